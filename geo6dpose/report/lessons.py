"""Small measurements behind the lesson pages on Tables 1 and 2 (notebooks 05 and 06).

Pure functions over typed records: rotation errors of the chosen template, the pose errors a page
recomputes to check the evaluator, controlled degradations of instance masks, and the counts of
false positives and misses of a set of detection priors. Units: mm, px, degrees.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from geo6dpose.bop import metrics as M
from geo6dpose.bop.detections import Detection
from geo6dpose.bop.protocols import mask_iou
from geo6dpose.config import config_hash, to_dict
from geo6dpose.geometry import invert_transform, rotation_angle_deg
from geo6dpose.io import file_digest, read_json, write_json
from geo6dpose.pipeline import DatasetRun, run_dataset
from geo6dpose.provenance import code_fingerprint


# ---- rotations -------------------------------------------------------------------------------

def symmetric_rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """``min_S angle(R_est, R_gt S_R)`` (deg) over the symmetry set ``syms (S x 4 x 4)``, model frame.

    ``R_est``: (3x3) or (N x 3 x 3); returns () or (N,)."""
    R_eq = R_gt[None] @ np.asarray(syms)[:, :3, :3]  # (S x 3 x 3) equivalent GT rotations
    R = np.asarray(R_est)
    err = rotation_angle_deg(R[..., None, :, :], R_eq)  # (..., S)
    return err.min(-1)


@dataclass(frozen=True)
class TemplateErrors:
    """How far the template stage left one instance from the GT rotation (deg, symmetry-aware).

    Attributes:
        chosen_deg: the template the pose came from, seen through the instance's crop camera.
        best_deg: the nearest of all the object's templates (the sampling floor: no matching
            can do better than this).  pose_deg: the final pose (after RANSAC and WAE).
    """

    chosen_deg: float
    best_deg: float
    pose_deg: float


def template_errors(R_cam_from_crop: np.ndarray, T_templates: np.ndarray, chosen: int, R_pose: np.ndarray,
                    R_gt: np.ndarray, syms: np.ndarray) -> TemplateErrors:
    """Rotation errors of one instance.

    Args:
        R_cam_from_crop: (3x3) the instance's virtual crop camera to the real camera.
        T_templates: (V x 4 x 4) ``T_cam_from_obj`` of the object's templates (template camera).
        chosen: index of the template the pose came from (-1: none; then ``chosen_deg`` is NaN).
        R_pose, R_gt: (3x3) estimated and GT rotations (camera from object).
        syms: (S x 4 x 4) the object's symmetry transforms (identity included).
    """
    R_all = R_cam_from_crop[None] @ np.asarray(T_templates)[:, :3, :3]  # (V x 3 x 3) in the real camera
    errs = symmetric_rotation_error_deg(R_all, R_gt, syms)
    return TemplateErrors(float(errs[chosen]) if chosen >= 0 else float("nan"), float(errs.min()),
                          float(symmetric_rotation_error_deg(R_pose, R_gt, syms)))


def camera_motion(T_a: dict[int, np.ndarray], T_b: dict[int, np.ndarray]) -> tuple[float, float]:
    """(deg, mm): how far the camera moved between two frames of a static scene.

    ``T_a``, ``T_b``: ``{obj_id: T_cam_from_obj (4x4)}`` of the objects annotated in each frame. For a
    static object ``T_cam_a_from_cam_b = T_a T_b^-1``; its rotation angle and the distance between the
    camera centres are returned as the medians over the objects both frames hold (NaN when none)."""
    common = sorted(set(T_a) & set(T_b))
    if not common:
        return float("nan"), float("nan")
    rel = np.stack([T_a[o] @ invert_transform(T_b[o]) for o in common])  # (C x 4 x 4) T_cam_a_from_cam_b
    angles = rotation_angle_deg(rel[:, :3, :3], np.eye(3)[None])
    # camera b's centre seen from camera a is the translation of T_cam_a_from_cam_b
    return float(np.median(angles)), float(np.median(np.linalg.norm(rel[:, :3, 3], axis=1)))


# ---- pose errors recomputed on a page (the check against the evaluator) ----------------------

def mssd_mspd_errors(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray,
                     points: np.ndarray, syms: np.ndarray, width: int) -> tuple[float, float]:
    """(MSSD mm, MSPD px at BOP's 640 px reference width) of one estimate; ``points (P x 3)`` the
    evaluation model's vertices (mm), ``syms (S x 4 x 4)``."""
    mssd = float(M.mssd(R, t, R_gt, t_gt, M.hull_points(points), syms))
    mspd = float(M.mspd(R, t, R_gt, t_gt, K, points, syms)) * M.MSPD_REFERENCE_WIDTH / width
    return mssd, mspd


def recall_of_errors(errors: np.ndarray, thresholds: np.ndarray, n_targets: int) -> float:
    """Mean over ``thresholds`` of the fraction of ``n_targets`` whose error (``errors (N,)``, one
    per matched target, same unit as the thresholds) is strictly below the threshold."""
    errors = np.asarray(errors, float)
    if n_targets == 0:
        return 0.0
    return float(np.mean([(errors < th).sum() / n_targets for th in np.asarray(thresholds, float)]))


# ---- controlled mask degradations ------------------------------------------------------------

def _disc(k: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))


