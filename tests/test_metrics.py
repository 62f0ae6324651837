"""Pose errors (geo6dpose.bop.metrics) against hand-checkable cases and independent references:
scipy rotations, a per-pair / per-symmetry loop written from the BOP definitions, and analytic
depth images of planes for VSD."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geo6dpose.bop import metrics as M
from geo6dpose.bop.dataset import ModelInfo
from geo6dpose.geometry import depth_to_points
from geo6dpose.mesh import Mesh


def info(disc=(), cont=()) -> ModelInfo:
    return ModelInfo(1, 100.0, np.asarray(disc, float).reshape(-1, 4, 4), tuple(cont),
                     np.zeros(3), np.ones(3))


def rot_z(a: float) -> np.ndarray:
    return Rotation.from_euler("z", a).as_matrix()


def transform(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


@pytest.fixture
def cloud(rng) -> np.ndarray:
    return rng.uniform(-50, 50, size=(500, 3))


# ---- symmetries --------------------------------------------------------------------------------


def test_discrete_symmetries_start_with_identity():
    flip = transform(rot_z(np.pi), [1.0, 2.0, 0.0])
    syms = M.symmetry_transforms(info(disc=[flip]))
    assert syms.shape == (2, 4, 4)
    np.testing.assert_array_equal(syms[0], np.eye(4))
    np.testing.assert_array_equal(syms[1], flip)


def test_continuous_symmetry_discretisation_matches_scipy():
    axis, offset = np.array([0.0, 2.0, 2.0]), np.array([10.0, 0.0, 5.0])
    syms = M.symmetry_transforms(info(cont=[(axis, offset)]))
    assert syms.shape == (315, 4, 4)  # ceil(pi / 0.01)
    angles = np.arange(315) * 2 * np.pi / 315
    R_ref = Rotation.from_rotvec(angles[:, None] * axis / np.linalg.norm(axis)).as_matrix()
    np.testing.assert_allclose(syms[:, :3, :3], R_ref, atol=1e-12)
    # every transform fixes the points of the axis line through `offset`
    on_axis = offset + 3.7 * axis
    moved = syms[:, :3, :3] @ on_axis + syms[:, :3, 3]
    np.testing.assert_allclose(moved, np.broadcast_to(on_axis, moved.shape), atol=1e-9)


def test_discrete_and_continuous_combine_as_cont_times_disc():
    flip = transform(Rotation.from_euler("x", np.pi).as_matrix(), [0.0, 0.0, 4.0])
    syms = M.symmetry_transforms(info(disc=[flip], cont=[([0, 0, 1.0], [0, 0, 0.0])]))
    assert syms.shape == (630, 4, 4)
    cont = M.symmetry_transforms(info(cont=[([0, 0, 1.0], [0, 0, 0.0])]))
    np.testing.assert_allclose(syms[:315], cont)
    np.testing.assert_allclose(syms[315 + 7], cont[7] @ flip, atol=1e-12)


# ---- MSSD / MSPD: hand-checkable cases ----------------------------------------------------------


def test_identity_gives_zero_errors(cloud):
    R, t = rot_z(0.3), np.array([10.0, -20.0, 800.0])
    syms = np.eye(4)[None]
    assert M.mssd(R, t, R, t, cloud, syms) == pytest.approx(0.0, abs=1e-9)
    assert M.mspd(R, t, R, t, K, cloud, syms) == pytest.approx(0.0, abs=1e-9)


def test_mssd_of_pure_translation_is_its_norm(cloud):
    R, t = rot_z(1.1), np.array([0.0, 0.0, 900.0])
    dt = np.array([3.0, -4.0, 12.0])  # norm 13
    assert M.mssd(R, t + dt, R, t, cloud, np.eye(4)[None]) == pytest.approx(13.0, abs=1e-9)


def test_mssd_pre_check_gives_inf_when_spheres_do_not_overlap(cloud):
    R, t = np.eye(3), np.array([0.0, 0.0, 900.0])
    e = M.mssd(np.stack([R, R]), np.stack([t + [99.0, 0, 0], t + [100.0, 0, 0]]), np.stack([R, R]),
               np.stack([t, t]), cloud, np.eye(4)[None], diameter=100.0)
    assert e[0] == pytest.approx(99.0) and np.isinf(e[1])


def test_symmetric_object_rotated_by_its_symmetry_has_zero_mssd(rng):
    box = rng.uniform(-1, 1, size=(400, 3)) * [40.0, 20.0, 10.0]
    box = np.concatenate([box, box * [-1, -1, 1]])  # symmetric under 180 deg about z
    R_gt, t_gt = Rotation.random(random_state=1).as_matrix(), np.array([30.0, 10.0, 700.0])
    R_est = R_gt @ rot_z(np.pi)
    sym = transform(rot_z(np.pi), np.zeros(3))
    assert M.mssd(R_est, t_gt, R_gt, t_gt, box, M.symmetry_transforms(info(disc=[sym]))) < 1e-9
    assert M.mssd(R_est, t_gt, R_gt, t_gt, box, np.eye(4)[None]) > 40.0  # without it: far off


def test_continuous_symmetry_mssd_is_zero_on_grid_and_small_between(rng):
    ang = rng.uniform(0, 2 * np.pi, 600)
    r = 30.0
    cyl = np.stack([r * np.cos(ang), r * np.sin(ang), rng.uniform(-40, 40, 600)], 1)
    syms = M.symmetry_transforms(info(cont=[([0, 0, 1.0], [0, 0, 0.0])]))
    R_gt, t_gt = Rotation.random(random_state=2).as_matrix(), np.array([0.0, 0.0, 600.0])
    step = 2 * np.pi / 315
    on_grid = M.mssd(R_gt @ rot_z(17 * step), t_gt, R_gt, t_gt, cyl, syms)
    between = M.mssd(R_gt @ rot_z(17.5 * step), t_gt, R_gt, t_gt, cyl, syms)
    assert on_grid < 1e-9
    assert 0 < between <= 2 * r * np.sin(step / 4) + 1e-9  # chord of half a step


def test_mspd_of_translation_along_x_in_pixels(cloud):
    t = np.array([0.0, 0.0, 1000.0])
    dx = 7.0
    e = M.mspd(np.eye(3), t + [dx, 0, 0], np.eye(3), t, K, cloud, np.eye(4)[None])
    # every point moves by fx dx / Z along u, the nearest point the most
    assert e == pytest.approx(K[0, 0] * dx / (cloud[:, 2] + t[2]).min(), rel=1e-9)


# ---- MSSD / MSPD: vectorised vs a loop written from the definitions -----------------------------


def naive_errors(R_e, t_e, R_g, t_g, Kmat, pts, syms):
    """bop_toolkit's pose_error.mssd / mspd: one pair, one symmetry at a time."""
    def proj(R, t):
        h = (Kmat @ (pts @ R.T + t).T).T
        return h[:, :2] / h[:, 2:]

    mssd, mspd = [], []
    for S in syms:
        R_s, t_s = R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g
        mssd.append(np.linalg.norm((pts @ R_e.T + t_e) - (pts @ R_s.T + t_s), axis=1).max())
        mspd.append(np.linalg.norm(proj(R_e, t_e) - proj(R_s, t_s), axis=1).max())
    return min(mssd), min(mspd)


