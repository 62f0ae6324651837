"""Property-based tests (hypothesis) of the geometric core and the BOP file formats.

Each property holds for every input the strategies draw, not only for hand-picked cases:

* Kabsch (numpy and torch): equivariance under rigid motions of either point set, invariance to
  the order of the correspondences and to a common weight scale; roma as the oracle.
* RANSAC-Kabsch (numba and torch): noise-free inliers among far outliers give the exact pose and
  the exact inlier set; the pose composes with rigid motions of the scene and of the model;
  permuting or padding the correspondences changes nothing.
* projection / back-projection are inverse on valid pixels; resized intrinsics move pixel
  centres as OpenCV's resize does.
* the virtual crop camera: its homography is the virtual camera, the crop centre looks at the
  mask box centre, crop pixels map back to the pixels whose depth they read.
* BOP'19 result CSV write -> read is bit-exact; COCO RLE encode -> decode is the identity.
* MSSD / MSPD are invariant to the object's own symmetries (BOP ``models_info`` semantics).

Examples are bounded and derandomized (``derandomize=True``, no example database), so CI sees
the same examples on every run. One tolerance helper serves float32 and float64 (roma style).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import roma
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from geo6dpose.bop import metrics as M
from geo6dpose.bop.dataset import ModelInfo
from geo6dpose.bop.detections import mask_to_rle, rle_to_mask
from geo6dpose.bop.results import ResultTable, read_results_csv, write_results_csv
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.geometry import backproject, depth_to_points, invert_transform, make_transform, project
from geo6dpose.inference.crop import crop_camera, scene_patch_points
from geo6dpose.inference.ransac import kabsch, ransac_kabsch

# Fixed, bounded examples: the same inputs on every run, a few seconds per property on 2 cores.
PROPS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
FEW = settings(PROPS, max_examples=10)

seeds = st.integers(0, 2**32 - 1)


def tol(dtype) -> float:
    """Tolerance per unit of magnitude of one dtype (numpy or torch).

    About 100x (float32) and over 1000x (float64) the largest error these examples show, so a real
    loss of precision fails while hardware differences (CUDA, BLAS) do not."""
    name = str(dtype).removeprefix("torch.") if isinstance(dtype, torch.dtype) else np.dtype(dtype).name
    return {"float32": 2e-5, "float64": 1e-11}[name]


def assert_close(a, b, dtype, scale: float = 1.0) -> None:
    """``|a - b| <= tol(dtype) * scale`` element-wise; numpy or torch, any device."""
    a = a.detach().cpu().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, np.float64)
    b = b.detach().cpu().double().numpy() if isinstance(b, torch.Tensor) else np.asarray(b, np.float64)
    np.testing.assert_allclose(a, b, rtol=0, atol=tol(dtype) * scale)


def random_rigid(rng: np.random.Generator, t_scale: float) -> np.ndarray:
    """(4x4) float64 uniformly random rotation and a normal translation (std ``t_scale`` mm)."""
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return make_transform(R, rng.normal(0, t_scale, 3))


def apply(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


# ---- Kabsch ------------------------------------------------------------------------------------


def kabsch_problem(seed: int, n: int, spread: float, t_scale: float, noise: float):
    rng = np.random.default_rng(seed)
    src = rng.normal(0, spread, (n, 3))
    T = random_rigid(rng, t_scale)
    dst = apply(T, src) + rng.normal(0, noise * spread, (n, 3))
    return rng, src, dst, T


def _to(lib, dtype, device, *xs):
    if lib == "numpy":
        return [np.asarray(x, dtype) for x in xs]
    return [torch.tensor(x, dtype=dtype, device=device) for x in xs]


@pytest.mark.parametrize("lib,dtype", [("numpy", np.float32), ("numpy", np.float64),
                                       ("torch", torch.float32), ("torch", torch.float64)])
@PROPS
@given(seed=seeds, n=st.integers(4, 40), spread=st.floats(5.0, 300.0),
       t_scale=st.floats(0.0, 1000.0), noise=st.sampled_from([0.0, 0.01, 0.2]))
def test_kabsch_is_equivariant_and_order_free(lib, dtype, device, seed, n, spread, t_scale, noise):
    if lib == "numpy" and device != "cpu":
        pytest.skip("numpy runs on the CPU")
    rng, src, dst, T_true = kabsch_problem(seed, n, spread, t_scale, noise)
    A, B = random_rigid(rng, t_scale), random_rigid(rng, t_scale)  # scene motion, model motion
    perm = rng.permutation(n)
    w = rng.uniform(0.2, 3.0, n)
    scale = spread + 3 * t_scale  # coordinates' magnitude: translations' tolerance scales with it
    s, d, s_b, d_a, wt, w7 = _to(lib, dtype, device, src, dst, apply(B, src), apply(A, dst), w, 7.0 * w)
    R, t = kabsch(s, d)
    if noise == 0.0:  # noise-free correspondences give the pose itself
        assert_close(R, T_true[:3, :3], dtype, 10)
        assert_close(t, T_true[:3, 3], dtype, 10 * scale)
    # oracle: roma on the float64 problem (weighted)
    R_ref, t_ref = roma.rigid_points_registration(torch.tensor(src), torch.tensor(dst), weights=torch.tensor(w))
    Rw, tw = kabsch(s, d, wt)
    assert_close(Rw, R_ref, dtype, 10)
    assert_close(tw, t_ref, dtype, 10 * scale)
    # weights are relative: a common factor changes nothing
    R7, t7 = kabsch(s, d, w7)
    assert_close(R7, Rw, dtype, 10)
    assert_close(t7, tw, dtype, 10 * scale)
    # order of the correspondences
    Rp, tp = kabsch(s[perm], d[perm])
    assert_close(Rp, R, dtype, 10)
    assert_close(tp, t, dtype, 10 * scale)
    # dst -> A dst: T -> A T
    Ra, ta = kabsch(s, d_a)
    T = make_transform(np.asarray(R.cpu() if lib == "torch" else R, np.float64),
                       np.asarray(t.cpu() if lib == "torch" else t, np.float64))
    assert_close(Ra, (A @ T)[:3, :3], dtype, 10)
    assert_close(ta, (A @ T)[:3, 3], dtype, 10 * scale)
    # src -> B src: T -> T B^-1
    Rb, tb = kabsch(s_b, d)
    T_b = T @ invert_transform(B)
    assert_close(Rb, T_b[:3, :3], dtype, 10)
    assert_close(tb, T_b[:3, 3], dtype, 10 * scale)
    for R_ in (R, Rw, Ra, Rb):  # always a proper rotation
        R64 = np.asarray(R_.cpu() if lib == "torch" else R_, np.float64)
        assert_close(R64 @ R64.T, np.eye(3), dtype, 10)
        assert_close(np.linalg.det(R64), 1.0, dtype, 10)


# ---- RANSAC-Kabsch -----------------------------------------------------------------------------

TAU = 5.0  # mm


def ransac_problem(seed: int, B: int, n_in: int, n_out: int, n_pad: int):
    """B problems: n_in noise-free inliers, n_out outliers >= 3 tau off the true pose, n_pad
    invalid rows of garbage; rows shuffled. Returns src, dst, valid, inlier truth, T_true."""
    rng = np.random.default_rng(seed)
    N = n_in + n_out + n_pad
    src = rng.uniform(-50, 50, (B, N, 3))  # a ~150 mm object
    T_true = np.stack([random_rigid(rng, 300.0) for _ in range(B)])
    T_true[:, 2, 3] += 800.0  # in front of the camera
    dst = np.einsum("bij,bnj->bni", T_true[:, :3, :3], src) + T_true[:, None, :3, 3]
    off = rng.normal(size=(B, n_out, 3))
    off *= rng.uniform(3 * TAU, 30 * TAU, (B, n_out, 1)) / np.linalg.norm(off, axis=-1, keepdims=True)
    dst[:, n_in:n_in + n_out] += off
    dst[:, n_in + n_out:] = rng.normal(0, 1e4, (B, n_pad, 3))  # padding: garbage, never read
    inlier = np.zeros((B, N), bool)
    inlier[:, :n_in] = True
    valid = np.zeros((B, N), bool)
    valid[:, :n_in + n_out] = True
    order = np.stack([rng.permutation(N) for _ in range(B)])
    take = lambda a: np.take_along_axis(a, order[..., None] if a.ndim == 3 else order, 1)
    return rng, take(src), take(dst), take(valid), take(inlier), T_true


def run_ransac(backend, dtype, device, src, dst, valid, refit=True):
    if backend == "numba":
        r = ransac_kabsch(src, dst, valid, TAU, iterations=200, seed=3, refit=refit, backend="numba")
        return r.T_scene_from_model, r.n_inliers, r.inlier_mask
    s, d = (torch.tensor(x, dtype=dtype, device=device) for x in (src, dst))
    r = ransac_kabsch(s, d, torch.tensor(valid, device=device), TAU, iterations=200, seed=3,
                      refit=refit, backend="torch")
    return (r.T_scene_from_model.cpu().double().numpy(), r.n_inliers.cpu().numpy(),
            r.inlier_mask.cpu().numpy())


@pytest.mark.parametrize("backend,dtype", [("numba", np.float64), ("torch", torch.float32),
                                           ("torch", torch.float64)])
@FEW
@given(seed=seeds, B=st.integers(1, 3), n_in=st.integers(8, 60), out_frac=st.floats(0.0, 0.5),
       n_pad=st.integers(0, 10), refit=st.booleans())
def test_ransac_recovers_noise_free_inliers_and_composes(backend, dtype, device, seed, B, n_in, out_frac,
                                                         n_pad, refit):
    if backend == "numba" and device != "cpu":
        pytest.skip("the numba backend is CPU only")
    n_out = int(round(n_in * out_frac / (1 - out_frac)))
    rng, src, dst, valid, inlier, T_true = ransac_problem(seed, B, n_in, n_out, n_pad)
    T, n, mask = run_ransac(backend, dtype, device, src, dst, valid, refit)
    scale = 1000.0  # mm, the scene's coordinate magnitude
    np.testing.assert_array_equal(mask, inlier)
    np.testing.assert_array_equal(n, n_in)
    assert_close(T[:, :3, :3], T_true[:, :3, :3], dtype, 50)
    assert_close(T[:, :3, 3], T_true[:, :3, 3], dtype, 50 * scale)

    # rigid motion A of the scene: T -> A T (same inliers)
    A = random_rigid(rng, 200.0)
    Ta, _, mask_a = run_ransac(backend, dtype, device, src, apply(A, dst), valid, refit)
    np.testing.assert_array_equal(mask_a, inlier)
    assert_close(Ta, A @ T_true, dtype, 50 * scale)
    # rigid motion B of the model: T -> T B^-1
    Bm = random_rigid(rng, 100.0)
    Tb, _, mask_b = run_ransac(backend, dtype, device, apply(Bm, src), dst, valid, refit)
    np.testing.assert_array_equal(mask_b, inlier)
    assert_close(Tb, T_true @ invert_transform(Bm), dtype, 50 * scale)
    # order of the correspondences and extra padding rows: nothing changes
    N = src.shape[1]
    perm = rng.permutation(N)
    pad = rng.normal(0, 1e3, (B, 5, 3))
    cat = lambda a, p: np.concatenate([a[:, perm], p], 1)
    Tp, n_p, mask_p = run_ransac(backend, dtype, device, cat(src, pad), cat(dst, pad[:, ::-1]),
                                 cat(valid, np.zeros((B, 5), bool)), refit)
    np.testing.assert_array_equal(mask_p[:, :N], inlier[:, perm])
    assert not mask_p[:, N:].any()
    np.testing.assert_array_equal(n_p, n_in)
    assert_close(Tp, T_true, dtype, 50 * scale)


# ---- projection --------------------------------------------------------------------------------


def random_K(rng, W: int, H: int) -> np.ndarray:
    f = rng.uniform(50, 3000)
    return np.array([[f * rng.uniform(0.9, 1.1), 0, rng.uniform(0.2, 0.8) * W],
                     [0, f, rng.uniform(0.2, 0.8) * H], [0, 0, 1.0]])


@pytest.mark.parametrize("lib,dtype", [("numpy", np.float32), ("numpy", np.float64),
                                       ("torch", torch.float32), ("torch", torch.float64)])
@PROPS
@given(seed=seeds, W=st.integers(1, 1280), H=st.integers(1, 960), n=st.integers(1, 50),
       z_lo=st.floats(10.0, 3000.0))
def test_backprojection_inverts_projection_on_valid_pixels(lib, dtype, device, seed, W, H, n, z_lo):
    if lib == "numpy" and device != "cpu":
        pytest.skip("numpy runs on the CPU")
    rng = np.random.default_rng(seed)
    K = random_K(rng, W, H)
    uv = rng.uniform(-0.5, [W - 0.5, H - 0.5], (2, n, 2))  # any point of the image, 2 batches
    z = rng.uniform(z_lo, 2 * z_lo, (2, n))
    K_, uv_, z_ = _to(lib, dtype, device, K, uv, z)
    x = backproject(K_, uv_, z_)
    assert tuple(x.shape) == (2, n, 3)
    assert_close(project(K_, x), uv, dtype, 10 * max(W, H, K[0, 0]))
    assert_close(x[..., 2], z_, dtype, 0)  # depth is kept exactly
    # and the other way round: a point in front of the camera -> its pixel -> the same point
    assert_close(backproject(K_, project(K_, x), x[..., 2]), x, dtype, 10 * 2 * z_lo * (1 + max(W, H) / K[0, 0]))


@PROPS
@given(seed=seeds, W=st.integers(8, 40), H=st.integers(8, 30), sx=st.floats(0.1, 4.0), sy=st.floats(0.1, 4.0))
def test_depth_image_projects_onto_its_pixel_grid_and_resize_moves_centres(seed, W, H, sx, sy):
    rng = np.random.default_rng(seed)
    K = random_K(rng, W, H)
    depth = rng.uniform(100, 2000, (H, W))
    xyz = depth_to_points(depth, K)
    v, u = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(project(K, xyz.reshape(-1, 3)), np.stack([u, v], -1).reshape(-1, 2).astype(float),
                               rtol=0, atol=1e-9 * max(W, H, K[0, 0]))
    # OpenCV resize: the pixel centre u maps to (u + 0.5) s - 0.5
    cam = CameraIntrinsics(K, W, H).scaled(sx, sy)
    uv = project(K, xyz.reshape(-1, 3))
    np.testing.assert_allclose(project(cam.K, xyz.reshape(-1, 3)), (uv + 0.5) * [sx, sy] - 0.5,
                               rtol=0, atol=1e-9 * max(W, H, K[0, 0]) * 4)


# ---- virtual crop camera -----------------------------------------------------------------------


@PROPS
@given(seed=seeds, W=st.integers(32, 1280), H=st.integers(32, 960), size=st.sampled_from([64, 224, 420]),
       with_depth=st.booleans(), box_frac=st.floats(0.02, 1.0))
def test_crop_camera_round_trips(seed, W, H, size, with_depth, box_frac):
    rng = np.random.default_rng(seed)
    K = random_K(rng, W, H)
    bw, bh = max(1, int(box_frac * W * rng.uniform(0.3, 1))), max(1, int(box_frac * H * rng.uniform(0.3, 1)))
    u0, v0 = int(rng.integers(0, W - bw + 1)), int(rng.integers(0, H - bh + 1))  # anywhere, borders too
    mask = np.zeros((H, W), bool)
    mask[v0:v0 + bh, u0:u0 + bw] = True
    depth = rng.uniform(300, 1500, (H, W)).astype(np.float32) if with_depth else None
    diameter, object_px = float(rng.uniform(20, 300)), float(rng.uniform(50, 300))
    crop = crop_camera(K, mask, depth, diameter, object_px, size)
    Rc, Kc, Hm = crop.R_crop_from_cam, crop.K_crop, crop.H_crop_from_image
    np.testing.assert_allclose(Rc @ Rc.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rc) == pytest.approx(1.0, abs=1e-12)
    # the crop's centre pixel looks at the centre of the mask box
    c = (size - 1) / 2
    np.testing.assert_allclose(crop.crop_to_image(np.array([[c, c]])),
                               [[u0 + (bw - 1) / 2, v0 + (bh - 1) / 2]], atol=1e-6 * max(W, H))
    # the homography is the virtual camera: project(K_crop, R x) == H(project(K, x))
    x = backproject(K, rng.uniform([0, 0], [W, H], (30, 2)), rng.uniform(200, 2000, 30))
    x_crop = x @ Rc.T
    front = x_crop[:, 2] > 1e-3 * np.linalg.norm(x_crop, axis=1)  # the virtual camera sees it
    uv = project(K, x)
    h = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ Hm.T
    np.testing.assert_allclose((h[:, :2] / h[:, 2:])[front], project(Kc, x_crop)[front],
                               rtol=1e-7, atol=1e-6 * size)
    # image -> crop -> image is the identity
    np.testing.assert_allclose(crop.crop_to_image((h[:, :2] / h[:, 2:])[front]), uv[front], rtol=1e-7,
                               atol=1e-6 * max(W, H))
    # scale: with depth the object of diameter d at range rho spans object_px; without, the box does
    if with_depth:
        vs, us = np.nonzero(mask)
        rho = np.median(np.linalg.norm(backproject(K, np.stack([us, vs], 1).astype(float),
                                                   depth[vs, us].astype(float)), axis=1))
        assert crop.range_mm == pytest.approx(rho, rel=1e-9)
        assert Kc[0, 0] == pytest.approx(object_px * rho / diameter, rel=1e-9)
    else:
        assert crop.range_mm is None
    # each crop pixel reads the depth of the real pixel it maps to (nearest), inside the mask
    g = np.stack(np.meshgrid(np.arange(0, size, 7), np.arange(0, size, 7)), -1).reshape(-1, 2).astype(float)
    valid, xyz = scene_patch_points(crop, g, mask, depth, K)
    if not with_depth:
        assert not valid.any()
        return
    px = np.rint(crop.crop_to_image(g))
    inside = (px >= 0).all(1) & (px[:, 0] < W) & (px[:, 1] < H)
    expect = inside.copy()
    expect[inside] = mask[px[inside, 1].astype(int), px[inside, 0].astype(int)]
    np.testing.assert_array_equal(valid, expect)
    np.testing.assert_allclose(project(K, xyz[valid].astype(np.float64)), px[valid], atol=2e-3)


# ---- BOP result CSV ----------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)
rows_of_image = st.lists(st.tuples(st.integers(0, 10**6), finite, quats, st.tuples(finite, finite, finite)),
                         min_size=1, max_size=4)
images = st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 10**6),
                            st.one_of(st.just(-1.0), st.floats(0, 1e4)), rows_of_image),
                  max_size=4, unique_by=lambda x: (x[0], x[1]))


@PROPS
@given(images=images)
def test_result_csv_round_trip_is_bit_exact(tmp_path_factory, images):
    cols = [[] for _ in range(7)]
    for scene_id, im_id, time, rows in images:
        for obj_id, score, q, t in rows:
            for c, v in zip(cols, (scene_id, im_id, obj_id, score, Rotation.from_quat(q).as_matrix(), t, time)):
                c.append(v)
    table = ResultTable(*(np.array(c, dtype=dt).reshape((-1,) + shape) for c, dt, shape in zip(
        cols, (np.int64,) * 3 + (np.float64,) * 4, ((), (), (), (), (3, 3), (3,), ()))))
    path = tmp_path_factory.mktemp("csv") / "m_lmo-test.csv"
    write_results_csv(path, table)
    back = read_results_csv(path)
    for field in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time"):
        a, b = getattr(table, field), getattr(back, field)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), field
    # and written again, the same bytes
    path2 = path.with_name("m_lmo-test2.csv")
    write_results_csv(path2, back)
    assert path2.read_bytes() == path.read_bytes()


# ---- COCO RLE ----------------------------------------------------------------------------------

masks = hnp.arrays(bool, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=24))


@settings(PROPS, max_examples=60)
@given(mask=masks)
def test_rle_encode_decode_is_the_identity(mask):
    import json

    from pycocotools import mask as mask_utils

    rle = mask_to_rle(mask)
    assert sum(rle["counts"]) == mask.size and all(c > 0 for c in rle["counts"][1:])
    back = rle_to_mask(json.loads(json.dumps(rle)))  # through JSON, as on disk
    assert back.dtype == bool and back.shape == mask.shape
    np.testing.assert_array_equal(back, mask)
    # pycocotools' compressed string of the same mask decodes to it as well
    coded = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    np.testing.assert_array_equal(rle_to_mask({"counts": coded["counts"].decode(), "size": rle["size"]}), mask)


# ---- MSSD / MSPD under the object's symmetries -------------------------------------------------


def rot(axis: str, angle: float) -> np.ndarray:
    return Rotation.from_euler(axis, angle).as_matrix()


def about(R: np.ndarray, centre: np.ndarray) -> list[float]:
    """models_info row-major 4x4 of the rotation R about the point ``centre`` (mm)."""
    return make_transform(R, centre - R @ centre).ravel().tolist()


def symmetric_object(kind: str, rng: np.random.Generator, step: float):
    """(ModelInfo, symmetry transforms (Sx4x4), points (Nx3)) of an object whose point set is
    mapped onto itself by every transform :func:`metrics.symmetry_transforms` builds from the info
    (continuous symmetries discretised with ``max_sym_disc_step = step``).

    The symmetries (with offsets, as BOP writes them for objects not centred at the origin) form
    a group; the points are the orbit of a few random points under it.
    """
    c = rng.uniform(-20, 20, 3)  # symmetry centre: models are not always centred
    disc, cont = [], []
    if kind == "box":  # D2: three half-turns
        disc = [about(rot(a, np.pi), c) for a in "xyz"]
    elif kind == "prism":  # C4 about z: a square cross-section
        disc = [about(rot("z", k * np.pi / 2), c) for k in (1, 2, 3)]
    elif kind == "cylinder":  # continuous about z through c
        cont = [(np.array([0.0, 0.0, 1.0]), c)]
    elif kind == "capped_cylinder":  # continuous about z, plus a half-turn about x (top = bottom)
        cont = [(np.array([0.0, 0.0, 1.0]), c)]
        disc = [about(rot("x", np.pi), c)]
    info = ModelInfo(1, 0.0, np.asarray(disc, float).reshape(-1, 4, 4), tuple(cont), np.zeros(3), np.ones(3))
    syms = M.symmetry_transforms(info, step)
    seed_pts = c + rng.uniform(-60, 60, (3, 3))
    pts = np.concatenate([apply(S, seed_pts) for S in syms])
    diameter = float(np.max(np.linalg.norm(pts[:, None] - pts[None], axis=-1)))
    return dataclasses.replace(info, diameter=diameter), syms, pts


def random_pose(rng) -> np.ndarray:
    T = random_rigid(rng, 50.0)
    T[2, 3] += 1000.0  # well in front of the camera: every projection is finite
    return T


K_LMO = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("kind", ["box", "prism", "cylinder", "capped_cylinder"])
@FEW
@given(seed=seeds, step=st.sampled_from([0.05, 0.2, 0.5]))
def test_mssd_mspd_are_invariant_to_object_symmetries(kind, seed, step):
    """bop_toolkit's default step (0.01, 315 angles) is checked against scipy in test_metrics;
    coarser steps keep this fast, and the properties hold for any step."""
    rng = np.random.default_rng(seed)
    info, syms, pts = symmetric_object(kind, rng, step)
    T_gt, T_est = random_pose(rng), random_pose(rng)
    T_est[:3, 3] = T_gt[:3, 3] + rng.normal(0, 10, 3)  # a nearby estimate
    S = syms[rng.integers(len(syms), size=6)]  # some of the object's symmetries
    scale = 1e-9 * (info.diameter + 1000.0)

    def errors(T_e):
        Te = np.broadcast_to(T_e, (len(S),) + T_e.shape[-2:]) if T_e.ndim == 2 else T_e
        Tg = np.broadcast_to(T_gt, Te.shape)
        return (M.mssd(Te[:, :3, :3], Te[:, :3, 3], Tg[:, :3, :3], Tg[:, :3, 3], pts, syms),
                M.mspd(Te[:, :3, :3], Te[:, :3, 3], Tg[:, :3, :3], Tg[:, :3, 3], K_LMO, pts, syms))

    # the GT pose composed with any symmetry is a perfect estimate
    e_sd, e_pd = errors(T_gt @ S)
    np.testing.assert_allclose(e_sd, 0.0, atol=1e-6 * info.diameter)
    np.testing.assert_allclose(e_pd, 0.0, atol=1e-6)
    # an estimate and the estimate composed with a symmetry have the same error
    ref_sd, ref_pd = errors(T_est)
    got_sd, got_pd = errors(T_est @ S)
    assert np.all(ref_sd > 0)
    np.testing.assert_allclose(got_sd, ref_sd, rtol=1e-9, atol=scale)
    np.testing.assert_allclose(got_pd, ref_pd, rtol=1e-9, atol=1e-9)
    # the convex-hull shortcut gives the same MSSD
    hull = M.hull_points(pts)
    np.testing.assert_allclose(M.mssd(T_est[:3, :3], T_est[:3, 3], T_gt[:3, :3], T_gt[:3, 3], hull, syms),
                               ref_sd[0], rtol=1e-12)
    if not info.symmetries_continuous:
        return
    # off the discretisation grid: at most the chord of half a step (ceil(pi / step) angles)
    n = math.ceil(math.pi / step)
    angle = (rng.integers(n) + rng.uniform(0.05, 0.95)) * 2 * math.pi / n
    axis, offset = info.symmetries_continuous[0]
    S_off = make_transform(rot("z", angle), offset - rot("z", angle) @ offset)
    r_max = np.max(np.linalg.norm((pts - offset)[:, :2], axis=1))  # distance from the axis
    T_off = T_gt @ S_off
    e_off = M.mssd(T_off[:3, :3], T_off[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts, syms)
    assert 0 < e_off <= 2 * r_max * math.sin(math.pi / n / 2) * (1 + 1e-9)
    # which is what the step means: about step / 2 of the diameter (the rim is <= d / 2 off the axis)
    assert e_off <= step / 2 * info.diameter * 1.01

