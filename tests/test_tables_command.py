"""``geo6dpose tables`` (grid.make_tables): rendering, run-cache keys and stand-in rows, on fake
data sources and a monkeypatched ``run`` / estimator, so no onboarding or evaluation happens."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from geo6dpose.cli import main
from geo6dpose.experiments import grid as G
from geo6dpose.experiments import specs as S
from geo6dpose.report import tables
from geo6dpose.io import write_json


def fake_sources(subset, results):
    root = Path(results) / "nowhere"
    return {"lmo": G.DataSource("lmo", root, "LM-O (fake)", None, None, "no CNOS detections (fake)"),
            G.SYNTHETIC: G.DataSource(G.SYNTHETIC, root, "synthetic (fake)", None, root / "det.json", "simulated")}


@pytest.fixture
def fake_grid(monkeypatch):
    """DINO weights absent; every run 'done' with an AR that encodes its spec; calls recorded."""
    calls = []

    def fake_run(spec, src, subset, results, log=print):
        calls.append((spec, src.name, subset))
        ar = 0.001 * (len(calls) + 100)  # distinct per run: 10.1 %, 10.2 %, ...
        return G.RunRecord(spec, "done", {"bop19_average_recall": ar}, 0.5 + len(calls) / 1000, 1)

    monkeypatch.setattr(G, "data_sources", fake_sources)
    monkeypatch.setattr(S, "weights_available", lambda b: b == G.CLASSICAL)
    monkeypatch.setattr(G, "run", fake_run)
    monkeypatch.delenv(G.TEST_SCALE_ENV, raising=False)
    return calls


def _table_lines(md: str) -> list[list[str]]:
    rows = [ln for ln in md.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in rows]


def test_tables_command_writes_markdown_and_latex_of_every_run(fake_grid, tmp_path):
    done = G.make_tables(tmp_path, "2,6", "tiny", executor="serial", log=lambda *a: None)
    assert list(done) == ["2", "6"]
    for t, recs in done.items():
        md = (tmp_path / "tables" / f"table{t}.md").read_text()
        tex = (tmp_path / "tables" / f"table{t}.tex").read_text()
        header, sep, *body = _table_lines(md)
        assert header == list(tables.table_rows(recs)[0])
        assert header[:4] == ["row", "dataset", "protocol", "backbone"]
        assert {"AR (ours)", "t s/img (ours)", "images", "AR (paper)", "t (paper)"} <= set(header)
        assert len(body) == len(recs) and set(sep) == {"---"}
        for cells, r in zip(body, recs):  # the table shows exactly its records, in order
            c = dict(zip(header, cells))
            assert cells[:4] == [r.spec.row, r.spec.dataset, r.spec.protocol, r.spec.backbone]
            assert c["AR (ours)"] == f"{r.ar:.1f}" and c["t s/img (ours)"] == f"{r.time_per_image:.3f}"
            assert c["AR (paper)"] == ("-" if r.spec.paper_ar is None else f"{r.spec.paper_ar:.1f}")
        assert md.startswith(f"**{tables.CAPTIONS[t]}") and "tiny" in md.splitlines()[0]
        # LaTeX: one tabular line per record, with TeX's specials escaped
        assert tex.count(r" \\") == len(recs) + 1 and f"\\label{{tab:table{t}}}" in tex
        assert "AR (ours)" in tex and "\\%" not in md and "_" not in tex.replace("\\_", "")
    # runs went to the datasets of the fake sources, with the requested subset
    assert {(n, s) for _, n, s in fake_grid} == {("lmo", "tiny"), (G.SYNTHETIC, "tiny")}


def test_standin_rows_run_the_classical_backbone_without_paper_values(fake_grid, tmp_path):
    recs = G.make_tables(tmp_path, "6", "tiny", executor="serial", log=lambda *a: None)["6"]
    dino = [r for r in recs if r.spec.backbone != G.CLASSICAL]
    standins = [r for r in recs if r.spec.backbone == G.CLASSICAL]
    assert dino and len(standins) == len(dino)  # one weight-free copy per DINO row
    for d, s in zip(dino, standins):
        assert "stand-in" in s.spec.row and "classical" in s.spec.row
        assert s.spec.paper_ar is None and s.spec.paper_time is None
        assert s.spec.onboarding.backbone.name == G.CLASSICAL and s.spec.inference == d.spec.inference
        assert s.spec.key("tiny") != d.spec.key("tiny")
    md = (tmp_path / "tables" / "table6.md").read_text()
    assert all(s.spec.row in md for s in standins)
    # Table 3 varies the backbone itself: no stand-ins there
    specs, _ = G.grid_specs("3", "tiny", tmp_path)
    assert all(s.backbone != G.CLASSICAL for s in specs)


def test_reasons_and_no_gt_are_rendered_instead_of_numbers():
    spec = G.table_specs("6", ["lmo"], "tiny")[0]
    rows = tables.table_rows([G.RunRecord(spec, "not run: dinov2_vitb14 weights absent"),
                         G.RunRecord(spec, "done", {}, 0.25, 3)])
    assert rows[0]["AR (ours)"] == "not run: dinov2_vitb14 weights absent" and rows[0]["t s/img (ours)"] == ""
    assert rows[1]["AR (ours)"] == G.NO_GT_SCORE and rows[1]["images"] == 3
    tex = tables.render_latex([{"a_b": "50%", "c": "x & y"}], "cap_1", "tab:x")
    assert r"a\_b & c \\" in tex and r"50\% & x \& y \\" in tex and r"\caption{cap\_1}" in tex


def test_run_cache_keys_hash_what_determines_the_result():
    spec = G.table_specs("1", ["lmo"], "tiny")[0]
    k = spec.key("tiny")
    assert k == replace(spec, row="renamed", paper_ar=1.0).key("tiny")  # labels are not part of it
    assert k != spec.key("full")
    assert k != replace(spec, protocol="cnos-tgt").key("tiny")
    assert k != replace(spec, objects=(9,)).key("tiny")
    assert k != replace(spec, onboarding=replace(spec.onboarding, alpha_deg=30.0)).key("tiny")
    assert k != replace(spec, inference=replace(spec.inference, top_k=5)).key("tiny")
    # refine_* settings only count once a refiner is on
    assert k == replace(spec, inference=replace(spec.inference, refine_iterations=3)).key("tiny")
    icp = replace(spec, inference=replace(spec.inference, refine="icp"))
    assert icp.key("tiny") != k
    assert icp.key("tiny") != replace(icp, inference=replace(icp.inference, refine_iterations=3)).key("tiny")


def test_run_returns_the_cached_record_without_recomputing(tmp_path, monkeypatch):
    spec = G.table_specs("6", ["lmo"], "tiny")[0]
    out = tmp_path / "runs" / spec.key("tiny")
    write_json(out / "run.json", {"status": "done", "scores": {"bop19_average_recall": 0.42},
                                  "time_per_image": 1.5, "n_images": 1})
    monkeypatch.setattr(S, "skip_reason", lambda *a: pytest.fail("a cached run was planned again"))
    src = fake_sources("tiny", tmp_path)["lmo"]
    rec = G.run(spec, src, "tiny", tmp_path)
    assert rec.status == "done" and rec.ar == pytest.approx(42.0) and rec.out_dir == out
    # another subset is another key: not served from this cache
    monkeypatch.setattr(S, "skip_reason", lambda *a: "not run: test")
    assert G.run(spec, src, "full", tmp_path).status == "not run: test"


def test_skip_reasons(tmp_path, monkeypatch):
    src = fake_sources("tiny", tmp_path)["lmo"]
    spec = G.table_specs("6", ["lmo"], "tiny")[0]
    monkeypatch.setattr(S, "weights_available", lambda b: False)
    assert G.skip_reason(spec, src, "tiny") == \
        f"not run: {spec.backbone} weights absent (make weights BACKBONE={spec.backbone})"
    dense = replace(spec, onboarding=replace(spec.onboarding, alpha_deg=10.0))
    assert "exceeds the tiny subset's CI budget" in G.skip_reason(dense, src, "tiny")
    monkeypatch.setattr(S, "weights_available", lambda b: True)
    assert G.skip_reason(replace(spec, protocol="cnos-tgt"), src, "tiny") == "not run: no CNOS detections (fake)"


def test_cli_tables_unknown_table_is_one_line(fake_grid, tmp_path, capsys):
    assert main(["tables", "--out", str(tmp_path), "--tables", "7", "--subset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "unknown table '7'" in err and len(err.strip().splitlines()) == 1


def test_run_cache_keys_follow_the_code_that_computes_results(tmp_path, monkeypatch):
    """A result cached by other library code is not reused; editing a book or label file keeps it."""
    import shutil

    from geo6dpose import provenance

    pkg = tmp_path / "geo6dpose"
    shutil.copytree(Path(provenance.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    before = provenance.code_fingerprint(str(pkg))
    (pkg / "report" / "labels.py").write_text("# reworded\n", encoding="utf-8")
    assert provenance.code_fingerprint.__wrapped__(str(pkg)) == before
    (pkg / "diagnostics" / "new_probe.py").write_text("x = 1\n")  # presentation folders by rule
    assert provenance.code_fingerprint.__wrapped__(str(pkg)) == before
    (pkg / "datagen" / "new_scenes.py").write_text("x = 1\n")  # a new computing module, listed nowhere
    with_new = provenance.code_fingerprint.__wrapped__(str(pkg))
    assert with_new != before
    wae = pkg / "inference" / "wae.py"
    wae.write_text(wae.read_text() + "\n# changed\n")
    assert provenance.code_fingerprint.__wrapped__(str(pkg)) not in (before, with_new)

    spec = G.table_specs("1", ["lmo"], "tiny")[0]
    k = spec.key("tiny")
    monkeypatch.setattr(S, "code_fingerprint", lambda: "other-code")
    assert spec.key("tiny") != k
