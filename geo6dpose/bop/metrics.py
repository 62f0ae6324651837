"""BOP'19 pose errors: VSD, MSSD, MSPD (Hodan et al., BOP, ECCV'18 / BOP Challenge 2019).

Each function computes exactly what ``bop_toolkit_lib.pose_error`` computes, including the cheap
pre-checks of ``scripts/eval_calc_errors.py`` where stated, but vectorised:

* MSSD / MSPD take any number of leading batch dimensions (``...``) of (estimate, GT) pairs and
  evaluate every symmetry of the object at once with torch (float64, on any device). MSSD uses
  that ``||A x + b||`` is convex in ``x``: its maximum over the model vertices is attained at a
  vertex of their convex hull, so only hull vertices are visited (same maximum, fewer points).
* VSD renders the object in both poses with :mod:`geo6dpose.render` (bop_toolkit's pixel
  convention) and then follows bop_toolkit step by step: distance images, ``bop19`` visibility
  masks with tolerance ``delta``, ``step`` cost, one error per misalignment tolerance tau.

Units: mm, poses ``T_cam_from_obj`` as ``R (...x3x3)``, ``t (...x3)``; pixels for MSPD (raw,
before BOP's ``640 / image_width`` normalisation, which :mod:`geo6dpose.bop.scoring` applies).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from geo6dpose.errors import ConfigError

if TYPE_CHECKING:
    from geo6dpose.bop.dataset import ModelInfo
    from geo6dpose.mesh import Mesh
    from geo6dpose.render import Renderer

# Constants of bop_toolkit's scripts/eval_bop19_pose.py (np.arange keeps its exact float values).
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerance, fraction of the diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # correctness threshold theta on the VSD error
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fraction of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # px, after scaling the error by 640 / image width
MSPD_REFERENCE_WIDTH = 640.0
MAX_SYM_DISC_STEP = 0.01  # fraction of the diameter travelled between discretised rotations
VSD_DELTA_DEFAULT = 15.0  # mm; ITODD uses 5 (DatasetSpec.vsd_delta)

# Poses whose model corners lie beyond this (mm) are not rendered (render_distance): 1e15 mm is
# ten orders of magnitude past the VSD far plane and keeps OpenGL's float32 products finite.
RENDER_MAX_COORD_MM = 1e15
# |R^T R - I| tolerance under which R is drawn as a rotation by pyrender; 1e-5 keeps result files
# written with 6 decimals on the fast path.
RIGID_ATOL = 1e-5

_CHUNK_ELEMENTS = 1 << 21  # points x hypotheses per torch call (bounds memory to ~150 MB)


# ---- symmetries --------------------------------------------------------------------------------


def rotation_about_axis(angles: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(Ax3x3)`` by ``angles (A,)`` rad about ``axis (3,)`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    c, s = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + (1.0 - c) * np.outer(a, a) + s * skew


def symmetry_transforms(info: "ModelInfo", max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> np.ndarray:
    """Object symmetries ``T_obj_from_obj (Sx4x4)`` as ``bop_toolkit misc.get_symmetry_transformations``.

    The identity and the discrete symmetries of ``models_info``; each continuous symmetry
    (axis through ``offset``) is discretised into ``ceil(pi / max_sym_disc_step)`` rotations
    (315 for the default 0.01) and combined with every discrete one as ``T_cont @ T_disc``.
    """
    disc = np.asarray(info.symmetries_discrete, np.float64).reshape(-1, 4, 4)
    disc = np.concatenate([np.eye(4)[None], disc])
    if not info.symmetries_continuous:
        return disc
    n = int(np.ceil(np.pi / max_sym_disc_step))
    angles = np.arange(n) * (2.0 * np.pi / n)
    conts = []
    for axis, offset in info.symmetries_continuous:
        R = rotation_about_axis(angles, axis)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = R
        off = np.asarray(offset, dtype=np.float64)
        T[:, :3, 3] = off - R @ off  # rotation about the axis through `offset`
        conts.append(T)
    cont = np.concatenate(conts)
    return (cont[None] @ disc[:, None]).reshape(-1, 4, 4)


def hull_points(pts: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``pts (Nx3)`` (all points if the hull is degenerate)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(pts, dtype=np.float64)
    try:
        return pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        return pts


# ---- MSSD / MSPD -------------------------------------------------------------------------------


def _to_torch(x, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=torch.float64)
    return torch.tensor(np.asarray(x, dtype=np.float64), device=device)  # copy: inputs may be read-only views


def _device_of(*xs, device=None) -> torch.device:
    if device is not None:
        return torch.device(device)
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _out(e: torch.Tensor, like) -> np.ndarray | torch.Tensor:
    return e if isinstance(like, torch.Tensor) else e.cpu().numpy()


def _sym_gt_poses(R_gt: torch.Tensor, t_gt: torch.Tensor, syms: torch.Tensor):
    """GT poses composed with each symmetry: ``R (Bx S x3x3)``, ``t (BxSx3)``."""
    R = R_gt[:, None] @ syms[None, :, :3, :3]
    t = (R_gt[:, None] @ syms[None, :, :3, 3:])[..., 0] + t_gt[:, None]
    return R, t


def _affine(P: torch.Tensor, A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A x + b`` for all points ``P (Nx3)`` and maps ``A (...x3x3)``, ``b (...x3)``: (N x ... x 3).

    One (N x 3) @ (3 x 3M) matrix product instead of M tiny batched ones.
    """
    out = (P @ A.reshape(-1, 3).T).view((P.shape[0],) + A.shape[:-1])
    return out.add_(b)