def erode(mask: np.ndarray, k: int) -> np.ndarray:
    """``mask (HxW bool)`` eroded by a disc of radius ``k`` px."""
    return cv2.erode(mask.astype(np.uint8), _disc(k)).astype(bool) if k > 0 else mask.copy()


def dilate(mask: np.ndarray, k: int) -> np.ndarray:
    """``mask (HxW bool)`` dilated by a disc of radius ``k`` px."""
    return cv2.dilate(mask.astype(np.uint8), _disc(k)).astype(bool) if k > 0 else mask.copy()


def cut(mask: np.ndarray, fraction: float) -> np.ndarray:
    """``mask`` with the ``fraction`` of its pixels furthest to the right removed (a vertical cut)."""
    ys, xs = np.nonzero(mask)
    out = mask.copy()
    if len(xs) and fraction > 0:
        limit = np.quantile(xs, 1.0 - fraction)
        out[ys[xs > limit], xs[xs > limit]] = False
    return out


def add_blob(mask: np.ndarray, area_fraction: float) -> np.ndarray:
    """``mask`` plus a disc of ``area_fraction`` of its area, centred on the right edge of its box
    (half inside, half outside: the background a detector bleeds into)."""
    ys, xs = np.nonzero(mask)
    out = mask.copy()
    if not len(xs):
        return out
    r = np.sqrt(area_fraction * len(xs) / np.pi)
    H, W = mask.shape
    yy, xx = np.mgrid[:H, :W]
    out |= (yy - ys.mean()) ** 2 + (xx - xs.max()) ** 2 <= r * r
    return out


def neighbour(masks: dict[int, np.ndarray], obj_id: int) -> np.ndarray:
    """The mask of the instance whose mask centroid is nearest to ``obj_id``'s (another object's)."""
    c = {o: np.argwhere(m).mean(0) for o, m in masks.items() if m.any()}
    others = [o for o in c if o != obj_id]
    near = min(others, key=lambda o: float(np.linalg.norm(c[o] - c[obj_id])))
    return masks[near].copy()


#: name -> (kind, parameter) of the degradations notebook 06 applies to every instance (``drop``:
#: to the most visible instance only).
DEGRADATIONS = {
    "GT mask": ("none", 0), "erode 3 px": ("erode", 3), "erode 8 px": ("erode", 8), "erode 15 px": ("erode", 15),
    "dilate 3 px": ("dilate", 3), "dilate 8 px": ("dilate", 8), "dilate 15 px": ("dilate", 15),
    "cut 25 %": ("cut", 0.25), "cut 50 %": ("cut", 0.5), "distractor blob 50 %": ("blob", 0.5),
    "neighbour's mask": ("neighbour", 0), "drop one instance": ("drop", 0),
}


def degrade(masks: dict[int, np.ndarray], kind: str, param: float, drop: int | None = None
            ) -> dict[int, np.ndarray | None]:
    """``{obj_id: mask or None (no prior)}``: every mask of ``masks`` degraded by ``kind``
    (``none | erode | dilate | cut | blob | neighbour | drop``; ``drop`` removes object ``drop``)."""
    ops = {"none": lambda m, o: m.copy(), "erode": lambda m, o: erode(m, int(param)),
           "dilate": lambda m, o: dilate(m, int(param)), "cut": lambda m, o: cut(m, float(param)),
           "blob": lambda m, o: add_blob(m, float(param)), "neighbour": lambda m, o: neighbour(masks, o),
           "drop": lambda m, o: None if o == drop else m.copy()}
    if kind not in ops:
        raise ValueError(f"unknown degradation {kind!r}; one of {sorted(ops)}")
    return {o: ops[kind](m, o) for o, m in masks.items()}


