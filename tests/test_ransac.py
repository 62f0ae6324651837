"""Kabsch vs scipy / roma; RANSAC vs a known pose, across backends, and vs open3d."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import roma
import torch
from scipy.spatial.transform import Rotation

from geo6dpose.inference import ransac as rs
from geo6dpose.inference.ransac import kabsch, ransac_kabsch

TOL = {np.float32: 2e-4, np.float64: 1e-9}


def random_problem(rng, shape, noise=1.0, dtype=np.float64):
    """src (shape x N x 3), dst = R src + t + noise, with the true R, t."""
    R = Rotation.random(int(np.prod(shape[:-1])), random_state=int(rng.integers(1 << 30))).as_matrix()
    R = R.reshape(shape[:-1] + (3, 3))
    t = rng.normal(0, 200, shape[:-1] + (3,))
    src = rng.normal(0, 50, shape + (3,))
    dst = np.einsum("...ij,...nj->...ni", R, src) + t[..., None, :] + rng.normal(0, noise, shape + (3,))
    return src.astype(dtype), dst.astype(dtype), R, t


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_kabsch_matches_scipy_align_vectors(dtype):
    rng = np.random.default_rng(0)
    src, dst, _, _ = random_problem(rng, (4, 3, 20), noise=5.0, dtype=dtype)
    w = rng.uniform(0.1, 2.0, (4, 3, 20)).astype(dtype)
    for weights in (None, w):
        R, t = kabsch(src, dst, weights)
        assert R.dtype == dtype and R.shape == (4, 3, 3, 3) and t.shape == (4, 3, 3)
        for i in np.ndindex(4, 3):
            ww = np.ones(20) if weights is None else weights[i].astype(np.float64)
            s, d = src[i].astype(np.float64), dst[i].astype(np.float64)
            cs, cd = np.average(s, 0, ww), np.average(d, 0, ww)
            R_ref = Rotation.align_vectors(d - cd, s - cs, weights=ww)[0].as_matrix()
            np.testing.assert_allclose(R[i], R_ref, atol=TOL[dtype])
            np.testing.assert_allclose(t[i], cd - R_ref @ cs, atol=TOL[dtype] * 500)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kabsch_torch_matches_roma(dtype, device):
    rng = np.random.default_rng(1)
    src, dst, _, _ = random_problem(rng, (6, 30), noise=3.0)
    s = torch.tensor(src, dtype=dtype, device=device)
    d = torch.tensor(dst, dtype=dtype, device=device)
    w = torch.rand(6, 30, generator=torch.Generator().manual_seed(0), dtype=dtype).to(device) + 0.1
    for weights in (None, w):
        R, t = kabsch(s, d, weights)
        R_ref, t_ref = roma.rigid_points_registration(s, d, weights=weights)
        tol = 1e-3 if dtype == torch.float32 else 1e-9
        torch.testing.assert_close(R, R_ref, atol=tol, rtol=0)
        torch.testing.assert_close(t, t_ref, atol=tol * 500, rtol=0)
        assert R.dtype == dtype and R.device.type == torch.device(device).type


def test_kabsch_fixes_reflections():
    rng = np.random.default_rng(2)
    src = rng.normal(0, 10, (50, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])  # best orthogonal fit is a reflection
    R, _ = kabsch(src, mirrored)
    assert np.isclose(np.linalg.det(R), 1.0)
    R_ref = Rotation.align_vectors(mirrored - mirrored.mean(0), src - src.mean(0))[0].as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-9)


def test_numba_closed_form_fits_equal_svd_kabsch():
    """The kernel's 3-point closed form and its Jacobi N-point fit equal the SVD solution."""
    rng = np.random.default_rng(3)
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    for n in (3, 3, 3, 7, 40):
        for _ in range(50):
            src, dst, _, _ = random_problem(rng, (n,), noise=10.0)
            R_ref, t_ref = kabsch(src, dst)
            if n == 3:
                assert rs._fit3(src, dst, 0, 1, 2, R, t)
            else:
                assert rs._fit(src, dst, np.arange(n), n, R, t, work)
            np.testing.assert_allclose(R, R_ref, atol=1e-8)
            np.testing.assert_allclose(t, t_ref, atol=1e-6)


