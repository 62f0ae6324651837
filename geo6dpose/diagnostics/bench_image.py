"""``geo6dpose bench`` on the real LM-O image (image 3, GT masks): per-stage times and precision.

:func:`bench_image` times ``Geo6DPoseEstimator.estimate_image`` stage by stage
(:data:`~geo6dpose.diagnostics.bench_floors.STAGE_NAMES`), best of repeats, next to each stage's
floor (:func:`image_floors`, FLOPs counted as in :mod:`geo6dpose.diagnostics.bench_floors`), for
the classical backbone and ViT-B with random weights (timing only), per precision.

Precision (``PRECISIONS``): each backbone / matching dtype pair is compared with fp32: templates
chosen, rotation / translation / MSSD deltas and AR (classical, real poses), and, where poses are
all fallbacks (ViT-B with random weights), the matching itself (top-k overlap, identical nearest
neighbours and mutual flags).
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from geo6dpose.bop import metrics as M
from geo6dpose.bop import protocols
from geo6dpose.bop.results import PoseEstimate, ResultTable
from geo6dpose.bop.scoring import evaluate
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.datagen.sources import LMO_IMAGE, lmo_image_dataset
from geo6dpose import pipeline
from geo6dpose.diagnostics.bench_floors import STAGE_NAMES, TOP_K, ransac_flops, record, vit_flops, wae_flops
from geo6dpose.features.backbones import load_backbone
from geo6dpose.features.patches import foreground_patches
from geo6dpose.features.pca import PCAProjection
from geo6dpose.inference import crop as cropping
from geo6dpose.inference.crop import scene_cloud
from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput
from geo6dpose.inference.matching import match_layout, template_scores
from geo6dpose.inference.runner import object_models
from geo6dpose.onboarding.database import TemplateDatabase
from geo6dpose.onboarding.onboard import onboard_dataset

SCENE, IMAGE = LMO_IMAGE  # the LM-O image with RGB-D
VITB = BackboneConfig(name="dinov2_vitb14", layer=9, random_init=True)
CLASSICAL_CONFIG = BackboneConfig(name="classical", layer=1)
TIMING_ONLY = "random weights, timing only"


def lmo_dataset():
    """The real LM-O image's dataset, or None."""
    return lmo_image_dataset()


def image_priors(ds, max_instances: int | None):
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (SCENE, IMAGE)]
    priors = protocols.build_priors(ds, "gt", targets=targets)[(SCENE, IMAGE)]
    return priors[:max_instances] if max_instances else priors


def onboard_for_image(ds, obj_ids, bcfg: BackboneConfig, onb: OnboardingConfig, device, feature_dtype, cache,
                      log):
    return onboard_dataset(ds, obj_ids, replace(onb, backbone=bcfg), cache, device=str(device),
                           feature_dtype=feature_dtype, progress=False, log=lambda m: log("  " + m))


def pose_differences(ds, a, b) -> list[dict]:
    """Per instance: rotation angle (deg), translation distance (mm) and MSSD (mm) between the
    poses of two runs, and each run's MSSD to the GT."""
    gt = {g.obj_id: g.T_cam_from_obj for g in ds.gt(SCENE, IMAGE)}
    out = []
    for pa, pb in zip(a.poses, b.poses):
        info = ds.models_info[pa.obj_id]
        pts = M.hull_points(ds.model_eval_points(pa.obj_id))
        syms = M.symmetry_transforms(info)
        Ta, Tb, Tg = pa.T_cam_from_obj, pb.T_cam_from_obj, gt[pa.obj_id]
        # chordal form ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2): exactly 0 for equal matrices, where
        # the trace form reads float32 non-orthonormality (~1e-7) as a ~0.02 deg rotation
        chord = np.linalg.norm(Ta[:3, :3] - Tb[:3, :3]) / (2 * np.sqrt(2))
        mssd = lambda X, Y: float(M.mssd(X[:3, :3], X[:3, 3], Y[:3, :3], Y[:3, 3], pts, syms))
        out.append({"obj_id": pa.obj_id, "rotation_deg": float(np.degrees(2 * np.arcsin(min(chord, 1.0)))),
                    "translation_mm": float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])),
                    "mssd_mm": mssd(Ta, Tb), "same_template": pa.template_index == pb.template_index,
                    "mssd_to_gt_fp32_mm": mssd(Ta, Tg), "mssd_to_gt_bf16_mm": mssd(Tb, Tg),
                    "diameter_mm": info.diameter})
    return out


