"""Mutation testing of the core kernels with mutmut (``make mutation``; not part of ``make test``).

For each file of ``mutation/targets.toml`` (one at a time: CPU is scarce) this copies the package
and the tests into ``.cache/mutation/<file>/`` (git-ignored), writes a ``[tool.mutmut]`` block
there that mutates only that file and selects only its fast tests, runs ``mutmut run`` and stores
the per-mutant outcome in ``mutation/results/<file>.json``. ``mutation/report.md`` is then rebuilt
from every stored result plus the explanations of surviving mutants in ``mutation/notes.toml``.

    python mutation/run.py                                   # every file
    python mutation/run.py --files geo6dpose/inference/wae.py --max-children 1
    python mutation/run.py --report-only                     # rebuild report.md from results/
    python mutation/run.py --files F --rerun-survivors       # after new tests: re-test F's survivors only
    python mutation/run.py --files geo6dpose/inference/ransac.py::kernels   # ransac's numba kernels only

mutmut leaves decorated functions alone, so the ``@nb.njit`` kernels need their own work tree: a
targets.toml entry with ``kernels = true`` (id ``<path>::kernels``, its own results file and report
row) copies the file with each njit decorator turned into a comment (the kernel runs as plain
Python, ``nb.prange`` being ``range`` outside numba) and every other function decorated with a
no-op, so mutmut mutates the kernels and nothing else. Its tests must keep the pure-Python kernels'
inputs small.

mutmut mangles a mutant's name as ``<module>.x_<function>__mutmut_<n>`` (or ``xǁClassǁmethod``).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
WORK = REPO / ".cache" / "mutation"
KILLED = {"killed", "timeout", "segfault", "caught by type check"}  # a test (or the clock) noticed
# no verdict: not run (interrupted), no test reaches the code, or stopped by a signal mutmut does
# not map (e.g. SIGTERM from its wall-clock limit on a starved machine)
UNDECIDED = {"not checked", "suspicious", "check was interrupted by user"}


def targets() -> list[dict]:
    """targets.toml's entries; its top-level ``deselect`` is prepended to each entry's own."""
    conf = tomllib.loads((HERE / "targets.toml").read_text())
    common = conf.get("deselect", [])
    return [{**t, "deselect": common + t.get("deselect", [])} for t in conf["file"]]


def tid(t: dict) -> str:
    """A targets.toml entry's id for --files: its path, plus ``::kernels`` for a kernels entry."""
    return t["path"] + ("::kernels" if t.get("kernels") else "")


def slug(t: dict | str) -> str:
    if isinstance(t, str):
        return t.replace("/", "__").removesuffix(".py")
    return slug(t["path"]) + ("__kernels" if t.get("kernels") else "")


def label(t: dict) -> str:
    return f"`{t['path']}` (numba kernels)" if t.get("kernels") else f"`{t['path']}`"


def _is_njit(d: ast.expr) -> bool:
    f = d.func if isinstance(d, ast.Call) else d
    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
    return name in ("njit", "jit")


SKIP = "_mutation_skip"


def kernel_source(src: str) -> tuple[str, list[str]]:
    """The source of a kernels-only mutation tree, and the kernels' names.

    Each ``@nb.njit(...)`` decorator becomes a comment (the kernel runs as plain Python; mutmut
    mutates undecorated functions) and every other function of the module, top level or method,
    gets ``@_mutation_skip`` (a no-op: mutmut leaves decorated functions alone).
    """
    tree = ast.parse(src)
    lines = src.splitlines(keepends=True)
    kernels, inserts = [], []
    funcs = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    funcs += [m for c in tree.body if isinstance(c, ast.ClassDef) for m in c.body
              if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef))]
    for fn in funcs:
        jit = [d for d in fn.decorator_list if _is_njit(d)]
        if jit:
            kernels.append(fn.name)
            for d in jit:
                for i in range(d.lineno - 1, d.end_lineno):
                    ind = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
                    lines[i] = f"{ind}# (mutation) {lines[i].strip()}\n" if i == d.lineno - 1 else "\n"
        else:
            first = min([d.lineno for d in fn.decorator_list] + [fn.lineno]) - 1
            inserts.append((first, " " * fn.col_offset + f"@{SKIP}\n"))
    if not kernels:
        raise SystemExit("kernels = true, but the file has no @njit function")
    top = min(min([d.lineno for d in n.decorator_list] + [n.lineno]) for n in tree.body
              if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))) - 1
    inserts.append((top, f"{SKIP} = lambda f: f  # (mutation) mutmut leaves decorated functions alone\n\n\n"))
    for i, text in sorted(inserts, key=lambda x: x[0], reverse=True):
        lines.insert(i, text)
    return "".join(lines), kernels


