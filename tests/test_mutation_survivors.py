"""Tests written to kill mutants that survived ``make mutation`` (see mutation/report.md): exact
formulas and boundary values the module tests left open. Grouped by the module they pin."""
from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from geo6dpose.errors import ConfigError
from geo6dpose.inference import matching as MT
from geo6dpose.inference import wae as W
from geo6dpose.onboarding import views as V


# ---- onboarding/views.py ------------------------------------------------------------------------


def test_fibonacci_sphere_is_the_marques_lattice():
    """Point i: z = 1 - (2 i + 1) / n, azimuth 2 pi i / phi (phi = golden ratio), written out here."""
    n = 37
    phi = (1 + 5 ** 0.5) / 2
    expected = []
    for i in range(n):
        z = 1 - (2 * i + 1) / n
        a = 2 * math.pi * i / phi
        r = math.sqrt(1 - z * z)
        expected.append([r * math.cos(a), r * math.sin(a), z])
    np.testing.assert_allclose(V.fibonacci_sphere(n), expected, atol=1e-12)
    assert V.fibonacci_sphere(1).tolist() == [[1.0, 0.0, 0.0]]


@pytest.mark.parametrize("alpha,count", [(180, 1), (179.9, 1), (0.5, math.floor(4 * math.pi / math.radians(0.5) ** 2)),
                                         (90, 5)])
def test_num_directions_bounds(alpha, count):
    assert V.num_directions(alpha) == count


@pytest.mark.parametrize("alpha", [0, -1, 180.5, 181])
def test_num_directions_rejects_out_of_range(alpha):
    """Outside (0, 180] the message names the valid range and echoes the value."""
    with pytest.raises(ConfigError, match=r"alpha_deg must be a number of degrees in \(0, 180\], got " + re.escape(repr(alpha)) + "$"):
        V.num_directions(alpha)


@pytest.mark.parametrize("delta,count", [(1, 360), (0.5, 720), (360, 1), (7.5, 48)])
def test_num_inplane_small_and_large_steps(delta, count):
    assert V.num_inplane(delta) == count


@pytest.mark.parametrize("delta", [0, 0.0, -60])
def test_num_inplane_rejects_steps_outside_the_range(delta):
    """A step <= 0 fails the range check (before the divisibility one): the message names the range."""
    with pytest.raises(ConfigError, match=r"delta_deg must be a number of degrees in \(0, 360\], got " + re.escape(repr(delta)) + "$"):
        V.num_inplane(delta)


@pytest.mark.parametrize("delta", [7, 200])
def test_num_inplane_rejects_steps_that_do_not_divide_360(delta):
    """An in-range step that does not divide 360 gets the divisibility message."""
    with pytest.raises(ConfigError, match="delta_deg must divide 360, got " + re.escape(repr(delta)) + "$"):
        V.num_inplane(delta)


