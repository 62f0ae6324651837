"""Honest labels: no caption or row label claims "reproduced", CNOS or a DINO backbone for a run
that used GT masks or the weight-free classical backbone (``geo6dpose.report.labels``).

Checked on what the book shows: the experiment grid's row labels and table captions (every table,
both subsets, with and without DINO weights) and the notebooks' Markdown and figure captions.
Pure text; no data, no runs (well under a second).
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from geo6dpose.experiments import grid
from geo6dpose.report import labels, tables
from geo6dpose.report.labels import RunFacts, label_problems

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.md"))
DATASETS = {"tiny": ["lmo", grid.SYNTHETIC], "full": ["lmo", "tless", "ycbv"]}
CLASSICAL_ONLY = RunFacts.of({"classical"}, {"gt"}, "tiny")


def _specs(subset: str, have_weights: bool) -> list[grid.RunSpec]:
    specs = grid.table_specs  # every table's rows, plus the weight-free stand-ins grid adds
    avail = (lambda b: True) if have_weights else (lambda b: b == grid.CLASSICAL)
    return [s for t in tables.CAPTIONS for s in grid.with_weight_free_standins(specs(t, DATASETS[subset], subset), avail)]


def _facts(spec: grid.RunSpec, subset: str) -> RunFacts:
    return RunFacts.of({spec.backbone}, {spec.protocol}, subset)


# ---- the checker itself ------------------------------------------------------------------------

@pytest.mark.parametrize("text", [
    "Geo6DPose DINOv2b-256 L9 a25d60 k15 [weight-free stand-in]",  # the old stand-in label
    "Paper Table 6 reproduced: our AR",
    "Table 4 -- ours: LM-O, CNOS masks",
    "estimated with dinov2_vitb14",
])
def test_checker_flags_false_claims(text):
    assert label_problems(text, CLASSICAL_ONLY)


@pytest.mark.parametrize("text", [
    "classical-256 a25d60 (stand-in for DINOv2-B)",
    "Table 4 -- ours: tiny subset, GT masks (no CNOS detections here); paper: LM-O, CNOS masks",
    "weight-free classical backbone unless DINOv2-B weights are installed",
    "the paper's DINOv2-B reaches 55.2 AR",
])
def test_checker_accepts_qualified_mentions(text):
    assert label_problems(text, CLASSICAL_ONLY) == []


def test_reproduced_needs_dino_on_full_data():
    text = "Table 1 reproduced"
    assert label_problems(text, RunFacts.of({"dinov2_vitb14"}, {"cnos-tgt"}, "full")) == []
    assert label_problems(text, RunFacts.of({"dinov2_vitb14"}, {"cnos-tgt"}, "tiny"))
    assert label_problems(text, RunFacts.of({"classical"}, {"cnos-tgt"}, "full"))


def test_standin_row_names_what_ran():
    row = labels.standin_row("Geo6DPose DINOv2b-256 L9 a25d60 k15", "dinov2_vitb14")
    assert row == "Geo6DPose classical-256 a25d60 k15 (stand-in for DINOv2-B)"
    assert label_problems(row, CLASSICAL_ONLY) == []


# ---- the grid: row labels and captions ---------------------------------------------------------

@pytest.mark.parametrize("subset", ["tiny", "full"])
@pytest.mark.parametrize("have_weights", [False, True])
def test_grid_row_labels_are_honest(subset, have_weights):
    bad = [p for s in _specs(subset, have_weights) for p in label_problems(s.row, _facts(s, subset))]
    assert bad == []


@pytest.mark.parametrize("subset", ["tiny", "full"])
@pytest.mark.parametrize("have_weights", [False, True])
def test_grid_captions_are_honest(subset, have_weights):
    bad = []
    for t in tables.CAPTIONS:
        specs = [s for s in _specs(subset, have_weights) if s.table == t]
        done = [grid.RunRecord(s, "done" if (have_weights or s.backbone == grid.CLASSICAL) else "not run: x")
                for s in specs]
        cap = tables.table_caption(t, subset, done, "some CPU")
        ran = [r.spec for r in done if r.status == "done"]
        facts = RunFacts.of({s.backbone for s in ran}, {s.protocol for s in ran}, subset)
        bad += label_problems(cap, facts)
        assert subset in cap and tables.PAPER_SETUPS[t] in cap
    assert bad == []


def test_caption_follows_the_protocol_used():
    spec = grid.table_specs("4", ["lmo"], "tiny")[0]
    classical = grid.with_weight_free_standins([spec], lambda b: b == grid.CLASSICAL)[-1]
    cap = tables.table_caption("4", "tiny", [grid.RunRecord(classical, "done")])
    assert "GT masks" in cap and "classical" in cap and "(object(s) [9])" in cap
    assert label_problems(cap, RunFacts.of({"classical"}, {"gt"}, "tiny")) == []


def test_table1_paper_time_is_per_dataset():
    rows = {s.dataset: s for s in grid.table_specs("1", ["lmo", "tless"], "full") if s.row.startswith("Geo6DPose D")}
    assert rows["lmo"].paper_time == 0.95  # Table 6's WAE row = Table 1's LM-O configuration
    assert rows["tless"].paper_time is None  # the paper gives only the 7-dataset average (0.92 s)


# ---- the notebooks -----------------------------------------------------------------------------

# A figure directive in a Markdown cell ({glue:figure}, {figure}); its first paragraph is the caption.
_FIGURE_DIRECTIVE = re.compile(r"^(```|:::)\{(?:glue:)?figure\}[^\n]*\n(.*?)^\1", re.M | re.S)


def _directive_caption(body: str) -> str:
    lines = [ln for ln in body.splitlines() if not ln.startswith(":")]  # options (:name: ...)
    paras = [p for p in re.split(r"\n\s*\n", "\n".join(lines)) if p.strip()]
    return " ".join(paras[0].split()) if paras else ""


def _notebook_texts(path: Path) -> tuple[list[str], list[str]]:
    """(Markdown paragraphs, figure captions) of a notebook: the text a reader takes as its claims.

    Captions are the code cells' ``mystnb: figure: caption:`` and the captions of the Markdown
    cells' ``{glue:figure}`` / ``{figure}`` directives (``{glue:text}`` roles left as written)."""
    import jupytext

    paragraphs, captions = [], []
    for c in jupytext.read(path).cells:
        if c.cell_type == "markdown":
            paragraphs += [p for p in re.split(r"\n\s*\n", c.source) if p.strip()]
            captions += [cap for m in _FIGURE_DIRECTIVE.finditer(c.source) if (cap := _directive_caption(m.group(2)))]
        cap = c.get("metadata", {}).get("mystnb", {}).get("figure", {}).get("caption")
        if cap:
            captions.append(cap)
    return paragraphs, captions


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebooks_claim_nothing_the_build_did_not_do(path):
    """The book's default build (CI) runs the tiny subset with the classical backbone, so no
    paragraph or caption may say it reproduced anything, and a figure caption may name a DINO
    model only as the paper's, as what a stand-in replaces, or under a condition. (CNOS-format
    detections do exist in the tiny subset, simulated on the synthetic set, so CNOS may be named.)"""
    paragraphs, captions = _notebook_texts(path)
    tiny = RunFacts.of({"classical"}, {"gt", "cnos-tgt", "cnos-conf"}, "tiny")
    bad = [p for text in paragraphs + captions for p in label_problems(text, tiny) if "'reproduced'" in p]
    bad += [p for text in captions for p in label_problems(text, tiny) if "DINO" in p]
    assert bad == []


