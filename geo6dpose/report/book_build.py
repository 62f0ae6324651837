"""``make book``: build the HTML book offline with Jupyter Book 1.x, executing every notebook.

The book's sources are ``book/`` (config, table of contents, bibliography, intro) and
``notebooks/*.md`` (MyST notebooks, one per paper section). Sphinx only reads files under its
source folder, so both are staged into ``book/_build/src`` (``notebooks/`` beside the config),
then ``jupyter-book build -W --all`` runs: every notebook is executed on every build (``execute_notebooks: force``),
any cell error or Sphinx warning fails the build. The HTML lands in ``book/_build/html``.

Prints each notebook's execution time (from MyST-NB's log) and the total build time, then checks
that the HTML reads offline: a page that loads a script or stylesheet from outside the build
folder fails the build (``--list-external-urls`` lists every external URL of a built book).
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.report import book_offline
from geo6dpose.report.book_sources import BOOK, BOOK_FILES, NOTEBOOKS, jupyter_book_executable, toc_files  # noqa: F401

_EXECUTED = re.compile(r"(\S+\.md): Executed notebook in ([0-9.]+) seconds")


def stage(src: Path) -> Path:
    """Copy the book sources and the notebooks into ``src`` (replacing it); return it.

    Raises DataError if a notebook is missing from the table of contents or vice versa: a
    notebook left out would silently never be executed or shown.
    """
    notebooks = sorted(NOTEBOOKS.glob("*.md"))
    listed = set(toc_files(BOOK / "_toc.yml"))
    missing = [f"notebooks/{p.stem}" for p in notebooks if f"notebooks/{p.stem}" not in listed]
    if missing:
        raise DataError(BOOK / "_toc.yml", f"notebook(s) not in the table of contents: {', '.join(missing)}")
    present = {f"notebooks/{p.stem}" for p in notebooks} | {Path(f).stem for f in BOOK_FILES}
    absent = sorted(f for f in listed if f not in present)
    if absent:
        raise DataError(BOOK / "_toc.yml", f"entries without a source file: {', '.join(absent)}")
    if src.exists():
        shutil.rmtree(src)
    (src / "notebooks").mkdir(parents=True)
    for name in BOOK_FILES:
        shutil.copy2(BOOK / name, src / name)
    for p in notebooks:
        shutil.copy2(p, src / "notebooks" / p.name)
    return src


def build() -> tuple[int, dict[str, float], float]:
    """Stage, build and execute; returns (exit code, {notebook: execution s}, total build s)."""
    t0 = time.perf_counter()
    src = stage(BOOK / "_build" / "src")
    # --path-output book: Jupyter Book writes to book/_build/{html,jupyter_execute}
    cmd = [jupyter_book_executable(), "build", str(src), "--path-output", str(BOOK), "--builder", "html",
           "-W", "--keep-going", "--all"]  # --all: re-read (so re-execute) every page, not only changed ones
    times: dict[str, float] = {}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    for line in proc.stdout:
        sys.stdout.write(line)
        m = _EXECUTED.search(line)
        if m:
            times[Path(m.group(1)).stem] = float(m.group(2))
    rc = proc.wait()
    return rc, times, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m geo6dpose.report.book_build",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--list-external-urls", nargs="?", const=BOOK / "_build" / "html", type=Path, metavar="HTML_DIR",
                    help="print the external URLs of a built book (default book/_build/html) instead of building")
    args = ap.parse_args(argv)
    try:
        if args.list_external_urls:
            print(book_offline.format_url_list(book_offline.scan(args.list_external_urls), str(args.list_external_urls)))
            return 0
        rc, times, total = build()
        external = book_offline.scan(BOOK / "_build" / "html").of_kind("load") if rc == 0 else []
    except (ConfigError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if external:
        print("\npages load files from outside the build folder (they will not work offline):")
        for u in external:
            print(f"  {u.page}: <{u.tag}> {u.url}")
        rc = 1
    print("\nnotebook execution times (s):")
    for name, s in sorted(times.items()):
        print(f"  {name:40s} {s:8.1f}")
    print(f"  {'all notebooks':40s} {sum(times.values()):8.1f}")
    html = BOOK / "_build" / "html" / "index.html"
    status = f"book built: {html}" if rc == 0 else f"book build FAILED (exit code {rc}; see the log above)"
    print(f"{status}   total build time {total:.1f} s")
    return rc


if __name__ == "__main__":
    sys.exit(main())
