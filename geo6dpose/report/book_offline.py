"""Is the built book self-contained? External URLs in the HTML, and a small book for the checks.

A page is readable offline when everything it *loads* (``<script src>``, ``<link href>``,
``<img src>``, ``<iframe src>``, ...) lies inside the build folder; hyperlinks (``<a href>``) to
papers and projects are fine. :func:`scan` sorts every external URL of a built book into those
two kinds, plus the URLs written inside inline ``<script>`` blocks (configuration a script may
fetch from at run time, e.g. a Binder server for a launch button).

:func:`build_sample` builds a few pages of the book with the real ``book/_config.yml`` (notebook
execution off unless asked) in a folder of its own, so the offline checks (``tests/
test_book_offline.py``) test the real configuration in seconds instead of a full ``make book``.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path

from geo6dpose.errors import DataError, Geo6DError
from geo6dpose.io import atomic_write
from geo6dpose.report.book_sources import BOOK, BOOK_FILES, NOTEBOOKS, jupyter_book_executable, toc_files

# <link rel=...> values that name a document instead of loading a resource into the page.
_NON_LOADING_RELS = {"canonical", "alternate", "author", "license", "help", "search", "index",
                     "next", "prev", "previous", "first", "last", "up", "bookmark", "tag"}
_URL_IN_TEXT = re.compile(r"""(?:https?:)?//[A-Za-z0-9.-]+\.[A-Za-z]{2,}[^\s"'<>`)\\]*""")
# Tags whose URL attribute the browser fetches while showing the page.
_LOADING_ATTRS = {"script": "src", "img": "src", "iframe": "src", "source": "src", "embed": "src",
                  "video": "src", "audio": "src", "track": "src", "object": "data", "input": "src"}


def is_external(url: str) -> bool:
    """True for a URL that leaves the build folder (``http:``, ``https:``, protocol-relative)."""
    u = url.strip().lower()
    return u.startswith(("http://", "https://", "//"))


@dataclass(frozen=True)
class ExternalUrl:
    """One external URL on one page: ``kind`` is ``load`` (fetched to show the page), ``link``
    (a hyperlink) or ``inline-script`` (inside an inline ``<script>``); ``tag`` says where."""

    page: str
    kind: str
    tag: str
    url: str


class _PageScanner(HTMLParser):
    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.page = page
        self.found: list[ExternalUrl] = []
        self.scripts_src: list[str] = []
        self.has_math = False
        self._in_inline_script = False

    def handle_starttag(self, tag, attrs):
        a = {k: (v or "") for k, v in attrs}
        cls = a.get("class", "").split()
        if "math" in cls:
            self.has_math = True
        if tag == "script":
            if "src" in a:
                self.scripts_src.append(a["src"])
            else:
                self._in_inline_script = True
        if tag == "link" and a.get("href"):
            rels = set(a.get("rel", "").lower().split())
            kind = "link" if rels and rels <= _NON_LOADING_RELS else "load"
            self._add(kind, f"link rel={a.get('rel', '')}", a["href"])
        elif tag == "a" and a.get("href"):
            self._add("link", "a", a["href"])
        elif tag in _LOADING_ATTRS and a.get(_LOADING_ATTRS[tag]):
            self._add("load", tag, a[_LOADING_ATTRS[tag]])

    def handle_endtag(self, tag):
        if tag == "script":
            self._in_inline_script = False

    def handle_data(self, data):
        if self._in_inline_script:
            for url in _URL_IN_TEXT.findall(data):
                self._add("inline-script", "script", url)

    def _add(self, kind: str, tag: str, url: str):
        if is_external(url):
            self.found.append(ExternalUrl(self.page, kind, tag, url.strip()))


@dataclass
class ScanResult:
    """External URLs of a built book (``html_dir``), and for each page with maths its scripts."""

    html_dir: Path
    n_pages: int = 0
    urls: list[ExternalUrl] = field(default_factory=list)
    math_pages: dict[str, list[str]] = field(default_factory=dict)  # page -> its <script src>

    def of_kind(self, kind: str) -> list[ExternalUrl]:
        return [u for u in self.urls if u.kind == kind]


