"""Kabsch and RANSAC-Kabsch on 3D-3D correspondences (paper Sec. 3.5).

``kabsch`` is the closed-form least-squares rigid fit ``dst ~ R src + t`` (SVD of the weighted
cross-covariance, reflection fixed so det R = +1).

``ransac_kabsch`` solves B independent problems (one per top-k template) in one call:
3-point samples of distinct valid correspondences, degenerate samples rejected (triangle area in
the model or the scene below ``(0.1 tau)^2 / 2``), inlier iff ``||R c_T + t - c_S|| < tau``, best
hypothesis by inlier count (ties: lower mean inlier residual), then optionally Kabsch refits on
the inliers (recount; repeated while the count grows, at most 4 rounds), each kept only if it
loses no inlier. Two backends:

* ``numba``: one njit kernel, parallel over problems; float64; each problem has its own
  xorshift64* stream seeded from ``(seed, b)``, so results do not depend on the thread count.
  The 3x3 fit uses a Jacobi eigen-solver of ``H H^T`` instead of LAPACK (a LAPACK call costs
  ~4 us, which is most of an iteration).
* ``torch``: all ``iterations x B`` hypotheses as batched tensor ops (``torch.linalg.svd``); any
  device, seeded with a ``torch.Generator``.

They draw different samples but agree on well-posed problems (same inliers, pose within
tolerance); ``tests/test_ransac.py`` checks it. Units: mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import torch

from geo6dpose.errors import ConfigError
from geo6dpose.geometry import make_transform

# A sample is degenerate if its triangle area is below this fraction of tau^2 (in either cloud).
_MIN_AREA_FRACTION = 0.005
# Refit rounds (Kabsch on the inliers, recount) while the inlier count grows.
_REFIT_ROUNDS = 4


@dataclass
class RansacResult:
    """Best hypothesis per problem.

    Attributes:
        T_scene_from_model: (Bx4x4) maps model-frame points to the scene (camera) frame; identity
            when no hypothesis was found.
        n_inliers: (B,) int64 inliers of that pose (0 if none).
        inlier_mask: (BxN) bool.
        valid: (B,) bool, n_inliers >= min_inliers.
    """

    T_scene_from_model: np.ndarray | torch.Tensor
    n_inliers: np.ndarray | torch.Tensor
    inlier_mask: np.ndarray | torch.Tensor
    valid: np.ndarray | torch.Tensor


def kabsch(src, dst, weights=None):
    """Least-squares rigid fit ``dst ~ R src + t``.

    Args:
        src, dst: (...xNx3) corresponding points, numpy or torch.
        weights: (...xN) non-negative, or None (uniform); only their ratios matter, at any scale
            (subnormal weights such as 1e-40 give the same fit as ones). All-zero weights give
            R = I-like garbage: callers pass at least 3 non-collinear weighted points.
    Returns:
        R (...x3x3) proper rotation (det +1), t (...x3); same array type and device as src, dtype
        the promotion of src's and dst's (numpy: at least float32), e.g. float32 with float64 -> float64.
        numpy computes in float64 whatever the dtype (the fit is the float64 fit of the given values,
        rounded once to the result dtype); torch computes in src's dtype (GPU batches stay float32).
    """
    if src.shape != dst.shape or src.shape[-1] != 3:
        raise ValueError(f"kabsch needs src, dst (...xNx3) of equal shape, got {tuple(src.shape)}, "
                         f"{tuple(dst.shape)}")
    if isinstance(src, torch.Tensor):
        if weights is None:
            w = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
        else:
            # Divide by the largest weight first, in the weights' own dtype: the sum of tiny
            # weights is no longer below finfo.tiny (where the clamp below would skew the mean)
            # and tiny float64 weights do not flush to 0 when cast to a float32 src.
            w = weights if weights.is_floating_point() else weights.to(src.dtype)
            top = w.amax(-1, keepdim=True)
            w = (w / torch.where(top > 0, top, torch.ones_like(top))).to(src.dtype)
        w = (w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(src.dtype).tiny))[..., None]
        mu_s, mu_d = (w * src).sum(-2), (w * dst).sum(-2)
        H = (src - mu_s[..., None, :]).transpose(-1, -2) @ (w * (dst - mu_d[..., None, :]))
        U, _, Vh = torch.linalg.svd(H)
        V = Vh.transpose(-1, -2)
        d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
        V = torch.cat([V[..., :2], V[..., 2:] * d[..., None, None]], -1)
        R = V @ U.transpose(-1, -2)
        return R, mu_d - (R @ mu_s[..., None])[..., 0]
    src, dst = np.asarray(src), np.asarray(dst)
    dt = np.result_type(src.dtype, dst.dtype, np.float32)
    # float64 throughout: numpy's fits are small (tests, references), and one rounding at the end
    # keeps float32 points metres from the origin as exact as their values allow.
    s64, d64 = src.astype(np.float64), dst.astype(np.float64)
    if weights is None:
        w = np.ones(src.shape[:-1], np.float64)
    else:  # scale-safe, as in the torch branch: ratios to the largest weight
        w = np.asarray(weights, np.float64)
        top = w.max(-1, keepdims=True)
        w = w / np.where(top > 0, top, 1.0)
    w = (w / np.maximum(w.sum(-1, keepdims=True), np.finfo(np.float64).tiny))[..., None]
    mu_s, mu_d = (w * s64).sum(-2), (w * d64).sum(-2)
    H = np.swapaxes(s64 - mu_s[..., None, :], -1, -2) @ (w * (d64 - mu_d[..., None, :]))
    U, _, Vh = np.linalg.svd(H)
    V = np.swapaxes(Vh, -1, -2).copy()
    V[..., 2] *= np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))[..., None]
    R = V @ np.swapaxes(U, -1, -2)
    return R.astype(dt), (mu_d - (R @ mu_s[..., None])[..., 0]).astype(dt)


# ----------------------------------------------------------------------------------- numba
_U64 = np.uint64


@nb.njit(cache=True, inline="always")
def _next(state):  # pragma: no cover - numba
    """xorshift64*: returns (new_state, 64 random bits)."""
    x = state
    x ^= x >> _U64(12)
    x ^= x << _U64(25)
    x ^= x >> _U64(27)
    return x, x * _U64(0x2545F4914F6CDD1D)


@nb.njit(cache=True)
def _seed_state(seed, b):  # pragma: no cover - numba
    """splitmix64 of (seed, problem index): independent, never-zero streams."""
    z = _U64(seed) * _U64(0x9E3779B97F4A7C15) + _U64(b + 1) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    z = z ^ (z >> _U64(31))
    return z if z != _U64(0) else _U64(0x9E3779B97F4A7C15)


@nb.njit(cache=True)
def _sym3_eig(A, evec):  # pragma: no cover - numba
    """Cyclic Jacobi on a symmetric 3x3 ``A`` (overwritten); columns of ``evec`` = eigenvectors.

    Returns the eigenvalues (unsorted) as a tuple; ``A`` ends diagonal.
    """
    for i in range(3):
        for j in range(3):
            evec[i, j] = 1.0 if i == j else 0.0
    scale = abs(A[0, 0]) + abs(A[1, 1]) + abs(A[2, 2]) + 1e-300
    for _ in range(12):
        off = abs(A[0, 1]) + abs(A[0, 2]) + abs(A[1, 2])
        if off <= 1e-15 * scale:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = A[p, q]
            if abs(apq) <= 1e-300:
                continue
            theta = (A[q, q] - A[p, p]) / (2.0 * apq)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # A <- A J (columns p, q)
                akp, akq = A[k, p], A[k, q]
                A[k, p] = c * akp - s * akq
                A[k, q] = s * akp + c * akq
            for k in range(3):  # A <- J^T A (rows p, q)
                apk, aqk = A[p, k], A[q, k]
                A[p, k] = c * apk - s * aqk
                A[q, k] = s * apk + c * aqk
            for k in range(3):
                vkp, vkq = evec[k, p], evec[k, q]
                evec[k, p] = c * vkp - s * vkq
                evec[k, q] = s * vkp + c * vkq
    return A[0, 0], A[1, 1], A[2, 2]


@nb.njit(cache=True)
def _fit(src, dst, idx, n, R, t, work):  # pragma: no cover - numba
    """Unweighted Kabsch on src[idx[:n]] -> dst[idx[:n]] into R, t (``work``: (12x3) scratch).

    With ``H = sum (s - mu_s)(d - mu_d)^T = U S V^T`` the Kabsch rotation (det +1) is
    ``v1 u1^T + v2 u2^T + (v1 x v2)(u1 x u2)^T`` whatever the sign of det H, so only the two
    largest singular pairs are needed; they come from the eigenvectors of ``H H^T``. Returns
    False when the points are (numerically) collinear.
    """
    ms, md, u1, u2, v1, v2 = work[0], work[1], work[2], work[3], work[4], work[5]
    H, A, E = work[6:9], work[9:12], R  # R doubles as the eigenvector buffer until the end
    ms[:] = 0.0
    md[:] = 0.0
    for k in range(n):
        i = idx[k]
        for a in range(3):
            ms[a] += src[i, a]
            md[a] += dst[i, a]
    ms /= n
    md /= n
    H[:] = 0.0
    for k in range(n):
        i = idx[k]
        for a in range(3):
            sa = src[i, a] - ms[a]
            for b in range(3):
                H[a, b] += sa * (dst[i, b] - md[b])
    for a in range(3):
        for b in range(3):
            A[a, b] = H[a, 0] * H[b, 0] + H[a, 1] * H[b, 1] + H[a, 2] * H[b, 2]
    l0, l1, l2 = _sym3_eig(A, E)
    lam = (l0, l1, l2)
    i1 = 0 if (l0 >= l1 and l0 >= l2) else (1 if l1 >= l2 else 2)
    lo = 0 if (l0 < l1 and l0 < l2) else (1 if l1 < l2 else 2)
    if lo == i1:
        lo = (i1 + 1) % 3
    i2 = 3 - i1 - lo
    lam1, lam2 = lam[i1], lam[i2]
    # Jacobi's eigenvalues are exact to ~1e-15 lam1: below 1e-10 lam1 the second singular pair is
    # noise (collinear or coincident points, e.g. many patches on 3 pixels of a tiny object).
    if lam1 <= 0 or lam2 <= 1e-10 * lam1:
        return False
    for a in range(3):
        u1[a] = E[a, i1]
        u2[a] = E[a, i2]
    s1, s2 = np.sqrt(lam1), np.sqrt(lam2)
    for b in range(3):  # v_k = H^T u_k / s_k
        v1[b] = (H[0, b] * u1[0] + H[1, b] * u1[1] + H[2, b] * u1[2]) / s1
        v2[b] = (H[0, b] * u2[0] + H[1, b] * u2[1] + H[2, b] * u2[2]) / s2
    # Gram-Schmidt: a no-op up to rounding for a well-conditioned H; keeps R a rotation when it is not
    n1 = np.sqrt(v1[0] * v1[0] + v1[1] * v1[1] + v1[2] * v1[2])
    v1 /= n1
    d12 = v1[0] * v2[0] + v1[1] * v2[1] + v1[2] * v2[2]
    for b in range(3):
        v2[b] -= d12 * v1[b]
    n2 = np.sqrt(v2[0] * v2[0] + v2[1] * v2[1] + v2[2] * v2[2])
    if n2 <= 1e-6:
        return False
    v2 /= n2
    u3x, u3y, u3z = u1[1] * u2[2] - u1[2] * u2[1], u1[2] * u2[0] - u1[0] * u2[2], u1[0] * u2[1] - u1[1] * u2[0]
    v3x, v3y, v3z = v1[1] * v2[2] - v1[2] * v2[1], v1[2] * v2[0] - v1[0] * v2[2], v1[0] * v2[1] - v1[1] * v2[0]
    u3 = (u3x, u3y, u3z)
    v3 = (v3x, v3y, v3z)
    for a in range(3):
        for b in range(3):
            R[a, b] = v1[a] * u1[b] + v2[a] * u2[b] + v3[a] * u3[b]
    for a in range(3):
        t[a] = md[a] - (R[a, 0] * ms[0] + R[a, 1] * ms[1] + R[a, 2] * ms[2])
    return True


@nb.njit(cache=True)
def _fit3(src, dst, i0, i1, i2, R, t):  # pragma: no cover - numba
    """Kabsch of the 3-point sample (rows i0, i1, i2) into R, t, without an iterative solver.

    Same solution as :func:`_fit`: for 3 points ``H H^T`` has the source-triangle normal as null
    vector, so its two leading eigenvectors are a 2x2 symmetric eigenproblem in the triangle's
    plane (closed form). Returns False for a (numerically) collinear scene triangle.
    """
    ms0 = (src[i0, 0] + src[i1, 0] + src[i2, 0]) / 3.0
    ms1 = (src[i0, 1] + src[i1, 1] + src[i2, 1]) / 3.0
    ms2 = (src[i0, 2] + src[i1, 2] + src[i2, 2]) / 3.0
    md0 = (dst[i0, 0] + dst[i1, 0] + dst[i2, 0]) / 3.0
    md1 = (dst[i0, 1] + dst[i1, 1] + dst[i2, 1]) / 3.0
    md2 = (dst[i0, 2] + dst[i1, 2] + dst[i2, 2]) / 3.0
    H = np.zeros((3, 3))
    for i in (i0, i1, i2):
        sa = (src[i, 0] - ms0, src[i, 1] - ms1, src[i, 2] - ms2)
        db = (dst[i, 0] - md0, dst[i, 1] - md1, dst[i, 2] - md2)
        for a in range(3):
            for b in range(3):
                H[a, b] += sa[a] * db[b]
    # in-plane orthonormal basis (e1, e2) of the source triangle
    ax, ay, az = src[i1, 0] - src[i0, 0], src[i1, 1] - src[i0, 1], src[i1, 2] - src[i0, 2]
    bx, by, bz = src[i2, 0] - src[i0, 0], src[i2, 1] - src[i0, 1], src[i2, 2] - src[i0, 2]
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    na = np.sqrt(ax * ax + ay * ay + az * az)
    if nn <= 0 or na <= 0:
        return False
    nx, ny, nz = nx / nn, ny / nn, nz / nn
    e1 = (ax / na, ay / na, az / na)
    e2 = (ny * e1[2] - nz * e1[1], nz * e1[0] - nx * e1[2], nx * e1[1] - ny * e1[0])
    g1 = np.zeros(3)  # H^T e1, H^T e2
    g2 = np.zeros(3)
    for b in range(3):
        for a in range(3):
            g1[b] += H[a, b] * e1[a]
            g2[b] += H[a, b] * e2[a]
    b00 = g1[0] * g1[0] + g1[1] * g1[1] + g1[2] * g1[2]
    b11 = g2[0] * g2[0] + g2[1] * g2[1] + g2[2] * g2[2]
    b01 = g1[0] * g2[0] + g1[1] * g2[1] + g1[2] * g2[2]
    phi = 0.5 * np.arctan2(2.0 * b01, b00 - b11)  # leading eigenvector angle in (e1, e2)
    c, s = np.cos(phi), np.sin(phi)
    u1 = (c * e1[0] + s * e2[0], c * e1[1] + s * e2[1], c * e1[2] + s * e2[2])
    u2 = (-s * e1[0] + c * e2[0], -s * e1[1] + c * e2[1], -s * e1[2] + c * e2[2])
    v1x, v1y, v1z = c * g1[0] + s * g2[0], c * g1[1] + s * g2[1], c * g1[2] + s * g2[2]
    v2x, v2y, v2z = -s * g1[0] + c * g2[0], -s * g1[1] + c * g2[1], -s * g1[2] + c * g2[2]
    l1 = np.sqrt(v1x * v1x + v1y * v1y + v1z * v1z)
    if l1 <= 0:
        return False
    v1 = (v1x / l1, v1y / l1, v1z / l1)
    # Gram-Schmidt (a no-op up to rounding): near-collinear scene triangles otherwise leave
    # v1.v2 ~ 1e-6 and R R^T off the identity by as much
    d12 = v1[0] * v2x + v1[1] * v2y + v1[2] * v2z
    v2x, v2y, v2z = v2x - d12 * v1[0], v2y - d12 * v1[1], v2z - d12 * v1[2]
    l2 = np.sqrt(v2x * v2x + v2y * v2y + v2z * v2z)
    if l2 <= 1e-10 * l1:
        return False
    v2 = (v2x / l2, v2y / l2, v2z / l2)
    u3 = (u1[1] * u2[2] - u1[2] * u2[1], u1[2] * u2[0] - u1[0] * u2[2], u1[0] * u2[1] - u1[1] * u2[0])
    v3 = (v1[1] * v2[2] - v1[2] * v2[1], v1[2] * v2[0] - v1[0] * v2[2], v1[0] * v2[1] - v1[1] * v2[0])
    for a in range(3):
        for b in range(3):
            R[a, b] = v1[a] * u1[b] + v2[a] * u2[b] + v3[a] * u3[b]
    t[0] = md0 - (R[0, 0] * ms0 + R[0, 1] * ms1 + R[0, 2] * ms2)
    t[1] = md1 - (R[1, 0] * ms0 + R[1, 1] * ms1 + R[1, 2] * ms2)
    t[2] = md2 - (R[2, 0] * ms0 + R[2, 1] * ms1 + R[2, 2] * ms2)
    return True


@nb.njit(cache=True)
def _tri_area2(p, i, j, k):  # pragma: no cover - numba
    """Squared doubled area |(pj - pi) x (pk - pi)|^2 of a triangle of rows i, j, k of p."""
    ax, ay, az = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1], p[j, 2] - p[i, 2]
    bx, by, bz = p[k, 0] - p[i, 0], p[k, 1] - p[i, 1], p[k, 2] - p[i, 2]
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return cx * cx + cy * cy + cz * cz


@nb.njit(cache=True, fastmath=True)
def _score(P, Q, n, R, t, thr2):  # pragma: no cover - numba
    """Inlier count and summed inlier residual of (R, t) over the compacted (3 x n) src P, dst Q.

    Branch-free over contiguous rows so LLVM vectorises it; this loop is the RANSAC hot spot.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1],
                                                   R[1, 2], R[2, 0], R[2, 1], R[2, 2])
    t0, t1, t2 = t[0], t[1], t[2]
    cnt = 0
    res = 0.0
    for k in range(n):
        x, y, z = P[0, k], P[1, k], P[2, k]
        ex = r00 * x + r01 * y + r02 * z + t0 - Q[0, k]
        ey = r10 * x + r11 * y + r12 * z + t1 - Q[1, k]
        ez = r20 * x + r21 * y + r22 * z + t2 - Q[2, k]
        e2 = ex * ex + ey * ey + ez * ez
        inl = e2 < thr2
        cnt += inl
        res += np.sqrt(e2) if inl else 0.0
    return cnt, res