@pytest.mark.parametrize("n_disc, n_cont", [(0, 0), (1, 0), (1, 1)])
def test_vectorised_errors_match_the_definitions(rng, cloud, n_disc, n_cont, device):
    disc = [transform(rot_z(np.pi), [2.0, 1.0, 0.0])] * n_disc
    cont = [([0.2, 0.1, 1.0], [1.0, 2.0, 3.0])] * n_cont
    syms = M.symmetry_transforms(info(disc, cont))
    n = 6
    R_g = Rotation.random(n, random_state=3).as_matrix()
    R_e = (Rotation.from_matrix(R_g) * Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3)))).as_matrix()
    t_g = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(600, 1200, n)]
    t_e = t_g + rng.normal(0, 15, (n, 3))
    ref = np.array([naive_errors(R_e[i], t_e[i], R_g[i], t_g[i], K, cloud, syms) for i in range(n)])
    args = [torch.as_tensor(a, device=device) for a in (R_e, t_e, R_g, t_g)]
    e_mssd = M.mssd(*args, cloud, syms)
    e_mspd = M.mspd(*args, K, cloud, syms)
    assert isinstance(e_mssd, torch.Tensor) and e_mssd.device.type == device
    np.testing.assert_allclose(e_mssd.cpu().numpy(), ref[:, 0], rtol=1e-9)
    np.testing.assert_allclose(e_mspd.cpu().numpy(), ref[:, 1], rtol=1e-9)
    # numpy in, numpy out; hull vertices give the same MSSD as all points
    hull = M.hull_points(cloud)
    assert len(hull) < len(cloud)
    np.testing.assert_allclose(M.mssd(R_e, t_e, R_g, t_g, hull, syms), ref[:, 0], rtol=1e-12)