def outlier_problem(rng, B=6, N=160, outlier_fraction=0.5, noise=0.5, n_pad=20):
    src, dst, R, t = random_problem(rng, (B, N), noise=noise)
    out = rng.random((B, N)) < outlier_fraction
    # outliers moved 20-150 mm away: no correspondence sits near the threshold (well-posed)
    step = rng.normal(size=(out.sum(), 3))
    dst[out] += step / np.linalg.norm(step, axis=1, keepdims=True) * rng.uniform(20, 150, (out.sum(), 1))
    valid = np.ones((B, N), bool)
    valid[:, N - n_pad:] = False
    dst[:, N - n_pad:] = 1e6  # padding must never become an inlier
    return src, dst, valid, R, t, ~out & valid


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_ransac_recovers_pose_with_half_outliers(backend):
    rng = np.random.default_rng(4)
    src, dst, valid, R, t, inl = outlier_problem(rng)
    res = ransac_kabsch(src, dst, valid, 5.0, iterations=1000, backend=backend)
    assert res.valid.all()
    np.testing.assert_array_equal(res.inlier_mask, inl)
    np.testing.assert_array_equal(res.n_inliers, inl.sum(1))
    np.testing.assert_allclose(res.T_scene_from_model[:, :3, :3], R, atol=5e-3)
    np.testing.assert_allclose(res.T_scene_from_model[:, :3, 3], t, atol=0.5)
    again = ransac_kabsch(src, dst, valid, 5.0, iterations=1000, backend=backend)
    np.testing.assert_array_equal(again.T_scene_from_model, res.T_scene_from_model)  # seeded


def test_backends_agree_and_torch_runs_on_device(device):
    rng = np.random.default_rng(5)
    src, dst, valid, _, _, _ = outlier_problem(rng, B=8, N=120, outlier_fraction=0.4, noise=0.4)
    thr = np.linspace(3.0, 6.0, 8)
    a = ransac_kabsch(src, dst, valid, thr, backend="numba")
    b = ransac_kabsch(torch.tensor(src, device=device), torch.tensor(dst, device=device),
                      torch.tensor(valid, device=device), torch.tensor(thr, device=device),
                      backend="torch")
    assert b.T_scene_from_model.device.type == torch.device(device).type
    np.testing.assert_array_equal(b.inlier_mask.cpu().numpy(), a.inlier_mask)
    np.testing.assert_array_equal(b.n_inliers.cpu().numpy(), a.n_inliers)
    np.testing.assert_allclose(b.T_scene_from_model.cpu().numpy(), a.T_scene_from_model, atol=1e-6)


def test_torch_input_on_numba_backend_returns_torch():
    rng = np.random.default_rng(6)
    src, dst, valid, _, _, inl = outlier_problem(rng, B=2)
    res = ransac_kabsch(torch.tensor(src, dtype=torch.float32), torch.tensor(dst, dtype=torch.float32),
                        torch.tensor(valid), 5.0, backend="numba")
    assert isinstance(res.T_scene_from_model, torch.Tensor) and res.T_scene_from_model.dtype == torch.float32
    assert torch.equal(res.inlier_mask, torch.tensor(inl))


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_degenerate_inputs_are_invalid_not_crashes(backend):
    N = 30
    line = np.zeros((N, 3))
    line[:, 0] = np.arange(N) * 5.0
    same = np.ones((N, 3)) * 7.0
    src = np.stack([line, same, line, line])
    dst = np.stack([line + 100, same, line, np.zeros((N, 3))])
    valid = np.ones((4, N), bool)
    valid[2, 2:] = False  # only two valid correspondences
    valid[3] = False  # none
    res = ransac_kabsch(src, dst, valid, 5.0, iterations=200, backend=backend)
    assert not res.valid.any()
    np.testing.assert_array_equal(res.T_scene_from_model[:, :3, :3], np.broadcast_to(np.eye(3), (4, 3, 3)))
    assert np.isfinite(res.T_scene_from_model).all()


def _open3d_inliers(o3d, src, dst, thr, iterations):
    """Inliers (recounted with our criterion) of open3d's RANSAC pose on the same correspondences."""
    reg = o3d.pipelines.registration
    out = []
    for b in range(len(src)):
        ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src[b]))
        pd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst[b]))
        corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(src[b]))] * 2, 1))
        r = reg.registration_ransac_based_on_correspondence(
            ps, pd, corr, thr, reg.TransformationEstimationPointToPoint(False), 3, [],
            reg.RANSACConvergenceCriteria(iterations, 1.0))  # confidence 1: no early stop
        T = np.asarray(r.transformation)
        out.append(int((np.linalg.norm(src[b] @ T[:3, :3].T + T[:3, 3] - dst[b], axis=1) < thr).sum()))
    return np.array(out)