@nb.njit(cache=True)
def _mask(P, Q, n, R, t, thr2, idx, mask):  # pragma: no cover - numba
    """Write the inlier flags of (R, t) to mask[idx[:n]] (the other rows are left False)."""
    for k in range(n):
        e2 = 0.0
        for a in range(3):
            e = R[a, 0] * P[0, k] + R[a, 1] * P[1, k] + R[a, 2] * P[2, k] + t[a] - Q[a, k]
            e2 += e * e
        mask[idx[k]] = e2 < thr2


@nb.njit(cache=True)
def _ransac_one(src, dst, valid, thr, iterations, seed, b, refit, T_out, mask_out):  # pragma: no cover
    N = src.shape[0]
    idx = np.empty(N, np.int64)
    n = 0
    for i in range(N):
        mask_out[i] = False
        if valid[i]:
            idx[n] = i
            n += 1
    if n < 3:
        return 0
    P = np.empty((3, n))  # compacted, transposed: contiguous rows for the scoring loop
    Q = np.empty((3, n))
    for k in range(n):
        for a in range(3):
            P[a, k] = src[idx[k], a]
            Q[a, k] = dst[idx[k], a]
    thr2 = thr * thr
    min_area2 = (2.0 * _MIN_AREA_FRACTION * thr2) ** 2  # doubled area, squared
    R = np.empty((3, 3))
    t = np.empty(3)
    Rb = np.eye(3)
    tb = np.zeros(3)
    work = np.empty((12, 3))
    best_cnt = 0
    best_res = np.inf
    state = _seed_state(seed, b)
    for _ in range(iterations):
        state, r0 = _next(state)
        state, r1 = _next(state)
        state, r2 = _next(state)
        a = np.int64(r0 % _U64(n))
        c1 = np.int64(r1 % _U64(n - 1))
        c2 = np.int64(r2 % _U64(n - 2))
        c1 += c1 >= a  # distinct and uniform over ordered triples
        lo, hi = min(a, c1), max(a, c1)
        c2 += c2 >= lo
        c2 += c2 >= hi
        i0, i1, i2 = idx[a], idx[c1], idx[c2]
        if _tri_area2(src, i0, i1, i2) < min_area2 or _tri_area2(dst, i0, i1, i2) < min_area2:
            continue
        if not _fit3(src, dst, i0, i1, i2, R, t):
            continue
        cnt, res = _score(P, Q, n, R, t, thr2)
        if cnt > best_cnt or (cnt == best_cnt and cnt > 0 and res / cnt < best_res):
            best_cnt = cnt
            best_res = res / cnt
            Rb[:] = R
            tb[:] = t
    if best_cnt == 0:
        return 0
    if refit:
        inl = np.empty(n, np.int64)
        probe = np.zeros(N, np.bool_)
        for _ in range(_REFIT_ROUNDS):
            if best_cnt < 3:
                break
            _mask(P, Q, n, Rb, tb, thr2, idx, probe)
            m = 0
            for k in range(n):
                if probe[idx[k]]:
                    inl[m] = idx[k]
                    m += 1
            if not _fit(src, dst, inl, m, R, t, work):
                break
            cnt, _ = _score(P, Q, n, R, t, thr2)
            if cnt < best_cnt:
                break
            grew = cnt > best_cnt
            best_cnt = cnt
            Rb[:] = R
            tb[:] = t
            if not grew:
                break
    _mask(P, Q, n, Rb, tb, thr2, idx, mask_out)
    for a in range(3):
        for c in range(3):
            T_out[a, c] = Rb[a, c]
        T_out[a, 3] = tb[a]
    return best_cnt