def test_errors_keep_leading_batch_dims(cloud):
    R = np.broadcast_to(np.eye(3), (2, 3, 3, 3))
    t = np.broadcast_to([0.0, 0.0, 800.0], (2, 3, 3))
    assert M.mssd(R, t, R, t, cloud, np.eye(4)[None]).shape == (2, 3)
    assert M.mspd(R, t, R, t, K, cloud, np.eye(4)[None]).shape == (2, 3)


# ---- VSD building blocks -----------------------------------------------------------------------


def test_sphere_projection_overlap_by_hand():
    # centres at z = 1000 project 0.1 apart on z = 1; threshold radius * (1/1000 + 1/1000)
    a, b = np.array([0.0, 0.0, 1000.0]), np.array([100.0, 0.0, 1000.0])
    assert M.sphere_projections_overlap(a, b, radius=50.1)
    assert not M.sphere_projections_overlap(a, b, radius=50.0)
    assert not M.sphere_projections_overlap(a, np.array([0.0, 0.0, 0.0]), radius=1e6)


def test_depth_to_distance_is_the_norm_of_the_backprojected_point(rng):
    depth = rng.uniform(500, 1500, (6, 8)).astype(np.float32)
    depth[2, 3] = 0
    ref = np.linalg.norm(depth_to_points(depth.astype(np.float64), K), axis=-1)
    np.testing.assert_allclose(M.depth_to_distance(depth, K), ref, rtol=1e-12)
    assert M.depth_to_distance(depth, K)[2, 3] == 0


def test_visibility_masks_by_hand():
    test = np.array([[1000.0, 1000.0, 0.0, 1000.0, 1000.0]])
    gt = np.array([[1010.0, 1016.0, 1200.0, 0.0, 1000.0]])
    # within delta, beyond delta, missing measurement, not rendered, exact
    np.testing.assert_array_equal(M.visib_mask_gt(test, gt, 15.0), [[True, False, True, False, True]])
    est = np.array([[1100.0, 1100.0, 0.0, 1005.0, 0.0]])
    v_gt = M.visib_mask_gt(test, gt, 15.0)
    # own test fails at 0, 1; pixel 0 is visible in GT and covered by est -> visible
    np.testing.assert_array_equal(M.visib_mask_est(test, est, v_gt, 15.0),
                                  [[True, False, False, True, False]])


def test_vsd_from_distances_by_hand():
    test = np.full((1, 4), 1000.0)
    gt = np.array([[1000.0, 1000.0, 1000.0, 0.0]])
    est = np.array([[1000.0, 1004.0, 0.0, 1000.0]])
    # visib_gt = px 0..2, visib_est = px 0, 1, 3 -> inter {0, 1}, union {0..3}; |d| = 0, 4 (mm)
    e = M.vsd_from_distances(test, est, gt, delta=15.0, diameter=40.0, taus=[0.05, 0.1, 0.2])
    # tau * 40 = 2, 4, 8 mm: px 1 costs at tau 0.05 and 0.1 (>=), not at 0.2
    np.testing.assert_allclose(e, [(1 + 2) / 4, (1 + 2) / 4, 2 / 4])
    zeros = np.zeros((1, 4))
    np.testing.assert_array_equal(M.vsd_from_distances(test, zeros, zeros, 15.0, 40.0), np.ones(10))


# ---- VSD with rendering, against analytic images of planes ---------------------------------------


KP = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])
W, H = 64, 48


def square(a: float) -> Mesh:
    """A square in the object's z = 0 plane, its triangles facing -z (towards the camera)."""
    v = np.array([[-a, -a, 0.0], [a, -a, 0.0], [a, a, 0.0], [-a, a, 0.0]])
    return Mesh(v, np.array([[0, 2, 1], [0, 3, 2]]))


@pytest.fixture(scope="module")
def renderer():
    from geo6dpose.render import Renderer

    r = Renderer(W, H)
    yield r
    r.close()


