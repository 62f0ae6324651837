"""Do scene crops and templates show the object alike? A weight-free measurement (paper Sec. 3.3-3.4).

For every GT instance of a dataset's BOP'19 targets, the object is rendered twice, silhouettes and
model-point projections only (no appearance, no backbone):

* **crop**: at its GT pose, seen by the virtual crop camera the estimator builds for that instance
  (:func:`geo6dpose.inference.crop.crop_camera` from the GT visible mask and the depth image);
* **template**: at the same rotation relative to that crop camera, rendered as a template would
  be (:mod:`geo6dpose.onboarding.templates`: ``K_R``, the configured distance rule, S x S).

If the two agree, a template's patches describe the same surface as the crop's patches -- the
premise of matching DINO descriptors between them. Per instance:

* ``iou``: silhouette IoU after shifting the template's silhouette so the centroids coincide
  (shape, not position);
* ``scale_ratio``: median ratio crop/template of the pairwise 2D distances between model points
  visible in both renders (1 = same size; a spread around 1 = a different perspective);
* ``centre_offset_px``: distance between the two silhouettes' centroids.

Images without depth (the 199 LM-O images of ``../shared/data`` other than image 3) get a depth
rendered from their GT poses (all annotated objects, no noise), and the output counts them.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from geo6dpose.bop import metrics as M
from geo6dpose.bop.protocols import bop19_valid_gt
from geo6dpose.config import OnboardingConfig
from geo6dpose.geometry import make_transform
from geo6dpose.inference.crop import crop_camera
from geo6dpose.io import write_json
from geo6dpose.onboarding.onboard import resolve_template_distance
from geo6dpose.onboarding.templates import (model_centre, surface_to_centre_mm, template_camera, template_focal,
                                             template_poses)

SUMMARY_KEYS = ("iou", "scale_ratio", "centre_offset_px")
MAX_POINTS = 400  # model points per instance for the scale ratio (seeded subsample)


@dataclass(frozen=True)
class InstanceConsistency:
    scene_id: int
    im_id: int
    obj_id: int
    iou: float
    scale_ratio: float
    centre_offset_px: float
    depth_source: str  # "real" | "rendered from GT"


def _centroid(mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def _shifted(mask: np.ndarray, du: int, dv: int) -> np.ndarray:
    out = np.zeros_like(mask)
    H, W = mask.shape
    src = mask[max(0, -dv):H - max(0, dv), max(0, -du):W - max(0, du)]
    out[max(0, dv):max(0, dv) + src.shape[0], max(0, du):max(0, du) + src.shape[1]] = src
    return out


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(IoU after moving ``b``'s centroid onto ``a``'s, centroid distance px) of two (SxS) masks."""
    if not a.any() or not b.any():
        return 0.0, float("inf")
    d = _centroid(a) - _centroid(b)
    bs = _shifted(b, int(round(d[0])), int(round(d[1])))
    return float((a & bs).sum() / max((a | bs).sum(), 1)), float(np.linalg.norm(d))


