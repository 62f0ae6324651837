"""Crash-free sweep (issue 9, part 4): the estimator over every image present, with every protocol.

``geo6dpose sweep`` (``make sweep``) enumerates

* the real LM-O test images in ``../shared/data`` (:func:`geo6dpose.paths.shared_data_root`) that
  have pixels (only image 2/3 there; the other target images have GT but no RGB-D),
* every synthetic BOP dataset already rendered under ``results/synthetic`` (the grid's), the
  template cache's ``synthetic/`` and ``demo_out/synthetic``; when there is none, the grid's
  synthetic set is rendered into ``results/synthetic`` first,
* every BOP dataset under the datasets root (``--datasets-root``, ``$GEO6D_DATASETS``, ``data/bop``),

and runs the estimator on each image with the three detection protocols of
:func:`geo6dpose.bop.protocols.build_priors`: ``gt`` (GT visible masks) where the split has GT,
``cnos-tgt`` and ``cnos-conf`` where CNOS-format detections exist (the synthetic sets' are
*simulated*: noisy GT masks plus false positives, and are labelled so); a protocol that cannot
run is listed with the reason. Every exception raised for an image (loading, priors, estimation)
is caught and recorded with its type, one-line message and image id, so the sweep always
finishes; a returned pose that is not a finite rigid transform also counts as an error.

Outputs (atomic): ``<out>/sweep.json`` (every count, every error, every skipped protocol, the
configuration and provenance) and ``<out>/sweep.md``. The command exits with status 1 when any
error was recorded.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from geo6dpose import pipeline
from geo6dpose.bop.dataset import BopDataset, models_dir
from geo6dpose.bop.protocols import build_priors
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, to_dict
from geo6dpose.datagen.lmo_rgb import LABEL as LMO_RGB_LABEL
from geo6dpose.datagen.lmo_rgb import build_lmo_rgb
from geo6dpose.datagen.sources import SYNTHETIC, synthetic_set
from geo6dpose.datagen.synthetic import detections_filename
from geo6dpose.demo import default_backbone
from geo6dpose.errors import ConfigError
from geo6dpose.inference.estimator import InstanceInput, fallback_kind
from geo6dpose.io import atomic_write, write_json
from geo6dpose.paths import REPO, cache_dir, detections_path, shared_data_root, templates_cache
from geo6dpose.paths import datasets_root as default_datasets_root  # the argument `datasets_root` shadows it
from geo6dpose.provenance import provenance

PROTOCOLS = ("gt", "cnos-tgt", "cnos-conf")
SUMMARY_JSON, SUMMARY_MD = "sweep.json", "sweep.md"


@dataclass(frozen=True)
class SweepSource:
    """One dataset of the sweep.

    Attributes:
        name: BOP dataset name (folder under ``root``).  root: its datasets root.
        label: where it comes from, for the summary.
        detections: CNOS-format detection JSON, or None.  detections_label: what they are.
    """

    name: str
    root: Path
    label: str
    detections: Path | None
    detections_label: str


@dataclass
class ProtocolRun:
    """Counts of one (dataset, protocol).

    Attributes:
        images: images the estimator ran on (or tried to).  instances: poses returned.
        geometric: poses from the geometric path (no fallback).  fallbacks: reason -> count, with
        numbers replaced by N so that "3 valid scene points < 20" and "7 ..." group together.
        errors: one record per failed image.  skipped: why the protocol did not run (None if it did).
    """

    dataset: str
    protocol: str
    skipped: str | None = None
    images: int = 0
    instances: int = 0
    geometric: int = 0
    fallbacks: Counter = field(default_factory=Counter)
    errors: list = field(default_factory=list)
    time_s: float = 0.0

    def as_dict(self) -> dict:
        return {"dataset": self.dataset, "protocol": self.protocol, "skipped": self.skipped, "images": self.images,
                "instances": self.instances, "geometric": self.geometric, "fallbacks": dict(self.fallbacks),
                "n_fallbacks": int(sum(self.fallbacks.values())), "errors": self.errors,
                "n_errors": len(self.errors), "time_s": round(self.time_s, 3)}


def one_line(e: BaseException) -> str:
    """An exception as ``Type: first line of its message`` (never a traceback)."""
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}".rstrip(": ")


def pose_problem(T: np.ndarray) -> str | None:
    """Why ``T (4x4)`` is not a finite rigid transform (None if it is)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return "pose is not a finite 4x4 matrix"
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-5) and abs(np.linalg.det(R) - 1.0) < 1e-5):
        return "pose rotation is not orthonormal with det +1"
    return None


# ---- discovery ---------------------------------------------------------------------------------