@pytest.mark.parametrize("noise, slack", [(0.5, 0), (2.0, 2)])
def test_open3d_same_or_better_inlier_count(noise, slack):
    """Same correspondences, same 1000 iterations, 70% outliers: at least open3d's inlier count.

    With noise 2 mm against tau = 5 mm many inliers sit near the threshold and both randomised
    searches land on slightly different local optima, so a single problem may lose by ``slack``;
    the total must not.
    """
    o3d = pytest.importorskip("open3d", reason="open3d 0.20 needs libusb-1.0-0 (apt-get install -y libusb-1.0-0)")
    o3d.utility.random.seed(0)
    rng = np.random.default_rng(7)
    src, dst, valid, _, _, _ = outlier_problem(rng, B=20, N=200, outlier_fraction=0.7, noise=noise, n_pad=0)
    ours = ransac_kabsch(src, dst, valid, 5.0, iterations=1000).n_inliers
    theirs = _open3d_inliers(o3d, src, dst, 5.0, 1000)
    assert ours.sum() >= theirs.sum() and (ours >= theirs - slack).all(), (ours, theirs)


# ------------------------------------------------------------------ contract details (mutation)
def _scipy_fit(src, dst, w=None):
    """Reference weighted rigid fit in float64 (scipy align_vectors on the centred points)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, np.float64)
    cs, cd = np.average(src, 0, w), np.average(dst, 0, w)
    R = Rotation.align_vectors(dst - cd, src - cs, weights=w)[0].as_matrix()
    return R, cd - R @ cs


def test_kabsch_rejects_bad_shapes_with_a_clear_message():
    for s, d in ((np.zeros((5, 3)), np.zeros((6, 3))), (np.zeros((4, 2)), np.zeros((4, 2)))):
        with pytest.raises(ValueError, match=rf"kabsch needs .*got {s.shape}, {d.shape}".replace("(", r"\(")
                           .replace(")", r"\)")):
            kabsch(s, d)
        with pytest.raises(ValueError, match="kabsch needs"):
            kabsch(torch.tensor(s), torch.tensor(d))


def test_kabsch_dtypes_follow_promotion():
    rng = np.random.default_rng(10)
    src, dst, _, _ = random_problem(rng, (12,), noise=1.0)
    f32, f64 = np.float32, np.float64
    cases = [((f32, f32), f32), ((f64, f32), f64), ((f32, f64), f64), ((np.int64, np.int64), f64)]
    for (ds, dd), want in cases:
        s, d = np.round(src).astype(ds), np.round(dst).astype(dd)
        R, t = kabsch(s, d)
        assert R.dtype == want and t.dtype == want, (ds, dd, R.dtype, t.dtype)
        R_ref, t_ref = _scipy_fit(s.astype(f64), d.astype(f64))
        tol = TOL[f32] if want == f32 else 1e-9
        np.testing.assert_allclose(R, R_ref, atol=tol)
        np.testing.assert_allclose(t, t_ref, atol=tol * 500)
    # torch: same dtype as src whatever the weights' dtype
    w64 = torch.rand(12, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.1
    R, t = kabsch(torch.tensor(src, dtype=torch.float32), torch.tensor(dst, dtype=torch.float32), w64)
    assert R.dtype == torch.float32 and t.dtype == torch.float32


def test_kabsch_low_precision_weights_are_normalised_in_float64():
    """float32 weights on float64 points: the fit is the float64 one of those weight values."""
    rng = np.random.default_rng(11)
    src, dst, _, _ = random_problem(rng, (30,), noise=5.0)
    w = rng.uniform(0.1, 2.0, 30).astype(np.float32)
    R, t = kabsch(src, dst, w)
    R_ref, t_ref = _scipy_fit(src, dst, w)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=5e-7)


def test_kabsch_float32_far_from_origin_matches_float64_reference():
    """Camera-frame points metres away, float32: the fit centres before the cross-covariance."""
    rng = np.random.default_rng(12)
    R_true = Rotation.random(random_state=1).as_matrix()
    src = rng.normal(0, 30, (40, 3)) + np.array([3000.0, -2000.0, 5000.0])
    dst = src @ R_true.T + np.array([100.0, 200.0, 1500.0]) + rng.normal(0, 1, (40, 3))
    R_ref, _ = _scipy_fit(src, dst)
    R, _ = kabsch(src.astype(np.float32), dst.astype(np.float32))
    np.testing.assert_allclose(R, R_ref, atol=1e-4)
    Rt, _ = kabsch(torch.tensor(src, dtype=torch.float32), torch.tensor(dst, dtype=torch.float32))
    np.testing.assert_allclose(Rt.numpy(), R_ref, atol=1e-4)


def test_kabsch_torch_unbatched_matches_roma():
    rng = np.random.default_rng(13)
    src, dst, _, _ = random_problem(rng, (25,), noise=2.0)
    s, d = torch.tensor(src), torch.tensor(dst)
    R, t = kabsch(s, d)
    R_ref, t_ref = roma.rigid_points_registration(s, d)
    torch.testing.assert_close(R, R_ref, atol=1e-9, rtol=0)
    torch.testing.assert_close(t, t_ref, atol=1e-7, rtol=0)


def test_count_inlier_is_strictly_below_threshold():
    """``||R c + t - d|| < tau``: a residual of exactly tau is an outlier."""
    src = torch.zeros(1, 3, 3, dtype=torch.float64)
    dst = torch.tensor([[[0.0, 0.0, 5.0], [0.0, 4.0, 0.0], [0.0, 0.0, 6.0]]], dtype=torch.float64)
    R, t = torch.eye(3, dtype=torch.float64)[None, None], torch.zeros(1, 1, 3, dtype=torch.float64)
    inl, res = rs._count(R, t, src, dst, torch.ones(1, 3, dtype=torch.bool), torch.tensor([5.0]))
    assert inl.tolist() == [[[False, True, False]]]
    torch.testing.assert_close(res, torch.tensor([[[5.0, 4.0, 6.0]]], dtype=torch.float64))


def _triangle(L, offset=(100.0, -50.0, 20.0)):
    src = np.array([[0.0, 0.0, 0.0], [L, 0.0, 0.0], [0.0, L, 0.0]])
    return src[None], (src + np.array(offset))[None], np.ones((1, 3), bool)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_degenerate_area_threshold_is_exact(backend):
    """A 3-point sample is kept iff its doubled area^2 >= (2 * 0.005 tau^2)^2 (= 1 for tau = 10)."""
    kw = dict(iterations=3, min_inliers=3, backend=backend)
    at = ransac_kabsch(*_triangle(1.0), 10.0, **kw)  # doubled area exactly 1: kept
    assert at.n_inliers.tolist() == [3] and at.valid.all()
    # tau = 5: doubled-area threshold 0.25 mm^2; 5 % above is kept, 5 % below rejected
    above = ransac_kabsch(*_triangle(np.sqrt(0.25 * 1.05)), 5.0, **kw)
    below = ransac_kabsch(*_triangle(np.sqrt(0.25 * 0.95)), 5.0, **kw)
    assert above.n_inliers.tolist() == [3] and below.n_inliers.tolist() == [0]
    np.testing.assert_allclose(above.T_scene_from_model[0, :3, 3], [100.0, -50.0, 20.0], atol=1e-9)
    np.testing.assert_array_equal(below.T_scene_from_model[0], np.eye(4))


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_degenerate_problems_next_to_a_good_one(backend):
    """Per-problem degeneracy: collinear, coincident or < 3 valid rows give 0 inliers, identity."""
    rng = np.random.default_rng(14)
    N = 30
    good_s, good_d, R, t = random_problem(rng, (N,), noise=0.0)
    line = np.zeros((N, 3))
    line[:, 0], line[:, 1], line[:, 2] = np.arange(N) * 5.0, 100.0, 30.0  # off the origin
    same = np.tile([7.0, -3.0, 40.0], (N, 1))
    src = np.stack([good_s, line, same, good_s])
    dst = np.stack([good_d, line + [10.0, 20.0, 30.0], same + 5.0, good_d])  # row 3: rigid copy
    valid = np.ones((4, N), bool)
    valid[3, 2:] = False  # only two valid rows; the (rigid) padding must not be sampled
    res = ransac_kabsch(src, dst, valid, 5.0, iterations=200, backend=backend)
    assert np.asarray(res.n_inliers).tolist() == [N, 0, 0, 0]
    assert np.asarray(res.valid).tolist() == [True, False, False, False]
    assert not np.asarray(res.inlier_mask)[1:].any()
    np.testing.assert_array_equal(res.T_scene_from_model[1:], np.broadcast_to(np.eye(4), (3, 4, 4)))
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R, atol=1e-9)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_planar_object_turned_upside_down(backend):
    """Coplanar points whose normal flips (half turn about x) are a well-posed problem."""
    rng = np.random.default_rng(15)
    src = np.zeros((1, 20, 3))
    src[0, :, :2] = rng.uniform(-50, 50, (20, 2))
    dst = src * np.array([1.0, -1.0, -1.0]) + np.array([10.0, 20.0, 500.0])
    res = ransac_kabsch(src, dst, np.ones((1, 20), bool), 2.0, iterations=50, backend=backend)
    assert res.n_inliers.tolist() == [20]
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-9)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_lone_inlier_is_reported(backend):
    """A sample whose fit keeps only one point within tau: n_inliers 1, its mask and pose."""
    src = np.array([[[0.0, 0.0, 0.0], [40.0, 0.0, 0.0], [0.0, 40.0, 0.0]]])
    dst = np.array([[[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, 40.0, 0.0]]])  # stretched: no rigid fit
    R_ref, t_ref = _scipy_fit(src[0], dst[0])
    r = np.linalg.norm(src[0] @ R_ref.T + t_ref - dst[0], axis=1)
    assert r[2] < 8.0 < r[:2].min()  # only the third point within tau = 8
    res = ransac_kabsch(src, dst, np.ones((1, 3), bool), 8.0, iterations=5, backend=backend)
    assert res.n_inliers.tolist() == [1] and res.inlier_mask.tolist() == [[False, False, True]]
    assert not res.valid.any()
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R_ref, atol=1e-9)
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, 3], t_ref, atol=1e-7)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_best_sample_is_max_count_then_lowest_mean_residual(backend):
    """6 points, every one of the 20 triples drawn (300 iterations), tau so large (60 mm against
    3 mm noise) that all tie on count: the pose is the triple with the lowest mean residual (brute
    force with scipy)."""
    rng = np.random.default_rng(16)
    B = 4
    src, dst, _, _ = random_problem(rng, (B, 6), noise=3.0)
    res = ransac_kabsch(src, dst, np.ones((B, 6), bool), 60.0, iterations=300, refit=False,
                        backend=backend)
    assert np.asarray(res.n_inliers).tolist() == [6] * B
    for b in range(B):
        fits = [_scipy_fit(src[b, list(tri)], dst[b, list(tri)]) for tri in itertools.combinations(range(6), 3)]
        mean_res = [np.linalg.norm(src[b] @ R.T + t - dst[b], axis=1).mean() for R, t in fits]
        R, t = fits[int(np.argmin(mean_res))]
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, :3], R, atol=1e-8)
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, 3], t, atol=1e-6)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_refit_that_loses_inliers_is_not_kept(backend):
    """10 exact points, 10 at +0.9 tau along x, 2 at -0.95 tau: Kabsch on all 22 inliers moves the
    pose toward the first group and loses the last two, so the 3-point pose stays (per problem)."""
    rng = np.random.default_rng(0)
    tau = 5.0
    s = rng.uniform(-50, 50, (22, 3))
    d = s.copy()
    d[10:20, 0] += 0.9 * tau
    d[20:, 0] -= 0.95 * tau
    R_all, t_all = _scipy_fit(s, d)
    assert (np.linalg.norm(s @ R_all.T + t_all - d, axis=1) >= tau).sum() == 2  # the refit would lose 2
    easy_s, easy_d, _, _ = random_problem(rng, (22,), noise=0.0)
    res = ransac_kabsch(np.stack([s, easy_s]), np.stack([d, easy_d]), np.ones((2, 22), bool), tau,
                        iterations=300, backend=backend)
    assert np.asarray(res.n_inliers).tolist() == [22, 22] and np.asarray(res.inlier_mask).all()


def reference_refit(src, dst, T, mask, tau, fit=None):
    """The documented refit loop from a sample's pose ``T`` (4x4) and inliers ``mask`` (N,):
    Kabsch on the inliers (``fit``, default scipy), recount against ``tau``, keep it unless it
    loses inliers, repeat while the count grows, at most 4 rounds. Returns the final (T, mask)."""
    fit = fit or _scipy_fit
    T = T.copy()
    for _ in range(4):
        if mask.sum() < 3:  # Kabsch needs 3 points: fewer inliers keep the sample's pose
            break
        R, t = fit(src[mask], dst[mask])
        m = np.linalg.norm(src @ R.T + t - dst, axis=1) < tau
        if m.sum() < mask.sum():
            break
        grew = m.sum() > mask.sum()
        T[:3, :3], T[:3, 3], mask = R, t, m
        if not grew:
            break
    return T, mask


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("seed, B, N, noise, iterations", [(1, 8, 40, 2.5, 20), (8, 16, 8, 4.0, 3)])
def test_refit_loop_follows_the_documented_rule(backend, seed, B, N, noise, iterations):
    """Noise near tau. From the best 3-point pose (refit=False, same seed: same samples), the
    documented loop -- Kabsch on the inliers (scipy), recount, keep it unless it loses inliers,
    repeat while the count grows, at most 4 rounds -- gives refit=True's inliers and pose. The
    second case has best samples with exactly 3 inliers (not the sample's own points) that a
    refit turns into 5."""
    rng = np.random.default_rng(seed)
    tau = 5.0
    src, dst, _, _ = random_problem(rng, (B, N), noise=noise)
    valid = np.ones((B, N), bool)
    raw = ransac_kabsch(src, dst, valid, tau, iterations=iterations, refit=False, backend=backend)
    res = ransac_kabsch(src, dst, valid, tau, iterations=iterations, backend=backend)
    for b in range(B):
        T, mask = reference_refit(src[b], dst[b], raw.T_scene_from_model[b], raw.inlier_mask[b], tau)
        np.testing.assert_array_equal(res.inlier_mask[b], mask, err_msg=str(b))
        assert res.n_inliers[b] == mask.sum()
        np.testing.assert_allclose(res.T_scene_from_model[b], T, atol=1e-8, err_msg=str(b))


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_threshold_is_applied_in_float64(backend):
    """tau = 4.7 (not a float32 number): a residual 1e-8 below it is an inlier."""
    rng = np.random.default_rng(18)
    src, dst, R, t = random_problem(rng, (11,), noise=0.0)
    tau = 4.7
    assert float(np.float32(tau)) < tau - 1e-8
    dst[10] += R @ np.array([tau - 1e-8, 0.0, 0.0])
    res = ransac_kabsch(src[None], dst[None], np.ones((1, 11), bool), tau, iterations=400, refit=False,
                        backend=backend)
    assert res.n_inliers.tolist() == [11]
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R, atol=1e-9)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_min_inliers_default_is_six_inclusive(backend):
    rng = np.random.default_rng(19)
    src, dst, _, _ = random_problem(rng, (2, 6), noise=0.0)
    valid = np.ones((2, 6), bool)
    valid[1, 5] = False
    res = ransac_kabsch(src, dst, valid, 2.0, iterations=50, backend=backend)
    assert np.asarray(res.n_inliers).tolist() == [6, 5] and np.asarray(res.valid).tolist() == [True, False]


def test_ransac_rejects_bad_arguments_with_clear_messages():
    from geo6dpose.errors import ConfigError

    s, v = np.zeros((2, 5, 3)), np.ones((2, 5), bool)
    bad = [(np.zeros((2, 5, 2)), np.zeros((2, 5, 2)), v),  # not 3-D points
           (s, np.zeros((2, 4, 3)), v),  # dst shape
           (s, s, np.ones((2, 4), bool)),  # valid shape
           (np.zeros((5, 3)), np.zeros((5, 3)), np.ones((5, 3), bool))]  # not batched
    for a, b, c in bad:
        msg = rf"ransac_kabsch needs .*got {a.shape}, {b.shape}, {c.shape}".replace("(", r"\(").replace(")", r"\)")
        with pytest.raises(ValueError, match=msg):
            ransac_kabsch(a, b, c, 5.0)
    with pytest.raises(ConfigError, match=r"unknown RANSAC backend 'cuda' \(auto, numba, torch\)"):
        ransac_kabsch(s, s, v, 5.0, backend="cuda")
    with pytest.raises(ConfigError, match="RANSAC iterations must be >= 1, got 0"):
        ransac_kabsch(s, s, v, 5.0, iterations=0)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_single_iteration_is_allowed(backend):
    rng = np.random.default_rng(20)
    src, dst, _, _ = random_problem(rng, (1, 10), noise=0.0)
    res = ransac_kabsch(src, dst, np.ones((1, 10), bool), 1.0, iterations=1, backend=backend)
    assert res.n_inliers.tolist() == [10]


@pytest.mark.parametrize("is_torch, backend, want", [(False, "auto", "numba"), (True, "auto", "numba"),
                                                     (False, "numba", "numba"), (False, "torch", "torch"),
                                                     (True, "torch", "torch")])
def test_backend_dispatch_on_cpu(monkeypatch, is_torch, backend, want):
    calls = []
    for name in ("_ransac_numba", "_ransac_torch"):
        real = getattr(rs, name)
        monkeypatch.setattr(rs, name, lambda *a, _r=real, _n=name: calls.append(_n) or _r(*a))
    rng = np.random.default_rng(21)
    src, dst, _, _ = random_problem(rng, (1, 10), noise=0.0)
    valid = np.ones((1, 10), bool)
    if is_torch:
        src, dst, valid = torch.tensor(src), torch.tensor(dst), torch.tensor(valid)
    res = ransac_kabsch(src, dst, valid, 1.0, iterations=10, backend=backend)
    assert calls == ["_" + "ransac_" + want] and int(res.n_inliers[0]) == 10


def test_numba_output_dtypes_and_float64_kernel():
    """numba: T in the input's float dtype (float64 for integers), n_inliers int64, mask bool; the
    kernel runs in float64, so float32 input gives the float64 result of the same values."""
    rng = np.random.default_rng(22)
    src, dst, valid, _, _, _ = outlier_problem(rng, B=2, N=60, n_pad=5)
    s32, d32 = src.astype(np.float32), dst.astype(np.float32)
    r32 = ransac_kabsch(s32, d32, valid, 5.0, iterations=100, refit=False, backend="numba")
    r64 = ransac_kabsch(s32.astype(np.float64), d32.astype(np.float64), valid, 5.0, iterations=100,
                        refit=False, backend="numba")
    assert r32.T_scene_from_model.dtype == np.float32 and r64.T_scene_from_model.dtype == np.float64
    np.testing.assert_array_equal(r32.T_scene_from_model, r64.T_scene_from_model.astype(np.float32))
    for r in (r32, r64):
        assert r.n_inliers.dtype == np.int64 and r.inlier_mask.dtype == np.bool_
    ri = ransac_kabsch(np.round(src).astype(np.int64), np.round(dst).astype(np.int64), valid, 5.0,
                       iterations=50, backend="numba")
    assert ri.T_scene_from_model.dtype == np.float64


def test_torch_backend_casts_dst_and_valid():
    """torch backend: dst in src's dtype, valid as bool (0/1 uint8 accepted), numpy out."""
    rng = np.random.default_rng(23)
    src, dst, valid, _, _, inl = outlier_problem(rng, B=2, N=60, n_pad=5)
    res = ransac_kabsch(src.astype(np.float32), dst, valid.astype(np.uint8), 5.0, iterations=300,
                        backend="torch")
    assert res.T_scene_from_model.dtype == np.float32 and res.inlier_mask.dtype == np.bool_
    np.testing.assert_array_equal(res.inlier_mask, inl)


def test_inputs_that_require_grad_are_accepted():
    rng = np.random.default_rng(24)
    src, dst, valid, _, _, inl = outlier_problem(rng, B=2, N=60, n_pad=5)
    s = torch.tensor(src, requires_grad=True)
    d = torch.tensor(dst, requires_grad=True)
    thr = torch.tensor([5.0, 5.0], dtype=torch.float64, requires_grad=True)
    for backend, th in (("numba", thr), ("numba", torch.tensor([5.0, 5.0])), ("torch", 5.0)):
        res = ransac_kabsch(s, d, torch.tensor(valid), th, iterations=300, backend=backend)
        assert torch.equal(res.inlier_mask, torch.tensor(inl)), backend


def test_torch_seed_reproducible_and_independent_of_global_rng():
    """Without refit the pose is the raw best sample: it depends on the seed only; the defaults are
    seed 0 and 1000 iterations."""
    rng = np.random.default_rng(26)
    # 48 problems: keys are drawn (B x iterations x N) in one go, so 1001 iterations would shift
    # every later problem's samples by one (4 of these 48 poses change; a seed of 1 changes 28)
    src, dst, valid, _, _, _ = outlier_problem(rng, B=48, N=16, noise=2.0, n_pad=0)
    kw = dict(refit=False, backend="torch")
    torch.manual_seed(1)
    a = ransac_kabsch(src, dst, valid, 5.0, iterations=1000, seed=0, **kw)
    torch.manual_seed(2)
    b = ransac_kabsch(src, dst, valid, 5.0, **kw)  # defaults
    np.testing.assert_array_equal(a.T_scene_from_model, b.T_scene_from_model)
    c = ransac_kabsch(src, dst, valid, 5.0, iterations=10, seed=3, **kw)
    torch.manual_seed(7)
    d = ransac_kabsch(src, dst, valid, 5.0, iterations=10, seed=3, **kw)
    np.testing.assert_array_equal(c.T_scene_from_model, d.T_scene_from_model)


@pytest.mark.parametrize("dtype,tiny", [(np.float32, 1e-40), (np.float64, 1e-320)])
def test_kabsch_subnormal_weights_give_the_uniform_fit(dtype, tiny, device):
    """Weights only matter through their ratios: equal subnormal weights (their sum is below
    finfo.tiny, where the normalisation used to clamp) are the uniform fit (scipy, float64)."""
    rng = np.random.default_rng(14)
    R_true = Rotation.random(random_state=3).as_matrix()
    src = rng.normal(0, 40, (10, 3))
    dst = src @ R_true.T + np.array([100.0, 100.0, 100.0]) + rng.normal(0, 0.5, (10, 3))
    s, d = src.astype(dtype), dst.astype(dtype)
    R_ref, t_ref = _scipy_fit(s.astype(np.float64), d.astype(np.float64))  # uniform weights
    w = np.full(10, tiny, dtype)
    assert 0 < w[0] < np.finfo(dtype).tiny  # subnormal indeed
    tol_R, tol_t = (1e-5, 1e-3) if dtype == np.float32 else (1e-9, 1e-7)
    R, t = kabsch(s, d, w)
    np.testing.assert_allclose(R, R_ref, atol=tol_R)
    np.testing.assert_allclose(t, t_ref, atol=tol_t)
    tdt = torch.float32 if dtype == np.float32 else torch.float64
    Rt, tt = kabsch(torch.tensor(s, device=device), torch.tensor(d, device=device), torch.tensor(w, device=device))
    Rr, tr = roma.rigid_points_registration(torch.tensor(s, dtype=torch.float64), torch.tensor(d, dtype=torch.float64))
    assert Rt.dtype == tdt
    np.testing.assert_allclose(Rt.cpu().double().numpy(), Rr.numpy(), atol=tol_R * 10)
    np.testing.assert_allclose(tt.cpu().double().numpy(), tr.numpy(), atol=tol_t * 10)
    # non-uniform subnormal weights: the fit of the same ratios at normal scale
    w2 = (np.arange(1, 11) * tiny).astype(dtype)
    R2, t2 = kabsch(s, d, w2)
    R2_ref, t2_ref = _scipy_fit(s.astype(np.float64), d.astype(np.float64), w2.astype(np.float64) / w2.max())
    np.testing.assert_allclose(R2, R2_ref, atol=tol_R)
    np.testing.assert_allclose(t2, t2_ref, atol=tol_t)


def test_kabsch_numpy_float32_is_the_float64_fit_rounded_once():
    """numpy computes in float64: float32 points metres from the origin give the float64 fit of
    those very float32 values (scipy), rounded to float32 (a few ulp), not float32 arithmetic's
    accumulated error."""
    rng = np.random.default_rng(15)
    R_true = Rotation.random(random_state=4).as_matrix()
    src = rng.normal(0, 30, (200, 3)) + np.array([3000.0, -2000.0, 5000.0])
    dst = src @ R_true.T + np.array([100.0, 200.0, 1500.0]) + rng.normal(0, 1, (200, 3))
    s, d = src.astype(np.float32), dst.astype(np.float32)
    w = rng.uniform(0.1, 2.0, 200).astype(np.float32)
    for weights in (None, w):
        R_ref, t_ref = _scipy_fit(s.astype(np.float64), d.astype(np.float64), weights)
        R, t = kabsch(s, d, weights)
        assert R.dtype == np.float32 and t.dtype == np.float32
        np.testing.assert_allclose(R, R_ref, atol=3e-7, rtol=0)
        np.testing.assert_allclose(t, t_ref, rtol=3e-7, atol=2e-4)  # |t| ~ 1e3-1e4 mm: 1-3 float32 ulp
