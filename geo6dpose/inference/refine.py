"""Optional ICP refinement of the selected pose (after WAE selection; off by default).

The paper stops at the coarse pose and names ICP as the next step; this is that step.
Point-to-plane ICP (open3d) with a robust Tukey kernel, a bounded number of iterations and a
trust region. All lengths mm, camera frame as everywhere (OpenCV/BOP).

Direction of the registration: the *scene* points (depth inside the visible mask, camera
frame) are registered onto the *model's visible surface* (a seeded, area-uniform surface sample
with its exact face normals, in the model frame), i.e. ICP estimates ``T_obj_from_cam`` starting
from ``inv(T_cam_from_obj_coarse)``. Two reasons for this side rather than model -> scene:

* under occlusion (LM-O) every masked scene point has a model counterpart but many model points
  have none: scene -> model needs no visibility model of the clutter, model -> scene would pull
  the occluded part of the model towards the mask border;
* the plane normals come from the CAD model (exact) instead of from noisy depth, so no scene
  normals are estimated at all.

Model visible surface: the surface samples whose normals face the camera under the coarse pose
(``n_cam . p_cam < 0``). No hidden-point removal: self-occluded front-facing patches stay in the
target, which only adds target points that no scene point selects.

Trust region (the refinement is rejected and the coarse pose kept, with the reason):

* the refined pose moves some model point by more than ``max_move_fraction * d``
  (max over the model points of ``||T_ref x - T_coarse x||``);
* the WAE of the refined pose, on the selected hypothesis' correspondences, exceeds the coarse
  WAE by more than ``wae_tolerance`` (a fraction of it; the caller passes the WAE as a function of
  the pose). Why a tolerance: the WAE is a selection score, not an alignment error -- its
  numerator follows the hypothesis' correspondences (wrong ones included) and its denominator
  counts occluded and back-side model points, so a pose that fits the depth better often has a
  slightly higher WAE. Measured with the weight-free backbone on the tiny subset's synthetic
  scenes (GT masks), tolerance 0 rejected 9 of 24 refinements, all of which had brought the pose
  closer to GT; 0.1 rejected 6. The gate never fired on a refinement that made a pose worse
  there, so it is a guard against gross failures, not a fine filter.

The trust region bounds the damage; it cannot see a pose that slides along a weakly
constrained direction of the visible surface (the half-hidden LM-O eggbox turns ~11 degrees off
GT at an equal fit, tests/test_refine.py).

Degenerate input (too few scene points, too few front-facing model points, no normals, no
correspondence within reach) skips the refinement with the reason; nothing raises.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geo6dpose.errors import ConfigError
from geo6dpose.geometry import invert_transform, transform_points

REFINERS = ("none", "icp")
_CONVERGED = 1e-6  # open3d's default relative fitness / rmse change that ends the iterations


@dataclass(frozen=True)
class IcpParams:
    """ICP and trust-region settings; lengths as fractions of the object diameter d.

    Attributes:
        iterations: ICP iteration cap.
        kernel_fraction: Tukey's k (point-to-plane residual where weights reach 0) over d.
        max_corr_fraction: correspondence search radius over d.
        max_move_fraction: trust region: largest allowed model-point displacement over d.
        wae_tolerance: trust region: largest allowed relative WAE increase.
        min_points: fewest scene points (and front-facing model points) to attempt ICP.

    The defaults are :class:`~geo6dpose.config.InferenceConfig`'s.
    """

    iterations: int = 30
    kernel_fraction: float = 0.05
    max_corr_fraction: float = 0.1
    max_move_fraction: float = 0.25
    wae_tolerance: float = 0.1
    min_points: int = 50

    @classmethod
    def from_config(cls, cfg) -> "IcpParams":
        """From an :class:`~geo6dpose.config.InferenceConfig` (its ``refine_*`` fields)."""
        return cls(cfg.refine_iterations, cfg.refine_kernel_fraction, cfg.refine_max_corr_fraction,
                   cfg.refine_max_move_fraction, cfg.refine_wae_tolerance, cfg.refine_min_points)


@dataclass(frozen=True)
class RefineResult:
    """Outcome of one refinement.

    Attributes:
        T_cam_from_obj: (4x4) mm, the pose to use: refined when ``applied``, else the coarse one.
        status: "applied" | "rejected" (trust region) | "skipped" (degenerate input).
        reason: why not applied (None when applied).
        fitness: fraction of scene points with a model correspondence within reach (final ICP state).
        rmse: RMS point distance of those correspondences (mm).
        iterations: ICP iterations run.
        move_mm: largest model-point displacement refined vs coarse (mm; 0 when ICP did not run).
        wae_coarse, wae: WAE of the coarse pose and of the returned pose (mm; inf when undefined,
            NaN for an applied refinement when no WAE function was given).
        time_s: wall time of the refinement (set by the caller that times it; 0 here).
    """

    T_cam_from_obj: np.ndarray
    status: str
    reason: str | None = None
    fitness: float = 0.0
    rmse: float = float("nan")
    iterations: int = 0
    move_mm: float = 0.0
    wae_coarse: float = float("inf")
    wae: float = float("inf")
    time_s: float = 0.0

    @property
    def applied(self) -> bool:
        return self.status == "applied"

    def summary(self) -> dict:
        """JSON-ready record for side files (non-finite numbers as None)."""
        fin = lambda v: float(v) if np.isfinite(v) else None
        return {"status": self.status, "reason": self.reason, "fitness": fin(self.fitness), "rmse": fin(self.rmse),
                "iterations": self.iterations, "move_mm": fin(self.move_mm), "wae_coarse": fin(self.wae_coarse),
                "wae": fin(self.wae), "time_s": self.time_s}


def check_refiner(name: str) -> str:
    """``name`` when it is a known refiner (``InferenceConfig.refine``), else a one-line ConfigError."""
    if name not in REFINERS:
        raise ConfigError(f"unknown refiner '{name}' (choose from: {', '.join(REFINERS)})")
    return name


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on a mesh with their face normals, seeded.

    Args:
        vertices: (Vx3) mm.  faces: (Fx3) vertex indices.
    Returns:
        points (nx3) float32 mm, normals (nx3) float32 unit (outward for consistently wound meshes).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    ok = area > 0
    if not ok.any() or n <= 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    rng = np.random.default_rng(seed)
    face = rng.choice(np.flatnonzero(ok), n, p=area[ok] / area[ok].sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform barycentric sampling (Osada et al. 2002)
    pts = (1 - s)[:, None] * a[face] + (s * (1 - r2))[:, None] * b[face] + (s * r2)[:, None] * c[face]
    normals = cross[face] / (2 * area[face])[:, None]
    return pts.astype(np.float32), normals.astype(np.float32)


def facing_camera(T_cam_from_obj: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) bool: model ``points (Nx3)`` whose ``normals (Nx3)`` face the camera under the pose."""
    R = T_cam_from_obj[:3, :3]
    p_cam = transform_points(T_cam_from_obj, np.asarray(points, np.float64))
    return np.einsum("ij,ij->i", np.asarray(normals, np.float64) @ R.T, p_cam) < 0