def test_vsd_identity_is_zero(renderer):
    t = np.array([5.0, 5.0, 1000.0])
    depth = renderer.render([square(100.0)], transform(np.eye(3), t)[None], KP, depth_only=True).depth
    e = M.vsd(np.eye(3), t, np.eye(3), t, depth, KP, square(100.0), diameter=283.0, renderer=renderer)
    np.testing.assert_array_equal(e, np.zeros(10))


def test_vsd_of_a_lateral_shift_is_the_mask_complement(renderer):
    # A 200 mm square at z = 1000 covers pixel centres u, v in (22.5, 42.5) -> 20 x 20 pixels.
    # Shifted by 30 mm = 3 px it overlaps 17 columns of a 23-column union; the scene depth is the
    # square itself (analytic), and 0 (missing) elsewhere, so both masks are fully visible.
    t = np.array([5.0, 5.0, 1000.0])
    depth = np.zeros((H, W), np.float32)
    depth[23:43, 23:43] = 1000.0
    e = M.vsd(np.eye(3), t + [30.0, 0, 0], np.eye(3), t, depth, KP, square(100.0), diameter=283.0,
              renderer=renderer)
    np.testing.assert_allclose(e, np.full(10, 6 / 23), atol=1e-12)


def test_vsd_of_a_depth_shift_counts_pixels_by_ray_length(renderer):
    # A plane filling the image at z = 1000, estimate 10 mm farther: along the ray of pixel (u, v)
    # the distances differ by 10 * s, s = |(x, y, 1)|; cost at tau iff 10 s / diameter >= tau.
    plane, dz, diameter = square(5000.0), 10.0, 190.0
    t = np.array([0.0, 0.0, 1000.0])
    depth = np.full((H, W), 1000.0, np.float32)
    taus = np.array([0.05, 0.054, 0.055, 0.1])
    e = M.vsd(np.eye(3), t + [0, 0, dz], np.eye(3), t, depth, KP, plane, diameter, taus=taus,
              renderer=renderer)
    v, u = np.mgrid[0:H, 0:W]
    s = np.sqrt(1 + ((u - KP[0, 2]) / KP[0, 0]) ** 2 + ((v - KP[1, 2]) / KP[1, 1]) ** 2)
    expected = [(dz * s / diameter >= tau).mean() for tau in taus]
    assert 0 < expected[1] < 1 and 0 < expected[2] < 1  # the two middle taus split the image
    np.testing.assert_allclose(e, expected, atol=0.01)  # depth-buffer rounding may flip edge pixels


def test_vsd_pre_check_gives_ones_without_rendering():
    t = np.array([0.0, 0.0, 1000.0])
    e = M.vsd(np.eye(3), t + [500.0, 0, 0], np.eye(3), t, np.zeros((H, W), np.float32), KP,
              square(10.0), diameter=28.0, renderer=object())  # a renderer that cannot render
    np.testing.assert_array_equal(e, np.ones(10))


# ---- inputs, dtypes, devices and chunking of the torch paths (mutation testing) ------------------


def test_rotation_about_an_oblique_axis_matches_scipy():
    # every axis component non-zero, so each entry of the skew matrix matters
    axis, angles = np.array([0.6, -0.3, 0.74]), np.array([0.0, 0.4, 2.5, -1.3])

    def ref(a):
        a = np.asarray(a, np.float64)
        return Rotation.from_rotvec(angles[:, None] * a / np.linalg.norm(a)).as_matrix()

    np.testing.assert_allclose(M.rotation_about_axis(angles, axis), ref(axis), atol=1e-14)
    # a float32 axis is normalised in float64 (float32 normalisation is off by ~1e-8)
    a32 = axis.astype(np.float32)
    np.testing.assert_allclose(M.rotation_about_axis(angles, a32), ref(a32), atol=1e-14)


def test_hull_points_of_a_cube_are_its_corners():
    corners = np.array([[x, y, z] for x in (0, 10) for y in (0, 10) for z in (0, 10)])
    pts = np.concatenate([[[5, 5, 5], [2, 3, 4]], corners, [[9, 1, 1]]])  # integers
    for p in (pts, pts.astype(np.float32)):
        hull = M.hull_points(p)
        assert hull.dtype == np.float64
        assert sorted(map(tuple, hull)) == sorted(map(tuple, corners.astype(np.float64)))
    flat = M.hull_points(pts * [1, 1, 0])  # planar: no 3-D hull, every point is kept
    assert flat.dtype == np.float64
    np.testing.assert_array_equal(flat, pts * [1, 1, 0])