def test_in_plane_views_turn_about_the_optical_axis_by_multiples_of_delta():
    R = V.view_rotations(90, 45)
    n_in = 8
    for k in range(len(R) // n_in):
        base = R[k * n_in]
        for j in range(n_in):
            a = math.radians(45 * j)
            Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
            np.testing.assert_allclose(R[k * n_in + j] @ base.T, Rz, atol=1e-12)


# ---- inference/wae.py ---------------------------------------------------------------------------

def test_sample_model_points_is_a_seeded_subset_without_repeats():
    v = np.random.default_rng(3).normal(size=(1500, 3))
    np.testing.assert_array_equal(W.sample_model_points(v), v[np.random.default_rng(0).choice(1500, 1000, replace=False)])
    s = W.sample_model_points(v, 200, seed=5)
    np.testing.assert_array_equal(s, v[np.random.default_rng(5).choice(1500, 200, replace=False)])
    assert len(np.unique(s, axis=0)) == 200
    small = v[:10]
    out = W.sample_model_points(small, 10)
    np.testing.assert_array_equal(out, small)
    out[0] = 99.0  # a copy, never a view of the caller's vertices
    assert small[0, 0] != 99.0


def test_nearest_neighbour_distances_numpy_and_torch_equal_brute_force():
    rng = np.random.default_rng(0)
    scene, q = rng.normal(size=(300, 3)), rng.normal(size=(W._CDIST_CHUNK + 37, 3))
    brute = np.linalg.norm(q[:, None] - scene[None], axis=-1).min(1)
    np.testing.assert_allclose(W._nn_dist_numpy(q, cKDTree(scene)), brute, rtol=1e-12)
    d = W._nn_dist_torch(torch.from_numpy(q), torch.from_numpy(scene))
    assert d.shape == (len(q),)
    np.testing.assert_allclose(d.numpy(), brute, rtol=1e-9, atol=1e-9)
    assert W._nn_dist_torch(torch.zeros(0, 3, dtype=torch.float64), torch.from_numpy(scene)).shape == (0,)


def _support_brute(T, pts, mask, K):
    h, w = mask.shape
    out = []
    for Th in T:
        hits = 0
        for p in pts:
            x = Th[:3, :3] @ p + Th[:3, 3]
            if x[2] <= 0:
                continue
            u, v = math.floor(K[0, 0] * x[0] / x[2] + K[0, 2] + 0.5), math.floor(K[1, 1] * x[1] / x[2] + K[1, 2] + 0.5)
            hits += 0 <= u < w and 0 <= v < h and bool(mask[v, u])
        out.append(hits / len(pts))
    return np.array(out)


def test_mask_support_counts_points_in_front_inside_the_image_and_mask():
    h, w = 6, 8
    K = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 1]])
    mask = np.zeros((h, w), bool)
    mask[1:5, 2:7] = True
    mask[0, 0] = mask[h - 1, w - 1] = True
    # pixel centres and the rounding edges: u = 2.5 -> 3, u = -0.5 -> 0, u = 7.5 -> 8 (outside)
    uv = np.array([[2.5, 1.0], [-0.5, 0.0], [7.5, 5.0], [6.49, 4.49], [1.49, 1.0], [7.0, 5.5], [0.0, -0.51],
                   [3.0, 2.0], [4.0, 3.0]])
    z = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, -10.0, 0.0])
    pts = np.c_[uv * np.abs(z[:, None]) / 10.0, z]
    pts[8] = [0.4, 0.3, 0.0]  # on the camera plane
    T = np.stack([np.eye(4), np.eye(4)])
    T[1, :3, 3] = [0.05, 0.0, 0.0]  # shifts every projection by 0.05 px / z
    expected = _support_brute(T, pts, mask, K)
    got = W.mask_support(T, pts, mask, K)
    np.testing.assert_array_equal(got, expected)
    assert 0 < expected[0] < 1
    tt = W.mask_support(torch.from_numpy(T), torch.from_numpy(pts), torch.from_numpy(mask), torch.from_numpy(K))
    np.testing.assert_array_equal(tt.numpy(), expected)
    assert tt.dtype == torch.float64


@pytest.mark.parametrize("as_torch", [False, True])
def test_select_hypothesis_tie_rules(as_torch):
    def sel(wae, n, valid, s="wae"):
        c = (lambda a: torch.as_tensor(np.asarray(a))) if as_torch else np.asarray
        return W.select_hypothesis(c(np.asarray(wae, float)), c(np.asarray(n)), c(np.asarray(valid)), s)

    inf, nan = np.inf, np.nan
    assert sel([3.0, 1.0, 1.0, 0.5], [5, 4, 9, 9], [True, True, True, False]) == 2  # tie on WAE: more inliers
    assert sel([1.0, 1.0], [4, 4], [True, True]) == 0  # full tie: lower index
    assert sel([inf, nan, 2.0], [9, 9, 1], [True, True, True]) == 2  # non-finite WAE never chosen by "wae"
    assert sel([inf, nan], [9, 9], [True, True]) is None
    assert sel([1.0, 2.0], [3, 3], [False, False]) is None
    assert sel([5.0, 1.0, 0.1], [9, 9, 2], [True, True, True], "max_inliers") == 1  # tie on inliers: lower WAE
    assert sel([nan, 7.0], [9, 9], [True, True], "max_inliers") == 1  # NaN WAE ranks as inf
    assert sel([nan, inf], [9, 9], [True, True], "max_inliers") == 0  # then the lower index
    assert sel([0.1, 9.0], [2, 3], [True, False], "max_inliers") == 0  # invalid never chosen
    with pytest.raises(ConfigError, match="unknown hypothesis selector 'best'"):
        sel([1.0], [1], [True], "best")


def _wae_case():
    """3 hypotheses of one instance: 2 correspondences, 1 correspondence, none (all padded)."""
    K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
    mask = np.zeros((24, 32), bool)
    mask[4:20, 6:26] = True
    rng = np.random.default_rng(7)
    model_points = rng.uniform(-5, 5, (50, 3))
    T = np.stack([np.eye(4)] * 3)
    T[:, 2, 3] = 100.0
    T[1, 0, 3] = 1.5
    corr = rng.uniform(-5, 5, (3, 2, 3))
    valid = np.array([[True, True], [True, False], [False, False]])
    scene = rng.uniform(-6, 6, (40, 3)) + [0, 0, 100.0]
    return T, corr, valid, scene, model_points, mask, K