def _chunks(n_pairs: int, n_syms: int, n_pts: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, n_syms * n_pts))
    return range(0, n_pairs, step), step


def mssd(R_est, t_est, R_gt, t_gt, pts, syms, diameter: float | None = None, device=None):
    """Maximum Symmetry-aware Surface Distance (mm) of pose pairs.

    ``min_S max_x ||(R_e x + t_e) - (R_g S x + t_g)||`` over the model vertices ``x`` and the
    symmetries ``S``.

    Args:
        R_est, R_gt: (...x3x3) rotations; t_est, t_gt: (...x3) translations, mm.
        pts: (Nx3) model vertices (mm); passing :func:`hull_points` of them gives the same result faster.
        syms: (Sx4x4) symmetry transforms from :func:`symmetry_transforms` (include the identity).
        diameter: if given, bop_toolkit's pre-check: ``inf`` where ``||t_e - t_g|| >= diameter``.
        device: torch device for the computation (default: that of a tensor input, else CPU).

    Returns:
        (...) float64 errors, numpy unless ``R_est`` is a tensor.
    """
    dev = _device_of(R_est, t_est, R_gt, t_gt, device=device)
    Re, te, Rg, tg = (_to_torch(x, dev) for x in (R_est, t_est, R_gt, t_gt))
    batch = Re.shape[:-2]
    Re, te, Rg, tg = Re.reshape(-1, 3, 3), te.reshape(-1, 3), Rg.reshape(-1, 3, 3), tg.reshape(-1, 3)
    P, S = _to_torch(pts, dev), _to_torch(syms, dev)
    err = torch.empty(Re.shape[0], dtype=torch.float64, device=dev)
    starts, step = _chunks(Re.shape[0], S.shape[0], P.shape[0])
    for i in starts:
        sl = slice(i, i + step)
        Rs, ts = _sym_gt_poses(Rg[sl], tg[sl], S)
        A = Re[sl, None] - Rs  # (R_e - R_g S_R) x + (t_e - R_g S_t - t_g): one affine map per pair
        b = te[sl, None] - ts
        d = _affine(P, A, b)  # (N, b, S, 3)
        err[sl] = (d ** 2).sum(-1).amax(0).amin(-1).sqrt()
    if diameter is not None:
        err[torch.linalg.norm(te - tg, dim=-1) >= diameter] = math.inf
    err[torch.isnan(err)] = math.inf  # non-finite estimates: never a match, as NaN is in bop_toolkit
    return _out(err.reshape(batch), R_est)


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms, device=None):
    """Maximum Symmetry-aware Projection Distance (px) of pose pairs.

    ``min_S max_x ||proj(K, R_e x + t_e) - proj(K, R_g S x + t_g)||``; no pre-check (as bop_toolkit).

    Args:
        R_est, R_gt: (...x3x3); t_est, t_gt: (...x3) mm; K: (3x3) or (...x3x3) intrinsics.
        pts: (Nx3) model vertices, mm.  syms: (Sx4x4) symmetry transforms.

    Returns:
        (...) float64 errors in pixels of the image ``K`` belongs to.
    """
    dev = _device_of(R_est, t_est, R_gt, t_gt, device=device)
    Re, te, Rg, tg = (_to_torch(x, dev) for x in (R_est, t_est, R_gt, t_gt))
    batch = Re.shape[:-2]
    Re, te, Rg, tg = Re.reshape(-1, 3, 3), te.reshape(-1, 3), Rg.reshape(-1, 3, 3), tg.reshape(-1, 3)
    Kt = torch.broadcast_to(_to_torch(K, dev), batch + (3, 3)).reshape(-1, 3, 3)
    P, S = _to_torch(pts, dev), _to_torch(syms, dev)
    err = torch.empty(Re.shape[0], dtype=torch.float64, device=dev)
    starts, step = _chunks(Re.shape[0], S.shape[0] + 1, P.shape[0])
    for i in starts:
        sl = slice(i, i + step)
        Rs, ts = _sym_gt_poses(Rg[sl], tg[sl], S)
        k = Kt[sl]
        # Rows of K [R | t]: the estimate first, then the GT under each symmetry.
        A = torch.cat([(k @ Re[sl])[:, None], k[:, None] @ Rs], 1)  # (b, 1+S, 3, 3)
        c = torch.cat([(k @ te[sl, :, None])[:, None, :, 0], (k[:, None] @ ts[..., None])[..., 0]], 1)
        h = _affine(P, A, c)  # (N, b, 1+S, 3) homogeneous pixels
        uv = h[..., :2] / h[..., 2:]
        d = uv[:, :, 1:] - uv[:, :, :1]
        err[sl] = (d[..., 0] ** 2 + d[..., 1] ** 2).amax(0).amin(-1).sqrt()
    err[torch.isnan(err)] = math.inf  # non-finite estimates, points on the camera plane: never a match
    return _out(err.reshape(batch), R_est)


