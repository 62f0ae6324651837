"""WAE / hypothesis-selection contract on torch inputs (paper Sec. 3.5), against a direct numpy
reference: the dtype and device of the result follow the input whatever torch's defaults are,
an unsupported hypothesis is inf without floating-point warnings, and the selector accepts WAE
tensors that carry autograd history (the torch.cdist path returns such tensors for poses that
require grad)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from geo6dpose.inference.wae import select_hypothesis, weighted_alignment_error


SEED = 21  # seeded case whose float32 pixels are >= 3e-3 px from any rounding boundary


def _rot(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _case(seed=SEED):
    """4 hypotheses of one object 300 mm away; the last one has no valid correspondence."""
    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0, 31.3], [0, 200.0, 23.7], [0, 0, 1]])
    mask = np.zeros((48, 64), bool)
    mask[8:40, 12:50] = True
    model_points = rng.uniform(-20, 20, (60, 3))
    T = np.zeros((4, 4, 4))
    T[:, 3, 3] = 1
    for h in range(4):
        T[h, :3, :3] = _rot(rng) if h else np.eye(3)
        T[h, :3, 3] = [rng.uniform(-10, 10), rng.uniform(-10, 10), 300 + rng.uniform(-20, 20)]
    corr = rng.uniform(-20, 20, (4, 5, 3))
    valid = np.ones((4, 5), bool)
    valid[1, 3:] = False
    valid[3] = False
    scene = rng.uniform(-25, 25, (80, 3)) + [0, 0, 300.0]
    return T, corr, valid, scene, model_points, mask, K


def _pixels(T, pts, K):
    """(H x P) camera-frame depth and pixel coordinates, written out per point."""
    cam = np.einsum("hij,pj->hpi", T[:, :3, :3], pts) + T[:, None, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2]
        v = K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2]
    return cam[..., 2], u, v


def _wae_reference(T, corr, valid, scene, model_points, mask, K):
    """WAE(T) = mean_i min_y ||T c_i - y|| / mean_x 1[round(project(K, T x)) in M_S], inf when
    there is no correspondence, no scene point or no support."""
    T, corr, scene, model_points, K = (np.asarray(a, np.float64) for a in (T, corr, scene, model_points, K))
    z, u, v = _pixels(T, model_points, K)
    tree = cKDTree(scene) if len(scene) else None
    out = []
    for h in range(len(T)):
        hits = 0
        for p in range(len(model_points)):
            if z[h, p] > 0 and np.isfinite(u[h, p]) and np.isfinite(v[h, p]):
                ui, vi = int(np.floor(u[h, p] + 0.5)), int(np.floor(v[h, p] + 0.5))
                hits += 0 <= ui < mask.shape[1] and 0 <= vi < mask.shape[0] and bool(mask[vi, ui])
        q = [T[h, :3, :3] @ c + T[h, :3, 3] for c, ok in zip(corr[h], valid[h]) if ok]
        if hits == 0 or not q or tree is None:
            out.append(np.inf)
            continue
        out.append(np.mean(tree.query(np.array(q))[0]) / (hits / len(model_points)))
    return np.array(out)


def _torch(args, dtype=None):
    T, corr, valid, scene, mp, mask, K = (torch.from_numpy(np.asarray(a)) for a in args)
    if dtype is not None:
        T = T.to(dtype)
    return T, corr, valid, scene, mp, mask, K


def test_reference_case_is_informative():
    args = _case()
    ref = _wae_reference(*args)
    assert np.isfinite(ref[:3]).all() and len(np.unique(ref[:3])) == 3 and ref[3] == np.inf
    np.testing.assert_allclose(weighted_alignment_error(*args), ref, rtol=1e-12)
    # float32 pixels stay on the same side of every rounding boundary (the float32 test below)
    T32, mp32, K32 = (np.asarray(a, np.float32).astype(np.float64) for a in (args[0], args[4], args[6]))
    _, u, v = _pixels(T32, mp32, K32)
    frac = np.concatenate([u.ravel(), v.ravel()]) % 1.0
    assert np.abs(frac - 0.5).min() > 1e-3


def test_float32_hypotheses_give_a_float32_wae_on_cpu():
    """Docstring: torch input -> torch output on the input's device and dtype."""
    args = _case()
    # every array is used in T's dtype: the reference sees the float32-rounded inputs (in float64)
    ref = _wae_reference(*(np.asarray(a, np.float32).astype(np.float64) if a.dtype == np.float64 else a
                           for a in args))
    got = weighted_alignment_error(*_torch(args, torch.float32))
    assert got.dtype == torch.float32 and got.device.type == "cpu"
    np.testing.assert_allclose(got.numpy(), ref, rtol=2e-5)
    assert got[3] == float("inf")