def max_displacement(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray) -> float:
    """Largest ``||T_a x - T_b x||`` (mm) over model ``points (Nx3)``."""
    if len(points) == 0:
        return 0.0
    x = np.asarray(points, np.float64)
    return float(np.linalg.norm(transform_points(T_a, x) - transform_points(T_b, x), axis=1).max())


def load_open3d():
    """open3d, imported without its Jupyter web visualiser (which it would otherwise enable, with
    log lines, in every notebook that runs the refiner; nothing here draws with open3d)."""
    import os

    os.environ.setdefault("OPEN3D_DISABLE_WEB_VISUALIZER", "true")
    import open3d

    return open3d


def _cloud(points: np.ndarray, normals: np.ndarray | None = None):
    o3d = load_open3d()

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc


def icp_point_to_plane(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                       T_target_from_source: np.ndarray, max_corr: float, kernel_k: float | None,
                       iterations: int):
    """Point-to-plane ICP: open3d's robust point-to-plane step, iterated here so the count is known.

    Same iteration as ``open3d.pipelines.registration.registration_icp`` (nearest target point
    within ``max_corr`` of each source point; one Gauss-Newton step of the robust point-to-plane
    objective; stop when fitness and inlier RMSE change by less than 1e-6), with the nearest
    neighbours from one scipy KD-tree and each iteration's correspondences reused as the next
    one's start (open3d's loop does the same; calling it with ``max_iteration=1`` repeatedly
    would search twice per iteration).

    Args:
        source: (Nx3), target: (Mx3) with unit ``target_normals (Mx3)``.
        T_target_from_source: (4x4) initial transform.
        max_corr: correspondence search radius.  kernel_k: Tukey's k (None: plain least squares).
        iterations: cap.
    Returns:
        (T_target_from_source (4x4), fitness, inlier rmse, iterations run); fitness = matched
        fraction of the source points, as open3d defines it.
    """
    from scipy.spatial import cKDTree

    o3d = load_open3d()

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel_k) if kernel_k else reg.L2Loss())
    src = np.asarray(source, np.float64)
    tgt = _cloud(target, target_normals)
    tree = cKDTree(np.asarray(target, np.float64))
    moved = o3d.geometry.PointCloud()

    def match(T):
        x = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(x, distance_upper_bound=max_corr)
        ok = np.isfinite(d)
        rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else 0.0
        return x, np.stack([np.flatnonzero(ok), j[ok]], 1).astype(np.int32), float(ok.mean()), rmse

    T = np.asarray(T_target_from_source, np.float64).copy()
    x, corr, fitness, rmse = match(T)
    n = 0
    while n < iterations and len(corr) >= 6:  # fewer than 6 correspondences cannot fix 6 dof
        n += 1
        moved.points = o3d.utility.Vector3dVector(x)
        T = np.asarray(est.compute_transformation(moved, tgt, o3d.utility.Vector2iVector(corr))) @ T
        x, corr, f1, r1 = match(T)
        done = abs(f1 - fitness) < _CONVERGED and abs(r1 - rmse) < _CONVERGED
        fitness, rmse = f1, r1
        if done:
            break
    return T, fitness, rmse, n