def bop_dataset_names(root: Path) -> list[str]:
    """Folders of ``root`` that look like BOP datasets (a models folder with ``models_info.json``,
    as :func:`geo6dpose.bop.dataset.models_dir` resolves it -- T-LESS ships ``models_cad`` -- and a
    test split)."""
    if not Path(root).is_dir():
        return []
    return sorted(p.name for p in Path(root).iterdir()
                  if (models_dir(p, p.name) / "models_info.json").is_file() and any(p.glob("test*/0*")))


def synthetic_roots() -> list[Path]:
    """Where synthetic BOP sets are rendered: the grid's, the cache's and the demo's."""
    return [REPO / "results" / "synthetic", cache_dir() / "synthetic", REPO / "demo_out" / "synthetic"]


def _synthetic_detections(root: Path, name: str) -> Path | None:
    p = root / name / "detections" / detections_filename(name)
    return p if p.is_file() else None


def discover_sources(datasets_root: Path | None = None, synth_roots: list[Path] | None = None,
                     include_shared: bool = True, generate_synthetic: bool = True, log=print) -> list[SweepSource]:
    """Every dataset of the sweep (see the module docstring); each real dataset folder once."""
    out: list[SweepSource] = []
    seen: set[Path] = set()

    def add(src: SweepSource) -> None:
        key = (src.root / src.name).resolve()
        if key not in seen:
            seen.add(key)
            out.append(src)

    if include_shared:
        shared = shared_data_root() / "bop"
        for name in bop_dataset_names(shared):
            det = detections_path(shared, name)
            add(SweepSource(name, shared, f"real {name} ({shared / name})", det if det.is_file() else None,
                            "CNOS-FastSAM detections" if det.is_file() else
                            f"no CNOS detections for {name} here (make data DATASETS={name} fetches them)"))
        if (shared_data_root() / "lmo_rgb" / "rgb").is_dir():  # the 100 real LM-O RGB images
            root = build_lmo_rgb(shared_data_root(), REPO / "results" / "lmo_rgb", progress=False).parent
            add(SweepSource("lmo", root, f"{LMO_RGB_LABEL} ({root / 'lmo'})", None,
                            "no CNOS detections for real RGB with rendered depth"))
    roots = synthetic_roots() if synth_roots is None else list(synth_roots)
    found = [(r, n) for r in roots for n in bop_dataset_names(r)]
    if not found and generate_synthetic and roots:
        log(f"no synthetic scenes found: rendering the grid's set into {roots[0] / SYNTHETIC}")
        found = [(synthetic_set(roots[0]), SYNTHETIC)]
    for r, n in found:
        det = _synthetic_detections(r, n)
        add(SweepSource(n, r, f"synthetic {n} ({r / n})", det,
                        "simulated CNOS-format detections (noisy GT masks + false positives)" if det else
                        "no detection file"))
    droot = Path(datasets_root) if datasets_root is not None else default_datasets_root()
    for name in bop_dataset_names(droot):
        det = detections_path(droot, name)
        add(SweepSource(name, droot, f"{name} under the datasets root ({droot / name})",
                        det if det.is_file() else None,
                        "CNOS-FastSAM detections" if det.is_file() else
                        f"no CNOS detections (make data DATASETS={name} fetches them)"))
    return out


def images_with_pixels(ds) -> tuple[list, int]:
    """The dataset's targets on images that have an RGB/gray file, and how many target images have none."""
    targets = ds.targets()
    images = sorted({(t.scene_id, t.im_id) for t in targets})
    present = {k for k in images if ds.image_path(*k) is not None}
    return [t for t in targets if (t.scene_id, t.im_id) in present], len(images) - len(present)


# ---- running -----------------------------------------------------------------------------------


def _priors_by_image(ds, protocol: str, src: SweepSource, targets: list, run: ProtocolRun) -> dict:
    """Priors of all images at once; if that fails, image by image so one bad image costs only itself."""
    det = None if protocol == "gt" else src.detections
    try:
        return build_priors(ds, protocol, detections_path=det, targets=targets)
    except Exception:  # noqa: BLE001 - isolate the culprit below
        pass
    out = {}
    for key in sorted({(t.scene_id, t.im_id) for t in targets}):
        try:
            out.update(build_priors(ds, protocol, detections_path=det,
                                    targets=[t for t in targets if (t.scene_id, t.im_id) == key]))
        except Exception as e:  # noqa: BLE001 - recorded, the sweep goes on
            run.errors.append({"scene_id": key[0], "im_id": key[1], "stage": "priors", "error": one_line(e)})
    return out