def mutmut_block(t: dict) -> str:
    """The ``[tool.mutmut]`` block of one targets.toml entry (path, tests, deselect, isolation)."""
    def arr(xs):
        return "[" + ", ".join(json.dumps(x) for x in xs) + "]"

    path, tests = t["path"], t["tests"]
    extra = [a for d in t.get("deselect", []) for a in ("--deselect", d)]
    return "\n".join([
        "", "[tool.mutmut]",
        'source_paths = ["geo6dpose"]',
        f"only_mutate = {arr([path])}",
        f"pytest_add_cli_args_test_selection = {arr(tests)}",
        f'pytest_add_cli_args = {arr(["-p", "no:cacheprovider", "-p", "no:xdist", "-q", "-x", *extra])}',
        # "fork": workers fork from the process that ran the tests once, so numba's compiled
        # kernels are inherited (a fresh interpreter per mutant recompiles them: seconds of CPU,
        # read as timeouts); single-threaded torch/numba (run_mutmut's env) keeps the fork safe.
        # "forkserver" (targets.toml `isolation`) for files whose tests render: an EGL context
        # inherited through fork hangs the child, and every hang read as a "timeout" kill.
        f'process_isolation = "{t.get("isolation", "fork")}"',
        "use_git_change_detection = false",
        "",
    ])


_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc")


def copy_tests(dst: Path) -> None:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(REPO / "tests", dst, ignore=_IGNORE)


def prepare(work: Path, t: dict) -> None:
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    shutil.copytree(REPO / "geo6dpose", work / "geo6dpose", ignore=_IGNORE)
    copy_tests(work / "tests")
    text = (REPO / "pyproject.toml").read_text()
    if "[tool.mutmut]" in text:
        raise SystemExit("pyproject.toml already has a [tool.mutmut] block: this script writes its own")
    (work / "pyproject.toml").write_text(text + mutmut_block(t))
    if t.get("kernels"):
        target = work / t["path"]
        target.write_text(kernel_source(target.read_text())[0])