def _wae_brute(T, corr, valid, scene, model_points, mask, K):
    frac = _support_brute(T, model_points, mask, K)
    out = []
    for h in range(len(T)):
        q = [T[h, :3, :3] @ c + T[h, :3, 3] for c, v in zip(corr[h], valid[h]) if v]
        if not q or frac[h] == 0 or not len(scene):
            out.append(np.inf)
            continue
        d = [np.min(np.linalg.norm(scene - p, axis=1)) for p in q]
        out.append(np.mean(d) / frac[h])
    return np.array(out)


def test_wae_per_hypothesis_counts_and_dtypes():
    T, corr, valid, scene, mp, mask, K = _wae_case()
    expected = _wae_brute(T, corr, valid, scene, mp, mask, K)
    assert np.isfinite(expected[:2]).all() and expected[2] == np.inf
    got = W.weighted_alignment_error(T, corr, valid, scene, mp, mask, K)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # float32 / integer-coded inputs are read as float64 / bool: the very same numbers
    f32 = lambda a: a.astype(np.float32)
    T32, c32, s32, m32, K32 = f32(T), f32(corr), f32(scene), f32(mp), f32(K)
    ref = W.weighted_alignment_error(T32.astype(np.float64), c32.astype(np.float64), valid, s32.astype(np.float64),
                                     m32.astype(np.float64), mask, K32.astype(np.float64))
    got32 = W.weighted_alignment_error(T32, c32, valid.astype(np.uint8), s32, m32, mask.astype(np.uint8) * 2, K32)
    assert got32.dtype == np.float64
    np.testing.assert_array_equal(got32, ref)
    # torch: same numbers, float64 throughout even from float32 correspondences and scene
    tt = W.weighted_alignment_error(torch.from_numpy(T), torch.from_numpy(c32), torch.from_numpy(valid),
                                    torch.from_numpy(s32), torch.from_numpy(mp), torch.from_numpy(mask),
                                    torch.from_numpy(K))
    ref_t = W.weighted_alignment_error(T, c32.astype(np.float64), valid, s32.astype(np.float64), mp, mask, K)
    assert tt.dtype == torch.float64
    np.testing.assert_allclose(tt.numpy(), ref_t, rtol=1e-12)


def test_wae_is_inf_without_support_even_for_a_zero_numerator():
    T, corr, valid, scene, mp, mask, K = _wae_case()
    scene = np.concatenate([scene, [T[0, :3, :3] @ c + T[0, :3, 3] for c in corr[0]]])  # numerator 0
    empty = np.zeros_like(mask)
    for args in ((T, corr, valid, scene, mp, empty, K),):
        assert np.all(W.weighted_alignment_error(*args) == np.inf)
        tt = W.weighted_alignment_error(*[torch.from_numpy(np.asarray(a)) for a in args])
        assert torch.all(tt == float("inf")), tt
    assert W.weighted_alignment_error(T, corr, valid, scene, mp, mask, K)[0] == 0.0
    no_scene = np.zeros((0, 3))
    assert np.all(W.weighted_alignment_error(T, corr, valid, no_scene, mp, mask, K) == np.inf)


def test_wae_input_errors_name_the_shapes():
    T, corr, valid, scene, mp, mask, K = _wae_case()
    with pytest.raises(ValueError, match=r"WAE needs T \(Hx4x4\), corr_model \(HxNx3\), corr_valid \(HxN\); "
                                         r"got \(3, 4, 4\), \(3, 2, 3\), \(3, 3\)"):
        W.weighted_alignment_error(T, corr, np.ones((3, 3), bool), scene, mp, mask, K)
    with pytest.raises(ConfigError, match=r"^inliers_only=True needs inlier_mask$"):
        W.weighted_alignment_error(T, corr, valid, scene, mp, mask, K, inliers_only=True)


