"""The README's and the book intro's page tables list every notebook, in the book's order
(``book/_toc.yml``). Pure text, well under a second."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.md"))

# A page-table row names its page first: README "| `05_table1_main_results` |", intro "| {doc}`notebooks/05_...` |".
_ROW = {"README.md": re.compile(r"^\|\s*`(\w+)`\s*\|", re.M),
        "book/intro.md": re.compile(r"^\|\s*\{doc\}`notebooks/(\w+)`\s*\|", re.M)}


def page_table(text: str, row: re.Pattern) -> list[str]:
    """The notebook stems of a page table's rows, in order (other tables' rows do not match)."""
    return [s for s in row.findall(text) if re.match(r"\d\d", s)]


def toc_notebooks() -> list[str]:
    from geo6dpose.report.book_build import BOOK, toc_files

    return [f.split("/", 1)[1] for f in toc_files(BOOK / "_toc.yml") if f.startswith("notebooks/")]


@pytest.mark.parametrize("doc", list(_ROW))
def test_page_table_lists_every_notebook_in_book_order(doc):
    listed = page_table((ROOT / doc).read_text(), _ROW[doc])
    assert sorted(listed) == NOTEBOOKS, f"{doc}: missing {sorted(set(NOTEBOOKS) - set(listed))}, " \
                                        f"extra {sorted(set(listed) - set(NOTEBOOKS))}"
    assert listed == toc_notebooks(), f"{doc}: not in the order of book/_toc.yml"


@pytest.mark.parametrize("doc", list(_ROW))
def test_page_table_check_fails_on_a_missing_page(doc):
    """The check can fail: a dropped row is missing from what it reads."""
    text = (ROOT / doc).read_text()
    dropped = "\n".join(ln for ln in text.splitlines() if not (ln.startswith("|") and "14_your_own_object" in ln))
    assert len(page_table(text, _ROW[doc])) == len(NOTEBOOKS)
    assert "14_your_own_object" not in page_table(dropped, _ROW[doc])


def test_a_collapsed_range_of_pages_counts_as_missing():
    """README's old "`07_table3_features` ... `10_table6_selection`" row hid 08 and 09: none of its pages count."""
    rows = "| `00_quickstart` | - | x |\n| `07_table3_features` … `10_table6_selection` | Tables 3–6 | y |\n"
    assert page_table(rows, _ROW["README.md"]) == ["00_quickstart"]