def run_mutmut(work: Path, max_children: int, names: list[str] = ()) -> tuple[int, float]:
    env = dict(os.environ)
    # the copied tests resolve ../shared/data from the copy: point them at the real one
    env.setdefault("GEO6D_SHARED_DATA", str(REPO.parent / "shared" / "data"))
    env.setdefault("GEO6D_CACHE", str(work / "cache"))
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[v] = "1"  # one thread per worker: fork-safe, and --max-children sets the CPU use
    # numba's OpenMP layer raise()s SIGTERM in a child forked after a parallel kernel ran in the
    # parent ("fork() called from a process already using GNU OpenMP"): every mutant whose tests
    # passed then died with -15 and read as "suspicious". The workqueue layer is fork-safe.
    env["NUMBA_THREADING_LAYER"] = "workqueue"
    t0 = time.perf_counter()
    with open(work / "mutmut.log", "w") as log:
        rc = subprocess.call([sys.executable, "-m", "mutmut", "run", "--max-children", str(max_children), *names],
                             cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    if rc != 0:
        # e.g. "failed to collect stats": a test of the selection fails on the unmutated code, and
        # every mutant would be recorded "not checked"; keep the previous results instead
        tail = (work / "mutmut.log").read_text(errors="replace").replace("\r", "\n").strip().splitlines()[-8:]
        raise SystemExit(f"mutmut exited {rc} in {work} (nothing saved):\n  " + "\n  ".join(tail))
    return rc, wall


def collect(work: Path, path: str) -> dict[str, str]:
    from mutmut.stats import status_by_exit_code

    meta = json.loads((work / "mutants" / (path + ".meta")).read_text())
    return {k: status_by_exit_code[v] for k, v in sorted(meta["exit_code_by_key"].items())}


_DIFFS = """
import json, sys
from mutmut.mutation.diff_apply import get_diff_for_mutant
out = {}
for name in sys.argv[2:]:
    d = get_diff_for_mutant(name, path=sys.argv[1])
    out[name] = "\\n".join(ln for ln in d.splitlines() if ln.startswith(("+", "-")) and not ln.startswith(("+++", "---")))
print(json.dumps(out))
"""


def diffs(work: Path, path: str, names: list[str]) -> dict[str, str]:
    """The changed lines of each mutant, from mutmut's own diff (one process for all of them)."""
    if not names:
        return {}
    p = subprocess.run([sys.executable, "-c", _DIFFS, path, *names], cwd=work, capture_output=True, text=True,
                       check=True)
    return json.loads(p.stdout)


def run_file(t: dict, max_children: int, collect_only: bool = False) -> dict:
    path, tests = t["path"], t["tests"]
    work = WORK / slug(t)
    if collect_only:  # results of an earlier (e.g. interrupted after the run) mutmut run in work/
        prev = RESULTS / f"{slug(t)}.json"
        rc, wall = None, json.loads(prev.read_text())["wall_s"] if prev.exists() else float("nan")
    else:
        prepare(work, t)
        print(f"mutmut: {tid(t)} against {' '.join(tests)}", flush=True)
        rc, wall = run_mutmut(work, max_children)
    status = collect(work, path)
    out = {"path": path, "kernels": bool(t.get("kernels")), "tests": tests, "deselect": t.get("deselect", []), "isolation": t.get("isolation", "fork"),
           "wall_s": round(wall, 1), "mutmut_exit": rc,
           "mutmut_version": _mutmut_version(), "status": status,
           "survivor_diffs": diffs(work, path, [k for k, s in status.items() if s not in KILLED])}
    return save(t, out, wall)


def save(t: dict, out: dict, wall: float) -> dict:
    """Write one file's results to mutation/results/ and print its killed fraction."""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{slug(t)}.json").write_text(json.dumps(out, indent=1, ensure_ascii=False) + "\n")
    n, k = len(out["status"]), sum(s in KILLED for s in out["status"].values())
    print(f"  {k}/{n} killed ({100 * k / max(n, 1):.1f} %) in {wall:.0f} s", flush=True)
    return out


def rerun_survivors(t: dict, max_children: int) -> dict:
    """Re-test only the last run's survivors (and undecided) against the current tests.

    Adding tests cannot revive a killed mutant, so the other verdicts stand. The tests and the
    test selection of ``work/`` are refreshed from the repo first (or ``work/`` is built afresh
    when it is gone, e.g. on another machine); mutmut's named run resets the verdicts it was not
    asked about, so they are restored from the previous results afterwards. mutmut numbers the
    mutants of each function in order, so a changed function renames them: each re-run mutant's
    diff must be the stored one, else nothing is saved (run the whole file instead).
    """
    path, tests = t["path"], t["tests"]
    work = WORK / slug(t)
    prev_file = RESULTS / f"{slug(t)}.json"
    if not prev_file.exists():
        raise SystemExit(f"{tid(t)}: no earlier run to re-check (run it first without --rerun-survivors)")
    prev = json.loads(prev_file.read_text())
    names = [k for k, s in prev["status"].items() if s not in KILLED]
    if (work / "mutants").is_dir():
        for dst in (work / "tests", work / "mutants" / "tests"):
            copy_tests(dst)
        block = mutmut_block(t)
        for pp in (work / "pyproject.toml", work / "mutants" / "pyproject.toml"):
            if pp.exists():
                text = pp.read_text()
                pp.write_text(text[:text.index("\n[tool.mutmut]")] + block)
    else:
        prepare(work, t)
    print(f"mutmut: re-checking {len(names)} survivors of {tid(t)}", flush=True)
    rc, wall = run_mutmut(work, max_children, names)
    now = diffs(work, path, names)
    moved = [k for k in names if now.get(k) != prev["survivor_diffs"].get(k)]
    if moved:
        raise SystemExit(f"{tid(t)}: {len(moved)} survivors are other mutants now (the file changed), e.g. "
                         f"{moved[0]}: run the whole file; nothing saved")
    status = dict(prev["status"])
    status.update({k: v for k, v in collect(work, path).items() if k in names})
    out = {**prev, "tests": tests, "deselect": t.get("deselect", []), "mutmut_exit": rc, "status": status,
           "survivor_diffs": {k: now[k] for k, s in status.items() if s not in KILLED},
           "note": (prev.get("note", "") + "; " if prev.get("note") else "")
           + f"{len(names)} survivors re-checked against the current tests in {wall:.0f} s"}
    return save(t, out, wall)


def _mutmut_version() -> str:
    from importlib.metadata import version

    return version("mutmut")


def report() -> str:
    notes = {}
    for f in sorted(HERE.glob("notes*.toml")):  # notes.toml, plus one notes_<file>.toml per target
        notes.update(tomllib.loads(f.read_text()).get("mutant", {}))
    rows, details = [], []
    common = tomllib.loads((HERE / "targets.toml").read_text()).get("deselect", [])
    for t in targets():
        f = RESULTS / f"{slug(t)}.json"
        if not f.exists():
            rows.append(f"| {label(t)} | not run | | | | | | | | {' '.join(t['tests'])} | |")
            continue
        r = json.loads(f.read_text())
        st = r["status"]
        n = len(st)
        killed = sum(s in KILLED for s in st.values())
        undecided = [k for k, s in st.items() if s in UNDECIDED]
        surv = [k for k, s in st.items() if s not in KILLED and s not in UNDECIDED]
        explained = [k for k in surv if k in notes]
        timeouts = sum(s == "timeout" for s in st.values())
        rows.append(f"| {label(t)} | {n} | {killed} ({timeouts} by timeout) | {len(surv)} | {len(explained)} | "
                    f"{len(undecided)} | {100 * killed / max(n, 1):.1f} % | "
                    f"{100 * (killed + len(explained)) / max(n, 1):.1f} % | {r['wall_s']:.0f} s | "
                    f"{' '.join(r['tests'])}{''.join(' (not ' + d + ')' for d in r.get('deselect', []) if d not in common)} | "
                    f"{r.get('note', '')} |")
        if surv:
            details.append(f"\n### {label(t)}: {len(surv)} surviving\n")
            for k in surv:
                why = notes.get(k, "**not explained yet**")
                details.append(f"- `{k}` ({st[k]}): {why}\n\n  ```diff\n" +
                               "\n".join("  " + ln for ln in r["survivor_diffs"].get(k, "").splitlines()) +
                               "\n  ```")
    head = [
        "# Mutation testing report", "",
        "Generated by `make mutation` (`python mutation/run.py`, mutmut "
        f"{_mutmut_version()}); each file is mutated alone and run against only its fast tests "
        "(`mutation/targets.toml`). *killed* counts mutants a test failed on, timed out on or "
        "crashed on; *explained* are survivors shown (`mutation/notes*.toml`) to be equivalent to "
        "the original or out of the tests' reach by design." + (
            " Every row's tests run without " + ", ".join(f"`{d}`" for d in common)
            + " (targets.toml's top-level `deselect`: they fail on the unmutated code)." if common else ""), "",
        "mutmut does not mutate decorated functions, so the numba kernels (`@nb.njit`) have rows of "
        "their own, *(numba kernels)*: a separate work tree where each njit decorator is dropped "
        "(the kernel runs as plain Python, `nb.prange` is `range`) and every other function of the "
        "file carries a no-op decorator, so only the kernels are mutated; their tests keep the "
        "inputs small enough for pure-Python kernels. A kernel mutant is judged by what the Python "
        "kernel computes: numba's own semantics (fastmath reassociation in `_score`, integer "
        "widening, no bounds checks) are not what was mutated.", "",
        "**Never mutated**, in any row, so these counts say nothing about them: module-level "
        "statements, constants included; `@property` methods and every other decorated non-kernel "
        "function (mutmut skips decorated functions but `@staticmethod`/`@classmethod`); default "
        "argument values that are not a plain name, number or string (mutmut leaves them so that a "
        "mutant cannot fail at import); dataclass field defaults (class bodies are not mutated); "
        "type annotations; decorators and their arguments (e.g. `cache=True`, `parallel=True`, "
        "`fastmath=True`). What covers them instead:", "",
        "- pinned against their sources by `tests/test_published_constants.py` (bop_toolkit's "
        "`eval_bop19_pose.py` / `eval_calc_errors.py` as quoted in GUIDE.md, the paper's design "
        "choices, the docstrings of project choices): metrics.py `VSD_TAUS`, `VSD_THRESHOLDS`, "
        "`MSSD_THRESHOLDS`, `MSPD_THRESHOLDS`, `MSPD_REFERENCE_WIDTH`, `MAX_SYM_DISC_STEP`, "
        "`VSD_DELTA_DEFAULT` (and `DatasetSpec.vsd_delta`, ITODD 5 mm), ransac.py "
        "`_MIN_AREA_FRACTION`, `_REFIT_ROUNDS`, crop.py `PATCH_DEPTH_SAMPLES`, "
        "`PATCH_DEPTH_SPAN`, and the config defaults of the paper (alpha 25, delta 60, N_V 396, "
        "PCA 256, 420 px, gamma 0.3, top-k 15, tau 0.05 d, 6 inliers, 20 scene points);", "",
        "- by behaviour tests only, no pin (tuning, memory or numeric guards without an outside "
        "source): matching.py `_BLOCK_BYTES`, `_LAYOUT_CACHE_SIZE`; metrics.py `_CHUNK_ELEMENTS`, "
        "`RENDER_MAX_COORD_MM`, `RIGID_ATOL`; wae.py `_CDIST_CHUNK`; crop.py `BOX_FRACTION`, "
        "`MIN_FOCAL_FRACTION`; the string constants of scoring.py (`METRICS`, the score file "
        "names: tests/test_scoring_contract.py reads them back); scoring.py's two `@property` "
        "`average_recall` (MetricRecalls, EvaluationResult), checked against published recalls "
        "by tests/test_scoring.py.", "",
        "| file | mutants | killed | survived | explained | undecided | killed % | killed + explained % | wall | tests | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    text = "\n".join(head + rows) + "\n" + ("\n## Surviving mutants\n" + "\n".join(details) + "\n" if details else "")
    (HERE / "report.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", nargs="*", default=None, help="paths from targets.toml, <path>::kernels for a kernels entry (default: all)")
    ap.add_argument("--max-children", type=int, default=2)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--collect-only", action="store_true", help="re-read the results of the last run in .cache/mutation")
    ap.add_argument("--rerun-survivors", action="store_true",
                    help="re-test only the last run's survivors against the current tests (after adding tests)")
    a = ap.parse_args(argv)
    if not a.report_only:
        chosen = [t for t in targets() if a.files is None or tid(t) in a.files]
        unknown = set(a.files or ()) - {tid(t) for t in chosen}
        if unknown:
            raise SystemExit(f"not in mutation/targets.toml: {sorted(unknown)}")
        for t in chosen:
            if a.rerun_survivors:
                rerun_survivors(t, a.max_children)
            else:
                run_file(t, a.max_children, a.collect_only)
    report()
    print(f"wrote {HERE / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