def test_mask_support_rounds_to_the_nearest_pixel_silently():
    """A checkerboard mask: any pixel off by one flips a hit. Points on the camera plane or at the
    camera centre (inf / NaN pixels) are rejected without a floating-point warning."""
    h, w = 7, 9
    K = np.array([[20.0, 0, 3.7], [0, 20.0, 2.9], [0, 0, 1]])
    mask = (np.add.outer(np.arange(h), np.arange(w)) % 2).astype(bool)
    rng = np.random.default_rng(11)
    pts = np.c_[rng.uniform(-3, 6, (300, 2)), rng.uniform(0.2, 20, 300)]
    pts[:20, 2] = rng.uniform(0.1, 0.99, 20)  # in front but nearer than 1 mm
    pts[20:25] = [[0.4, 0.3, 0.0], [0, 0, 0], [1, 1, -5], [2, 1, -0.5], [0, 0, 2]]
    T = np.stack([np.eye(4), np.eye(4)])
    T[1, :3, 3] = [0.3, -0.2, 1.0]
    expected = _support_brute(T, pts, mask, K)
    assert expected[0] != expected[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(W.mask_support(T, pts, mask, K), expected)
        tt = W.mask_support(torch.from_numpy(T), torch.from_numpy(pts), torch.from_numpy(mask), torch.from_numpy(K))
    np.testing.assert_array_equal(tt.numpy(), expected)
    # a one-pixel image: points outside it must not index past it
    one = np.ones((1, 1), bool)
    K1 = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]])
    far = np.array([[5.0, 5.0, 1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(W.mask_support(T[:1], far, one, K1), [0.5])
    np.testing.assert_array_equal(
        W.mask_support(torch.from_numpy(T[:1]), torch.from_numpy(far), torch.from_numpy(one), torch.from_numpy(K1)).numpy(),
        [0.5])


def test_select_hypothesis_casts_its_inputs():
    # unsigned inlier counts must not wrap when negated; truthy non-bool validity is validity
    n = np.array([0, 5], np.uint8)  # as uint8, -0 = 0 would rank before -5 = 251
    assert W.select_hypothesis(np.array([1.0, 1.0]), n, np.array([True, True])) == 1
    assert W.select_hypothesis(np.array([1.0, 2.0]), n, np.array([True, True]), "max_inliers") == 1
    assert W.select_hypothesis(torch.tensor([1.0, 1.0]), torch.tensor([0, 5], dtype=torch.uint8),
                               torch.tensor([True, True])) == 1
    assert W.select_hypothesis(np.array([2.0, 1.0]), np.array([4, 4]), np.array([2, 2], np.uint8)) == 1
    assert W.select_hypothesis(np.array([2.0, 1.0], np.float32), [4, 4], [True, False]) == 0


def test_wae_torch_cpu_path_reads_nearest_neighbours_with_the_kd_tree():
    """100 m away, torch.cdist's matrix-product distances lose ~1e-6 mm; the k-d tree does not,
    so the CPU tensor path must agree with numpy to 1e-9. float32 model points and K are read
    as the hypotheses' float64."""
    T, corr, valid, scene, mp, mask, K = _wae_case()
    T[:, 2, 3] = 1e5
    scene = scene + [0, 0, 1e5 - 100.0]
    K = K.copy()
    K[0, 0] = K[1, 1] = 1e5  # same pixels as at 100 mm with f = 100
    ref = W.weighted_alignment_error(T, corr, valid, scene, mp, mask, K)
    assert np.isfinite(ref[:2]).all()
    tt = W.weighted_alignment_error(torch.from_numpy(T), torch.from_numpy(corr), torch.from_numpy(valid),
                                    torch.from_numpy(scene), torch.from_numpy(mp.astype(np.float32)),
                                    torch.from_numpy(mask), torch.from_numpy(K.astype(np.float32)))
    ref32 = W.weighted_alignment_error(T, corr, valid, scene, mp.astype(np.float32).astype(np.float64), mask,
                                       K.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(tt.numpy(), ref32, rtol=1e-9)
    with pytest.raises(ValueError, match="WAE needs T"):
        W.weighted_alignment_error(T[:, :3], corr, valid, scene, mp, mask, K)


# ---- inference/matching.py ------------------------------------------------------------------------

def test_top_k_breaks_ties_by_the_lower_index_on_large_inputs():
    scores = (torch.arange(100_000) % 3).float()  # 3 values, ~33k ties each
    top = MT.top_k_templates(scores, 50_000)
    expected = torch.cat([torch.arange(2, 100_000, 3), torch.arange(1, 100_000, 3)])[:50_000]
    assert torch.equal(top, expected)
    assert MT.top_k_templates(scores, 0).shape == (0,)
    with pytest.raises(ConfigError, match=r"^top-k must be >= 0, got -1$"):
        MT.top_k_templates(scores, -1)


# ---- bop/metrics.py ---------------------------------------------------------------------------------


def test_spheres_overlap_is_strict_and_vectorised():
    from geo6dpose.bop import metrics as M

    t_gt = np.array([10.0, -20.0, 500.0])
    t_est = t_gt + np.array([[30.0, 40.0, 0.0], [0.0, 0.0, 49.999], [0.0, 0.0, -50.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(M.spheres_overlap(t_est, t_gt, 50.0), [False, True, False, True])
    assert M.spheres_overlap([0, 0, 0], [0, 0, 1], 1.0001) and not M.spheres_overlap([0, 0, 0], [0, 0, 1], 1.0)
