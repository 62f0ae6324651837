"""Every notebook of the book executes without error (jupytext reads the MyST ``.md``, nbclient runs it).

One test per notebook, so ``pytest -n 2`` spreads them over the workers. The notebooks share the
template cache and ``results/`` (onboardings and runs are keyed by config and reused), so their
executions take one file lock: a notebook never recomputes, in parallel, what another one is
computing (both workers would pay for the same onboarding). Other tests run beside them.

Marked ``slow`` (``make test`` runs them, ``make test-fast`` does not); they need the real data
(the ``shared_data`` fixture skips, or fails under CI, without it).
"""
from __future__ import annotations

import contextlib
import fcntl
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.md"))
CELL_TIMEOUT_S = 1800  # a cold template cache makes the onboarding cells long

pytestmark = pytest.mark.slow


@contextlib.contextmanager
def _shared_cache_lock():
    from geo6dpose.paths import cache_dir

    path = cache_dir() / "notebooks.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def test_every_notebook_is_in_the_book():
    from geo6dpose.report.book_build import BOOK, toc_files

    listed = set(toc_files(BOOK / "_toc.yml"))
    assert NOTEBOOKS, "no notebooks found"
    assert [p.stem for p in NOTEBOOKS if f"notebooks/{p.stem}" not in listed] == []


# Appended (in memory only) to the table notebooks: dumps the table they display and where each
# row's run lives, so the test can hold the table against the run records on disk.
TABLE_MARK = "GEO6D_TABLE_CHECK="
TABLE_DUMP = (
    "import json as _json\n"
    f"print({TABLE_MARK!r} + _json.dumps({{'rows': table.reset_index().astype(str).to_dict('records'), "
    "'out_dirs': [str(r.out_dir) if r.status == 'done' and r.out_dir is not None else None for r in records]}))"
)


def is_table_notebook(text: str) -> bool:
    # the table pages' one cell, book_helpers.table_page: it defines `records` and `table`
    return "book_helpers.table_page(" in text


def check_table_against_runs(rows: list[dict], out_dirs: list[str | None]) -> int:
    """Every row of a displayed table shows its run's ``run.json`` (AR, time, images, data), and
    run.json's scores are the evaluator's own ``scores_bop19.json``. Returns the rows checked."""
    from geo6dpose.bop.scoring import SCORES_FILENAME
    from geo6dpose.experiments.grid import NO_GT_SCORE
    from geo6dpose.io import read_json

    assert len(rows) == len(out_dirs)
    checked = 0
    for row, out in zip(rows, out_dirs):
        if out is None:
            assert row["AR (ours)"].startswith("not run"), row
            continue
        run = read_json(Path(out) / "run.json")
        assert run["status"] == "done" and (row["dataset"], row["protocol"]) == (run["dataset"], run["protocol"]), row
        sc = run["scores"]
        if sc:
            assert row["AR (ours)"] == f"{100 * sc['bop19_average_recall']:.1f}", (row, sc)
            assert read_json(Path(out) / SCORES_FILENAME) == sc
        else:
            assert row["AR (ours)"] == NO_GT_SCORE, row
        assert row["t s/img (ours)"] == f"{run['time_per_image']:.3f}" and row["images"] == str(run["n_images"]), row
        checked += 1
    return checked


def test_table_check_catches_a_table_that_is_not_its_run_record(tmp_path):
    from geo6dpose.experiments import grid
    from geo6dpose.report import tables
    from geo6dpose.io import write_json

    spec = grid.table_specs("6", ["lmo"], "tiny")[0]
    out = tmp_path / "run"
    scores = {"bop19_average_recall": 0.4321, "bop19_average_time_per_image": 1.25}
    write_json(out / "run.json", {"status": "done", "scores": scores, "time_per_image": 1.25, "n_images": 1,
                                  "dataset": "lmo", "protocol": spec.protocol})
    write_json(out / "scores_bop19.json", scores)
    recs = [grid.cached_record(spec, out), grid.RunRecord(spec, "not run: no weights")]
    rows = [{k: str(v) for k, v in r.items()} for r in tables.table_rows(recs)]
    assert check_table_against_runs(rows, [str(out), None]) == 1
    for key, wrong in (("AR (ours)", "43.3"), ("t s/img (ours)", "1.200"), ("images", "2")):
        with pytest.raises(AssertionError):
            check_table_against_runs([{**rows[0], key: wrong}, rows[1]], [str(out), None])
    write_json(out / "scores_bop19.json", {**scores, "bop19_average_recall": 0.5})  # run.json != evaluator
    with pytest.raises(AssertionError):
        check_table_against_runs(rows, [str(out), None])


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path: Path, shared_data):
    import jupytext
    import nbclient
    import nbformat

    nb = jupytext.read(path)
    table_nb = is_table_notebook(path.read_text())
    if table_nb:
        nb.cells.append(nbformat.v4.new_code_cell(TABLE_DUMP))
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    with _shared_cache_lock():
        t0 = time.perf_counter()
        client.execute()  # raises CellExecutionError (with the cell's traceback) on any error
    print(f"{path.name}: executed in {time.perf_counter() - t0:.1f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert errors == []
    if table_nb:
        import json

        dumps = [ln[len(TABLE_MARK):] for o in nb.cells[-1].get("outputs", []) if o.get("name") == "stdout"
                 for ln in o["text"].splitlines() if ln.startswith(TABLE_MARK)]
        assert len(dumps) == 1, nb.cells[-1].get("outputs")
        d = json.loads(dumps[0])
        check_table_against_runs(d["rows"], d["out_dirs"])