@nb.njit(parallel=True, cache=True)
def _ransac_batch(src, dst, valid, thr, iterations, seed, refit, T, n_inl, mask):  # pragma: no cover
    for b in nb.prange(src.shape[0]):
        n_inl[b] = _ransac_one(src[b], dst[b], valid[b], thr[b], iterations, seed, b, refit,
                               T[b], mask[b])


def _ransac_numba(src, dst, valid, thr, iterations, seed, refit):
    B, N, _ = src.shape
    T = np.tile(np.eye(4), (B, 1, 1))
    n_inl = np.zeros(B, np.int64)
    mask = np.zeros((B, N), np.bool_)
    _ransac_batch(np.ascontiguousarray(src, np.float64), np.ascontiguousarray(dst, np.float64),
                  np.ascontiguousarray(valid, np.bool_), np.ascontiguousarray(thr, np.float64),
                  int(iterations), int(seed), bool(refit), T, n_inl, mask)
    return T, n_inl, mask


# ----------------------------------------------------------------------------------- torch
def _cross_norm2(a, b, c):
    """Squared doubled triangle areas ``|(b - a) x (c - a)|^2`` of ``(...x3)`` corners."""
    return torch.linalg.cross(b - a, c - a, dim=-1).pow(2).sum(-1)


def _count(R, t, src, dst, valid, thr):
    """Inlier mask (B x I x N) and residuals of poses R (BxIx3x3), t (BxIx3)."""
    pred = torch.einsum("biac,bnc->bina", R, src) + t[:, :, None]
    res = (pred - dst[:, None]).norm(dim=-1)
    return (res < thr[:, None, None]) & valid[:, None], res