def _pose_pairs(rng, n):
    R_g = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    R_e = (Rotation.from_matrix(R_g) * Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3)))).as_matrix()
    t_g = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(600, 1200, n)]
    return R_e, t_g + rng.normal(0, 15, (n, 3)), R_g, t_g


def test_float32_inputs_are_evaluated_in_float64(rng, cloud):
    syms = M.symmetry_transforms(info([transform(rot_z(np.pi), [2.0, 1.0, 0.0])]))
    pairs32 = [a.astype(np.float32) for a in _pose_pairs(rng, 3)]
    pts32 = cloud.astype(np.float32)
    # the reference sees the same (float32-rounded) numbers in float64
    pts64 = pts32.astype(np.float64)
    ref = np.array([naive_errors(*(a[i].astype(np.float64) for a in pairs32), K, pts64, syms)
                    for i in range(3)])
    for args in (pairs32, [torch.from_numpy(a) for a in pairs32]):
        e_mssd, e_mspd = M.mssd(*args, pts32, syms), M.mspd(*args, K, pts32, syms)
        for e, r in ((e_mssd, ref[:, 0]), (e_mspd, ref[:, 1])):
            # numpy in, numpy out; tensor in, tensor out; float64 either way
            assert isinstance(e, type(args[0]))
            assert e.dtype == (torch.float64 if isinstance(e, torch.Tensor) else np.float64)
            np.testing.assert_allclose(np.asarray(e), r, rtol=1e-9)


def test_device_argument_and_mixed_inputs(rng, cloud, device):
    # numpy inputs with an explicit device, CPU tensors moved to it, and a single tensor input
    # (R_est) whose device is taken: the values are those of the definitions in every case.
    syms = M.symmetry_transforms(info([transform(rot_z(np.pi), [2.0, 1.0, 0.0])]))
    pairs = _pose_pairs(rng, 3)
    ref = np.array([naive_errors(*(a[i] for a in pairs), K, cloud, syms) for i in range(3)])
    cpu = [torch.from_numpy(a) for a in pairs]
    on_dev = [torch.as_tensor(pairs[0], device=device), *pairs[1:]]
    for args, kw, out_device in ((pairs, {"device": device}, None),
                                 (pairs, {"device": torch.device(device)}, None),
                                 (cpu, {"device": device}, device),
                                 (on_dev, {}, device)):
        for e, r in ((M.mssd(*args, cloud, syms, **kw), ref[:, 0]),
                     (M.mspd(*args, K, cloud, syms, **kw), ref[:, 1])):
            if out_device is None:
                assert isinstance(e, np.ndarray)
            else:
                assert isinstance(e, torch.Tensor) and e.device.type == out_device
                e = e.cpu().numpy()
            np.testing.assert_allclose(e, r, rtol=1e-9)


