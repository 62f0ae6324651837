"""The table pages' paper-vs-ours chart and table, in one place (each page's code is then its
experiment, not this boilerplate).

:func:`paper_vs_ours` takes the records of ``grid.run_table`` and returns the bar chart (grey: the
paper's AR; blue: ours), the table (``tables.table_rows`` plus each run's data and the backbone it
actually used) and the caption (``tables.table_caption``: what the runs used, then the paper's
setup), so every label on a table page comes from the same honest-label rules
(:mod:`geo6dpose.report.labels`). :func:`glue_paper_vs_ours` is what a page's one (hidden) cell
calls: it prints the setup lines, glues the three for the page's ``{glue:figure}`` directives, the
runs' data in words (:func:`data_phrase`) and one sentence on why our AR differs from the paper's
(:func:`interpretation`), keys :func:`glue_keys`, and returns the table.
"""
from __future__ import annotations

from geo6dpose.experiments import grid
from geo6dpose.report import tables


def backbone_used(record: grid.RunRecord) -> str:
    """What the run's side file says produced its features: ``"weight-free stand-in: ..."``,
    ``"real weights: ..."``, or ``"not run"``."""
    from geo6dpose.io import read_json

    if record.status != "done":
        return "not run"
    run_json = record.out_dir / "run.json" if record.out_dir is not None else None
    weights = read_json(run_json).get("backbone_weights", "") if run_json is not None and run_json.is_file() else ""
    kind = "weight-free stand-in" if record.spec.backbone == grid.CLASSICAL else "real weights"
    return f"{kind}: {weights}" if weights else kind


def ours_table(records: list[grid.RunRecord], sources: dict, extra_columns: dict | None = None) -> "pandas.DataFrame":
    """One row per record, indexed by its (honest) row label: ours, the paper's, data, backbone.

    extra_columns: ``{name: f(record) -> str}``, columns inserted after "data" (Table 2's prior)."""
    import pandas as pd

    table = pd.DataFrame(tables.table_rows(records))
    if table.empty:
        return table
    table.insert(2, "data", [sources[r.spec.dataset].label if r.spec.dataset in sources else r.spec.dataset
                             for r in records])
    for i, (name, column) in enumerate((extra_columns or {}).items()):
        table.insert(3 + i, name, [column(r) for r in records])
    table.insert(table.columns.get_loc("protocol") + 1, "backbone used", [backbone_used(r) for r in records])
    return table.set_index("row")