def spheres_overlap(t_est, t_gt, diameter: float) -> np.ndarray:
    """bop_toolkit's MSSD pre-check: bounding spheres overlap iff ``||t_e - t_g|| < diameter``."""
    return np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt), axis=-1) < diameter


def sphere_projections_overlap(t_est, t_gt, radius: float) -> np.ndarray:
    """bop_toolkit ``misc.overlapping_sphere_projections`` for ``t (...x3)`` (VSD pre-check).

    Approximation: centres projected on the z = 1 plane overlap iff their distance is below
    ``radius (1/z_e + 1/z_g)``; False if either centre has z = 0.
    """
    te, tg = np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64)
    ze, zg = te[..., 2], tg[..., 2]
    ok = (ze != 0) & (zg != 0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # huge t: d = inf, no overlap
        d = np.linalg.norm(te[..., :2] / ze[..., None] - tg[..., :2] / zg[..., None], axis=-1)
        return ok & (d < radius * (1.0 / ze + 1.0 / zg))


# ---- VSD ---------------------------------------------------------------------------------------


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance image ``(HxW)`` float64 (camera centre to surface point, mm) of a depth map.

    Same arithmetic as bop_toolkit ``misc.depth_im_to_dist_im_fast``; 0 stays 0.
    """
    H, W = depth.shape
    px = (np.arange(W) - K[0, 2]) / np.float64(K[0, 0])
    py = (np.arange(H) - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt((px[None, :] * depth) ** 2 + (py[:, None] * depth) ** 2 + depth.astype(np.float64) ** 2)


def visib_mask_gt(dist_test: np.ndarray, dist_gt: np.ndarray, delta: float) -> np.ndarray:
    """bop_toolkit ``estimate_visib_mask_gt`` (``bop19`` mode): ``(HxW)`` bool.

    Visible where the model is rendered and either lies at most ``delta`` mm behind the measured
    surface or the measurement is missing (0), so shiny objects without depth still count.
    """
    d_diff = dist_gt.astype(np.float32) - dist_test.astype(np.float32)
    return ((d_diff <= delta) | (dist_test == 0)) & (dist_gt > 0)


def visib_mask_est(dist_test: np.ndarray, dist_est: np.ndarray, visib_gt: np.ndarray,
                   delta: float) -> np.ndarray:
    """bop_toolkit ``estimate_visib_mask_est``: the GT-pose visibility test, plus every pixel
    visible in the GT pose that the estimate also covers (eq. 14 of Hodan et al., ECCVW'16)."""
    return visib_mask_gt(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))


def vsd_from_distances(dist_test: np.ndarray, dist_est: np.ndarray, dist_gt: np.ndarray,
                       delta: float, diameter: float, taus=VSD_TAUS) -> np.ndarray:
    """VSD errors ``(T,)`` for the misalignment tolerances ``taus`` (fractions of ``diameter``).

    Args:
        dist_test, dist_est, dist_gt: (HxW) distance images of the scene and of the model rendered
            in the estimated and the GT pose (:func:`depth_to_distance`; 0 = nothing).
        delta: visibility tolerance (mm).

    'step' cost: ``e = (#{inter: |d_g - d_e| / diameter >= tau} + #(union - inter)) / #union``;
    1 for every tau when the union is empty.
    """
    taus = np.asarray(taus, dtype=np.float64)
    v_gt = visib_mask_gt(dist_test, dist_gt, delta)
    v_est = visib_mask_est(dist_test, dist_est, v_gt, delta)
    inter = v_gt & v_est
    union_count = int((v_gt | v_est).sum())
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    costs = (dists[None, :] >= taus[:, None]).sum(1)
    return (costs + comp_count) / float(union_count)


def render_distance(renderer: "Renderer", mesh: "Mesh", T_cam_from_obj: np.ndarray, K: np.ndarray,
                    width: int, height: int) -> np.ndarray:
    """Distance image ``(HxW)`` float64 of ``mesh`` alone at ``T_cam_from_obj (4x4)``.

    Estimates are scored as given (bop_toolkit does not re-orthonormalise them either):

    * a pose that cannot be drawn -- a non-finite entry, or a model bounding-box corner farther
      than :data:`RENDER_MAX_COORD_MM` -- renders nothing (all zeros), as a rasteriser shows
      nothing for NaN vertices; VSD then scores it 1 instead of the whole evaluation failing;
    * a non-rigid ``R`` is applied to the vertices here: pyrender would decompose the node pose
      into rotation and per-axis scale and draw a different shape.
    """
    T = np.asarray(T_cam_from_obj, np.float64)
    nothing = np.zeros((int(height), int(width)))
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return nothing
    R, t = T[:3, :3], T[:3, 3]
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)  # (8x3)
    with np.errstate(over="ignore", invalid="ignore"):
        c = corners @ R.T + t
    if not np.isfinite(c).all() or np.abs(c).max() > RENDER_MAX_COORD_MM:
        return nothing
    if not np.allclose(R.T @ R, np.eye(3), atol=RIGID_ATOL):
        from geo6dpose.mesh import Mesh

        mesh = Mesh(mesh.vertices @ R.T + t, mesh.faces, name=mesh.name)
        T = np.eye(4)
    r = renderer.render([mesh], T[None], K, width=width, height=height, depth_only=True)
    return depth_to_distance(r.depth, K)