def html_pages(html_dir: Path) -> list[Path]:
    """The book's HTML pages (Sphinx's own ``_static``/``_sources`` copies left out)."""
    pages = [p for p in sorted(html_dir.rglob("*.html"))
             if not {"_static", "_sources", "_images"} & set(p.relative_to(html_dir).parts)]
    if not pages:
        raise DataError(html_dir, "no HTML pages: build the book first (make book)")
    return pages


def scan(html_dir: Path) -> ScanResult:
    """Every external URL of every page under ``html_dir``; which pages have maths."""
    html_dir = Path(html_dir)
    pages = html_pages(html_dir)
    result = ScanResult(html_dir, n_pages=len(pages))
    for path in pages:
        name = path.relative_to(html_dir).as_posix()
        parser = _PageScanner(name)
        parser.feed(path.read_text(encoding="utf-8", errors="replace"))
        result.urls += parser.found
        if parser.has_math:
            result.math_pages[name] = parser.scripts_src
    return result


def format_url_list(result: ScanResult, title: str) -> str:
    """Markdown: each distinct external URL by kind, with the number of pages it is on."""
    lines = [f"### {title}", "", f"{result.n_pages} HTML page(s) scanned, {len(result.math_pages)} with maths.", ""]
    names = {"load": "Loaded by the page (`<script src>`, `<link href>`, `<img src>`, ...)",
             "inline-script": "Inside inline `<script>` blocks (fetched by a script at run time)",
             "link": "Hyperlinks (`<a href>`, document `<link>`s; not loaded)"}
    for kind, heading in names.items():
        on_pages: dict[tuple[str, str], set[str]] = {}
        for u in result.of_kind(kind):
            on_pages.setdefault((u.tag, u.url), set()).add(u.page)
        lines += [f"**{heading}**: {len(on_pages) or 'none'}", ""]
        lines += [f"- `{url}` ({tag}, on {len(p)} page(s))" for (tag, url), p in sorted(on_pages.items(), key=lambda t: t[0][1])]
        lines += [""] if on_pages else []
    return "\n".join(lines)


# The keys of book/_config.yml that make the book offline (issue 20); without them Jupyter Book's
# defaults apply (MathJax from jsDelivr, thebe from unpkg, require.js and widgets from CDNs).
OFFLINE_SPHINX_KEYS = ("extensions", "nb_ipywidgets_js")


def build_sample(pages: list[str], out: Path, *, execute: bool = False, cdn_defaults: bool = False,
                 jupyter_book: str | None = None, timeout_s: float = 600) -> Path:
    """Build the notebooks ``pages`` (stems, e.g. ``03_mutual_filtering``) as a small book in ``out``.

    Uses the real ``book/_config.yml`` (and the book's intro, bibliography and references) with a
    table of contents of just these pages; notebook execution is off unless ``execute``;
    ``cdn_defaults`` drops the offline settings (:data:`OFFLINE_SPHINX_KEYS`), giving the book as
    it was built before them. Warnings are not errors here (cross-references to pages left out
    are expected). Returns the HTML folder; raises DataError if the build fails.
    """
    import yaml


    out = Path(out)
    src = out / "src"
    if src.exists():
        shutil.rmtree(src)
    (src / "notebooks").mkdir(parents=True)
    for name in BOOK_FILES:
        if name not in ("_toc.yml", "_config.yml"):
            shutil.copy2(BOOK / name, src / name)
    for stem in pages:
        nb = NOTEBOOKS / f"{stem}.md"
        if not nb.is_file():
            raise DataError(nb, "no such notebook")
        shutil.copy2(nb, src / "notebooks" / nb.name)
    config = yaml.safe_load((BOOK / "_config.yml").read_text())
    if not execute:
        config.setdefault("execute", {})["execute_notebooks"] = "off"
    if cdn_defaults:
        sphinx = config.setdefault("sphinx", {})
        for key in OFFLINE_SPHINX_KEYS:
            sphinx.get("config", {}).pop(key, None)
        sphinx["extra_extensions"] = ["sphinxcontrib.bibtex"]
    (src / "_config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    toc = {"format": "jb-book", "root": "intro",
           "chapters": [{"file": f"notebooks/{s}"} for s in pages] + [{"file": "bibliography"}]}
    (src / "_toc.yml").write_text(yaml.safe_dump(toc, sort_keys=False))
    cmd = [jupyter_book or jupyter_book_executable(), "build", str(src), "--path-output", str(out),
           "--builder", "html", "--all"]
    rc, log, _ = _run(cmd, timeout_s, src, "sample book build")
    html = out / "_build" / "html"
    if rc != 0 or not (html / "index.html").is_file():
        raise DataError(src, f"sample book build failed (exit {rc}): {log[-3000:]}")
    return html