def iou_or_zero(mask: np.ndarray | None, gt: np.ndarray) -> float:
    """Mask IoU with the GT mask; 0 for a missing prior."""
    return 0.0 if mask is None else mask_iou(mask, gt)


# ---- false positives and misses of detection priors ------------------------------------------

@dataclass(frozen=True)
class PriorCounts:
    """What a protocol hands the estimator on a dataset.

    Attributes:
        priors: instance masks handed over.  true_pos: priors matched (IoU >= the threshold, same
            object, each GT instance at most once, best IoU first) to a target instance.
        false_pos: priors matched to no target instance (a spurious detection, a wrong object, a
            non-target instance or a duplicate).  missed: target instances no prior matched.
        targets: target instances (the sum of the targets' ``inst_count``).
    """

    priors: int
    true_pos: int
    false_pos: int
    missed: int
    targets: int


def count_priors(priors: dict, gt_masks: dict, targets, min_iou: float = 0.5) -> PriorCounts:
    """Counts of one protocol's priors against the targets' GT visible masks.

    Args:
        priors: ``{(scene_id, im_id): [prior with obj_id, mask]}`` (:func:`geo6dpose.bop.protocols.build_priors`).
        gt_masks: ``{(scene_id, im_id): {obj_id: [visible mask (HxW bool) of each target instance]}}``.
        targets: the BOP'19 targets (``scene_id, im_id, obj_id, inst_count``).
    """
    n_targets = sum(t.inst_count for t in targets)
    tp = n_priors = 0
    for key, ps in priors.items():
        n_priors += len(ps)
        per_obj = gt_masks.get(key, {})
        pairs = []
        for i, p in enumerate(ps):
            for j, g in enumerate(per_obj.get(p.obj_id, [])):
                iou = mask_iou(np.asarray(p.mask, bool), g)
                if iou >= min_iou:
                    pairs.append((iou, i, p.obj_id, j))
        used_p, used_g = set(), set()
        for iou, i, o, j in sorted(pairs, reverse=True):
            if i not in used_p and (o, j) not in used_g:
                used_p.add(i)
                used_g.add((o, j))
        tp += len(used_p)
    return PriorCounts(n_priors, tp, n_priors - tp, n_targets - tp, n_targets)


def read_per_object(path: str | Path) -> dict[int, dict[str, float]]:
    """``{obj_id: {targets, ar_vsd, ar_mssd, ar_mspd, ar}}`` from the evaluator's ``per_object_recalls.csv``."""
    with open(path, newline="") as f:
        return {int(r["obj_id"]): {k: float(v) for k, v in r.items() if k != "obj_id"} for r in csv.DictReader(f)}


# ---- runs and per-instance records of a page ---------------------------------------------------

def cached_gt_mask_run(src, onboarding, inference, out_root: str | Path, *, view=None, backbone=None,
                       log=None) -> Path:
    """A GT-mask run of the pipeline on data source ``src`` (its targets file), once: the folder
    holding the result CSV, its side file and the evaluator's score files. Keyed by the configs,
    the targets, the code and the backbone's name; a folder with ``done.json`` is reused as is.
    ``view`` / ``backbone``: what onboarding and estimation see (the oracle's dataset view)."""
    key = config_hash({"onb": to_dict(onboarding), "inf": to_dict(inference), "code": code_fingerprint(),
                       "targets": file_digest(src.targets_path) if src.targets_path else None,
                       "data": src.label, "backbone": getattr(backbone, "name", onboarding.backbone.name)})
    out = Path(out_root) / f"{onboarding.backbone.name}-{key}"
    if not (out / "done.json").is_file():
        ds = src.dataset()
        res = run_dataset(ds, DatasetRun("gt", onboarding, inference, targets_path=src.targets_path), out,
                          view=view, backbone=backbone, log=log or (lambda *a: None))
        write_json(out / "done.json", {"stage_s": res.stage_s, "wall_s": res.wall_s})
    return out