def _estimate_image(ds, est, key, priors, run: ProtocolRun) -> None:
    scene_id, im_id = key
    try:
        inst = [InstanceInput(p.obj_id, p.mask, float(p.score)) for p in priors]
        res = est.estimate_image(ds.rgb(scene_id, im_id), ds.depth(scene_id, im_id),
                                 ds.camera(scene_id, im_id).K, inst)
    except Exception as e:  # noqa: BLE001 - recorded, the sweep goes on
        run.errors.append({"scene_id": scene_id, "im_id": im_id, "stage": "estimate", "error": one_line(e)})
        return
    for p in res.poses:
        bad = pose_problem(p.T_cam_from_obj) or (None if np.isfinite(p.score) else "score is not finite")
        if bad:
            run.errors.append({"scene_id": scene_id, "im_id": im_id, "stage": "result",
                               "error": f"obj {p.obj_id}: {bad} (fallback: {p.fallback})"})
        run.instances += 1
        if p.fallback:
            run.fallbacks[fallback_kind(p.fallback)] += 1
        else:
            run.geometric += 1


def sweep_source(src: SweepSource, protocols, onboarding: OnboardingConfig, inference: InferenceConfig,
                 templates: Path, max_images: int | None = None, progress: bool = True,
                 log=print) -> tuple[list[ProtocolRun], dict]:
    """All protocols of one dataset. Returns the runs and the dataset's own record (images, skips)."""
    info = {"dataset": src.name, "label": src.label, "detections": str(src.detections) if src.detections else None,
            "detections_label": src.detections_label}
    runs = [ProtocolRun(src.name, p) for p in protocols]
    try:
        ds = BopDataset(src.root, src.name, "test")
        targets, no_pixels = images_with_pixels(ds)
        if max_images:
            keep = sorted({(t.scene_id, t.im_id) for t in targets})[:max_images]
            targets = [t for t in targets if (t.scene_id, t.im_id) in set(keep)]
        has_gt = ds.has_gt
    except Exception as e:  # noqa: BLE001 - a dataset that cannot even be listed is one error
        for r in runs:
            r.errors.append({"scene_id": None, "im_id": None, "stage": "dataset", "error": one_line(e)})
        return runs, info
    images = sorted({(t.scene_id, t.im_id) for t in targets})
    info.update(images=len(images), target_images_without_pixels=no_pixels)
    estimators: dict[tuple, object] = {}
    for run in runs:
        if run.protocol == "gt" and not has_gt:
            run.skipped = "no ground truth in this split"
        elif run.protocol != "gt" and src.detections is None:
            run.skipped = src.detections_label
        elif not images:
            run.skipped = "no image with pixels"
        if run.skipped:
            continue
        priors = _priors_by_image(ds, run.protocol, src, targets, run)
        obj_ids = pipeline.prior_objects(priors, ds)
        try:
            key = tuple(obj_ids)
            if key not in estimators:
                t_onb = time.perf_counter()
                tdirs = pipeline.onboard(ds, obj_ids, onboarding, templates=templates, device=inference.device,
                                         progress=progress, log=log)
                estimators[key] = pipeline.make_estimator(ds, tdirs, inference, obj_ids) if obj_ids else None
                info["onboarding_s"] = round(info.get("onboarding_s", 0.0) + time.perf_counter() - t_onb, 1)
            est = estimators[key]
        except Exception as e:  # noqa: BLE001 - without an estimator no image of this protocol runs
            run.errors.append({"scene_id": None, "im_id": None, "stage": "onboarding", "error": one_line(e)})
            continue
        t0 = time.perf_counter()  # images only: onboarding (cached after the first run) is timed apart
        bar = tqdm(images, desc=f"sweep {src.name} {run.protocol}", unit="img", disable=not progress)
        for k in bar:
            run.images += 1
            if priors.get(k) and est is not None:
                _estimate_image(ds, est, k, priors[k], run)
        bar.close()
        run.time_s = time.perf_counter() - t0
    return runs, info


def backbone_config(name: str | None) -> BackboneConfig:
    """``classical`` (default, weight-free), ``auto`` (DINOv2-B when its weights exist) or a backbone name."""
    if name in (None, "classical"):
        return BackboneConfig(name="classical", layer=1)
    if name == "auto":
        return default_backbone(None, None)
    return BackboneConfig(name=name, layer=9)


