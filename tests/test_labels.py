"""Honest labels: no caption or row label claims "reproduced", CNOS or a DINO backbone for a run
that used GT masks or the weight-free classical backbone (``geo6dpose.experiments.labels``).

Checked on what the book shows: the experiment grid's row labels and table captions (every table,
both subsets, with and without DINO weights) and the notebooks' Markdown and figure captions.
Pure text; no data, no runs (well under a second).
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from geo6dpose.experiments import grid, labels
from geo6dpose.experiments.labels import RunFacts, label_problems

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.md"))
DATASETS = {"tiny": ["lmo", grid.SYNTHETIC], "full": ["lmo", "tless", "ycbv"]}
CLASSICAL_ONLY = RunFacts.of({"classical"}, {"gt"}, "tiny")


def _specs(subset: str, have_weights: bool) -> list[grid.RunSpec]:
    specs = grid.table_specs  # every table's rows, plus the weight-free stand-ins grid adds
    avail = (lambda b: True) if have_weights else (lambda b: b == grid.CLASSICAL)
    return [s for t in grid.CAPTIONS for s in grid.with_weight_free_standins(specs(t, DATASETS[subset], subset), avail)]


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
    for t in grid.CAPTIONS:
        specs = [s for s in _specs(subset, have_weights) if s.table == t]
        done = [grid.RunRecord(s, "done" if (have_weights or s.backbone == grid.CLASSICAL) else "not run: x")
                for s in specs]
        cap = grid.table_caption(t, subset, done, "some CPU")
        ran = [r.spec for r in done if r.status == "done"]
        facts = RunFacts.of({s.backbone for s in ran}, {s.protocol for s in ran}, subset)
        bad += label_problems(cap, facts)
        assert subset in cap and grid.PAPER_SETUPS[t] in cap
    assert bad == []


def test_caption_follows_the_protocol_used():
    spec = grid.table_specs("4", ["lmo"], "tiny")[0]
    classical = grid.with_weight_free_standins([spec], lambda b: b == grid.CLASSICAL)[-1]
    cap = grid.table_caption("4", "tiny", [grid.RunRecord(classical, "done")])
    assert "GT masks" in cap and "classical" in cap and "(object(s) [9])" in cap
    assert label_problems(cap, RunFacts.of({"classical"}, {"gt"}, "tiny")) == []


def test_table1_paper_time_is_per_dataset():
    rows = {s.dataset: s for s in grid.table_specs("1", ["lmo", "tless"], "full") if s.row.startswith("Geo6DPose D")}
    assert rows["lmo"].paper_time == 0.95  # Table 6's WAE row = Table 1's LM-O configuration
    assert rows["tless"].paper_time is None  # the paper gives only the 7-dataset average (0.92 s)


# ---- the notebooks -----------------------------------------------------------------------------

def _notebook_texts(path: Path) -> tuple[list[str], list[str]]:
    """(Markdown paragraphs, figure captions) of a notebook: the text a reader takes as its claims."""
    import jupytext

    paragraphs, captions = [], []
    for c in jupytext.read(path).cells:
        if c.cell_type == "markdown":
            paragraphs += [p for p in re.split(r"\n\s*\n", c.source) if p.strip()]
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
    from geo6dpose.experiments import book_helpers

    specs = grid.with_weight_free_standins(grid.table_specs("6", ["lmo"], "tiny"), lambda b: b == grid.CLASSICAL)
    recs = [grid.RunRecord(s, "done", {"bop19_average_recall": 0.5}, 0.2, 1) if s.backbone == grid.CLASSICAL
            else grid.RunRecord(s, "not run: dinov2_vitb14 weights absent") for s in specs]
    fig, table, cap = book_helpers.paper_vs_ours("6", recs, {}, "tiny", "some CPU")
    assert len(table) == len(recs) and len(fig.axes[0].patches) == 2 * len(recs)
    assert set(table["backbone used"]) == {"not run", "weight-free stand-in"}
    assert label_problems(cap, RunFacts.of({"classical"}, {"gt"}, "tiny")) == []
    assert all(label_problems(row, RunFacts.of({s.backbone}, {s.protocol}, "tiny")) == []
               for row, s in zip(table.index, specs))