def _ransac_torch(src, dst, valid, thr, iterations, seed, refit):
    B, N, _ = src.shape
    dev, dt = src.device, src.dtype
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    keys = torch.rand((B, iterations, N), generator=gen).to(dev)
    keys = keys.masked_fill(~valid[:, None], -1.0)  # invalid rows are drawn only if < 3 valid
    pick = keys.topk(3, dim=-1).indices  # (B x I x 3) distinct indices
    ok = torch.gather(valid[:, None].expand(-1, iterations, -1), 2, pick).all(-1)
    bidx = torch.arange(B, device=dev)[:, None, None]
    s3, d3 = src[bidx, pick], dst[bidx, pick]  # (B x I x 3 x 3)
    min_area2 = (2.0 * _MIN_AREA_FRACTION * thr**2) ** 2
    for p in (s3, d3):
        ok &= _cross_norm2(p[..., 0, :], p[..., 1, :], p[..., 2, :]) >= min_area2[:, None]
    R, t = kabsch(s3, d3)
    inl, res = _count(R, t, src, dst, valid, thr)
    cnt = torch.where(ok, inl.sum(-1), -1)
    mean_res = torch.where(inl, res, 0).sum(-1) / inl.sum(-1).clamp_min(1)
    best_cnt = cnt.max(-1, keepdim=True).values
    tie = torch.where(cnt == best_cnt, mean_res, torch.inf)
    best = tie.argmin(-1)  # lowest residual among the max-count hypotheses, then lowest index
    ar = torch.arange(B, device=dev)
    Rb, tb = R[ar, best], t[ar, best]
    n_inl = torch.where(best_cnt[:, 0] > 0, best_cnt[:, 0], 0)
    mask = inl[ar, best] & (n_inl > 0)[:, None]
    if refit:
        active = n_inl >= 3
        for _ in range(_REFIT_ROUNDS):
            Rr, tr = kabsch(src, dst, mask.to(dt))
            inl_r = _count(Rr[:, None], tr[:, None], src, dst, valid, thr)[0][:, 0]
            cnt_r = inl_r.sum(-1)
            keep = active & (cnt_r >= n_inl)
            Rb = torch.where(keep[:, None, None], Rr, Rb)
            tb = torch.where(keep[:, None], tr, tb)
            mask = torch.where(keep[:, None], inl_r, mask)
            active = keep & (cnt_r > n_inl)
            n_inl = mask.sum(-1)
            if not bool(active.any()):
                break
    eye = torch.eye(3, dtype=dt, device=dev).expand(B, 3, 3)
    found = n_inl > 0
    T = make_transform(torch.where(found[:, None, None], Rb, eye),
                       torch.where(found[:, None], tb, torch.zeros_like(tb)))
    return T, n_inl.long(), mask