def run_files(out: str | Path) -> tuple[Path, dict, dict]:
    """(result CSV, side file, scores) of a run folder (a grid run or :func:`cached_gt_mask_run`'s)."""
    out = Path(out)
    (csv,) = sorted(out.glob("*-test.csv"))
    return csv, read_json(str(csv) + ".info.json"), read_json(out / "scores_bop19.json")


def instance_records(ds, estimator, priors: dict, info: dict, estimates) -> list[dict]:
    """One row per estimated instance of a GT-mask run (one instance per object and image, as LM-O):
    image, object, visib_fract, fallback reason, template index, N_s, inliers, the rotation errors of
    :func:`template_errors` (deg) and the pose's MSSD (mm) / MSPD (px at 640 px).

    ``priors``: the run's GT-mask priors (:func:`geo6dpose.pipeline.build_priors`); ``info``: its side
    file; ``estimates``: its result CSV rows (:class:`geo6dpose.bop.results.PoseEstimate`)."""
    pose = {(e.scene_id, e.im_id, e.obj_id): e for e in estimates}
    rows = []
    for im in info["images"]:
        key = (im["scene_id"], im["im_id"])
        depth, cam = ds.depth(*key), ds.camera(*key)
        gts = {g.obj_id: g for g in ds.gt(*key)}
        masks = {p.obj_id: p.mask for p in priors[key]}
        for inst in im["instances"]:
            o = inst["obj_id"]
            g, e, info_o = gts[o], pose[key + (o,)], ds.models_info[o]
            syms = M.symmetry_transforms(info_o)
            crop = estimator.crop(o, masks[o], depth, cam.K)
            R_cam_from_crop = crop.R_crop_from_cam.T if crop is not None else np.eye(3)
            te = template_errors(R_cam_from_crop, estimator.databases[o].T_cam_from_obj, inst["template"],
                                 e.R, g.T_cam_from_obj[:3, :3], syms)
            mssd, mspd = mssd_mspd_errors(e.R, e.t, g.T_cam_from_obj[:3, :3], g.T_cam_from_obj[:3, 3], cam.K,
                                          ds.model_eval_points(o), syms, cam.width)
            rows.append({"im_id": key[1], "obj_id": o, "visib_fract": g.visib_fract,
                         "fallback": inst["fallback"], "template": inst["template"],
                         "N_s": inst["n_scene_points"], "inliers": inst["n_inliers"],
                         "chosen template err (deg)": te.chosen_deg, "best template err (deg)": te.best_deg,
                         "pose rot err (deg)": te.pose_deg, "MSSD (mm)": mssd, "MSPD (px)": mspd,
                         "diameter (mm)": info_o.diameter})
    return rows


def harder_detections(detections, shape: tuple[int, int], obj_ids, *, fp_per_image: int = 3,
                      fp_score: tuple[float, float] = (0.3, 0.9), score_jitter: float = 0.25, seed: int = 0):
    """A harder simulated CNOS: ``detections`` (:class:`geo6dpose.bop.detections.Detection`) with each
    score moved by ``N(0, score_jitter)`` (clipped to [0.05, 1]) and ``fp_per_image`` extra false
    positives per image -- an ellipse blob (10-50 px half-axes) at a random place, a random object of
    ``obj_ids``, score ``U(fp_score)``. ``shape``: (H, W) of the images. Seeded; returns a new list."""
    rng = np.random.default_rng(seed)
    H, W = shape
    out = [replace(d, score=float(np.clip(d.score + rng.normal(0, score_jitter), 0.05, 1.0))) for d in detections]
    for scene_id, im_id in sorted({(d.scene_id, d.im_id) for d in detections}):
        for _ in range(fp_per_image):
            blob = np.zeros((H, W), np.uint8)
            axes = tuple(int(a) for a in rng.uniform(10, 50, 2))
            cv2.ellipse(blob, (int(rng.integers(W)), int(rng.integers(H))), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            m = blob > 0
            ys, xs = np.nonzero(m)
            box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)
            out.append(Detection(scene_id, im_id, int(rng.choice(list(obj_ids))), float(rng.uniform(*fp_score)), box, m, 0.0))
    return out


def by_image(priors, images) -> dict:
    """``{(scene_id, im_id): [prior]}`` of a flat list of priors, every image of ``images`` present."""
    out = {k: [] for k in images}
    for p in priors:
        out.setdefault((p.scene_id, p.im_id), []).append(p)
    return out
