"""Every number of ours in a page's prose is computed; every number of the paper's says so.

The book's claim (``book/intro.md``) is that no number on its pages is typed in by hand: a number
in a markdown cell is either computed on the page (a ``{glue:text}`` / ``{glue}`` reference or an
``{eval}`` expression, which this test never sees as a number) or it is not a result of ours. This
test reads every ``notebooks/*.md`` as text -- no execution, so it runs in a second -- and fails on
each number in prose that is neither computed nor one of these:

* attributed: in a clause (a sentence, or its part between ``;``, ``:``, brackets and dashes)
  that names its source -- the paper ("paper", a ``{cite:...}`` role),
  the benchmark's toolkit ("bop_toolkit", "BOP's", "BOP'19's"), a peer method's code ("'s code",
  "released", "published");
* a reference or an identifier: a section, table, figure, equation, exercise or step number
  ("Sec. 4.1", "Table 3"), an object / scene / image / instance id ("object 10", "image 2/3"), a
  year, a number that is part of a name ("DINOv2", "ViT-S/14", "top-15", "LM-O", "6D", "2-903");
* a definition, not a result: inside math (``$...$``, ``$$...$$``), inline code, a link's target,
  a fenced block or directive option, a code cell;
* a small count: an integer from 0 to 10 (list numbering, "two templates", "three metrics").

Everything else -- a decimal, a number with a unit, an integer above 10 -- must be glued from a
cell or attributed. A failure names the page, line, number and its sentence.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "notebooks").glob("*.md"))

#: Words after which a number is a reference or an id, not a quantity.
REFERENCE_WORDS = (
    "sec", "secs", "section", "sections", "table", "tables", "fig", "figs", "figure", "figures", "eq", "eqs",
    "equation", "exercise", "exercises", "step", "steps", "page", "pages", "suppl", "object", "objects",
    "obj", "objs", "scene", "scenes", "image", "images", "im", "instance", "id", "ids", "issue", "row",
    "rows", "column", "columns", "chapter", "part", "level", "python", "ray", "version", "mutmut", "torch",
    "numpy", "cuda", "step",
)
#: A sentence containing one of these names the source of its numbers.
ATTRIBUTION = re.compile(r"paper|\{cite:|bop_toolkit|BOP'?s\b|BOP'19's|'s code|\breleased\b|\bpublished\b",
                         re.IGNORECASE)
# Spans removed before numbers are looked for (replaced by a space of the same length, so that
# line numbers and sentence boundaries survive).
_ROLE = re.compile(r"\{[\w:.-]+\}`[^`]*`")  # {glue:text}`x`, {cite:p}`x`, {ref}`x`, {doc}`x`, {eval}`x`
_CODE = re.compile(r"``[^`]+``|`[^`\n]+`")
_DISPLAY_MATH = re.compile(r"\$\$.*?\$\$", re.S)
_INLINE_MATH = re.compile(r"(?<!\\)\$[^$\n]+?(?<!\\)\$")
_LINK_TARGET = re.compile(r"\]\([^)]*\)|<https?://[^>]*>|https?://\S+")
_HTML_COMMENT = re.compile(r"<!--.*?-->", re.S)
_LABEL = re.compile(r"^\([\w-]+\)=\s*$", re.M)  # (label)=
_FRONT_MATTER = re.compile(r"\A---\n.*?\n---\n", re.S)
# a number, not part of a name ("DINOv2", "top-15", "2-903", "6D"); "268-d" is a quantity
_NUMBER = re.compile(r"(?<![\w.'/-])[-+]?\d+(?:,\d{3})*(?:\.\d+)?(?![\w'/]|-(?!d\b|dim)\w|\.\d)")
# an attribution holds for its clause: a sentence, or a part of one between ; : ( ) and dashes
_CLAUSE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z*(\[])|[;:()]|\s--?\s|\s—\s|\n\s*\n|\n[*-] |\n\d+\. |\n\|")


def _blank(text: str, pattern: re.Pattern) -> str:
    return pattern.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)


def _prose(text: str) -> str:
    """The page with everything that is not prose blanked out (same length, same line breaks)."""
    text = _blank(text, _FRONT_MATTER)
    out, fence = [], None
    for line in text.split("\n"):
        stripped = line.lstrip()
        opener = re.match(r"(`{3,}|~{3,})(\{[\w:-]+\})?", stripped)
        if fence is None and opener:
            directive = opener.group(2) or ""
            # prose directives (admonitions, notes, dropdowns) keep their body as prose
            if directive in ("{admonition}", "{note}", "{warning}", "{tip}", "{important}", "{dropdown}",
                             "{seealso}", "{attention}", "{caution}", "{hint}", "{epigraph}"):
                out.append(" " * len(line))
                continue
            fence = opener.group(1)
            out.append(" " * len(line))
            continue
        if fence is not None:
            if stripped.startswith(fence[0] * len(fence)) and stripped.strip() == stripped.strip()[0] * len(stripped.strip()):
                fence = None
            out.append(" " * len(line))
            continue
        if re.match(r"`{3,}\s*$", stripped) or re.match(r":[\w-]+:", stripped):  # end of a prose directive, an option
            out.append(" " * len(line))
            continue
        out.append(line)
    text = "\n".join(out)
    for pattern in (_HTML_COMMENT, _DISPLAY_MATH, _ROLE, _CODE, _INLINE_MATH, _LINK_TARGET, _LABEL):
        text = _blank(text, pattern)
    return text


def _allowed(number: str, before: str, sentence: str) -> bool:
    value = float(number.replace(",", ""))
    if re.fullmatch(r"[-+]?\d+", number) and 0 <= value <= 10:
        return True
    if re.fullmatch(r"\d{4}", number) and 1900 <= value <= 2100:
        return True
    word = re.search(r"([A-Za-z]+)\.?\s*(?:\d+[,/–-]\s*)*$", before)
    if word and word.group(1).lower() in REFERENCE_WORDS:
        return True
    return bool(ATTRIBUTION.search(sentence))


def unattributed_numbers(text: str) -> list[tuple[int, str, str]]:
    """(line, number, sentence) for each number in ``text``'s prose that is neither computed nor allowed."""
    prose = _prose(text)
    bounds = [0] + [m.end() for m in _CLAUSE_END.finditer(prose)] + [len(prose)]
    found = []
    for m in _NUMBER.finditer(prose):
        start = max(b for b in bounds if b <= m.start())
        end = min(b for b in bounds if b > m.start())
        sentence = " ".join(text[start:end].split())
        if not _allowed(m.group(0), prose[max(0, m.start() - 40):m.start()], text[start:end]):
            found.append((prose.count("\n", 0, m.start()) + 1, m.group(0), sentence[:160]))
    return found


