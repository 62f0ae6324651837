"""The table pages' paper-vs-ours chart and table, in one place (each page's code is then its
experiment, not this boilerplate).

:func:`paper_vs_ours` takes the records of ``grid.run_table`` and returns the bar chart (grey: the
paper's AR; blue: ours), the table (``tables.table_rows`` plus each run's data and the backbone it
actually used) and the caption (``tables.table_caption``: what the runs used, then the paper's
setup), so every label on a table page comes from the same honest-label rules
(:mod:`geo6dpose.report.labels`). :func:`glue_paper_vs_ours` is what a page's one (hidden) cell
calls: it prints the setup lines, glues the three for the page's ``{glue:figure}`` directives
(keys :func:`glue_keys`) and returns the table.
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
    """The glue keys of a table page: ``{"chart": "table6-chart", "table": "table6", "caption": "table6-caption"}``."""
    return {"chart": f"table{table}-chart", "table": f"table{table}", "caption": f"table{table}-caption"}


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
    return df