def paper_vs_ours_chart(records: list[grid.RunRecord], subset: str):
    """Horizontal bars per record: the paper's AR (grey, where it has one) and ours (blue, where
    the run was done). Returns the matplotlib Figure."""
    import matplotlib.pyplot as plt
    import numpy as np

    y = np.arange(len(records))
    fig, ax = plt.subplots(figsize=(9, 0.42 * len(records) + 1.2))
    ax.barh(y + 0.2, [r.spec.paper_ar or 0 for r in records], 0.4, color="lightgrey", label="paper")
    ax.barh(y - 0.2, [r.ar if r.status == "done" else 0 for r in records], 0.4, color="tab:blue",
            label=f"ours ({subset})")
    ax.set_yticks(y, [f"{r.spec.row}\n[{r.spec.dataset}, {r.spec.protocol}]" for r in records], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("AR (%)")
    ax.legend(loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    return fig


def paper_vs_ours(table: str, records: list[grid.RunRecord], sources: dict, subset: str,
                  hardware: str = "", extra_columns: dict | None = None):
    """(chart Figure, table DataFrame, caption str) of one paper table's page."""
    return (paper_vs_ours_chart(records, subset), ours_table(records, sources, extra_columns),
            tables.table_caption(table, subset, records, hardware))


def glue_keys(table: str) -> dict[str, str]:
    """The glue keys of a table page: ``{"chart": "table6-chart", "table": "table6", "caption":
    "table6-caption", "chart-caption": "table6-chart-caption", "table-caption":
    "table6-table-caption", "data": "table6-data", "why": "table6-why"}``."""
    return {"chart": f"table{table}-chart", "table": f"table{table}", "caption": f"table{table}-caption",
            "chart-caption": f"table{table}-chart-caption", "table-caption": f"table{table}-table-caption",
            "data": f"table{table}-data", "why": f"table{table}-why"}


def figure_captions(table: str, caption: str) -> dict[str, str]:
    """The two captions every table page shows, under their glue keys: the chart's and the table's
    (the table caption, then how to read the figure), written here once for all six pages."""
    keys = glue_keys(table)
    return {
        keys["chart-caption"]: f"{caption}. Bars: grey, the paper's AR; blue, ours (the data and backbone of "
                               "each row are in the table below); a row that could not run here has no blue bar.",
        keys["table-caption"]: f"{caption}. Per row: our AR (%) and time per image (s), with the data, protocol "
                               "and backbone of its run (or the reason it did not run); the paper columns are the "
                               "authors' numbers. A row named \"stand-in for X\" ran the weight-free classical "
                               f"backbone instead of the DINO model X. The rows come from grid.run_table(\"{table}\"), "
                               f"the runs make tables writes to results/tables/table{table}.md (cached by "
                               "configuration in results/runs/).",
    }


def _source(record: grid.RunRecord, sources: dict):
    return sources.get(record.spec.dataset)


def _rendered_depth(record: grid.RunRecord, sources: dict) -> bool:
    """Whether the run's depth was rendered from the GT poses (LM-O *real RGB, rendered depth*)."""
    src = _source(record, sources)
    return src is not None and "rendered depth" in src.label


def data_phrase(records: list[grid.RunRecord], sources: dict) -> str:
    """What the table's runs ran on, in words, from the records: per dataset its source label, the
    objects the runs were restricted to, how many BOP'19 targets were scored and the masks.
    E.g. ``"LM-O real RGB, rendered depth: 15 images, tiny selection (not LM-O's RGB-D), object 9
    only (14 BOP'19 targets scored), GT masks"``."""
    from geo6dpose.report import labels

    parts = []
    for d in dict.fromkeys(r.spec.dataset for r in records):
        recs = [r for r in records if r.spec.dataset == d]
        done = [r for r in recs if r.status == "done"] or recs
        src = sources.get(d)
        objs = sorted({o for r in done for o in (r.spec.objects or ())})
        text = src.label if src is not None else d
        if objs:
            text += f", object{'s' if len(objs) > 1 else ''} {', '.join(map(str, objs))} only"
        n = max((r.n_instances for r in done if r.status == "done"), default=0)
        if n:
            text += f" ({n} BOP'19 targets scored)"
        protos = ", ".join(labels.PROTOCOL_TITLES.get(p, p) for p in dict.fromkeys(r.spec.protocol for r in done))
        parts.append(f"{text}, {protos}")
    return "; ".join(parts) if parts else "no data"


def _paper_ar(record: grid.RunRecord, records: list[grid.RunRecord]) -> float | None:
    """The paper's AR for ``record``'s row: its own, or, for a weight-free stand-in, that of the
    DINO row it stands in for (same table and dataset)."""
    from geo6dpose.report import labels

    if record.spec.paper_ar is not None:
        return record.spec.paper_ar
    for r in records:
        if (r.spec.backbone != record.spec.backbone and r.spec.dataset == record.spec.dataset
                and labels.standin_row(r.spec.row, r.spec.backbone, record.spec.backbone) == record.spec.row):
            return r.spec.paper_ar
    return None


def interpretation(table: str, records: list[grid.RunRecord], sources: dict) -> str:
    """One sentence, computed from the records, on why our AR can exceed or fall short of the
    paper's: the masks (GT vs the paper's CNOS detections), the depth (rendered from the GT poses
    vs measured), how many targets the AR averages over, and the backbone (the weight-free
    classical stand-in vs the paper's DINO models). Only the factors the records show are named."""
    from geo6dpose.bop.dataset import DATASET_SPECS
    from geo6dpose.features.backbones import CLASSICAL

    paper_of = {id(r): _paper_ar(r, records) for r in records}
    pairs = [r for r in records if r.status == "done" and r.ar is not None and paper_of[id(r)] is not None]
    if not pairs:
        return ("No row ran here with an AR the paper also reports, so this page compares no bar of ours "
                "with one of the paper's.")
    ours = sum(r.ar for r in pairs) / len(pairs)
    theirs = sum(paper_of[id(r)] for r in pairs) / len(pairs)
    easier, harder = [], []
    # the paper's masks for a row: Table 2's rows name their protocol; every other table is CNOS-tgt
    if any(r.spec.protocol == "gt" for r in pairs) and table != "2":
        easier.append("GT masks instead of the paper's CNOS detections")
    if any(_rendered_depth(r, sources) for r in pairs):
        easier.append("depth rendered from the GT poses (the annotated objects only) instead of measured depth")
    if any(r.spec.backbone == CLASSICAL for r in pairs):
        harder.append("the weight-free classical backbone (SIFT + colour) standing in for the paper's DINO features")
    n = sorted({r.n_instances for r in pairs if r.n_instances})
    bop = {}
    for r in pairs:
        src = _source(r, sources)
        name = src.name if src is not None else r.spec.dataset
        if name in DATASET_SPECS and DATASET_SPECS[name].bop19_targets:
            bop[DATASET_SPECS[name].title] = DATASET_SPECS[name].bop19_targets[1]
    noise = ""
    if n:
        count = f"{n[0]}" if len(n) == 1 else f"{n[0]}-{n[-1]}"
        paper_n = " and ".join(f"{v} on {k}" for k, v in bop.items())
        noise = (f"; and each of our ARs averages over {count} targets" + (f", the paper's over {paper_n}"
                 if paper_n else "") + f", so one instance moves ours by up to {100 / n[0]:.0f} points")
    rows = f"{len(pairs)} row{'s' if len(pairs) != 1 else ''}"
    lead = (f"Over the {rows} with a paper value (a stand-in row compared with the row it stands in for), "
            f"our AR averages {ours:.1f} against the paper's {theirs:.1f}. ")
    if ours > theirs:
        if easier:
            why = (f"Ours is higher because our runs are easier -- {', and '.join(easier)}"
                   + (f" -- which outweighs {' and '.join(harder)}" if harder else ""))
        else:
            why = ("Ours is higher although nothing in our setup makes the runs easier"
                   + (f", despite {' and '.join(harder)}" if harder else ""))
    else:
        why = ((f"Ours is not higher because of {' and '.join(harder)}" if harder else
                "Ours is not higher, with no difference of setup to explain it")
               + (f", despite {', and '.join(easier)}" if easier else ""))
    return lead + why + noise + "."


def setup_lines(records: list[grid.RunRecord], sources: dict, subset: str) -> list[str]:
    """What a table page prints above its chart: our hardware beside the paper's, each data
    source, and how many of the table's runs were done here."""
    from geo6dpose.report import paper
    from geo6dpose.provenance import hardware_label

    done = sum(r.status == "done" for r in records)
    return ([f"ours: {subset} subset on {hardware_label(cores=True)}; "
             f"paper: {paper.TABLE1['Geo6DPose']['gpu']} GPU"]
            + [f"data {name}: {s.label}; detections: {s.detections_label}" for name, s in sources.items()]
            + [f"{done} of {len(records)} runs done here; not run: {len(records) - done}"])


def glue_paper_vs_ours(table: str, records: list[grid.RunRecord], sources: dict, subset: str,
                       extra_columns: dict | None = None, glue=None) -> "pandas.DataFrame":
    """A table page's one cell: print :func:`setup_lines`, glue the chart, table and caption of
    :func:`paper_vs_ours` (keys :func:`glue_keys`, not displayed: the page's ``{glue:figure}``
    directives show them) and return the table. ``glue``: ``myst_nb.glue`` unless given (tests)."""
    import matplotlib.pyplot as plt

    from geo6dpose.provenance import hardware_label

    if glue is None:
        from myst_nb import glue
    print("\n".join(setup_lines(records, sources, subset)))
    fig, df, caption = paper_vs_ours(table, records, sources, subset, hardware_label(), extra_columns)
    keys = glue_keys(table)
    glue(keys["chart"], fig, display=False)
    plt.close(fig)  # shown once, by the page's {glue:figure}, not again as this cell's output
    glue(keys["table"], df, display=False)
    glue(keys["caption"], caption, display=False)
    for key, text in figure_captions(table, caption).items():
        glue(key, text, display=False)
    glue(keys["data"], data_phrase(records, sources), display=False)
    glue(keys["why"], interpretation(table, records, sources), display=False)
    return df


def table_page(table: str, extra_columns: dict | None = None, subset: str | None = None, results=None):
    """A table page's whole hidden cell: the subset (``$GEO6D_SUBSET``, default ``tiny``), the
    results folder (``REPO/results``), the table's run records (``grid.run_table``, cached by
    configuration) and data sources, and :func:`glue_paper_vs_ours` on them.

    Returns ``(subset, results, records, sources, table)``, the names the page's own experiment
    cells (and the notebook test's table check: ``records``, ``table``) use."""
    import os
    from pathlib import Path

    import pandas as pd

    from geo6dpose.paths import REPO

    subset = subset or os.environ.get("GEO6D_SUBSET", "tiny")
    results = Path(results) if results is not None else REPO / "results"
    pd.set_option("display.max_colwidth", None)
    records = grid.run_table(table, subset, results)
    sources = grid.data_sources(subset, results)
    return subset, results, records, sources, glue_paper_vs_ours(table, records, sources, subset, extra_columns)