def _visible_projections(points_cam: np.ndarray, K: np.ndarray, depth: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``(uv (Nx2), visible (N,))`` of camera-frame points against a rendered depth (z-test, mm)."""
    z = points_cam[:, 2]
    uv = (points_cam @ K.T)[:, :2] / np.maximum(z[:, None], 1e-9)
    H, W = depth.shape
    ui, vi = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)  # BOP sampling: pixel u covers [u, u+1)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & (z > 0)
    vis = np.zeros(len(z), bool)
    d = depth[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]
    vis[inside] = (d[inside] > 0) & (np.abs(d[inside] - z[inside]) < tol)
    return uv, vis


def scale_ratio(uv_a: np.ndarray, uv_b: np.ndarray) -> float:
    """Median ratio of pairwise distances ``|uv_a_i - uv_a_j| / |uv_b_i - uv_b_j|`` (same points)."""
    if len(uv_a) < 3:
        return float("nan")
    i, j = np.triu_indices(len(uv_a), 1)
    da, db = np.linalg.norm(uv_a[i] - uv_a[j], axis=1), np.linalg.norm(uv_b[i] - uv_b[j], axis=1)
    keep = db > 2.0  # pairs closer than 2 px carry rounding, not scale
    return float(np.median(da[keep] / db[keep])) if keep.any() else float("nan")


def object_geometry(dataset, obj_id: int, cfg: OnboardingConfig, camera, renderer, size: int = 420) -> dict:
    """What the templates of ``obj_id`` would use: ``K_R``, the distance, the surface-to-centre
    offset (from the depth of the templates' view directions; in-plane rotation changes nothing)."""
    mesh, d = dataset.model(obj_id), dataset.models_info[obj_id].diameter
    K_R = template_camera(camera, size, template_focal(camera, d, cfg.template_distance, cfg.object_px,
                                                       cfg.scene_distance_mm))
    poses = template_poses(mesh, d, K_R, cfg.alpha_deg, 360.0, cfg.object_px)  # one in-plane angle per view
    centre = model_centre(mesh)
    gaps = []
    for T in poses:
        r = renderer.render([mesh], T[None], K_R.K, width=size, height=size, depth_only=True)
        gaps.append(surface_to_centre_mm(r.xyz, r.mask(0), T, centre))
    return {"K_R": K_R.K, "z_R": float(K_R.f_mean * d / cfg.object_px), "centre": centre,
            "surface_to_centre_mm": float(np.median(gaps)), "mesh": mesh, "diameter": float(d)}


def measure_instance(geo: dict, T_cam_from_obj: np.ndarray, mask: np.ndarray, depth: np.ndarray, K: np.ndarray,
                     object_px: float, renderer, points: np.ndarray, size: int = 420) -> tuple[float, float, float] | None:
    """(iou, scale_ratio, centre_offset_px) of one instance, None when the crop is undefined."""
    cam = crop_camera(K, mask, depth, geo["diameter"], object_px, size, geo["surface_to_centre_mm"])
    if cam is None:
        return None
    R_crop = cam.R_crop_from_cam
    T_crop = make_transform(R_crop @ T_cam_from_obj[:3, :3], R_crop @ T_cam_from_obj[:3, 3])
    R_t = T_crop[:3, :3]
    T_tpl = make_transform(R_t, np.array([0.0, 0.0, geo["z_R"]]) - R_t @ geo["centre"])
    mesh = geo["mesh"]
    a = renderer.render([mesh], T_crop[None], cam.K_crop, width=size, height=size, depth_only=True)
    b = renderer.render([mesh], T_tpl[None], geo["K_R"], width=size, height=size, depth_only=True)
    iou, off = silhouette_iou(a.mask(0), b.mask(0))
    tol = 0.01 * geo["diameter"]
    uv_a, vis_a = _visible_projections(points @ T_crop[:3, :3].T + T_crop[:3, 3], cam.K_crop, a.depth, tol)
    uv_b, vis_b = _visible_projections(points @ T_tpl[:3, :3].T + T_tpl[:3, 3], geo["K_R"], b.depth, tol)
    both = vis_a & vis_b
    return iou, scale_ratio(uv_a[both], uv_b[both]), off


def _summary(values: list[float]) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if not len(v):
        return {"median": None, "p10": None, "p90": None, "n": 0}
    return {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90)),
            "n": int(len(v))}


def _gt_depth(dataset, scene_id: int, im_id: int, gts, cam, renderer) -> tuple[np.ndarray, str]:
    depth = dataset.depth(scene_id, im_id)
    if depth is not None:
        return depth, "real"
    meshes = [dataset.model(g.obj_id) for g in gts]
    r = renderer.render(meshes, np.stack([g.T_cam_from_obj for g in gts]), cam.K, width=cam.width, height=cam.height,
                        depth_only=True)
    return r.depth, "rendered from GT"


