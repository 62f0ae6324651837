"""The paper's tables rendered from the grid's run records (``make tables``): one row per run,
an honest caption (what the runs used, then the paper's setup), Markdown and LaTeX.

:mod:`geo6dpose.experiments.grid` runs the grid; this module only shows its records.
"""
from __future__ import annotations

from pathlib import Path

from geo6dpose.report import labels
from geo6dpose.errors import ConfigError
from geo6dpose.experiments.specs import NO_GT_SCORE, RunRecord, fmt_number
from geo6dpose.io import atomic_write
from geo6dpose.provenance import hardware_label


def table_rows(records: list[RunRecord]) -> list[dict]:
    """One dict per record: row, dataset, protocol, backbone, ours (AR %, s/img) or the reason, paper."""
    rows = []
    for r in records:
        done = r.status == "done"
        rows.append({"row": r.spec.row, "dataset": r.spec.dataset, "protocol": r.spec.protocol,
                     "backbone": r.spec.backbone, "AR (ours)": (fmt_number(r.ar) if r.scores else NO_GT_SCORE) if done else r.status,
                     "t s/img (ours)": fmt_number(r.time_per_image, 3) if done else "", "images": r.n_images if done else "",
                     "instances": r.n_instances if done else "",
                     "AR (paper)": fmt_number(r.spec.paper_ar), "t (paper)": fmt_number(r.spec.paper_time, 2)})
    return rows


def render_markdown(rows: list[dict], caption: str) -> str:
    cols = list(rows[0]) if rows else []
    lines = [f"**{caption}**", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def render_latex(rows: list[dict], caption: str, label: str) -> str:
    cols = list(rows[0]) if rows else []
    esc = lambda s: str(s).replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")
    body = "\n".join(" & ".join(esc(r[c]) for c in cols) + r" \\" for r in rows)
    return (f"\\begin{{table}}[t]\n\\centering\n\\caption{{{esc(caption)}}}\n\\label{{{label}}}\n"
            f"\\begin{{tabular}}{{{'l' * len(cols)}}}\n\\toprule\n{' & '.join(esc(c) for c in cols)} \\\\\n\\midrule\n"
            f"{body}\n\\bottomrule\n\\end{{tabular}}\n\\end{{table}}\n")


# What each table varies (no claim about data or masks: table_caption adds what was used).
CAPTIONS = {
    "1": "Table 1: AR (%) per dataset and time per image",
    "2": "Table 2: AR (%) under the detection-prior protocols",
    "3": "Table 3: feature extractor (backbone, PCA, layer), 618 templates",
    "4": "Table 4: template density (alpha, delta -> N_V)",
    "5": "Table 5: top-k and dense pre-filter",
    "6": "Table 6: pose selector (WAE vs max inliers)",
}
# The paper's setup of each table (the "paper:" part of the caption).
PAPER_SETUPS = {
    "1": "paper: 7 BOP core datasets, CNOS-tgt masks, RTX A4000",
    "2": "paper: 7 BOP core datasets, CNOS-conf / CNOS-tgt detections and GT masks, RTX A4000",
    **{t: "paper: LM-O, CNOS masks, RTX A4000" for t in ("3", "4", "5", "6")},
}


def table_caption(table: str, subset: str, records: list[RunRecord], hardware: str = "") -> str:
    """Caption of a table's rendering: what it varies, then what our runs used (subset, datasets,
    objects, masks, backbones: only the runs that were done), then the paper's setup."""
    done = [r for r in records if r.status == "done"]
    if done:
        facts = labels.RunFacts.of({r.spec.backbone for r in done}, {r.spec.protocol for r in done}, subset)
        objs = sorted({o for r in done for o in (r.spec.objects or ())})
        data = ", ".join(sorted({r.spec.dataset for r in done})) + (f" (object(s) {objs})" if objs else "")
        ours = f"ours: {labels.describe_runs(facts)}, on {data}; {len(done)} of {len(records)} runs done"
    else:
        ours = f"ours: {subset} subset, none of the {len(records)} runs could be done here (no backbone ran)"
    return f"{CAPTIONS[table]} -- {ours}{', ' + hardware if hardware else ''}; {PAPER_SETUPS[table]}"


def table_ids(tables: str = "all") -> list[str]:
    """``"all"`` or ``"2,6"`` -> the table ids (ConfigError for an unknown one)."""
    ids = list(CAPTIONS) if tables == "all" else [t.strip() for t in tables.split(",")]
    for t in ids:
        if t not in CAPTIONS:
            raise ConfigError(f"unknown table {t!r}; tables are {', '.join(CAPTIONS)}")
    return ids


def write_table(t: str, recs: list[RunRecord], out: Path, subset: str) -> None:
    """Render one table's records to ``out/tables/table{t}.{md,tex}`` (atomic writes)."""
    rows = table_rows(recs)
    cap = table_caption(t, subset, recs, hardware_label())
    with atomic_write(Path(out) / "tables" / f"table{t}.md") as f:
        f.write(render_markdown(rows, cap))
    with atomic_write(Path(out) / "tables" / f"table{t}.tex") as f:
        f.write(render_latex(rows, cap, f"tab:table{t}"))