def image_floors(res, est, priors, depth, K, machine) -> dict:
    """Per-stage floors of one ``estimate_image`` result (sums over its instances)."""
    # backbone and matching precisions are separate settings: each stage at its own dtype's peak
    peak_b = machine["matmul"][est.cfg.dtype]["peak_gflops"] * 1e9
    peak = machine["matmul"][est.cfg.matching_dtype]["peak_gflops"] * 1e9
    rate32 = machine["matmul"]["float32"]["peak_gflops"] * 1e9
    bb = est.backbone
    n_crops = len(res.poses)
    S = bb.input_size
    f = {"crop": (None, n_crops * 2.0 * S * S * 4, None)}  # rgb + mask written, source read once
    if bb.spec.family == "classical":
        f["backbone"] = (None, None, None)
    else:
        f["backbone"] = (n_crops * vit_flops(bb.grid ** 2 + 1 + bb.spec.registers, bb.feature_dim, bb.layer),
                         None, peak_b)
    fl = {k: 0.0 for k in ("pca", "matching", "ransac", "wae")}
    by = {k: 0.0 for k in fl}
    it = est.cfg.ransac_iterations
    for p, prior in zip(res.poses, priors):
        db = est.databases[p.obj_id]
        d_in, d_out = db.meta["feature_dim"], db.meta["pca_dim"]
        ns = p.n_scene_points
        fl["pca"] += 2.0 * ns * d_in * d_out
        total = int(db.counts().sum())
        fl["matching"] += 2.0 * ns * total * d_out
        by["matching"] += total * d_out * 2  # packed once in float16 (fp32 matching) or bfloat16
        if p.fallback is None:
            # C of the selected template stands in for the top-k mean (not exposed per template)
            corr = np.full(est.cfg.top_k, p.n_correspondences)
            fl["ransac"] += ransac_flops(it, corr)
            m = len(scene_cloud(prior.mask, depth, K, 4000))
            fl["wae"] += wae_flops(est.cfg.top_k, len(est.objects[p.obj_id].model_points), corr.sum(), m)
    f["pca"] = (fl["pca"], None, rate32)
    f["matching"] = (fl["matching"], by["matching"], peak)
    f["ransac"] = (fl["ransac"], None, rate32)
    f["wae"] = (fl["wae"], None, rate32)
    return f


QUICK_VIEWS = dict(alpha_deg=90.0, delta_deg=180.0)  # 10 templates: the smoke-test size


def timing_only_vit_databases(dbs: dict, feature_dim: int, seed: int = 0) -> dict:
    """ViT-B timing databases from the classical ones: same templates (renders, N_i, points,
    D_pca = 256 descriptors), PCA replaced by a seeded random orthonormal ``feature_dim -> 256``
    projection. Costs depend on these shapes (and, for RANSAC/WAE, on match counts); poses from
    them mean nothing: timing only."""
    out = {}
    for oid, db in dbs.items():
        d_out = db.descriptors.shape[1]
        q, _ = np.linalg.qr(np.random.default_rng(seed + oid).normal(size=(feature_dim, d_out)))
        pca = PCAProjection(np.zeros(feature_dim, np.float32), q.astype(np.float32),
                            np.ones(d_out, np.float32), float(d_out))
        meta = {**db.meta, "feature_dim": feature_dim, "pca_dim": d_out}
        out[oid] = replace(db, pca=pca, meta=meta)
    return out


def time_image(est, rgb, depth, K, inst, priors, machine, repeats, label, weights, log) -> tuple:
    """Best-of-``repeats`` per-stage times of ``est`` on one image, next to their floors."""
    bw = machine["copy_bandwidth_gbs"] * 1e9
    est.estimate_image(rgb, depth, K, inst)  # warm-up: numba, padded databases
    best, stages = None, {s: math.inf for s in STAGE_NAMES}
    for _ in range(repeats):
        r = est.estimate_image(rgb, depth, K, inst)
        best = r if best is None or r.time_s < best.time_s else best
        stages = {s: min(stages[s], r.stage_s[s]) for s in STAGE_NAMES}
    floors = image_floors(best, est, priors, depth, K, machine)
    n = len(inst)
    rec = {s: record(stages[s], *floors[s][:2], floors[s][2], bw, per="image",
                     per_instance_seconds=stages[s] / n) for s in STAGE_NAMES}
    t_floor = sum(v["floor_seconds"] or 0 for v in rec.values())
    rec["total"] = record(best.time_s, None, None, None, 0, per="image", per_instance_seconds=best.time_s / n,
                          sum_of_stage_floors=t_floor, fallbacks=sum(p.fallback is not None for p in best.poses))
    rec["weights"] = weights
    rec["instances"] = n
    log(f"  {label}: {best.time_s:.2f} s/image, {best.time_s / n:.3f} s/instance ("
        + ", ".join(f"{s} {stages[s] / n * 1e3:.0f}" for s in STAGE_NAMES) + " ms/instance)")
    return rec, best