def ransac_kabsch(src_model, dst_scene, valid, threshold, *, iterations: int = 1000,
                  min_inliers: int = 6, seed: int = 0, refit: bool = True,
                  backend: str = "auto") -> RansacResult:
    """Robust rigid fit ``dst_scene ~ R src_model + t`` for B padded problems at once.

    Args:
        src_model: (BxNx3) model-frame correspondence points (mm), numpy or torch.
        dst_scene: (BxNx3) scene (camera-frame) points.
        valid: (BxN) bool, which rows are real correspondences (padding is False).
        threshold: tau in mm, float or (B,).
        iterations: 3-point samples per problem (degenerate ones count).
        min_inliers: ``valid`` needs at least this many inliers (paper: 6).
        seed: the same seed gives the same result on the same backend.
        refit: Kabsch on the inliers of the best sample (repeated while it gains inliers),
            kept only if it loses none.
        backend: "numba" (CPU), "torch" (any device) or "auto" (numba for numpy/CPU input,
            torch for CUDA tensors).
    Returns:
        :class:`RansacResult`, numpy for numpy input, torch (input device) for torch input.
    """
    is_torch = isinstance(src_model, torch.Tensor)
    if src_model.ndim != 3 or src_model.shape[-1] != 3 or dst_scene.shape != src_model.shape \
            or tuple(valid.shape) != tuple(src_model.shape[:2]):
        raise ValueError(f"ransac_kabsch needs src, dst (BxNx3) and valid (BxN); got "
                         f"{tuple(src_model.shape)}, {tuple(dst_scene.shape)}, {tuple(valid.shape)}")
    if backend not in ("auto", "numba", "torch"):
        raise ConfigError(f"unknown RANSAC backend '{backend}' (auto, numba, torch)")
    if iterations < 1:
        raise ConfigError(f"RANSAC iterations must be >= 1, got {iterations}")
    B = src_model.shape[0]
    dev = src_model.device if is_torch else torch.device("cpu")
    if backend == "auto":
        backend = "numba" if dev.type == "cpu" else "torch"
    if backend == "numba":
        to_np = (lambda x: x.detach().cpu().numpy()) if is_torch else np.asarray
        thr = np.broadcast_to(np.asarray(to_np(threshold) if isinstance(threshold, torch.Tensor)
                                         else threshold, np.float64), (B,))
        T, n_inl, mask = _ransac_numba(to_np(src_model), to_np(dst_scene), to_np(valid), thr,
                                       iterations, seed, refit)
        if is_torch:
            T = torch.from_numpy(T).to(device=dev, dtype=src_model.dtype)
            n_inl, mask = torch.from_numpy(n_inl).to(dev), torch.from_numpy(mask).to(dev)
        else:
            T = T.astype(np.result_type(src_model.dtype, np.float32))
        return RansacResult(T, n_inl, mask, n_inl >= min_inliers)
    src = src_model if is_torch else torch.from_numpy(np.asarray(src_model))
    dst = dst_scene if is_torch else torch.from_numpy(np.asarray(dst_scene))
    dst = dst.to(src.dtype)
    v = (valid if is_torch else torch.from_numpy(np.asarray(valid))).to(device=src.device,
                                                                       dtype=torch.bool)
    thr = torch.as_tensor(threshold, dtype=src.dtype, device=src.device).expand(B).clone()
    T, n_inl, mask = _ransac_torch(src, dst, v, thr, int(iterations), seed, refit)
    if not is_torch:
        T, n_inl, mask = T.numpy(), n_inl.numpy(), mask.numpy()
    return RansacResult(T, n_inl, mask, n_inl >= min_inliers)