def _run(cmd: list[str], timeout_s: float, where: Path, what: str) -> tuple[int, str, str]:
    """Run ``cmd`` in its own process group (a timeout ends its children too: notebook kernels,
    browser renderers); returns (exit code, stdout, stderr)."""
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as proc:
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise DataError(where, f"{what} took over {timeout_s:.0f} s") from None
    return proc.returncode, out, err


# --- the browser check --------------------------------------------------------------------------

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "chromium", "chromium-browser")
# Headless Chromium with every way out closed: a proxy that refuses, no name resolves, and none
# of Chrome's own background traffic. file:// pages still load their local files.
OFFLINE_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-default-apps", "--no-first-run",
                 "--disable-extensions", "--proxy-server=127.0.0.1:9", "--proxy-bypass-list=<-loopback>",
                 "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE localhost", "--hide-scrollbars")
_SCRIPT_BLOCK = re.compile(r"<script\b.*?</script>", re.S | re.I)


def find_chromium() -> str | None:
    """The Chromium executable (env ``CHROMIUM``, else the Debian package's), or None."""
    for cand in ((os.environ["CHROMIUM"],) if os.environ.get("CHROMIUM") else CHROMIUM_CANDIDATES):
        found = shutil.which(cand)
        if found:
            return found
    return None


def _run_chromium(chromium: str, page: Path, extra: list[str], timeout_s: float) -> str:
    import tempfile

    with tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        # virtual time: scripts (MathJax's typesetting, its font loads) run to completion before
        # the DOM is dumped or the screenshot taken
        cmd = [chromium, *OFFLINE_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=20000",
               *extra, Path(page).resolve().as_uri()]
        rc, out, err = _run(cmd, timeout_s, page, "chromium")
    if rc != 0:
        raise DataError(page, f"chromium failed (exit {rc}): {err[-1500:]}")
    return out


def offline_dom(chromium: str, page: Path, timeout_s: float = 60) -> str:
    """The DOM of ``page`` after headless Chromium, with networking disabled, ran its scripts."""
    return _run_chromium(chromium, page, ["--dump-dom"], timeout_s)


def offline_screenshot(chromium: str, page: Path, png: Path, size: tuple[int, int] = (1200, 900),
                       timeout_s: float = 60) -> Path:
    """A PNG of the top ``size`` (width, height px) of ``page``, shown offline as in :func:`offline_dom`."""
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(png.name + ".tmp.png")
    _run_chromium(chromium, page, [f"--window-size={size[0]},{size[1]}", f"--screenshot={tmp}"], timeout_s)
    if not tmp.is_file():
        raise DataError(page, "chromium wrote no screenshot")
    tmp.replace(png)  # atomic: a failed run leaves the previous screenshot
    return png


@dataclass(frozen=True)
class RenderedMaths:
    """What a browser made of a page's maths: rendered MathJax elements, TeX left as text."""

    n_formulas: int   # span/div.math elements in the built HTML
    n_rendered: int   # <mjx-container> elements in the DOM after the scripts ran
    raw_tex: list[str]  # TeX delimiters still in the text (outside <script>), e.g. "\\("


def rendered_maths(html: str, dom: str) -> RenderedMaths:
    """Compare a built page (``html``) with its DOM after rendering (``dom``)."""
    parser = _MathCounter()
    parser.feed(html)
    text = _SCRIPT_BLOCK.sub("", dom)
    raw = [d for d in ("\\(", "\\[") if d in text]
    return RenderedMaths(parser.n, text.count("<mjx-container"), raw)


