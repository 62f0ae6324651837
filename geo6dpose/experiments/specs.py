"""What the experiment grid runs and what a run produced: the paper's configs of each table.

Each table is a list of :class:`RunSpec` (backbone, layer, PCA, alpha/delta, k, selector,
protocol) over the datasets the chosen subset provides (:mod:`geo6dpose.datagen.sources`). A run's
outputs live in ``results/runs/<key>/`` (key = hash of everything that determines the result):
result CSV + side file, ``scores_bop19.json``, ``run.json`` (resolved config, versions, hardware,
timings), read back as a :class:`RunRecord`. A run that cannot be done here is recorded with the
reason ("not run: DINOv2-B weights absent") instead of a number.

Subsets (``GEO6D_SUBSET``):

* ``tiny`` -- what CI has: the real LM-O image 3 (real RGB-D; GT masks: no CNOS detections exist
  for it here), a fixed selection of LM-O *real RGB, rendered depth* images (the ablations run on
  it), and a synthetic BOP scene set of the project's procedural objects with simulated
  CNOS-format detections (GT masks with noise and false positives, labelled as simulated).
* ``full`` -- the BOP datasets under ``$GEO6D_DATASETS`` with the official CNOS detections
  (``make data``).

Without DINO weights, rows whose varied factor is not the backbone also run with the
weight-free classical backbone, labelled as such, so the trend of each ablation is visible.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, config_hash, to_dict
from geo6dpose.datagen.sources import LMO_RGB, SYNTHETIC, DataSource
from geo6dpose.errors import ConfigError
from geo6dpose.report import labels, paper
from geo6dpose.features.backbones import BACKBONES, CLASSICAL, default_weights_path
from geo6dpose.io import read_json, write_json
from geo6dpose.onboarding.views import num_views
from geo6dpose.pipeline import DatasetRun
from geo6dpose.provenance import code_fingerprint, provenance

TINY_MAX_TEMPLATES = 1000  # CI budget: onboarding costs ~0.1-0.2 s per template per object on 2 cores
TINY_ABLATION_OBJECTS = (9,)  # LM-O duck (visib 0.96): one onboarding per density fits CI
ICP_ROW = "Geo6DPose + ICP (ours)"  # Table 1's row with the ICP refiner (no paper value)
# Table 2's rows: the paper's three protocols plus CNOS-count (the caption's count-only reading of CNOS-tgt)
TABLE2_PROTOCOLS = ("cnos-conf", "cnos-tgt", "cnos-count", "gt")


@dataclass(frozen=True)
class RunSpec:
    """One cell group of a table: a config evaluated on one dataset."""

    table: str
    row: str
    dataset: str
    protocol: str
    onboarding: OnboardingConfig
    inference: InferenceConfig
    paper_ar: float | None = None
    paper_time: float | None = None
    objects: tuple[int, ...] | None = None  # restrict to these objects (tiny ablations)

    @property
    def backbone(self) -> str:
        return self.onboarding.backbone.name

    def key(self, subset: str) -> str:
        """The run-cache key: the config, the data and the code that computes the result."""
        return config_hash({"dataset": self.dataset, "subset": subset, "protocol": self.protocol,
                            "objects": self.objects, "code": code_fingerprint(),
                            "onboarding": to_dict(self.onboarding), "inference": _inference_key(self.inference)})


def _inference_key(inf: InferenceConfig) -> dict:
    """The inference settings that determine a run's result: without a refiner its ``refine_*``
    settings change nothing, so they stay out of the key (runs cached before they existed stay valid)."""
    d = to_dict(inf)
    return {k: v for k, v in d.items() if not k.startswith("refine")} if inf.refine == "none" else d


@dataclass
class RunRecord:
    spec: RunSpec
    status: str  # "done" | "not run: <reason>"
    scores: dict = field(default_factory=dict)
    time_per_image: float | None = None
    n_images: int = 0
    out_dir: Path | None = None
    n_instances: int = 0  # BOP'19 targets scored (instances the AR averages over)

    @property
    def ar(self) -> float | None:
        v = self.scores.get("bop19_average_recall")
        return None if v is None else 100.0 * v


def _cfg(backbone: str, layer: int = 9, pca: int | None = 256, alpha: float = 25, delta: float = 60,
         k: int = 15, selector: str = "wae", dense_k: int | None = None,
         final_norm: bool = False) -> tuple[OnboardingConfig, InferenceConfig]:
    onb = OnboardingConfig(backbone=BackboneConfig(name=backbone, layer=layer, final_norm=final_norm),
                           alpha_deg=float(alpha), delta_deg=float(delta), pca_dim=pca)
    return onb, InferenceConfig(top_k=k, selector=selector, dense_prefilter_k=dense_k)


def _row(backbone, pca, layer=None, alpha=None, delta=None, k=None, selector=None, dense=None,
         final_norm=False) -> str:
    short = BACKBONES[backbone].short
    parts = [f"{short}-{pca if pca else 'noPCA'}"]
    if layer is not None:
        parts.append(f"L{layer}" + ("+norm (FoundPose: blocks[9]+norm)" if final_norm else ""))
    if alpha is not None:
        parts.append(f"a{alpha:g}d{delta:g}")
    if dense is not None or k is not None:
        parts.append(f"dense{dense}-k{k}" if dense else f"k{k}")
    if selector is not None:
        parts.append(selector)
    return " ".join(parts)


def table_specs(table: str, datasets: list[str], subset: str = "full") -> list[RunSpec]:
    """The paper's configs of ``table`` ("1".."6") on ``datasets``.

    Full subset: the paper's protocol (CNOS-tgt) on every dataset (ablations on LM-O). Tiny
    subset: no CNOS detections exist for the real image, so tables 1 and 3-6 use GT masks, and
    the ablations run on :data:`TINY_ABLATION_OBJECTS` only, to stay within the CI budget; Table 2
    adds the synthetic set with simulated detections for the CNOS rows.
    """
    tiny = subset == "tiny"
    main = "gt" if tiny else "cnos-tgt"
    objs = TINY_ABLATION_OBJECTS if tiny else None
    real = [d for d in datasets if d != SYNTHETIC]
    # ablations: LM-O; in the tiny subset its real-RGB selection (more instances than image 3)
    lmo_like = [d for d in real if d == LMO_RGB] or [d for d in real if d == "lmo"] or real[:1]
    specs: list[RunSpec] = []

    def add(row, d, proto, onb, inf, ar=None, t=None, objects=None):
        specs.append(RunSpec(table, row, d, proto, onb, inf, ar, t, objects))

    if table == "1":
        onb, inf = _cfg("dinov2_vitb14")
        for d in real:
            i = paper.DATASETS.index(d) if d in paper.DATASETS else None
            add("Geo6DPose DINOv2b-256 L9 a25d60 k15", d, main, onb, inf,
                paper.TABLE1["Geo6DPose"]["ar"][i] if i is not None else None, paper_time_table1(d))
            # not in the paper (its named next step): the same run with ICP after selection
            add(ICP_ROW, d, main, onb, replace(inf, refine="icp"))
    elif table == "2":
        onb, inf = _cfg("dinov2_vitb14")
        for proto in TABLE2_PROTOCOLS:
            for d in datasets:
                i = paper.DATASETS.index(d) if d in paper.DATASETS and proto in paper.TABLE2 else None
                add(proto, d, proto, onb, inf, paper.TABLE2[proto][i] if i is not None else None)
    elif table == "3":
        seen = set()
        for b, p, l, ar, t in paper.TABLE3_PCA + paper.TABLE3_LAYER:
            if (b, p, l) in seen:
                continue
            seen.add((b, p, l))
            onb, inf = _cfg(b, layer=l, pca=p, alpha=20, delta=60)
            for d in lmo_like:
                add(_row(b, p, layer=l), d, main, onb, inf, ar, t, objs)
        # the other read-out of "layer 9": FoundPose's blocks[9] (0-based) + final LayerNorm, i.e.
        # layer=10, final_norm=True here (no paper value: the paper does not say which it used)
        for b, p, l, _, _ in paper.TABLE3_LAYER:
            if l == 9 and b.startswith("dinov2"):
                onb, inf = _cfg(b, layer=10, pca=p, alpha=20, delta=60, final_norm=True)
                for d in lmo_like:
                    add(_row(b, p, layer=10, final_norm=True), d, main, onb, inf, None, None, objs)
    elif table == "4":
        for b, p, a, dl, n, ar, t in paper.TABLE4:
            onb, inf = _cfg(b, pca=p, alpha=a, delta=dl)
            for d in lmo_like:
                add(_row(b, p, alpha=a, delta=dl), d, main, onb, inf, ar, t, objs)
    elif table == "5":
        for b, p, n, dk, k, ar, t in paper.TABLE5:
            a, dl = {270: (30, 60), 396: (25, 60), 360: (30, 45)}[n]
            onb, inf = _cfg(b, pca=p, alpha=a, delta=dl, k=k, dense_k=dk)
            for d in lmo_like:
                add(_row(b, p, alpha=a, delta=dl, k=k, dense=dk), d, main, onb, inf, ar, t, objs)
    elif table == "6":
        for b, p, n, k, sel, ar, t in paper.TABLE6:
            onb, inf = _cfg(b, pca=p, k=k, selector=sel)
            for d in lmo_like:
                add(_row(b, p, k=k, selector=sel), d, main, onb, inf, ar, t, objs)
    else:
        raise ConfigError(f"unknown table {table!r}; tables are 1-6")
    return specs


def paper_time_table1(dataset: str) -> float | None:
    """The paper's time per image of its Table 1 configuration on ``dataset``, where it gives one.

    Table 1's "Time" (0.92 s) is averaged over the 7 datasets; the only per-dataset time of that
    configuration is LM-O's: Table 6's WAE row (DINOv2-B, PCA 256, 396 templates, top-15: the
    same 55.2 AR as Table 1's LM-O entry, 0.95 s, CNOS time excluded).
    """
    if dataset != "lmo":
        return None
    (t,) = [t for b, p, n, k, sel, ar, t in paper.TABLE6
            if (b, p, n, k, sel) == ("dinov2_vitb14", 256, 396, 15, "wae") and ar == paper.TABLE1["Geo6DPose"]["ar"][0]]
    return t


def with_refiner(spec: RunSpec, refine: str = "icp") -> RunSpec:
    """The same run with a refiner after pose selection (row suffixed `` + ICP``; no paper value)."""
    return replace(spec, row=f"{spec.row} + {refine.upper()}", inference=replace(spec.inference, refine=refine),
                   paper_ar=None, paper_time=None)


def with_weight_free_standins(specs: list[RunSpec], weights_available) -> list[RunSpec]:
    """Add a classical-backbone copy of each DINO row whose weights are absent (not for Table 3,
    whose varied factor is the backbone itself)."""
    out = list(specs)
    for s in specs:
        if s.table != "3" and s.backbone != CLASSICAL and not weights_available(s.backbone):
            onb = replace(s.onboarding, backbone=BackboneConfig(name=CLASSICAL, layer=1))
            out.append(replace(s, row=labels.standin_row(s.row, s.backbone), onboarding=onb, paper_ar=None,
                               paper_time=None))
    return out


def weights_available(backbone: str) -> bool:
    if backbone == CLASSICAL:
        return True
    return Path(default_weights_path(backbone)).exists()


def cached_record(spec: RunSpec, out: Path) -> RunRecord | None:
    """The record of a finished run from its ``run.json`` (the cache's source of truth), else None."""
    if not (out / "run.json").is_file():
        return None
    r = read_json(out / "run.json")
    return RunRecord(spec, r["status"], r.get("scores", {}), r.get("time_per_image"), r.get("n_images", 0), out,
                     r.get("targets", 0))


def skip_reason(spec: RunSpec, src: DataSource, subset: str) -> str | None:
    """Why ``spec`` cannot run here (``"not run: ..."``), or None when it can."""
    n_views = num_views(spec.onboarding.alpha_deg, spec.onboarding.delta_deg)
    if subset == "tiny" and n_views > TINY_MAX_TEMPLATES:
        return (f"not run: N_V = {n_views} templates per object exceeds the tiny subset's CI budget "
                f"(GEO6D_SUBSET=full runs it)")
    if not weights_available(spec.backbone):
        return f"not run: {spec.backbone} weights absent (make weights BACKBONE={spec.backbone})"
    if spec.protocol.startswith("cnos") and src.detections_path is None:
        return f"not run: {src.detections_label}"
    if spec.protocol == "gt" and not split_has_gt(src):
        return f"not run: the {src.name} test split has no public GT (BOP keeps it), so no GT masks"
    return None


def split_has_gt(src: DataSource) -> bool:
    """Does the source's test split ship GT (HB and ITODD test do not: only the BOP server scores them)?"""
    return BopDataset(src.root, src.name, "test").has_gt


NO_GT_SCORE = "no public GT: the CSV is scored by the BOP server"


def fmt_number(v, digits=1) -> str:
    """A table cell or log value: ``"-"`` for a missing number."""
    return "-" if v is None else f"{v:.{digits}f}"


def dataset_run(spec: RunSpec, src: DataSource, images: tuple[tuple[int, int], ...] | None = None) -> DatasetRun:
    """The pipeline's description of grid run ``spec`` on data source ``src`` (``images``: a chunk)."""
    return DatasetRun(spec.protocol, spec.onboarding, spec.inference, targets_path=src.targets_path,
                      detections_path=src.detections_path, objects=spec.objects, images=images)


def finish_run(spec: RunSpec, src: DataSource, out: Path, scores: dict, info: dict, n_targets: int,
               wall_s: float, **extra) -> RunRecord:
    """Write ``run.json`` (last, so its presence means the run is complete) and return the record."""
    rec = RunRecord(spec, "done", scores, info["mean_time_per_image_s"], info["n_images"], out, n_targets)
    write_json(out / "run.json", {
        "status": "done", "scores": scores, "time_per_image": rec.time_per_image, "n_images": rec.n_images,
        "table": spec.table, "row": spec.row, "dataset": spec.dataset, "data": src.label, "protocol": spec.protocol,
        "objects": spec.objects, "targets": n_targets,
        "onboarding": to_dict(spec.onboarding), "inference": to_dict(spec.inference),
        "backbone_weights": info["backbone_weights"], "wall_s": wall_s, **extra, **provenance()})
    return rec


TEST_SCALE_ENV = "GEO6D_TEST_SCALE"  # test only (tests/test_rehearsal.py): "alpha_deg=A,delta_deg=D,image_size=S"
_TEST_SCALE_FIELDS = ("alpha_deg", "delta_deg", "image_size")


def at_test_scale(specs: list[RunSpec]) -> list[RunSpec]:
    """``specs`` unchanged, or, when the test-only ``$GEO6D_TEST_SCALE`` is set (the rehearsal of
    the user's path on test-scale data), with every run's template spacing (``alpha_deg``,
    ``delta_deg``) and optionally the network input side (``image_size``, a multiple of 14, with
    the template object size ``object_px`` scaled alike) replaced, so a random-weight ViT-B runs
    every row on 2 CPU cores: a handful of templates of S x S px instead of hundreds of 420 px.
    Such rows are labelled ``[test scale: ...]``, lose their paper values (not comparable) and get
    their own cache keys."""
    raw = os.environ.get(TEST_SCALE_ENV)
    if not raw:
        return specs
    try:
        kv = {k.strip(): float(v) for k, v in (item.split("=") for item in raw.split(","))}
    except ValueError:
        raise ConfigError(f"{TEST_SCALE_ENV}={raw!r}: expected 'alpha_deg=A,delta_deg=D'") from None
    if set(kv) - set(_TEST_SCALE_FIELDS):
        raise ConfigError(f"{TEST_SCALE_ENV}: unknown field(s) {sorted(set(kv) - set(_TEST_SCALE_FIELDS))}; "
                          f"allowed: {list(_TEST_SCALE_FIELDS)}")
    size = kv.pop("image_size", None)
    out = []
    for s in specs:
        onb = replace(s.onboarding, **kv)
        label = f"N_V={num_views(onb.alpha_deg, onb.delta_deg)}"
        if size is not None and onb.backbone.name != CLASSICAL:
            scale = size / onb.backbone.image_size
            onb = replace(onb, backbone=replace(onb.backbone, image_size=int(size)), object_px=onb.object_px * scale)
            label += f", {int(size)} px"
        out.append(replace(s, row=f"{s.row} [test scale: {label}]", onboarding=onb, paper_ar=None, paper_time=None))
    return out