def vsd(R_est, t_est, R_gt, t_gt, depth_test: np.ndarray, K: np.ndarray, mesh: "Mesh",
        diameter: float, delta: float = VSD_DELTA_DEFAULT, taus=VSD_TAUS,
        renderer: "Renderer | None" = None) -> np.ndarray:
    """Visible Surface Discrepancy of one estimate: ``(T,)`` errors, one per tau.

    Includes bop_toolkit's pre-check: all ones when the projected bounding spheres do not
    overlap (:func:`sphere_projections_overlap`, radius ``diameter / 2``).

    Args:
        R_est, R_gt: (3x3); t_est, t_gt: (3,) mm.  depth_test: (HxW) measured depth, mm.
        K: (3x3) intrinsics of ``depth_test``.  mesh: the evaluation model of the object.
        diameter: object diameter (mm).  delta: visibility tolerance (mm).
        renderer: a reusable :class:`geo6dpose.render.Renderer` (one is created if None).
    """
    if depth_test is None or np.ndim(depth_test) != 2:
        raise ConfigError("VSD needs a measured (HxW) depth image")
    taus = np.asarray(taus, dtype=np.float64)
    t_est, t_gt = np.asarray(t_est, np.float64).reshape(3), np.asarray(t_gt, np.float64).reshape(3)
    if not sphere_projections_overlap(t_est, t_gt, 0.5 * diameter):
        return np.ones(len(taus))
    H, W = depth_test.shape
    if renderer is None:
        from geo6dpose.render import Renderer

        renderer = Renderer(W, H)
    T_e, T_g = np.eye(4), np.eye(4)
    T_e[:3, :3], T_e[:3, 3] = R_est, t_est
    T_g[:3, :3], T_g[:3, 3] = R_gt, t_gt
    dist_est = render_distance(renderer, mesh, T_e, K, W, H)
    dist_gt = render_distance(renderer, mesh, T_g, K, W, H)
    return vsd_from_distances(depth_to_distance(depth_test, K), dist_est, dist_gt, delta, diameter, taus)
