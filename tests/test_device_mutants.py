"""Device handling of metrics.py (MSSD, MSPD) and ransac.py (kabsch, the torch RANSAC), checked on
the CPU with torch's ``meta`` device standing in for CUDA: a meta tensor has a device, a shape and
a dtype but no data, and mixing it with a CPU tensor fails (as CPU with CUDA does). A tensor that
a function creates on the CPU instead of the computation device, or a device argument that is not
passed on, then shows as an exception or as a result that is not on the meta device.

These kill the mutants that notes_metrics.toml / notes_ransac.toml once explained as "GPU only"
(mutation/report.md); the CUDA versions are in bench/gpu_check.sh."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geo6dpose.bop import metrics as M
from geo6dpose.inference.ransac import kabsch, ransac_kabsch

META = torch.device("meta")


def _poses(n=4, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(2 * n, random_state=seed).as_matrix()
    t = rng.normal(0, 50, (2 * n, 3)) + [0.0, 0.0, 800.0]
    return R[:n], t[:n], R[n:], t[n:]


def _model(seed=1):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 30, (40, 3))
    syms = np.stack([np.eye(4), np.diag([-1.0, -1.0, 1.0, 1.0])])
    return pts, syms


K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _as(xs, kinds):
    """Each of xs as numpy ('np'), a CPU tensor ('cpu') or a meta tensor ('meta')."""
    out = []
    for x, k in zip(xs, kinds):
        out.append(x if k == "np" else torch.as_tensor(np.asarray(x), dtype=torch.float64, device=k))
    return out


def _is_meta(e, shape):
    assert isinstance(e, torch.Tensor) and e.device.type == "meta", (type(e), getattr(e, "device", None))
    assert tuple(e.shape) == shape and e.dtype == torch.float64


# Which inputs are tensors (and where), and the device argument. R_est is always a tensor so the
# result is a tensor (numpy results are read back from the device, which meta cannot do).
CASES = [
    (("cpu", "cpu", "cpu", "cpu"), "meta"),  # CPU tensors moved to the requested device
    (("cpu", "np", "np", "np"), "meta"),  # numpy inputs created on it
    (("meta", "np", "np", "np"), None),  # device taken from the (lone) tensor R_est
    (("meta", "meta", "meta", "meta"), None),
    (("meta", "cpu", "np", "cpu"), "meta"),
]


@pytest.mark.parametrize("kinds, device", CASES)
def test_mssd_computes_on_the_requested_or_the_tensor_device(kinds, device):
    pts, syms = _model()
    args = _as(_poses(), kinds)
    _is_meta(M.mssd(*args, pts, syms, device=device), (4,))
    _is_meta(M.mssd(*args, pts, syms, diameter=120.0, device=device), (4,))


@pytest.mark.parametrize("kinds, device", CASES)
def test_mspd_computes_on_the_requested_or_the_tensor_device(kinds, device):
    pts, syms = _model()
    args = _as(_poses(), kinds)
    _is_meta(M.mspd(*args, K, pts, syms, device=device), (4,))
    Ks = np.broadcast_to(K, (4, 3, 3))  # per-pair intrinsics, numpy: created on the device too
    _is_meta(M.mspd(*args, Ks, pts, syms, device=device), (4,))


def test_metrics_keep_batch_shape_on_the_device():
    pts, syms = _model()
    R_e, t_e, R_g, t_g = (np.asarray(x).reshape((2, 2) + np.shape(x)[1:]) for x in _poses())
    R_e = torch.as_tensor(R_e, device="meta")
    _is_meta(M.mssd(R_e, t_e, R_g, t_g, pts, syms), (2, 2))
    _is_meta(M.mspd(R_e, t_e, R_g, t_g, K, pts, syms), (2, 2))


def test_metrics_on_the_cpu_device_equal_the_numpy_path():
    """The same inputs as tensors with device='cpu': the values of the numpy path (so the meta
    results above are of the computation that the CPU suite checks)."""
    pts, syms = _model()
    P = _poses()
    ref_s, ref_p = M.mssd(*P, pts, syms), M.mspd(*P, K, pts, syms)
    args = _as(P, ("cpu", "np", "cpu", "np"))
    np.testing.assert_allclose(M.mssd(*args, pts, syms, device="cpu").numpy(), ref_s, rtol=1e-12)
    np.testing.assert_allclose(M.mspd(*args, K, pts, syms, device="cpu").numpy(), ref_p, rtol=1e-12)


# ---- ransac.py -----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kabsch_of_meta_tensors_stays_on_meta(dtype):
    src = torch.empty(2, 7, 3, dtype=dtype, device=META)
    dst = torch.empty(2, 7, 3, dtype=dtype, device=META)
    for w in (None, torch.empty(2, 7, dtype=dtype, device=META), torch.empty(2, 7, dtype=torch.bool, device=META)):
        R, t = kabsch(src, dst, w)
        assert R.device == META and t.device == META
        assert tuple(R.shape) == (2, 3, 3) and tuple(t.shape) == (2, 3) and R.dtype == t.dtype == dtype


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_torch_ransac_on_meta_tensors_stays_on_meta(backend):
    """refit=False (the refit loop reads a flag back from the device, which meta cannot). CPU
    valid masks and float / numpy / CPU thresholds are moved to the points' device; 'auto' picks
    torch for a non-CPU device."""
    B, N = 3, 9
    src = torch.empty(B, N, 3, dtype=torch.float32, device=META)
    dst = torch.empty(B, N, 3, dtype=torch.float64, device=META)
    for valid, thr in ((torch.ones(B, N, dtype=torch.bool), 5.0), (torch.ones(B, N, dtype=torch.uint8), np.array([5.0, 4.0, 3.0])),
                       (torch.ones(B, N, dtype=torch.bool, device=META), torch.tensor([5.0, 4.0, 3.0]))):
        res = ransac_kabsch(src, dst, valid, thr, iterations=4, refit=False, backend=backend, min_inliers=3)
        for x, shape, dt in ((res.T_scene_from_model, (B, 4, 4), torch.float32), (res.n_inliers, (B,), torch.int64),
                             (res.inlier_mask, (B, N), torch.bool), (res.valid, (B,), torch.bool)):
            assert x.device == META and tuple(x.shape) == shape and x.dtype == dt