def measure_consistency(dataset, cfg: OnboardingConfig = OnboardingConfig(), max_instances: int | None = None,
                        size: int = 420, seed: int = 0, progress: bool = True) -> tuple[list[InstanceConsistency], dict]:
    """Per-instance consistency over the dataset's BOP'19 targets, and the resolved geometry."""
    from geo6dpose.render import Renderer

    cfg = resolve_template_distance(cfg, dataset)
    targets = dataset.targets()
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    rng = np.random.default_rng(seed)
    first = next(iter(by_image))
    camera0 = dataset.camera(*first)
    out: list[InstanceConsistency] = []
    geos: dict[int, dict] = {}
    pts: dict[int, np.ndarray] = {}
    bar = tqdm(total=max_instances or sum(sum(w.values()) for w in by_image.values()), desc="consistency",
               unit="inst", disable=not progress)
    with Renderer(size, size) as tr, Renderer(camera0.width, camera0.height) as ir:
        for (scene_id, im_id), wanted in sorted(by_image.items()):
            if max_instances is not None and len(out) >= max_instances:
                break
            gts = dataset.gt(scene_id, im_id)
            cam = dataset.camera(scene_id, im_id)
            depth, source = _gt_depth(dataset, scene_id, im_id, gts, cam, ir)
            dist_test = M.depth_to_distance(depth, cam.K)
            valid = bop19_valid_gt([g.visib_fract for g in gts], [g.obj_id for g in gts], wanted)
            for g, ok in zip(gts, valid):
                if not ok or (max_instances is not None and len(out) >= max_instances):
                    continue
                oid = g.obj_id
                if oid not in geos:
                    geos[oid] = object_geometry(dataset, oid, cfg, camera0, tr, size)
                    v = dataset.model_eval_points(oid)
                    pts[oid] = v[rng.choice(len(v), min(MAX_POINTS, len(v)), replace=False)]
                dist_gt = M.render_distance(ir, geos[oid]["mesh"], g.T_cam_from_obj, cam.K, cam.width, cam.height)
                mask = M.visib_mask_gt(dist_test, dist_gt, float(dataset.spec.vsd_delta))
                r = measure_instance(geos[oid], g.T_cam_from_obj, mask, depth, cam.K, cfg.object_px, tr, pts[oid], size)
                bar.update(1)
                if r is not None:
                    out.append(InstanceConsistency(scene_id, im_id, oid, *r, source))
    bar.close()
    settings = {"template_distance": cfg.template_distance, "scene_distance_mm": cfg.scene_distance_mm,
                "object_px": cfg.object_px, "image_size": size,
                "objects": {str(o): {"z_R_mm": g["z_R"], "f_R_px": float(g["K_R"][0, 0]),
                                     "surface_to_centre_mm": g["surface_to_centre_mm"], "diameter_mm": g["diameter"]}
                            for o, g in sorted(geos.items())}}
    return out, settings


def summarise(rows: list[InstanceConsistency], settings: dict) -> dict:
    """The JSON of ``geo6dpose consistency``: each measure's median/p10/p90, counts, settings."""
    out = {k: _summary([getattr(r, k) for r in rows]) for k in SUMMARY_KEYS}
    out["n_instances"] = len(rows)
    out["depth_sources"] = {s: sum(r.depth_source == s for r in rows) for s in sorted({r.depth_source for r in rows})}
    out["settings"] = settings
    out["instances"] = [asdict(r) for r in rows]
    return out


def run_consistency(dataset, rules: list[str], out: Path, *, max_instances: int | None = None,
                    progress: bool = True, log=print) -> dict:
    """``geo6dpose consistency``: the summary per template-distance rule (``scene``, ``paper``) -> ``out`` (JSON).

    One rule: its summary; several: ``{"default": "scene", rule: summary, ...}``.
    """
    result = {}
    for rule in rules:
        rows, settings = measure_consistency(dataset, replace(OnboardingConfig(), template_distance=rule),
                                             max_instances, progress=progress)
        result[rule] = s = summarise(rows, settings)
        log(f"{rule:5s}: {s['n_instances']} instances  IoU median {s['iou']['median']:.3f} "
            f"(p10 {s['iou']['p10']:.3f})  scale median {s['scale_ratio']['median']:.3f} "
            f"(p10 {s['scale_ratio']['p10']:.3f}, p90 {s['scale_ratio']['p90']:.3f})  "
            f"centre offset median {s['centre_offset_px']['median']:.1f} px")
    summary = result[rules[0]] if len(rules) == 1 else {"default": "scene", **result}
    write_json(Path(out), summary)
    log(f"wrote {out}")
    return summary
