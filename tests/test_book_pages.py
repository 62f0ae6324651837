"""The page list lives once, in the book intro, and lists every notebook in the book's order
(``book/_toc.yml``); every page 00-14 is a lesson (scaffold, summary, exercises with solutions).
Pure text, well under a second."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.md"))

# A page-table row names its page first: intro "| {doc}`notebooks/05_...` |"; a second copy in the
# README would read "| `05_table1_main_results` |".
_ROW = {"book/intro.md": re.compile(r"^\|\s*\{doc\}`notebooks/(\w+)`\s*\|", re.M)}
_README_ROW = re.compile(r"^\|\s*`(\w+)`\s*\|", re.M)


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
    assert page_table(rows, _README_ROW) == ["00_quickstart"]


def test_the_page_list_lives_once():
    """README points to the intro's list instead of keeping a second one that drifts."""
    readme = (ROOT / "README.md").read_text()
    assert page_table(readme, _README_ROW) == []
    assert "book/intro.md" in readme


LESSON_PAGES = [s for s in NOTEBOOKS if re.match(r"(0\d|1[0-4])", s)]


def lesson_gaps(text: str) -> list[str]:
    """What a page lacks of a lesson: the "you will learn / need" admonition, a summary, numbered
    exercises, and for each exercise a solution dropdown followed by the code cell that computes it."""
    gaps = [w for w in ("**You will learn**", "**You will need**", "\n## Summary\n", "\n## Exercises\n") if w not in text]
    ex_part = text.split("\n## Exercises\n", 1)[-1]
    numbers = [int(n) for n in re.findall(r"^(\d+)\. ", ex_part, re.M)]
    if not numbers:
        gaps.append("no numbered exercise")
    for n in numbers:
        sol = re.search(r"```\{dropdown\} Solution to exercise %d\n.*?\n```\n\s*```\{code-cell\}" % n, ex_part, re.S)
        if sol is None:
            gaps.append(f"exercise {n}: no solution dropdown followed by its code cell")
    return gaps


@pytest.mark.parametrize("stem", LESSON_PAGES)
def test_every_page_is_a_lesson(stem):
    assert lesson_gaps((ROOT / "notebooks" / f"{stem}.md").read_text()) == []


def test_the_lesson_check_fails_on_a_missing_solution():
    text = (ROOT / "notebooks" / "04b_metrics.md").read_text()
    assert lesson_gaps(text) == []
    assert "exercise 1: no solution dropdown followed by its code cell" in lesson_gaps(
        text.replace("Solution to exercise 1", "Hint for exercise 1"))
    assert "**You will need**" in lesson_gaps(text.replace("**You will need**", "**Needed**"))