class _MathCounter(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.n = 0

    def handle_starttag(self, tag, attrs):
        if tag in ("span", "div") and "math" in (dict(attrs).get("class") or "").split():
            self.n += 1


# --- command line -------------------------------------------------------------------------------

SCREENSHOT_PAGE = "03_mutual_filtering"  # Sec. 3.4, the template score equation
SAMPLE_PAGES = ("03_mutual_filtering", "04_pose_hypotheses_wae")


def url_report(out: Path, pages: list[str], execute: bool = False) -> str:
    """Markdown: the external URLs of a sample build before (CDN defaults) and after the offline settings."""
    import yaml
    from myst_nb.core.config import ipywidgets_js_factory


    before = scan(build_sample(pages, out / "before", execute=execute, cdn_defaults=True))
    after = scan(build_sample(pages, out / "after", execute=execute))
    how = "executed" if execute else "execution off"
    widgets_after = yaml.safe_load((BOOK / "_config.yml").read_text())["sphinx"]["config"].get("nb_ipywidgets_js")
    widgets = ["### Scripts MyST-NB adds to executed pages with ipywidgets state (`nb_ipywidgets_js`)", "",
               f"None on these pages ({how}: no widget outputs); the default, before:", ""]
    widgets += [f"- `{url}`" for url in ipywidgets_js_factory()]
    widgets += ["", f"After: `nb_ipywidgets_js: {widgets_after}` in `book/_config.yml`, so none.", ""]
    return "\n".join([
        "# External URLs in the built book, before and after bundling MathJax (issue 20)", "",
        "Generated by `python -m geo6dpose.report.book_offline urls-doc --out docs/offline_urls.md`: "
        f"the book's pages ({', '.join(f'`{p}`' for p in pages)}; {how}) built with "
        "`book/_config.yml` twice, once without its offline settings (Jupyter Book's CDN defaults, "
        "the config before) and once as it is. `python -m geo6dpose.report.book_build "
        "--list-external-urls` lists the same for the full book in `book/_build/html`.", "",
        format_url_list(before, "Before: Jupyter Book defaults"),
        format_url_list(after, "After: book/_config.yml"),
        *widgets,
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m geo6dpose.report.book_offline", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    u = sub.add_parser("urls", help="external URLs of a built book (markdown)")
    u.add_argument("html_dir", type=Path, nargs="?", default=Path("book/_build/html"))
    d = sub.add_parser("urls-doc", help="before/after URL lists of a sample build")
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--pages", nargs="+", help="notebook stems (default: every notebook in book/_toc.yml)")
    d.add_argument("--execute", action="store_true", help="execute the sample notebooks")
    s = sub.add_parser("screenshot", help="build one page and screenshot it offline in Chromium")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--page", default=SCREENSHOT_PAGE)
    s.add_argument("--execute", action="store_true", help="execute the notebook (else code cells without outputs)")
    s.add_argument("--timeout", type=float, default=600, help="limit on the page's build (s)")
    s.add_argument("--size", default="1200x900", help="window WIDTHxHEIGHT px (the top of the page is shot)")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "urls":
            print(format_url_list(scan(args.html_dir), str(args.html_dir)))
        elif args.cmd == "urls-doc":
            pages = args.pages or [Path(f).name for f in toc_files(BOOK / "_toc.yml") if f.startswith("notebooks/")]
            with tempfile.TemporaryDirectory(prefix="book-urls-") as tmp:
                text = url_report(Path(tmp), pages, args.execute)
            with atomic_write(args.out, "w") as f:
                f.write(text)
            print(f"wrote {args.out}")
        else:
            chromium = find_chromium()
            if chromium is None:
                raise DataError(Path("chromium"), "not installed (apt-get install -y chromium; make setup does it as root)")
            with tempfile.TemporaryDirectory(prefix="book-shot-") as tmp:
                t0 = time.perf_counter()
                html = build_sample([args.page], Path(tmp), execute=args.execute, timeout_s=args.timeout)
                print(f"built {args.page} ({'executed' if args.execute else 'execution off'}) "
                      f"in {time.perf_counter() - t0:.0f} s")
                page = html / "notebooks" / f"{args.page}.html"
                got = rendered_maths(page.read_text(), offline_dom(chromium, page))
                if got.n_rendered < got.n_formulas or got.raw_tex:
                    raise DataError(page, f"maths not rendered offline: {got}")
                w, h = (int(x) for x in args.size.lower().split("x"))
                offline_screenshot(chromium, page, args.out, size=(w, h))
            print(f"wrote {args.out} ({got.n_rendered} of {got.n_formulas} formulas rendered offline)")
    except Geo6DError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