def test_float32_hypotheses_use_a_float64_scene_in_float32():
    """Torch input is computed in T's dtype: with float32 hypotheses a float64 scene cloud gives
    bit for bit the WAE of that cloud rounded to float32 first. (Rounding the cloud moves the
    WAE by ~5e-7 relative here, several float32 ulps, checked on the reference; no rtol separates
    the two, float32 arithmetic errs by as much.)"""
    args = _case()
    t = _torch(args, torch.float32)
    assert t[3].dtype == torch.float64
    got = weighted_alignment_error(*t)
    rounded = weighted_alignment_error(*t[:3], t[3].float(), *t[4:])
    assert got.dtype == torch.float32
    assert torch.equal(got, rounded)
    T32 = args[0].astype(np.float32)
    exact = _wae_reference(T32, *args[1:])
    scene32 = _wae_reference(T32, *args[1:3], args[3].astype(np.float32).astype(np.float64), *args[4:])
    assert np.abs(scene32[:3] / exact[:3] - 1).max() > 4 * np.finfo(np.float32).eps


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_wae_dtype_follows_the_input_not_the_torch_default(dtype):
    """A caller that runs with torch.set_default_dtype(other) still gets its own dtype back."""
    args = _case()
    other = torch.float64 if dtype == torch.float32 else torch.float32
    ref = _wae_reference(args[0].astype(np.float32 if dtype == torch.float32 else np.float64), *args[1:])
    old = torch.get_default_dtype()
    torch.set_default_dtype(other)
    try:
        got = weighted_alignment_error(*_torch(args, dtype))
        no_scene = weighted_alignment_error(*_torch(args[:3] + (np.zeros((0, 3)),) + args[4:], dtype))
    finally:
        torch.set_default_dtype(old)
    assert got.dtype == dtype and no_scene.dtype == dtype
    np.testing.assert_allclose(got.numpy(), ref, rtol=2e-5 if dtype == torch.float32 else 1e-12)
    assert torch.all(no_scene == float("inf"))


_OTHER_DEVICES = ["meta"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("default_device", _OTHER_DEVICES)
def test_wae_stays_on_the_input_device_under_another_default_device(default_device):
    """With torch.set_default_device(...) / a ``torch.device`` context active (e.g. a GPU
    default), CPU inputs are still computed and returned on the CPU (input device)."""
    args = _case()
    ref = _wae_reference(*args)
    with torch.device(default_device):
        got = weighted_alignment_error(*_torch(args))
        inl = weighted_alignment_error(*_torch(args), inlier_mask=torch.from_numpy(args[2]), inliers_only=True)
    for g in (got, inl):
        assert g.device.type == "cpu" and g.dtype == torch.float64
        np.testing.assert_allclose(g.numpy(), ref, rtol=1e-12)


def test_unsupported_hypothesis_is_inf_without_floating_point_warnings():
    """Numerator 0 (correspondences on the scene cloud) and support 0 (empty mask): WAE = inf,
    computed without a 0/0 (no 'invalid value' warning), for numpy and torch input."""
    T, corr, valid, scene, mp, mask, K = _case()
    on_scene = np.concatenate([scene, [T[0, :3, :3] @ c + T[0, :3, 3] for c in corr[0]]])
    args = (T, corr, valid, on_scene, mp, mask, K)
    assert _wae_reference(*args)[0] == 0.0
    empty = (T, corr, valid, on_scene, mp, np.zeros_like(mask), K)
    assert np.all(_wae_reference(*empty) == np.inf)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert weighted_alignment_error(*args)[0] == 0.0
        assert np.all(weighted_alignment_error(*empty) == np.inf)
        assert torch.all(weighted_alignment_error(*_torch(empty)) == float("inf"))


def _select_reference(wae, n, valid, selector):
    idx = [i for i in range(len(wae)) if valid[i] and (selector != "wae" or np.isfinite(wae[i]))]
    if not idx:
        return None
    key = (lambda i: (wae[i], -n[i], i)) if selector == "wae" else \
        (lambda i: (-n[i], np.inf if np.isnan(wae[i]) else wae[i], i))
    return min(idx, key=key)


@pytest.mark.parametrize("selector", ["wae", "max_inliers"])
def test_select_hypothesis_accepts_a_wae_tensor_with_autograd_history(selector):
    """WAE of poses from a differentiable refiner requires grad; selection must not need
    the caller to detach it (and must not touch the graph)."""
    scale = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    base = np.array([3.0, 1.5, 1.5, np.inf, 0.5, 4.0])
    n = np.array([8, 6, 9, 30, 12, 30])
    valid = np.array([True, True, True, True, False, True])
    wae = torch.from_numpy(base) * scale
    assert wae.requires_grad
    expected = _select_reference(base * 2.0, n, valid, selector)
    assert expected == (2 if selector == "wae" else 5)
    assert select_hypothesis(wae, torch.from_numpy(n), torch.from_numpy(valid), selector) == expected
    assert select_hypothesis(wae, n, valid, selector) == expected
    assert wae.requires_grad and scale.grad is None