def run_sweep(out: str | Path, datasets_root: str | Path | None = None, *, backbone: str | None = None,
              protocols=PROTOCOLS, sources: list[SweepSource] | None = None, max_images: int | None = None,
              onboarding: OnboardingConfig | None = None, inference: InferenceConfig | None = None,
              templates: str | Path | None = None, progress: bool = True, log=print) -> dict:
    """Run the sweep and write ``sweep.json`` + ``sweep.md`` into ``out``; returns the summary dict.

    Args:
        sources: datasets to sweep (default :func:`discover_sources`).
        max_images: per dataset, the first N images (tests; the full sweep leaves it None).
        onboarding, inference: configs (default: the project's, with ``backbone``; a given
            ``onboarding`` brings its own backbone).
        templates: template cache (default the shared ``.cache/templates``).
    """
    unknown = [p for p in protocols if p not in PROTOCOLS]
    if unknown or not protocols:
        raise ConfigError(f"sweep: unknown protocol(s) {unknown or list(protocols)}; choose from {list(PROTOCOLS)}")
    t0 = time.perf_counter()
    if onboarding is None:
        onboarding = replace(OnboardingConfig(), backbone=backbone_config(backbone))
    bcfg = onboarding.backbone
    inference = inference or InferenceConfig()
    templates = Path(templates) if templates is not None else templates_cache()
    sources = discover_sources(datasets_root, log=log) if sources is None else sources
    runs, datasets = [], []
    for src in sources:
        log(f"sweep: {src.label}; detections: {src.detections_label}")
        r, info = sweep_source(src, protocols, onboarding, inference, templates, max_images, progress, log)
        runs += r
        datasets.append(info)
    fallbacks = Counter()
    for r in runs:
        fallbacks.update(r.fallbacks)
    errors = [{"dataset": r.dataset, "protocol": r.protocol, **e} for r in runs for e in r.errors]
    done = [r for r in runs if not r.skipped]
    summary = {
        "totals": {"datasets": len(sources), "images": int(sum(d.get("images", 0) for d in datasets)),
                   "image_runs": int(sum(r.images for r in done)), "instances": int(sum(r.instances for r in done)),
                   "geometric": int(sum(r.geometric for r in done)), "fallbacks": int(sum(fallbacks.values())),
                   "errors": len(errors)},
        "fallbacks_by_reason": dict(fallbacks.most_common()),
        "errors": errors,
        "datasets": datasets,
        "runs": [r.as_dict() for r in runs],
        "backbone": bcfg.name, "onboarding_config": to_dict(onboarding), "inference_config": to_dict(inference),
        "time_s": round(time.perf_counter() - t0, 1), **provenance(),
    }
    write_summary(out, summary)
    tot = summary["totals"]
    log(f"sweep: {tot['images']} images, {tot['image_runs']} image runs, {tot['instances']} instances, "
        f"{tot['fallbacks']} fallbacks, {tot['errors']} errors in {summary['time_s']} s -> {Path(out) / SUMMARY_MD}")
    return summary


def summary_markdown(s: dict) -> str:
    t = s["totals"]
    L = ["# Crash-free sweep", "",
         f"Backbone: {s['backbone']}" + (" (weight-free classical descriptors, not DINOv2)"
                                         if s["backbone"] == "classical" else "") + f"; {s['time_s']} s.", "",
         "| datasets | images | image runs | instances | geometric | fallbacks | errors |",
         "|---|---|---|---|---|---|---|",
         f"| {t['datasets']} | {t['images']} | {t['image_runs']} | {t['instances']} | {t['geometric']} | "
         f"{t['fallbacks']} | {t['errors']} |", "",
         "## Datasets", "",
         "| dataset | source | images | target images without pixels | detections | onboarding s |",
         "|---|---|---|---|---|---|"]
    for d in s["datasets"]:
        L.append(f"| {d['dataset']} | {d['label']} | {d.get('images', '-')} | "
                 f"{d.get('target_images_without_pixels', '-')} | {d['detections_label']} | "
                 f"{d.get('onboarding_s', '-')} |")
    L += ["", "## Runs", "", "| dataset | protocol | images | instances | geometric | fallbacks | errors | s |",
          "|---|---|---|---|---|---|---|---|"]
    for r in s["runs"]:
        if r["skipped"]:
            L.append(f"| {r['dataset']} | {r['protocol']} | not run: {r['skipped']} | | | | | |")
        else:
            L.append(f"| {r['dataset']} | {r['protocol']} | {r['images']} | {r['instances']} | {r['geometric']} | "
                     f"{r['n_fallbacks']} | {r['n_errors']} | {r['time_s']:.1f} |")
    L += ["", "## Fallbacks by reason", "", "| reason | count |", "|---|---|"]
    L += [f"| {k} | {v} |" for k, v in s["fallbacks_by_reason"].items()] or ["| (none) | 0 |"]
    L += ["", "## Errors", ""]
    L += [f"- {e['dataset']} {e['protocol']} scene {e['scene_id']} image {e['im_id']} ({e['stage']}): {e['error']}"
          for e in s["errors"]] or ["None."]
    return "\n".join(L) + "\n"


def write_summary(out: str | Path, summary: dict) -> None:
    out = Path(out)
    write_json(out / SUMMARY_JSON, summary)
    with atomic_write(out / SUMMARY_MD, "w") as f:
        f.write(summary_markdown(summary))