@pytest.mark.parametrize("n_pairs, n_syms, n_pts", [(14, 2, 50), (3, 2, 600), (1500, 1, 1)])
def test_pairs_are_chunked_to_bound_memory(monkeypatch, rng, n_pairs, n_syms, n_pts):
    # Each torch call takes as many pairs as fit in _CHUNK_ELEMENTS points x hypotheses (S for
    # MSSD, 1 + S for MSPD), at least one, and every pair exactly once (a small budget here).
    chunk = 1000
    monkeypatch.setattr(M, "_CHUNK_ELEMENTS", chunk)
    calls = []
    affine = M._affine

    def spy(P, A, b):
        calls.append((P.shape[0], A.shape[0], A.shape[1]))
        return affine(P, A, b)

    monkeypatch.setattr(M, "_affine", spy)
    syms = M.symmetry_transforms(info([transform(rot_z(np.pi), [2.0, 1.0, 0.0])] * (n_syms - 1)))
    pts = rng.uniform(-50, 50, (n_pts, 3))
    pairs = _pose_pairs(rng, n_pairs)
    ref = np.array([naive_errors(*(a[i] for a in pairs), K, pts, syms) for i in range(n_pairs)])
    for col, (fn, hyp) in enumerate(((lambda: M.mssd(*pairs, pts, syms), n_syms),
                                     (lambda: M.mspd(*pairs, K, pts, syms), n_syms + 1))):
        calls.clear()
        np.testing.assert_allclose(fn(), ref[:, col], rtol=1e-9)
        step = max(1, chunk // (hyp * n_pts))
        sizes = [step] * (n_pairs // step) + ([n_pairs % step] if n_pairs % step else [])
        assert calls == [(n_pts, s, hyp) for s in sizes]


# ---- render_distance without rendering: what is drawn, and what is not -------------------------


class RecordingRenderer:
    """Stands in for geo6dpose.render.Renderer (same ``render`` signature): records each call and
    returns a fronto-parallel plane at ``z`` mm, at the requested size or else its own."""

    def __init__(self, width=80, height=60, z=1000.0):
        self.width, self.height, self.z, self.calls = width, height, z, []

    def render(self, meshes, T_cam_from_obj, K, *, width=None, height=None, depth_only=False, **kw):
        self.calls.append({"meshes": list(meshes), "T": np.array(T_cam_from_obj), "K": np.array(K),
                           "depth_only": depth_only})
        w, h = self.width if width is None else width, self.height if height is None else height
        return type("R", (), {"depth": np.full((h, w), self.z, np.float32)})()


def plane_distance(z, Kmat, width, height):
    """Distance image of the plane Z = z: z |(x, y, 1)| along each pixel's ray."""
    v, u = np.mgrid[0:height, 0:width]
    return z * np.sqrt(1 + ((u - Kmat[0, 2]) / Kmat[0, 0]) ** 2 + ((v - Kmat[1, 2]) / Kmat[1, 1]) ** 2)


def test_render_distance_draws_a_rigid_pose_as_given():
    r, mesh = RecordingRenderer(), square(100.0)
    T = transform(Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix(), [5.0, -3.0, 900.0])
    out = M.render_distance(r, mesh, T, KP, W, H)  # the renderer's own size is 80 x 60, not W x H
    assert len(r.calls) == 1 and r.calls[0]["meshes"][0] is mesh and r.calls[0]["depth_only"] is True
    np.testing.assert_array_equal(r.calls[0]["T"], T[None])
    np.testing.assert_array_equal(r.calls[0]["K"], KP)
    assert out.shape == (H, W) and out.dtype == np.float64
    np.testing.assert_allclose(out, plane_distance(1000.0, KP, W, H), rtol=1e-12)


def test_render_distance_applies_a_non_rigid_matrix_to_the_vertices():
    # A shear of 3e-6 is within RIGID_ATOL = 1e-5 (drawn as a rotation); 0.2 is not: then the
    # vertices are moved by R x + t and drawn at the identity (pyrender would re-decompose R).
    mesh = Mesh(square(100.0).vertices, square(100.0).faces, name="sq")
    rot, t = Rotation.from_euler("z", 0.4).as_matrix(), np.array([5.0, -3.0, 900.0])
    for shear, rigid in ((3e-6, True), (0.2, False)):
        R = rot @ np.array([[1.0, shear, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        r = RecordingRenderer()
        M.render_distance(r, mesh, transform(R, t), KP, W, H)
        (call,) = r.calls
        drawn = call["meshes"][0]
        if rigid:
            assert drawn is mesh
            np.testing.assert_array_equal(call["T"], transform(R, t)[None])
        else:
            np.testing.assert_allclose(drawn.vertices, mesh.vertices @ R.T + t, rtol=1e-15)
            np.testing.assert_array_equal(drawn.faces, mesh.faces)
            assert drawn.name == "sq"
            np.testing.assert_array_equal(call["T"], np.eye(4)[None])


@pytest.mark.parametrize("T", [np.full((4, 4), np.nan), transform(np.eye(3), [0.0, np.inf, 1000.0]),
                               np.eye(4)[:3], np.eye(3)])
def test_render_distance_of_an_undrawable_pose_is_empty(T):
    r = RecordingRenderer()
    out = M.render_distance(r, square(10.0), T, KP, W, H)
    assert r.calls == []
    np.testing.assert_array_equal(out, np.zeros((H, W)))


@pytest.mark.parametrize("t, drawn", [((-1e15, 0, 1e3), True), ((-(1e15 - 50), 0, 1e3), True),
                                      ((-(1e15 + 1), 0, 1e3), False), ((1e15 - 100, 0, 1e3), True),
                                      ((1e15 - 99, 0, 1e3), False), ((0, 0, 1e15 - 50), True)])
def test_render_distance_corner_limit(t, drawn):
    # Bounding box x in [0, 100], y in [-50, 50], z = 0: the corner farthest from the camera
    # decides; exactly RENDER_MAX_COORD_MM (1e15 mm) is still drawn.
    v = np.array([[0.0, -50.0, 0.0], [100.0, -50.0, 0.0], [100.0, 50.0, 0.0], [0.0, 50.0, 0.0]])
    assert (np.abs(v + t).max() <= M.RENDER_MAX_COORD_MM) == drawn
    r = RecordingRenderer()
    out = M.render_distance(r, Mesh(v, square(1.0).faces), transform(np.eye(3), t), KP, W, H)
    assert len(r.calls) == int(drawn)
    assert out.shape == (H, W) and (out.any() == drawn)


def test_render_distance_overflowing_pose_is_empty_without_warnings():
    import warnings

    T_add = np.eye(4)
    T_add[:3, :3] *= 1e308
    T_add[:3, 3] = [1e308, 0.0, 1000.0]  # R x + t overflows in the addition
    T_mul = transform(np.eye(3), [0.0, 0.0, 1000.0])
    T_mul[0, :3] = [1e308, 1e308, 0.0]  # ... and in the product
    # a model with an infinite vertex: inf * 0 in the product is invalid (NaN), also silently
    broken = Mesh(np.array([[np.inf, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]), np.array([[0, 1, 2]]))
    for T, mesh in ((T_add, square(2.0)), (T_mul, square(2.0)), (T_mul * 0 + np.eye(4), broken)):
        r = RecordingRenderer()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = M.render_distance(r, mesh, T, KP, W, H)
        assert r.calls == [] and not out.any()


# ---- VSD building blocks: boundaries and bop_toolkit's float32 arithmetic ------------------------


def test_sphere_projection_overlap_edge_cases_without_warnings():
    import warnings

    a, b = np.array([0.0, 0.0, 1000.0]), np.array([100.0, 0.0, 1000.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # z = 0 (x/0, 0/0) and huge ratios are expected, silently
        # z = 1 is a valid depth
        assert M.sphere_projections_overlap([0.0, 0.0, 1.0], [0.0, 0.0, 1.0], radius=1.0)
        # 0.3 < 0.2 (1 + 1/2)
        assert M.sphere_projections_overlap([0.3, 0.0, 1.0], [0.0, 0.0, 2.0], radius=0.2)
        assert not M.sphere_projections_overlap([0.0, 0.0, 0.0], a, radius=1e6)  # 0/0
        assert not M.sphere_projections_overlap(a, [5.0, 0.0, 0.0], radius=1e6)  # 5/0
        assert not M.sphere_projections_overlap([1e308, 0.0, 1e-10], a, radius=1e6)  # overflow: d = inf
    # float32 translations are compared in float64: 100/1000 in float32 (0.1000000015) would miss
    # the threshold 50.0000001 * 2/1000 = 0.1000000002
    for te, tg in ((b.astype(np.float32), a), (a, b.astype(np.float32))):
        assert M.sphere_projections_overlap(te, tg, radius=50.0000001)
        assert not M.sphere_projections_overlap(te, tg, radius=50.0)


def test_visibility_masks_at_the_boundaries():
    # bop_toolkit compares float32 distances with <= delta, and "rendered" means > 0 (not >= 1 mm)
    test = np.array([[1000.0, 1000.0, 999.99999, 1000.0, 0.0]])
    gt = np.array([[1015.0, 1015.00001, 1015.0, 0.5, 0.5]])
    # exactly delta; 15.00001 rounds to 15 in float32; so does 1015 - 999.99999; 0.5 mm rendered
    np.testing.assert_array_equal(M.visib_mask_gt(test, gt, 15.0), [[True, True, True, True, True]])
    # an estimate 0.7 mm behind a 0.2 mm measurement (delta 0.1) is still visible where the GT is
    test_e, est = np.array([[0.2, 0.2]]), np.array([[0.9, 0.9]])
    np.testing.assert_array_equal(M.visib_mask_est(test_e, est, np.array([[True, False]]), 0.1),
                                  [[True, False]])


def test_vsd_counts_occluded_and_near_pixels_of_the_union():
    # px 0: GT occluded (1020 > 1000 + 15), estimate visible (1010) -> union only;
    # px 1: visible in both, |d| = 2 mm; px 2: GT only, 10 mm from the camera (10 / 100 < tau 0.5).
    test = np.array([[1000.0, 1000.0, 0.0]])
    gt = np.array([[1020.0, 1000.0, 10.0]])
    est = np.array([[1010.0, 1002.0, 0.0]])
    e = M.vsd_from_distances(test, est, gt, delta=15.0, diameter=100.0, taus=[0.01, 0.03, 0.5])
    # union 3 px, inter = px 1 (cost iff 2 / 100 >= tau); px 0 and 2 cost at every tau
    np.testing.assert_allclose(e, [3 / 3, 2 / 3, 2 / 3])


@pytest.mark.parametrize("depth", [None, np.zeros((H, W, 1)), np.zeros(W)])
def test_vsd_needs_a_2d_depth_image(depth):
    from geo6dpose.errors import ConfigError

    t = np.array([0.0, 0.0, 1000.0])
    with pytest.raises(ConfigError, match=r"^VSD needs a measured \(HxW\) depth image$"):
        M.vsd(np.eye(3), t, np.eye(3), t, depth, KP, square(10.0), diameter=28.0, renderer=object())


def test_vsd_takes_bop_column_translations():
    # BOP result files store t as 3x1: far apart -> the pre-check answers, nothing is rendered
    t = np.array([[0.0], [0.0], [1000.0]])
    e = M.vsd(np.eye(3), t + [[500.0], [0], [0]], np.eye(3), t, np.zeros((H, W), np.float32), KP,
              square(10.0), diameter=28.0, renderer=object())
    np.testing.assert_array_equal(e, np.ones(10))


def test_vsd_without_a_renderer_creates_one_of_the_image_size(renderer):
    # the lateral-shift case of test_vsd_of_a_lateral_shift_is_the_mask_complement, renderer=None
    # (the module's renderer only initialises the display first, so the new one is cheap)
    t = np.array([5.0, 5.0, 1000.0])
    depth = np.zeros((H, W), np.float32)
    depth[23:43, 23:43] = 1000.0
    e = M.vsd(np.eye(3), t + [30.0, 0, 0], np.eye(3), t, depth, KP, square(100.0), diameter=283.0)
    np.testing.assert_allclose(e, np.full(10, 6 / 23), atol=1e-12)


def test_vsd_pre_check_radius_is_half_the_diameter():
    # centres 30 mm apart at z = 1000: 0.03 on the z = 1 plane > 14 * 2 / 1000 (radius diameter / 2)
    t = np.array([0.0, 0.0, 1000.0])
    e = M.vsd(np.eye(3), t + [30.0, 0, 0], np.eye(3), t, np.zeros((H, W), np.float32), KP,
              square(10.0), diameter=28.0, renderer=object())  # a renderer that cannot render
    np.testing.assert_array_equal(e, np.ones(10))


def test_render_distance_judges_float32_poses_in_float64():
    # A float32 rotation times a 1e-5 shear (found by a seeded search): |R^T R - I| exceeds
    # RIGID_ATOL in float64 but not when R^T R is evaluated in float32.
    R32 = np.array([[0.6812630295753479, 0.30059242248535156, 0.6674795746803284],
                    [0.7134413719177246, -0.47684404253959656, -0.5134338736534119],
                    [0.16395758092403412, 0.8259927034378052, -0.5393112897872925]], np.float32)
    R = R32.astype(np.float64)
    assert not np.allclose(R.T @ R, np.eye(3), atol=M.RIGID_ATOL)  # non-rigid in float64
    T32 = transform(R, [5.0, -3.0, 900.0]).astype(np.float32)
    r, mesh = RecordingRenderer(), square(100.0)
    M.render_distance(r, mesh, T32, KP, W, H)
    (call,) = r.calls
    np.testing.assert_allclose(call["meshes"][0].vertices, mesh.vertices @ R.T + [5.0, -3.0, 900.0],
                               rtol=1e-15)


def test_sphere_projection_overlap_is_vectorised():
    # (N x 3) pairs, one answer each; centres on the same ray overlap however far off-axis
    t_e = np.array([[100.0, 0.0, 1000.0], [0.0, 0.0, 1000.0], [300.0, 200.0, 2000.0]])
    t_g = np.array([[100.0, 0.0, 1000.0], [100.0, 0.0, 1000.0], [150.0, 100.0, 1000.0]])
    np.testing.assert_array_equal(M.sphere_projections_overlap(t_e, t_g, radius=1.0), [True, False, True])
    np.testing.assert_array_equal(M.sphere_projections_overlap(t_e, t_g, radius=50.1), [True, True, True])
