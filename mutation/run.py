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

mutmut mangles a mutant's name as ``<module>.x_<function>__mutmut_<n>`` (or ``xǁClassǁmethod``).
"""
from __future__ import annotations

import argparse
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
    return tomllib.loads((HERE / "targets.toml").read_text())["file"]


def slug(path: str) -> str:
    return path.replace("/", "__").removesuffix(".py")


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
    return rc, time.perf_counter() - t0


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
    work = WORK / slug(path)
    if collect_only:  # results of an earlier (e.g. interrupted after the run) mutmut run in work/
        prev = RESULTS / f"{slug(path)}.json"
        rc, wall = None, json.loads(prev.read_text())["wall_s"] if prev.exists() else float("nan")
    else:
        prepare(work, t)
        print(f"mutmut: {path} against {' '.join(tests)}", flush=True)
        rc, wall = run_mutmut(work, max_children)
    status = collect(work, path)
    out = {"path": path, "tests": tests, "deselect": t.get("deselect", []), "isolation": t.get("isolation", "fork"),
           "wall_s": round(wall, 1), "mutmut_exit": rc,
           "mutmut_version": _mutmut_version(), "status": status,
           "survivor_diffs": diffs(work, path, [k for k, s in status.items() if s not in KILLED])}
    return save(out, wall)


def save(out: dict, wall: float) -> dict:
    """Write one file's results to mutation/results/ and print its killed fraction."""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{slug(out['path'])}.json").write_text(json.dumps(out, indent=1, ensure_ascii=False) + "\n")
    n, k = len(out["status"]), sum(s in KILLED for s in out["status"].values())
    print(f"  {k}/{n} killed ({100 * k / max(n, 1):.1f} %) in {wall:.0f} s", flush=True)
    return out


def rerun_survivors(t: dict, max_children: int) -> dict:
    """Re-test only the last run's survivors (and undecided) against the current tests.

    Adding tests cannot revive a killed mutant, so the other verdicts stand. The tests and the
    test selection of ``work/`` are refreshed from the repo first; mutmut's named run resets the
    verdicts it was not asked about, so they are restored from the previous results afterwards.
    """
    path, tests = t["path"], t["tests"]
    work = WORK / slug(path)
    prev_file = RESULTS / f"{slug(path)}.json"
    if not prev_file.exists() or not (work / "mutants").is_dir():
        raise SystemExit(f"{path}: no earlier run to re-check (run it first without --rerun-survivors)")
    prev = json.loads(prev_file.read_text())
    names = [k for k, s in prev["status"].items() if s not in KILLED]
    for dst in (work / "tests", work / "mutants" / "tests"):
        copy_tests(dst)
    block = mutmut_block(t)
    for pp in (work / "pyproject.toml", work / "mutants" / "pyproject.toml"):
        if pp.exists():
            text = pp.read_text()
            pp.write_text(text[:text.index("\n[tool.mutmut]")] + block)
    print(f"mutmut: re-checking {len(names)} survivors of {path}", flush=True)
    rc, wall = run_mutmut(work, max_children, names)
    status = dict(prev["status"])
    status.update({k: v for k, v in collect(work, path).items() if k in names})
    out = {**prev, "tests": tests, "deselect": t.get("deselect", []), "mutmut_exit": rc, "status": status,
           "survivor_diffs": diffs(work, path, [k for k, s in status.items() if s not in KILLED]),
           "note": (prev.get("note", "") + "; " if prev.get("note") else "")
           + f"{len(names)} survivors re-checked against the current tests in {wall:.0f} s"}
    return save(out, wall)


def _mutmut_version() -> str:
    from importlib.metadata import version

    return version("mutmut")


def report() -> str:
    notes = {}
    for f in sorted(HERE.glob("notes*.toml")):  # notes.toml, plus one notes_<file>.toml per target
        notes.update(tomllib.loads(f.read_text()).get("mutant", {}))
    rows, details = [], []
    for t in targets():
        f = RESULTS / f"{slug(t['path'])}.json"
        if not f.exists():
            rows.append(f"| `{t['path']}` | not run | | | | | | | | {' '.join(t['tests'])} | |")
            continue
        r = json.loads(f.read_text())
        st = r["status"]
        n = len(st)
        killed = sum(s in KILLED for s in st.values())
        undecided = [k for k, s in st.items() if s in UNDECIDED]
        surv = [k for k, s in st.items() if s not in KILLED and s not in UNDECIDED]
        explained = [k for k in surv if k in notes]
        timeouts = sum(s == "timeout" for s in st.values())
        rows.append(f"| `{r['path']}` | {n} | {killed} ({timeouts} by timeout) | {len(surv)} | {len(explained)} | "
                    f"{len(undecided)} | {100 * killed / max(n, 1):.1f} % | "
                    f"{100 * (killed + len(explained)) / max(n, 1):.1f} % | {r['wall_s']:.0f} s | "
                    f"{' '.join(r['tests'])}{''.join(' (not ' + d + ')' for d in r.get('deselect', []))} | "
                    f"{r.get('note', '')} |")
        if surv:
            details.append(f"\n### `{r['path']}`: {len(surv)} surviving\n")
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
        "crashed on; *explained* are survivors shown (`mutation/notes.toml`) to be equivalent to "
        "the original or out of the tests' reach by design. mutmut does not mutate decorated "
        "functions, so the numba kernels (`@nb.njit`) are not in these counts.", "",
        "| file | mutants | killed | survived | explained | undecided | killed % | killed + explained % | wall | tests | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    text = "\n".join(head + rows) + "\n" + ("\n## Surviving mutants\n" + "\n".join(details) + "\n" if details else "")
    (HERE / "report.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", nargs="*", default=None, help="paths from targets.toml (default: all)")
    ap.add_argument("--max-children", type=int, default=2)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--collect-only", action="store_true", help="re-read the results of the last run in .cache/mutation")
    ap.add_argument("--rerun-survivors", action="store_true",
                    help="re-test only the last run's survivors against the current tests (after adding tests)")
    a = ap.parse_args(argv)
    if not a.report_only:
        chosen = [t for t in targets() if a.files is None or t["path"] in a.files]
        unknown = set(a.files or ()) - {t["path"] for t in chosen}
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