@pytest.mark.parametrize("path", PAGES, ids=[p.stem for p in PAGES])
def test_prose_numbers_are_computed_or_attributed(path: Path):
    bad = unattributed_numbers(path.read_text())
    assert not bad, f"{path.name}: numbers in prose that are neither glued nor attributed:\n" + "\n".join(
        f"  line {ln}: {num!r} in: {s}" for ln, num, s in bad)


def test_prose_numbers_check_catches_a_typed_in_result():
    page = ("# A page\n\nOur AR on LM-O is 54.3 and one image takes 0.92 s.\n\n"
            "The paper reports 57.6 AR (its Table 1); we measure 61.2 with 268-d descriptors.\n\n"
            "Our AR is {glue:text}`ar-lmo` with `alpha_deg=25`, $\\delta = 60^\\circ$, object 10, Sec. 4.2.\n\n"
            "```{code-cell} ipython3\nx = 123.4\n```\n")
    assert [(n, ln) for ln, n, _ in unattributed_numbers(page)] == [("54.3", 3), ("0.92", 3), ("61.2", 5), ("268", 5)]


def test_prose_numbers_check_reads_admonitions_as_prose():
    page = "```{admonition} On this page\nIt takes 174 mm.\n```\n\n```python\ny = 99.5\n```\n"
    assert [n for _, n, _ in unattributed_numbers(page)] == ["174"]