def test_book_helper_labels_what_ran():
    """The table pages' helper: its chart, table and caption name the backbone that ran."""
    import matplotlib

    matplotlib.use("Agg")
    from geo6dpose.report import book_helpers

    specs = grid.with_weight_free_standins(grid.table_specs("6", ["lmo"], "tiny"), lambda b: b == grid.CLASSICAL)
    recs = [grid.RunRecord(s, "done", {"bop19_average_recall": 0.5}, 0.2, 1) if s.backbone == grid.CLASSICAL
            else grid.RunRecord(s, "not run: dinov2_vitb14 weights absent") for s in specs]
    fig, table, cap = book_helpers.paper_vs_ours("6", recs, {}, "tiny", "some CPU")
    assert len(table) == len(recs) and len(fig.axes[0].patches) == 2 * len(recs)
    assert set(table["backbone used"]) == {"not run", "weight-free stand-in"}
    assert label_problems(cap, RunFacts.of({"classical"}, {"gt"}, "tiny")) == []
    assert all(label_problems(row, RunFacts.of({s.backbone}, {s.protocol}, "tiny")) == []
               for row, s in zip(table.index, specs))


def test_glue_paper_vs_ours_prints_and_glues_what_the_page_shows(capsys):
    """The table pages' one cell: setup lines printed, chart/table/caption glued under the keys
    the page's directives use, the chart closed (shown once, by the directive)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from geo6dpose.report import book_helpers

    specs = grid.with_weight_free_standins(grid.table_specs("2", ["lmo"], "tiny"), lambda b: b == grid.CLASSICAL)
    recs = [grid.RunRecord(s, "done", {"bop19_average_recall": 0.5}, 0.2, 1) if s.backbone == grid.CLASSICAL
            else grid.RunRecord(s, "not run: dinov2_vitb14 weights absent") for s in specs]
    glued = {}
    table = book_helpers.glue_paper_vs_ours("2", recs, {}, "tiny", glue=lambda k, v, display: glued.setdefault(k, (v, display)),
                                            extra_columns={"prior protocol": lambda r: labels.PROTOCOL_TITLES[r.spec.protocol]})
    keys = book_helpers.glue_keys("2")
    assert set(glued) == set(keys.values()) and not any(d for _, d in glued.values())
    assert glued[keys["table"]][0] is table and list(table.columns[:4]) == ["dataset", "data", "prior protocol", "protocol"]
    assert table.columns[4] == "backbone used"
    assert glued[keys["caption"]][0].startswith(tables.CAPTIONS["2"]) and "classical" in glued[keys["caption"]][0]
    assert not plt.fignum_exists(glued[keys["chart"]][0].number)
    done = sum(r.status == "done" for r in recs)
    assert f"{done} of {len(recs)} runs done here; not run: {len(recs) - done}" in capsys.readouterr().out


# ---- every figure caption names its backbone and its data (issue 16, item 3) -------------------

# What counts as naming them. Backbone: the one our figure used -- "classical" / "weight-free" / "oracle" /
# a DINO name (DINO, DINOv2-B, dinov2_vitb14 ...) -- or "no backbone" for a figure that involves no
# features (data, geometry, metrics on GT poses). Data: the dataset or images shown -- LM-O / lmo /
# lmo-rgb / a "real RGB|image" / synthetic / the tiny subset or selection / the full subset /
# T-LESS / YCB-V / BOP core datasets / HOPE / own object -- or "no data" for pure geometry. Only
# text that is a claim about our figure counts (labels.claims: the paper's setup, what a
# stand-in replaces and negations such as "not DINOv2" are removed first), so "the paper's
# DINOv2-B on LM-O" names neither.
_BACKBONE = re.compile(r"\bclassical\b|\bweight-free\b|\boracle\b|\bDINO[\w\-]*", re.I)
_NO_BACKBONE = re.compile(r"\bno backbone\b", re.I)
_DATA = re.compile(r"\bLM-?O\b|\blmo\b|\blmo[_-]rgb\b|\breal (?:RGB|image)|\bsynthetic\b|\btiny (?:subset|selection)\b"
                   r"|\bfull subset\b|\bT-?LESS\b|\bYCB-?V\b|\bBOP core datasets\b|\bHOPE\b|\bown object\b", re.I)
_NO_DATA = re.compile(r"\bno data\b", re.I)
_GLUE_TEXT = re.compile(r"\{glue:text\}`([^`]+)`")


def _generated_captions(key: str) -> list[str]:
    """Every caption ``book_helpers`` may glue under ``key`` (``table6-caption``): each table's
    ``tables.table_caption`` for both subsets, with and without weights, and with no run done.
    Any other key: no known text (a caption leaning on it must name both itself)."""
    from geo6dpose.report import book_helpers

    kinds = ("caption", "chart-caption", "table-caption")
    t, kind = next(((t, k) for t in tables.CAPTIONS for k in kinds if book_helpers.glue_keys(t)[k] == key), (None, None))
    if t is None:
        return [f"<glued {key}>"]
    out = []
    for subset in ("tiny", "full"):
        for have_weights in (False, True):
            specs = [s for s in _specs(subset, have_weights) if s.table == t]
            for none_done in (False, True):
                recs = [grid.RunRecord(s, "done" if not none_done and (have_weights or s.backbone == grid.CLASSICAL)
                                       else "not run: x") for s in specs]
                caption = tables.table_caption(t, subset, recs, "some CPU")
                out.append(caption if kind == "caption" else book_helpers.figure_captions(t, caption)[key])
    return out


def _expanded(caption: str) -> list[str]:
    """The caption with each ``{glue:text}`` role replaced by each text it may show."""
    m = _GLUE_TEXT.search(caption)
    if m is None:
        return [caption]
    return [x for g in _generated_captions(m.group(1)) for x in _expanded(caption[:m.start()] + g + caption[m.end():])]


def caption_gaps(caption: str) -> list[str]:
    """What a figure caption fails to name, of "backbone" and "data" (empty = names both), for
    every text its glued parts may show."""
    gaps = set()
    for text in _expanded(caption):
        c = labels.claims(text)
        if not (_BACKBONE.search(c) or _NO_BACKBONE.search(text)):
            gaps.add("backbone")
        if not (_DATA.search(c) or _NO_DATA.search(text)):
            gaps.add("data")
    return sorted(gaps)


@pytest.mark.parametrize("caption, gaps", [
    ("Estimated poses of the demo. The backbone and the data are named in the demo's log above.", ["backbone", "data"]),
    ("MSSD / d per object, WAE against max-inliers (real LM-O image 2/3, GT masks).", ["backbone"]),
    ("Similarity map of one scene patch; weight-free classical backbone.", ["data"]),
    ("Recall@k on the LM-O tiny selection, not DINOv2.", ["backbone"]),  # a negation names nothing
    ("Bars: the paper's DINOv2-B on the paper's LM-O.", ["backbone", "data"]),  # the paper's setup is not ours
    ("{glue:text}`some-other-key`. Bars: grey, the paper's AR; blue, ours.", ["backbone", "data"]),
])
def test_caption_check_flags_a_caption_that_does_not_say_what_ran(caption, gaps):
    assert caption_gaps(caption) == gaps


@pytest.mark.parametrize("caption", [
    "{glue:text}`table6-caption`. Bars: grey, the paper's AR; blue, ours.",
    "Camera directions on the unit sphere: pure geometry, no backbone, no data.",
    "LM-O test image 2/3 with its GT masks (no backbone).",
    "Recall@k on the LM-O real RGB tiny selection, weight-free classical backbone, not DINOv2.",
    "The synthetic view of the HOPE model, classical backbone unless DINOv2-B weights are installed.",
])
def test_caption_check_accepts_a_caption_that_names_both(caption):
    assert caption_gaps(caption) == []


@pytest.mark.parametrize("t", list(tables.CAPTIONS))
def test_generated_table_captions_name_backbone_and_data(t):
    """What ``{glue:text}`tableN-caption``` shows, in every case (subset, weights, nothing run)."""
    from geo6dpose.report import book_helpers

    for kind in ("caption", "chart-caption", "table-caption"):
        assert caption_gaps(f"{{glue:text}}`{book_helpers.glue_keys(t)[kind]}`") == []


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_every_figure_caption_names_its_backbone_and_data(path):
    bad = [(cap[:90], gaps) for cap in _notebook_texts(path)[1] if (gaps := caption_gaps(cap))]
    assert bad == []


_GLUE_USE = re.compile(r"\{glue:figure\}\s+(\S+)|\{glue:text\}`([^`:]+)")


def test_table_pages_use_the_helper_and_its_glue_keys():
    """Pages 05-10 build their chart and table with the one helper (no copied code), show every
    key the helper glues, and every other glue key their directives show is glued on the page
    itself (a lesson's own numbers; an unknown key fails the -W build)."""
    from geo6dpose.report import book_helpers

    pages = {p.stem: p.read_text() for p in NOTEBOOKS}
    table_pages = {s: txt for s, txt in pages.items() if "book_helpers.table_page(" in txt}
    assert sorted(table_pages) == sorted(s for s in pages if re.match(r"(0[5-9]|10)_table\d", s))
    for stem, txt in table_pages.items():
        assert "glue_paper_vs_ours(" not in txt, stem  # the one call only
        t = re.search(r"book_helpers\.table_page\(\"(\d)\"", txt).group(1)
        used = {a or b for a, b in _GLUE_USE.findall(txt)}
        keys = book_helpers.glue_keys(t)
        own = set(re.findall(r"\bglue\(\s*[\"']([^\"']+)[\"']", txt))  # keys the page glues itself
        helper_used = {k for k in used if k == keys["table"] or k.startswith(keys["table"] + "-")} - own
        assert helper_used <= set(keys.values()), (stem, helper_used - set(keys.values()))  # no unknown key
        assert used - set(keys.values()) <= own, (stem, sorted(used - set(keys.values()) - own))
        # the figures' captions are the helper's (written once); why: the computed interpretation
        required = {keys["chart"], keys["table"], keys["chart-caption"], keys["table-caption"], keys["why"]}
        assert "Bars: grey" not in txt and "Per row: our AR" not in txt, stem  # no copied caption text
        assert required <= used, (stem, required - used)
        assert "def backbone_used" not in txt and "tables.table_rows(" not in txt and "plt.barh(" not in txt, stem


# ---- the table pages' data phrase and interpretation (issue 27, parts 2 and 3) ---------------

def _table6_tiny_records(ar: float, n: int = 14):
    specs = grid.with_weight_free_standins(grid.table_specs("6", [grid.LMO_RGB], "tiny"), lambda b: b == grid.CLASSICAL)
    return [grid.RunRecord(s, "done", {"bop19_average_recall": ar}, 0.2, 15, None, n) if s.backbone == grid.CLASSICAL
            else grid.RunRecord(s, "not run: dinov2_vitb14 weights absent") for s in specs]


def _rendered_depth_sources():
    from types import SimpleNamespace

    return {grid.LMO_RGB: SimpleNamespace(name="lmo", label="LM-O real RGB, rendered depth: 15 images, tiny selection")}


def test_data_phrase_names_the_selection_object_targets_and_masks():
    from geo6dpose.report import book_helpers

    text = book_helpers.data_phrase(_table6_tiny_records(0.7), _rendered_depth_sources())
    assert "rendered depth" in text and "15 images" in text and "object 9 only" in text
    assert "14 BOP'19 targets" in text and "GT masks" in text
    assert label_problems(text, CLASSICAL_ONLY) == []


def test_interpretation_says_why_ours_exceeds_the_paper():
    """Table 6's classical bars (~72 AR) against the paper's DINOv2-B 53-55: the sentence must name
    GT masks, GT-rendered depth and the few targets as the reasons, and the backbone as a handicap."""
    from geo6dpose.report import book_helpers

    text = book_helpers.interpretation("6", _table6_tiny_records(0.72), _rendered_depth_sources())
    assert "higher because our runs are easier" in text and "GT masks" in text and "rendered from the GT poses" in text
    assert "14 targets" in text and "1445 on LM-O" in text and "classical" in text
    assert label_problems(text, CLASSICAL_ONLY) == []
    short = book_helpers.interpretation("6", _table6_tiny_records(0.30), _rendered_depth_sources())
    assert "not higher because of" in short and short.index("classical") < short.index("GT masks")
    assert "No row ran here" in book_helpers.interpretation("6", [r for r in _table6_tiny_records(0.5)
                                                                    if r.status != "done"], {})


@pytest.mark.parametrize("stem", ["08_table4_templates", "09_table5_topk", "10_table6_selection"])
def test_ablation_pages_say_what_their_runs_use(stem):
    """The tiny ablations run on the real-RGB selection with depth rendered from the GT poses
    (grid.LMO_RGB, datagen.sources.TINY_LMO_RGB_SELECTION), not on "the real LM-O image"."""
    text = (ROOT / "notebooks" / f"{stem}.md").read_text()
    intro = text.split("```{code-cell}")[0]
    assert "real LM-O image" not in intro and "rendered from the GT poses" in intro
    assert re.search(r"\{glue:text\}`table\d-data`", intro) and re.search(r"\{glue:text\}`table\d-why`", intro)


def test_refinement_page_caveats_icp_on_rendered_depth():
    text = (ROOT / "notebooks" / "13_refinement.md").read_text()
    assert "rendered from the GT model at the GT pose" in text and "most optimistic case for ICP" in text


def test_fallback_is_described_as_the_code_places_it():
    """Page 04 and page 17 describe the fallback as ``Geo6DPoseEstimator._fallback`` does it: the
    best template's rotation, the model centre at the crop's centre range on the ray through the
    mask box centre -- not "at the median depth, centred in the mask"."""
    p04 = " ".join((ROOT / "notebooks" / "04_pose_hypotheses_wae.md").read_text().split())
    p17 = " ".join((ROOT / "notebooks" / "17_choices.md").read_text().split())
    assert "ray through the centre of the mask's box" in p04 and "crop's centre range" in p04
    assert "ray through the mask box centre" in p17
    assert "at the instance's median depth, centred" not in p04