def refine_pose(T_cam_from_obj: np.ndarray, surface_points: np.ndarray | None, surface_normals: np.ndarray | None,
                scene_points: np.ndarray, diameter: float, params: IcpParams = IcpParams(), *,
                wae_of: Callable[[np.ndarray], float] | None = None, wae_coarse: float = float("inf"),
                check_points: np.ndarray | None = None) -> RefineResult:
    """ICP-refine one coarse pose inside its trust region (see the module doc).

    Args:
        T_cam_from_obj: (4x4) coarse pose, mm.
        surface_points, surface_normals: (Px3) model surface samples and unit normals (model frame).
        scene_points: (Mx3) camera-frame points of the depth inside the visible mask.
        diameter: object diameter d (mm); every length of ``params`` is a fraction of it.
        wae_of: pose (4x4) -> WAE (mm); when given, a refinement whose WAE exceeds
            ``(1 + params.wae_tolerance) * wae_coarse`` is rejected.
        check_points: (Qx3) model points for the displacement test (default: ``surface_points``).
    Returns:
        a :class:`RefineResult`; its pose is the coarse one unless ``status == "applied"``.
    """
    T0 = np.asarray(T_cam_from_obj, np.float64)
    keep = lambda status, reason, **kw: RefineResult(T0, status, reason, wae_coarse=wae_coarse, wae=wae_coarse, **kw)
    scene = np.asarray(scene_points, np.float64).reshape(-1, 3)
    scene = scene[np.isfinite(scene).all(1)]
    if surface_points is None or surface_normals is None or len(surface_points) == 0:
        return keep("skipped", "no model surface normals")
    if not np.isfinite(T0).all():
        return keep("skipped", "coarse pose is not finite")
    if T0[2, 3] <= 0:
        return keep("skipped", "coarse pose is behind the camera")
    if len(scene) < params.min_points:
        return keep("skipped", f"{len(scene)} scene points < {params.min_points}")
    front = facing_camera(T0, surface_points, surface_normals)
    if int(front.sum()) < params.min_points:
        return keep("skipped", f"{int(front.sum())} model points face the camera < {params.min_points}")
    T_obj_from_cam, fitness, rmse, its = icp_point_to_plane(
        scene, np.asarray(surface_points)[front], np.asarray(surface_normals)[front], invert_transform(T0),
        params.max_corr_fraction * diameter, params.kernel_fraction * diameter, params.iterations)
    stats = dict(fitness=fitness, rmse=rmse, iterations=its)
    if fitness == 0.0 or not np.isfinite(T_obj_from_cam).all():
        return keep("skipped", "no scene point within reach of the model surface", **stats)
    T1 = invert_transform(T_obj_from_cam)
    move = max_displacement(T1, T0, surface_points if check_points is None else check_points)
    stats["move_mm"] = move
    limit = params.max_move_fraction * diameter
    if move > limit:
        return keep("rejected", f"moves the model {move:.1f} mm > {params.max_move_fraction:g} d", **stats)
    w1 = float(wae_of(T1)) if wae_of is not None else float("nan")
    if wae_of is not None and not w1 <= (1 + params.wae_tolerance) * wae_coarse:  # NaN/inf rejects too
        return keep("rejected", f"raises the WAE {wae_coarse:.2f} -> {w1:.2f} mm", **stats)
    return RefineResult(T1, "applied", None, wae_coarse=wae_coarse, wae=w1, **stats)
