"""ransac.kabsch's weight handling and numerics, against scipy and against itself under changes
that must not matter: the scale of each problem's weights (per problem, in a batch), integer vs
float weights, tiny float64 weights with float32 points, all-zero weights (the documented
"I-like" result, finite), points far from the origin, and no numpy deprecation on the way."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geo6dpose.inference.ransac import kabsch


def _problem(seed, B=3, N=9, noise=0.5):
    rng = np.random.default_rng(seed)
    R = Rotation.random(B, random_state=seed).as_matrix()
    src = rng.normal(0, 40, (B, N, 3))
    dst = np.einsum("bij,bnj->bni", R, src) + rng.normal(0, 100, (B, 1, 3)) + rng.normal(0, noise, (B, N, 3))
    w = rng.uniform(0.2, 2.0, (B, N))
    return src, dst, w


def _scipy(src, dst, w):
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    R = Rotation.align_vectors(dst - md, src - ms, weights=w)[0].as_matrix()
    return R, md - R @ ms


def _both(src, dst, w):
    """kabsch's numpy result and its torch (float64) result as numpy."""
    Rn, tn = kabsch(src, dst, w)
    Rt, tt = kabsch(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(w))
    return (Rn, tn), (Rt.numpy(), tt.numpy())


def test_each_problem_of_a_batch_is_scaled_by_its_own_weights():
    """Weights ~1e300, ~1 and ~1e-30 in one batch: only the ratios within a problem matter, so
    each problem's fit is scipy's of its own weights (a batch-wide scale would flush the 1e-30
    problem's ratios to 0)."""
    src, dst, w = _problem(0)
    w = w * np.array([1e300, 1.0, 1e-30])[:, None]
    for R, t in _both(src, dst, w):
        for b in range(3):
            R_ref, t_ref = _scipy(src[b], dst[b], w[b] / w[b].max())
            np.testing.assert_allclose(R[b], R_ref, atol=1e-10, err_msg=str(b))
            np.testing.assert_allclose(t[b], t_ref, atol=1e-7, err_msg=str(b))


def test_all_zero_weights_give_the_identity_not_nan():
    """The docstring's "R = I-like garbage" for all-zero weights: finite, here exactly R = I,
    t = 0 (zero weights, zero means, H = 0), in a batch next to a normal problem."""
    src, dst, w = _problem(1, B=2)
    w[1] = 0.0
    for R, t in _both(src, dst, w):
        assert np.isfinite(R).all() and np.isfinite(t).all()
        np.testing.assert_array_equal(R[1], np.eye(3))
        np.testing.assert_array_equal(t[1], 0.0)
        R_ref, _ = _scipy(src[0], dst[0], w[0])
        np.testing.assert_allclose(R[0], R_ref, atol=1e-10)


@pytest.mark.parametrize("offset", [1e5, -4e5])
def test_points_far_from_the_origin(offset):
    """Both clouds ~100 m away (mm): the weighted centring keeps the fit at scipy's to 1e-10 (the
    uncentred cross terms would add errors ~1e-8)."""
    src, dst, w = _problem(2)
    shift = offset * np.array([0.36, 0.48, -0.8])
    src, dst = src + shift, dst - 0.7 * shift
    for R, t in _both(src, dst, w):
        for b in range(3):
            R_ref, t_ref = _scipy(src[b], dst[b], w[b])
            np.testing.assert_allclose(R[b], R_ref, atol=1e-10, err_msg=str(b))
            np.testing.assert_allclose(src[b] @ R[b].T + t[b], src[b] @ R_ref.T + t_ref, atol=1e-4)


def test_integer_and_bool_weights_are_the_same_weights_as_floats():
    """Integer (and bool) weights give bit for bit the fit of the same values as float64 weights,
    in numpy and in torch (no float32 detour for the ratios)."""
    src, dst, _ = _problem(3)
    wi = np.random.default_rng(3).integers(1, 1000, (3, 9))
    wb = wi % 3 != 0
    for wx in (wi, wb):
        Rf, tf = kabsch(src, dst, wx.astype(np.float64))
        Ri, ti = kabsch(src, dst, wx)
        assert np.array_equal(Rf, Ri) and np.array_equal(tf, ti)
        S, D = torch.from_numpy(src), torch.from_numpy(dst)
        Rf, tf = kabsch(S, D, torch.from_numpy(wx.astype(np.float64)))
        Ri, ti = kabsch(S, D, torch.from_numpy(wx))
        assert torch.equal(Rf, Ri) and torch.equal(tf, ti)


def test_tiny_float64_weights_with_float32_points():
    """float64 weights ~1e-50 (below float32's smallest subnormal) with float32 points: the ratios
    are taken in float64 before the cast, so the fit is that of the unit-scale weights."""
    src, dst, w = _problem(4)
    S, D = torch.from_numpy(src).float(), torch.from_numpy(dst).float()
    R1, t1 = kabsch(S, D, torch.from_numpy(w))
    R2, t2 = kabsch(S, D, torch.from_numpy(w * 1e-50))
    assert R2.dtype == torch.float32
    torch.testing.assert_close(R2, R1, atol=1e-6, rtol=0)
    torch.testing.assert_close(t2, t1, atol=1e-3, rtol=0)


def test_numpy_kabsch_raises_no_deprecation_warning():
    """Deprecated numpy calls (e.g. np.finfo(None), an error in a future numpy) are not used."""
    src, dst, w = _problem(5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        kabsch(src, dst, w)
        kabsch(src.astype(np.float32), dst.astype(np.float32))
        kabsch(src, dst, np.zeros((3, 9)))
