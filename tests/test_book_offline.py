"""The built book reads offline: no page loads anything from outside the build folder, and its maths
renders in a browser with networking disabled (issue 20).

A small book of two maths-heavy pages is built with the real ``book/_config.yml`` (notebook
execution off, so this takes seconds, not a full ``make book``). The browser check runs headless
Debian Chromium from ``file://`` with a proxy that refuses and no name resolution; it skips
where Chromium is absent, and fails under ``CI=true`` (``make setup`` installs it as root).
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

import pytest

from geo6dpose.report import book_offline as bo

PAGES = list(bo.SAMPLE_PAGES)  # 03 (Sec. 3.4) and 04 (Sec. 3.5): inline and display maths
CDN_MATHJAX = "https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js"  # Jupyter Book's default


@pytest.fixture(scope="module")
def html(tmp_path_factory) -> Path:
    """The sample book, built once per test session (``pytest -n 2`` workers share it)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of one session
    out = root / "offline_book"
    with open(root / "offline_book.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the first worker builds, the others wait for it
        if not (out / "built").is_file():
            bo.build_sample(PAGES, out)
            (out / "built").touch()
    return out / "_build" / "html"


@pytest.fixture(scope="module")
def chromium() -> str:
    found = bo.find_chromium()
    if found is None:
        msg = "Chromium not installed: apt-get install -y chromium (make setup does it when run as root)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " (CI=true: the browser check must run)")
        pytest.skip(msg)
    return found


def test_scanner_sorts_external_urls(tmp_path):
    page = tmp_path / "p.html"
    page.write_text(f"""<html><head>
<script src="{CDN_MATHJAX}"></script><script src="_static/local.js"></script>
<link rel="stylesheet" href="//fonts.example.com/a.css"><link rel="next" href="https://example.org/n">
<script>const THEBE_JS_URL = "https://unpkg.com/thebe@0.8.2/lib/index.js"</script></head>
<body><a href="https://arxiv.org/abs/2508.10104">paper</a><img src="http://example.com/x.png">
<span class="math notranslate nohighlight">\\(x\\)</span></body></html>""")
    r = bo.scan(tmp_path)
    assert sorted(u.url for u in r.of_kind("load")) == ["//fonts.example.com/a.css", "http://example.com/x.png",
                                                         CDN_MATHJAX]
    assert [u.url for u in r.of_kind("inline-script")] == ["https://unpkg.com/thebe@0.8.2/lib/index.js"]
    assert sorted(u.url for u in r.of_kind("link")) == ["https://arxiv.org/abs/2508.10104", "https://example.org/n"]
    assert r.math_pages == {"p.html": [CDN_MATHJAX, "_static/local.js"]}


def test_no_page_loads_anything_from_outside(html):
    r = bo.scan(html)
    assert r.n_pages >= len(PAGES) + 2  # intro, bibliography, the notebooks, genindex, search
    assert r.of_kind("load") == [], bo.format_url_list(r, "external URLs")
    assert r.of_kind("inline-script") == [], bo.format_url_list(r, "external URLs")


def test_every_page_with_maths_loads_the_bundled_mathjax(html):
    r = bo.scan(html)
    assert {f"notebooks/{p}.html" for p in PAGES} <= set(r.math_pages)
    for page, scripts in r.math_pages.items():
        bundled = [(html / page).parent.joinpath(s.split("?")[0]).resolve() for s in scripts if "mathjax" in s]
        assert bundled, f"{page} loads no MathJax: {scripts}"
        for js in bundled:
            assert js.is_relative_to((html / "_static" / "mathjax").resolve()) and js.is_file(), (page, js)
            assert "MathJax" in js.read_text(errors="replace")[:20000], js


@pytest.mark.parametrize("page", PAGES)
def test_maths_renders_in_chromium_offline(chromium, html, page):
    path = html / "notebooks" / f"{page}.html"
    got = bo.rendered_maths(path.read_text(), bo.offline_dom(chromium, path))
    assert got.n_formulas > 0
    assert got.n_rendered == got.n_formulas and got.raw_tex == [], got


def test_offline_browser_really_is_offline(chromium, html, tmp_path):
    """The same page with MathJax from the CDN (the book before issue 20) shows raw TeX."""
    path = html / "notebooks" / f"{PAGES[0]}.html"
    text = path.read_text()
    local = next(s for s in bo.scan(html).math_pages[f"notebooks/{PAGES[0]}.html"] if "mathjax" in s)
    assert f'src="{local}"' in text and text.count("<head>") == 1
    cdn = tmp_path / "cdn_mathjax.html"  # its other files still load from the build, via <base>
    cdn.write_text(text.replace(f'src="{local}"', f'src="{CDN_MATHJAX}"')
                   .replace("<head>", f'<head><base href="{path.parent.as_uri()}/">'))
    got = bo.rendered_maths(text, bo.offline_dom(chromium, cdn))
    assert got.n_rendered == 0 and "\\(" in got.raw_tex, got


def test_offline_screenshot(chromium, html, tmp_path):
    from PIL import Image

    png = bo.offline_screenshot(chromium, html / "notebooks" / f"{bo.SCREENSHOT_PAGE}.html", tmp_path / "p.png",
                                size=(800, 600))
    with Image.open(png) as im:
        assert im.size == (800, 600)
        lo, hi = im.convert("L").getextrema()
    assert hi - lo > 100  # text on a background, not a blank page


def test_book_build_fails_when_a_page_loads_from_outside(tmp_path, monkeypatch, capsys):
    from geo6dpose.report import book_build

    html = tmp_path / "_build" / "html"
    html.mkdir(parents=True)
    (html / "index.html").write_text(f'<html><head><script src="{CDN_MATHJAX}"></script></head></html>')
    monkeypatch.setattr(book_build, "BOOK", tmp_path)
    monkeypatch.setattr(book_build, "build", lambda: (0, {}, 0.0))  # as if jupyter-book had succeeded
    assert book_build.main([]) == 1
    assert f"index.html: <script> {CDN_MATHJAX}" in capsys.readouterr().out
    assert book_build.main(["--list-external-urls", str(html)]) == 0
    assert CDN_MATHJAX in capsys.readouterr().out
    (html / "index.html").write_text('<html><head><script src="_static/mathjax/tex-chtml.js"></script></head></html>')
    assert book_build.main([]) == 0
