"""Estimate poses over a BOP dataset and write the BOP'19 result CSV plus its side file.

The side file ``<csv>.info.json`` holds the resolved config, versions, hardware, per-image and
per-stage timings, and every fallback with its reason. The CSV ``time`` column is the
estimator's wall time for the whole image (all instances), excluding image loading and the
detector's own time (which the side file records separately when the detections carry it).
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.results import PoseEstimate, parse_result_filename, write_results_csv
from geo6dpose.config import BackboneConfig, InferenceConfig, from_dict, to_dict
from geo6dpose.errors import ConfigError, DataError
from geo6dpose.features.backbones import load_backbone
from geo6dpose.inference.estimator import STAGES, Geo6DPoseEstimator, InstanceInput, ObjectModel, fallback_kind
from geo6dpose.inference.refine import surface_samples
from geo6dpose.io import write_json
from geo6dpose.onboarding.database import TemplateDatabase
from geo6dpose.onboarding.templates import model_centre
from geo6dpose.paths import datasets_root
from geo6dpose.provenance import provenance


def find_databases(templates: str | Path) -> dict[int, Path]:
    """``{obj_id: folder}`` under ``templates`` (the folder ``onboard`` printed, or its parent
    when that holds exactly one onboarding)."""
    root = Path(templates)
    dirs = sorted(root.glob("obj_*/meta.json"))
    if not dirs:
        subs = sorted({p.parent.parent for p in root.glob("*/obj_*/meta.json")})
        if len(subs) > 1:
            raise DataError(root, f"holds {len(subs)} onboardings ({', '.join(s.name for s in subs)}): pass one of them")
        dirs = sorted(root.glob("*/obj_*/meta.json"))
    if not dirs:
        raise DataError(root, "no template database found (run `geo6dpose onboard` first)")
    return {int(p.parent.name.split("_")[1]): p.parent for p in dirs}


def object_models(dataset, obj_ids, n_points: int, seed: int, surface_points: int = 0) -> dict[int, ObjectModel]:
    """``{obj_id: ObjectModel}``: ``n_points`` seeded model points for the WAE and, when
    ``surface_points > 0``, that many seeded surface samples with normals for the ICP refiner."""
    out = {}
    for oid in obj_ids:
        mesh = dataset.model(oid)
        pts = dataset.model_eval_points(oid)
        if len(pts) > n_points:
            pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), n_points, replace=False))]
        surf, normals = surface_samples(mesh.vertices, mesh.faces, surface_points, seed) if surface_points else (None, None)
        out[oid] = ObjectModel(dataset.models_info[oid].diameter, np.asarray(pts, np.float32), model_centre(mesh),
                               surf, normals)
    return out


def load_estimator(dataset, templates: str | Path, cfg: InferenceConfig = InferenceConfig(),
                   obj_ids: list[int] | None = None, backbone=None) -> Geo6DPoseEstimator:
    """Estimator over the onboarded objects of ``dataset`` (backbone rebuilt from the databases' config)."""
    found = find_databases(templates)
    obj_ids = sorted(found) if obj_ids is None else obj_ids
    missing = [o for o in obj_ids if o not in found]
    if missing:
        raise DataError(templates, f"no template database for object(s) {missing}; onboard them first")
    dbs = {o: TemplateDatabase.load(found[o]) for o in obj_ids}
    bcfgs = {o: db.meta["config"]["backbone"] for o, db in dbs.items()}
    if len({str(sorted(b.items())) for b in bcfgs.values()}) > 1:
        raise ConfigError(f"{templates}: databases were built with different backbones")
    if backbone is None:
        backbone = load_backbone(from_dict(BackboneConfig, next(iter(bcfgs.values()))), device=cfg.device)
    objects = object_models(dataset, obj_ids, cfg.wae_model_points, cfg.seed,
                            cfg.refine_surface_points if cfg.refine != "none" else 0)
    object_px = float(next(iter(dbs.values())).meta["config"]["object_px"])
    return Geo6DPoseEstimator(dbs, objects, backbone, cfg, object_px)


def estimate_dataset(dataset, estimator: Geo6DPoseEstimator, priors: dict, out_csv: str | Path, *,
                     extra_info: dict | None = None, progress: bool = True, log=print) -> dict:
    """Run ``estimator`` on every image of ``priors`` and write the result CSV + side file.

    Args:
        priors: ``{(scene_id, im_id): [prior, ...]}``, each prior with ``obj_id``, ``mask (HxW bool)``
            and ``score`` (see :mod:`geo6dpose.bop.protocols`). Images with no prior are skipped.
    Returns:
        the side-file dict.
    """
    rows, images, fallbacks, refined = [], [], Counter(), Counter()
    depth_cleaned = 0  # depth pixels the input check set to 0 (NaN/inf, negative, beyond 100 m)
    stage_total = dict.fromkeys(STAGES, 0.0)
    keys = sorted(priors)
    for scene_id, im_id in tqdm(keys, desc=f"estimate {dataset.name}", unit="img", disable=not progress):
        inst = [InstanceInput(p.obj_id, p.mask, float(p.score)) for p in priors[(scene_id, im_id)]
                if p.obj_id in estimator.databases]
        if not inst:
            continue
        depth = dataset.depth(scene_id, im_id)
        res = estimator.estimate_image(dataset.rgb(scene_id, im_id), depth, dataset.camera(scene_id, im_id).K, inst)
        per = []
        for p in res.poses:
            rows.append(PoseEstimate(scene_id, im_id, p.obj_id, p.score, p.T_cam_from_obj[:3, :3],
                                     p.T_cam_from_obj[:3, 3], res.time_s))
            if p.fallback:
                fallbacks[fallback_kind(p.fallback)] += 1
            per.append({"obj_id": p.obj_id, "score": p.score, "fallback": p.fallback, "template": p.template_index,
                        "n_scene_points": p.n_scene_points, "n_correspondences": p.n_correspondences,
                        "n_inliers": p.n_inliers, "wae": p.wae if np.isfinite(p.wae) else None,
                        "det_score": p.det_score,
                        "refine": p.refinement.summary() if p.refinement is not None else None})
            if p.refinement is not None:
                refined[p.refinement.status] += 1
        for s in STAGES:
            stage_total[s] += res.stage_s[s]
        dr = res.depth_report
        depth_cleaned += dr.invalidated
        images.append({"scene_id": scene_id, "im_id": im_id, "time_s": res.time_s, "stages_s": res.stage_s,
                       "depth_pixels_set_to_0": {"non_finite": dr.non_finite, "negative": dr.negative,
                                                 "beyond_100_m": dr.beyond_max},
                       "instances": per})
    write_results_csv(out_csv, rows)
    n = max(len(images), 1)
    info = {
        "result_csv": Path(out_csv).name, "dataset": dataset.name, "split": dataset.split,
        "n_images": len(images), "n_estimates": len(rows),
        "mean_time_per_image_s": float(np.mean([i["time_s"] for i in images])) if images else None,
        "mean_stage_s": {s: v / n for s, v in stage_total.items()},
        "fallbacks": dict(fallbacks), "n_fallbacks": int(sum(fallbacks.values())),
        "n_depth_pixels_set_to_0": int(depth_cleaned),
        "refine_outcomes": dict(refined),  # applied / rejected / skipped counts (empty when refine is off)
        "inference_config": to_dict(estimator.cfg), "backbone": estimator.backbone.name,
        "backbone_weights": estimator.backbone.weights_label,
        "onboarding_config": next(iter(estimator.databases.values())).meta.get("config"),
        **(extra_info or {}), **provenance(), "images": images,
    }
    write_json(Path(str(out_csv) + ".info.json"), info)
    if log:
        log(f"wrote {out_csv}: {len(rows)} estimates in {len(images)} images, "
            f"{info['mean_time_per_image_s'] or 0:.3f} s/image, {info['n_fallbacks']} fallback(s)")
    return info


def run_estimate(dataset: str, templates: str | Path, out: str | Path, *, dataset_root: str | Path | None = None,
                 split: str = "test", detections: str = "gt", protocol: str | None = None,
                 targets: str | Path | None = None, max_images: int | None = None, size_gate: bool = False,
                 inference: InferenceConfig = InferenceConfig(), log=print) -> dict:
    """``geo6dpose estimate``: protocol -> priors -> estimator -> the result CSV ``out`` + side file.

    Args:
        dataset, dataset_root, split: the BOP dataset (root default :func:`geo6dpose.paths.datasets_root`).
        templates: the template database folder ``onboard`` printed (see :func:`find_databases`).
        out: result CSV, named ``{method}_{dataset}-{split}.csv`` as BOP requires (checked first).
        detections: ``"gt"`` (GT visible masks) or a CNOS detections JSON.
        protocol: detection prior (:func:`geo6dpose.bop.protocols.build_priors`); None = ``gt`` for
            ``detections="gt"``, else ``cnos-tgt``.
        targets: targets JSON (None = the dataset's ``test_targets_bop19.json``).
        max_images: the first N target images only.  size_gate: reject masks implausible for the
            object's size.  inference: estimator options (selector, top_k, device, refine, ...).

    Returns:
        the side-file dict (:func:`estimate_dataset`).
    """
    parse_result_filename(Path(out).name)  # fail before the work, not after
    ds = BopDataset(datasets_root(dataset_root), dataset, split)
    protocol = protocol or ("gt" if detections == "gt" else "cnos-tgt")
    if (protocol == "gt") != (detections == "gt"):
        raise ConfigError("--protocol gt goes with --detections gt; the CNOS protocols need a detections JSON")
    wanted = ds.targets(targets)
    images = sorted({(t.scene_id, t.im_id) for t in wanted})
    if max_images:
        images = images[:max_images]
    chosen = set(images)
    priors = protocols.build_priors(ds, protocol, detections_path=None if detections == "gt" else detections,
                                    targets=[t for t in wanted if (t.scene_id, t.im_id) in chosen],
                                    size_gate=size_gate)
    est = load_estimator(ds, templates, inference)
    return estimate_dataset(ds, est, priors, out, extra_info={"protocol": protocol, "detections": detections},
                            log=log)