#: Precision settings compared on the real image: (backbone dtype, matching dtype). Template
#: descriptors are stored as float16 in every case (the database format) and upcast for float32
#: matching, which is exact (tests/test_matching.py), so storage is not a separate variant.
PRECISIONS = {"fp32": ("float32", "float32"), "bf16 backbone": ("bfloat16", "float32"),
              "bf16 matching": ("float32", "bfloat16"), "bf16 both": ("bfloat16", "bfloat16")}


def image_ar(ds, res) -> float:
    """BOP'19 AR (mean of VSD, MSSD, MSPD recalls) of one ``estimate_image`` result on image 3."""
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (SCENE, IMAGE)]
    rows = [PoseEstimate(SCENE, IMAGE, p.obj_id, p.score, p.T_cam_from_obj[:3, :3], p.T_cam_from_obj[:3, 3],
                         res.time_s) for p in res.poses]
    ev = evaluate(ds, ResultTable.from_estimates(rows), targets=targets, progress=False)
    return float(ev.average_recall)


def instance_matches(est, rgb, depth, K, inst):
    """The estimator's matching step for one instance, outside it: (MatchResult, scores (V,)).

    Mirrors ``Geo6DPoseEstimator._estimate_instance`` up to the template scores (crop, scene
    patches with depth, backbone in ``est.cfg.dtype``, PCA, MNN in ``est.cfg.matching_dtype``),
    so precision variants can be compared where poses cannot (all fallbacks).
    """
    bb, g, P = est.backbone, est.backbone.grid, est.backbone.patch_size
    db = est.databases[inst.obj_id]
    cam = cropping.crop_camera(K, inst.mask, depth, est.objects[inst.obj_id].diameter, est.object_px, bb.input_size)
    crop = torch.from_numpy(cropping.warp(rgb, cam)[None]).permute(0, 3, 1, 2).float() / 255.0
    feat = bb.extract(crop, dtype=est.dtype)[0]
    fg = foreground_patches(cropping.warp(np.asarray(inst.mask, bool), cam, nearest=True), g, P)
    has_depth, _ = cropping.scene_patch_points(cam, est.uv_crop, inst.mask, depth, K)
    idx = torch.from_numpy(np.nonzero(fg & has_depth)[0])
    desc = db.pca.project(feat.reshape(g * g, -1)[idx].float())
    m = match_layout(desc, est.templates(inst.obj_id)[0], dtype=est.matching_dtype)
    return m, template_scores(m, len(idx), est.cfg.gamma)


def match_agreement(ref, other, k: int) -> dict:
    """How much of fp32's matching (``ref = (MatchResult, scores)``) another precision keeps."""
    (ma, sa), (mb, sb) = ref, other
    ta, tb = set(torch.topk(sa, k).indices.tolist()), set(torch.topk(sb, k).indices.tolist())
    return {"nearest_identical": float((ma.scene_to_template == mb.scene_to_template).float().mean()),
            "mutual_identical": float((ma.mutual == mb.mutual).float().mean()),
            "mutual_matches_fp32": int(ma.count.sum()), "mutual_matches": int(mb.count.sum()),
            "top_k_overlap": len(ta & tb) / k, "same_best_template": int(sa.argmax()) == int(sb.argmax())}


def precision_study(ds, runs: dict, ar: bool) -> dict:
    """Each precision variant against fp32: per-instance deltas, summary, and (when ``ar``) AR."""
    out = {}
    for name, res in runs.items():
        d = pose_differences(ds, runs["fp32"], res)
        out[name] = {"instances": d, "same_template": sum(x["same_template"] for x in d), "n": len(d),
                     "max_rotation_deg": max(x["rotation_deg"] for x in d),
                     "max_translation_mm": max(x["translation_mm"] for x in d),
                     "max_mssd_mm": max(x["mssd_mm"] for x in d),
                     "ar": image_ar(ds, res) if ar else None}
    return out


def bench_image(ds, device, timer, machine, quick: bool, cache: Path, vit_db_dir: Path | None, log) -> dict:
    """Per-stage times of the estimator on LM-O image 3 (GT masks), per backbone and precision.

    Classical: the real databases of all objects (cached onboarding); its backbone is numpy, so
    "bf16 backbone" is fp32 there and only matching precision is compared. ViT-B (random weights):
    the real ViT-B database of the onboarded object for the precision study and its instance's
    timing, and :func:`timing_only_vit_databases` for the whole image.
    """
    priors = image_priors(ds, 1 if quick else None)
    obj_ids = sorted({p.obj_id for p in priors})
    rgb, depth, K = ds.rgb(SCENE, IMAGE), ds.depth(SCENE, IMAGE), ds.camera(SCENE, IMAGE).K
    inst = [InstanceInput(p.obj_id, p.mask, float(p.score)) for p in priors]
    onb = replace(OnboardingConfig(), **QUICK_VIEWS) if quick else OnboardingConfig()
    reps = 1 if quick else 3
    out = {"instances": len(inst), "obj_ids": obj_ids}
    log(f"  templates of {len(obj_ids)} objects, classical (cache {cache})")
    dirs = onboard_for_image(ds, obj_ids, CLASSICAL_CONFIG, onb, device, "float32", cache, log)
    runs = {}
    for name in ("fp32", "bf16 matching"):
        bdt, mdt = PRECISIONS[name]
        cfg = InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt)
        est = pipeline.make_estimator(ds, dirs, cfg, obj_ids)
        out["templates_per_object"] = est.databases[obj_ids[0]].num_templates
        key = f"classical/{'float32' if name == 'fp32' else 'bf16 matching'}"
        out[key], runs[name] = time_image(est, rgb, depth, K, inst, priors, machine, reps, key, "weight-free",
                                          log)
    out["classical/precision"] = precision_study(ds, runs, ar=True)
    if quick:
        return out
    vit = load_backbone(VITB, device)
    dbs = {o: TemplateDatabase.load(d) for o, d in dirs.items()}
    objects = object_models(ds, obj_ids, InferenceConfig().wae_model_points, InferenceConfig().seed)
    tdbs = timing_only_vit_databases(dbs, vit.feature_dim)
    label = "dinov2_vitb14"
    for name in ("fp32", "bf16 backbone", "bf16 both"):
        bdt, mdt = PRECISIONS[name]
        est = Geo6DPoseEstimator(tdbs, objects, vit, InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt),
                                 float(onb.object_px))
        out[f"{label}/{name}"], _ = time_image(est, rgb, depth, K, inst, priors, machine, reps,
                                               f"{label}/{name}", TIMING_ONLY + "; matching on the classical "
                                               "templates with a random 768->256 projection", log)
    if vit_db_dir is not None:
        db = TemplateDatabase.load(vit_db_dir)
        one = [i for i in inst if i.obj_id == db.obj_id]
        one_p = [p for p in priors if p.obj_id == db.obj_id]
        obj = {db.obj_id: objects[db.obj_id]}
        res, matches = {}, {}
        for name in PRECISIONS:
            bdt, mdt = PRECISIONS[name]
            est = Geo6DPoseEstimator({db.obj_id: db}, obj, vit,
                                     InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt),
                                     float(onb.object_px))
            out[f"{label}/{name}/obj{db.obj_id}_real_db"], res[name] = time_image(
                est, rgb, depth, K, one, one_p, machine, reps, f"{label}/{name} obj {db.obj_id}, its real "
                f"ViT-B database", TIMING_ONLY, log)
            matches[name] = instance_matches(est, rgb, depth, K, one[0])
        study = precision_study(ds, res, ar=False)
        for name in PRECISIONS:  # random weights: every pose is a fallback, so compare the matching
            study[name]["matching_vs_fp32"] = match_agreement(matches["fp32"], matches[name], TOP_K)
            study[name]["fallbacks"] = sum(p.fallback is not None for p in res[name].poses)
        out[f"{label}/precision"] = study
    return out


