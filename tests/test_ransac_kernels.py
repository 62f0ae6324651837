"""ransac.py's numba kernels, called directly, against independent references: numpy/scipy
(eigen-decomposition, SVD Kabsch, cross products, brute-force residuals) and the published
splitmix64 / xorshift64* generators written out with Python integers.

These are the tests of ``make mutation``'s "ransac.py (numba kernels)" row, where the kernels run
as plain Python: inputs stay small (a few points, a few iterations)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geo6dpose.inference import ransac as rs
from geo6dpose.inference.ransac import ransac_kabsch
from test_ransac import reference_refit  # the documented refit loop, replayed

M64 = (1 << 64) - 1


# ---- references ---------------------------------------------------------------------------------


def splitmix_seed(seed: int, b: int) -> int:
    """The documented seeding: splitmix64's mix of seed * golden + (b + 1) * C1; never 0."""
    z = (seed * 0x9E3779B97F4A7C15 + (b + 1) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    z ^= z >> 31
    return z if z else 0x9E3779B97F4A7C15


def xorshift64star(x: int) -> tuple[int, int]:
    """Vigna's xorshift64* (shifts 12, 25, 27; multiplier 0x2545F4914F6CDD1D): (state, output)."""
    x ^= x >> 12
    x ^= (x << 25) & M64
    x ^= x >> 27
    return x, (x * 0x2545F4914F6CDD1D) & M64


def draw_triple(state: int, n: int) -> tuple[int, tuple[int, int, int]]:
    """Three distinct positions of n: the r0 % n-th, then the r1 % (n-1)-th of the rest, then
    the r2 % (n-2)-th of what remains (uniform over ordered triples)."""
    state, r0 = xorshift64star(state)
    state, r1 = xorshift64star(state)
    state, r2 = xorshift64star(state)
    rest = list(range(n))
    a = rest.pop(r0 % n)
    b = rest.pop(r1 % (n - 1))
    c = rest.pop(r2 % (n - 2))
    return state, (a, b, c)


def svd_fit(src, dst):
    """Least-squares rotation (scipy) and translation of dst ~ R src + t."""
    ms, md = src.mean(0), dst.mean(0)
    R = Rotation.align_vectors(dst - md, src - ms)[0].as_matrix()
    return R, md - R @ ms


# ---- random streams -----------------------------------------------------------------------------


@pytest.mark.parametrize("seed, b", [(0, 0), (0, 1), (1, 0), (12345, 7), (2**40 + 3, 2)])
def test_seed_state_is_splitmix64_of_seed_and_problem(seed, b):
    assert int(rs._seed_state(seed, b)) == splitmix_seed(seed, b)


def test_seed_state_never_returns_zero():
    """The one seed whose mix is 0 (seed * golden = -(b + 1) * C1 mod 2^64) gets the fixed stream."""
    inv = pow(0x9E3779B97F4A7C15, -1, 1 << 64)
    seed = (-(0 + 1) * 0xBF58476D1CE4E5B9 * inv) & M64
    assert (seed * 0x9E3779B97F4A7C15 + 0xBF58476D1CE4E5B9) & M64 == 0
    assert int(rs._seed_state(seed, 0)) == 0x9E3779B97F4A7C15


@pytest.mark.parametrize("x0", [1, 0x9E3779B97F4A7C15, 2**63 + 12345, 42])
def test_next_is_xorshift64star(x0):
    x = x0
    for _ in range(5):
        s, out = rs._next(np.uint64(x))
        x, ref = xorshift64star(x)
        assert (int(s) & M64, int(out) & M64) == (x, ref)  # compiled, the bits come back as int64


def _spread_problem(seed, N, tau):
    """A rigid motion plus 5 mm noise of points ~300 mm apart: every triple fits its own pose and
    no triangle is degenerate for tau (checked)."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-300, 300, (N, 3))
    dst = src @ Rotation.random(random_state=seed).as_matrix().T + rng.normal(0, 100, 3) + rng.normal(0, 5, (N, 3))
    min_area2 = (2 * 0.005 * tau**2) ** 2
    for tri in itertools.combinations(range(N), 3):
        for p in (src, dst):
            assert np.sum(np.cross(p[tri[1]] - p[tri[0]], p[tri[2]] - p[tri[0]]) ** 2) > 1.5 * min_area2
    return src, dst


def _residuals(src, dst, R, t):
    return np.linalg.norm(src @ R.T + t - dst, axis=1)


@pytest.mark.parametrize("seed", [0, 3, 9, 123])
def test_samples_follow_the_documented_streams(seed):
    """iterations=1, refit=False: the pose is the scipy fit of exactly the triple the reference
    streams draw, per problem b (own stream), over the valid rows only (rows 2 and 5 of 8
    invalid), and the mask its strict inliers."""
    B, N, tau = 3, 8, 100.0
    src, dst = zip(*[_spread_problem(100 * seed + b, N, tau) for b in range(B)])
    src, dst = np.stack(src), np.stack(dst)
    valid = np.ones((B, N), bool)
    valid[:, [2, 5]] = False
    rows = np.flatnonzero(valid[0])
    res = ransac_kabsch(src, dst, valid, tau, iterations=1, refit=False, seed=seed, min_inliers=3,
                        backend="numba")
    for b in range(B):
        _, tri = draw_triple(splitmix_seed(seed, b), len(rows))
        R, t = svd_fit(src[b, rows[list(tri)]], dst[b, rows[list(tri)]])
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, :3], R, atol=1e-9, err_msg=str(b))
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, 3], t, atol=1e-6, err_msg=str(b))
        inl = (_residuals(src[b], dst[b], R, t) < tau) & valid[b]
        assert res.inlier_mask[b].tolist() == inl.tolist()
        assert res.n_inliers[b] == inl.sum() >= 3


@pytest.mark.parametrize("seed", [1, 5, 6])
def test_best_of_several_documented_samples(seed):
    """iterations=6 (same streams): the kept pose is the first drawn triple with the most inliers,
    ties to the lower mean inlier residual (the documented rule, replayed with scipy)."""
    tau, N = 12.0, 7
    src, dst = _spread_problem(seed, N, tau)
    res = ransac_kabsch(src[None], dst[None], np.ones((1, N), bool), tau, iterations=6, refit=False,
                        seed=seed, min_inliers=3, backend="numba")
    state, best = splitmix_seed(seed, 0), None
    for _ in range(6):
        state, tri = draw_triple(state, N)
        R, t = svd_fit(src[list(tri)], dst[list(tri)])
        r = _residuals(src, dst, R, t)
        key = (-(r < tau).sum(), r[r < tau].mean())
        if best is None or key < best[0]:
            best = (key, R, t)
    _, R, t = best
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R, atol=1e-9)
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, 3], t, atol=1e-6)
    assert res.n_inliers[0] == -best[0][0]


def test_three_valid_rows_have_one_sample():
    tau = 100.0
    src, dst = _spread_problem(2, 3, tau)
    three = ransac_kabsch(src[None], dst[None], np.ones((1, 3), bool), tau, iterations=2,
                          refit=False, seed=4, min_inliers=3, backend="numba")
    R3, t3 = svd_fit(src, dst)
    np.testing.assert_allclose(three.T_scene_from_model[0, :3, :3], R3, atol=1e-9)
    np.testing.assert_allclose(three.T_scene_from_model[0, :3, 3], t3, atol=1e-6)


# ---- the batch kernel's outputs -----------------------------------------------------------------


def test_batch_kernel_writes_every_output_row():
    """Called directly with garbage in its output buffers: the mask is cleared for rows that are
    invalid or of a failed problem, the counts written, T written for solved problems only."""
    rng = np.random.default_rng(4)
    N = 6
    R0 = Rotation.random(random_state=4).as_matrix()
    s = rng.uniform(-50, 50, (N, 3))
    src = np.stack([s, s, s])
    dst = np.stack([s @ R0.T + [5.0, 6.0, 7.0], s @ R0.T, s])
    valid = np.ones((3, N), bool)
    valid[0, 4] = False
    valid[2, 2:] = False  # 2 valid rows: nothing to sample
    T = np.full((3, 4, 4), 7.0)
    n_inl = np.full(3, -5, np.int64)
    mask = np.ones((3, N), np.bool_)
    rs._ransac_batch(src, dst, valid, np.full(3, 1.0), 20, 0, True, T, n_inl, mask)
    assert n_inl.tolist() == [5, 6, 0]
    assert mask.tolist() == [[True] * 4 + [False, True], [True] * N, [False] * N]
    np.testing.assert_allclose(T[0, :3, :3], R0, atol=1e-9)
    np.testing.assert_allclose(T[0, :3, 3], [5.0, 6.0, 7.0], atol=1e-9)
    np.testing.assert_allclose(T[1, :3, :3], R0, atol=1e-9)
    np.testing.assert_allclose(T[1, :3, 3], 0.0, atol=1e-9)
    assert (T[:2, 3] == 7.0).all() and (T[2] == 7.0).all()  # the wrapper owns the last row / failures


# ---- the fits -----------------------------------------------------------------------------------


@pytest.mark.parametrize("case", range(6))
def test_sym3_eig_matches_numpy_eigh(case):
    rng = np.random.default_rng(case)
    A = rng.normal(0, 10 ** case, (3, 3))
    A = A + A.T
    if case == 4:
        A[0, 1] = A[1, 0] = 0.0  # a zero off-diagonal pair is skipped
    if case == 5:
        A = np.diag([3.0, -1.0, 2.0])  # already diagonal
    W, E = A.copy(), np.empty((3, 3))
    lam = np.array(rs._sym3_eig(W, E))
    ref = np.linalg.eigvalsh(A)
    scale = np.abs(ref).max()
    np.testing.assert_allclose(np.sort(lam), ref, atol=1e-13 * scale)
    np.testing.assert_allclose(np.diag(W), lam)
    np.testing.assert_allclose(W - np.diag(lam), 0.0, atol=1e-13 * scale)
    np.testing.assert_allclose(E.T @ E, np.eye(3), atol=1e-13)
    np.testing.assert_allclose(A @ E, E * lam, atol=1e-12 * scale)


def test_sym3_eig_negative_and_close_eigenvalues():
    Q = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    for lam in ([-5.0, 1.0, 7.0], [2.0, 2.0 + 1e-9, -3.0], [1e6, 1.0, 1e-6]):
        A = Q @ np.diag(lam) @ Q.T
        W, E = A.copy(), np.empty((3, 3))
        got = np.array(rs._sym3_eig(W, E))
        np.testing.assert_allclose(np.sort(got), np.sort(lam), atol=1e-9 * max(map(abs, lam)))
        np.testing.assert_allclose(A @ E, E * got, atol=1e-9 * max(map(abs, lam)))


@pytest.mark.parametrize("n", [3, 4, 9])
def test_fit_on_an_index_subset_matches_scipy(n):
    """_fit uses rows idx[:n] only (the rest of idx and of the arrays is ignored)."""
    rng = np.random.default_rng(n)
    src = rng.normal(0, 40, (12, 3))
    dst = src @ Rotation.random(random_state=n).as_matrix().T + rng.normal(0, 200, 3) + rng.normal(0, 3, (12, 3))
    idx = rng.permutation(12)
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(src, dst, idx, n, R, t, work)
    R_ref, t_ref = svd_fit(src[idx[:n]], dst[idx[:n]])
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-7)


def test_fit_reflection_case_is_a_rotation():
    """dst mirrored: det H < 0, the fit is still the best proper rotation (scipy)."""
    rng = np.random.default_rng(11)
    src = rng.normal(0, 30, (10, 3))
    dst = src * [1.0, 1.0, -1.0] + [1.0, 2.0, 3.0]
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(src, dst, np.arange(10), 10, R, t, work)
    R_ref, t_ref = svd_fit(src, dst)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-7)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_fit_rejects_collinear_and_coincident_points():
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    line = np.outer(np.arange(6.0), [1.0, 2.0, -1.0]) + [10.0, 0.0, 5.0]
    assert not rs._fit(line, line + 3.0, np.arange(6), 6, R, t, work)
    same = np.tile([1.0, 2.0, 3.0], (5, 1))
    assert not rs._fit(same, same + 1.0, np.arange(5), 5, R, t, work)
    # nearly collinear: kept iff lam2 > 1e-10 lam1 (eigenvalues of H H^T, numpy)
    for bump, ok in ((0.1, True), (0.01, False)):
        thin = line.copy()
        thin[::2, 2] += bump
        c = thin - thin.mean(0)
        lam = np.linalg.eigvalsh((c.T @ c) @ (c.T @ c).T)
        assert (lam[1] > 1e-10 * lam[2]) == ok and abs(np.log10(lam[1] / lam[2]) + 10) > 0.5
        assert rs._fit(thin, thin + 3.0, np.arange(6), 6, R, t, work) == ok
        if ok:
            np.testing.assert_allclose(R, np.eye(3), atol=1e-6)
            np.testing.assert_allclose(t, 3.0, atol=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_fit3_matches_scipy_on_any_rows(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(0, 40, (6, 3))
    dst = src @ Rotation.random(random_state=seed).as_matrix().T + rng.normal(0, 100, 3) + rng.normal(0, 8, (6, 3))
    R, t = np.empty((3, 3)), np.empty(3)
    rows = (4, 1, 3)
    assert rs._fit3(src, dst, *rows, R, t)
    R_ref, t_ref = svd_fit(src[list(rows)], dst[list(rows)])
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-7)


def test_fit3_rejects_collinear_or_coincident_triangles():
    R, t = np.empty((3, 3)), np.empty(3)
    tri = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    line = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 1.0], [20.0, 10.0, 2.0]])
    assert not rs._fit3(line, tri, 0, 1, 2, R, t)  # collinear source: no normal
    assert not rs._fit3(tri, line, 0, 1, 2, R, t)  # collinear scene: no second direction
    first_twice = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 10.0, 0.0]])
    assert not rs._fit3(first_twice, tri, 0, 1, 2, R, t)
    same = np.tile([4.0, 5.0, 6.0], (3, 1))
    assert not rs._fit3(tri, same, 0, 1, 2, R, t)  # scene collapsed to a point
    assert rs._fit3(tri, tri + 1.0, 0, 1, 2, R, t)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, 1.0, atol=1e-12)


def test_tri_area2_is_the_squared_cross_product():
    rng = np.random.default_rng(5)
    p = rng.normal(0, 10, (5, 3))
    for i, j, k in [(0, 1, 2), (4, 2, 0), (3, 1, 4)]:
        ref = np.sum(np.cross(p[j] - p[i], p[k] - p[i]) ** 2)
        assert np.isclose(rs._tri_area2(p, i, j, k), ref, rtol=1e-12)


# ---- scoring and masks --------------------------------------------------------------------------


def _pairs_at_residuals(seed: int, r: np.ndarray):
    """``(P, Q, R, t)``: random model points P (3 x n) and scene points Q = R P + t moved by
    residuals of norm ``r (n,)`` in random directions."""
    rng = np.random.default_rng(seed)
    n = len(r)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(0, 10, 3)
    P = rng.normal(0, 20, (3, n))
    E = rng.normal(0, 1, (3, n))
    E /= np.linalg.norm(E, axis=0)
    return P, R @ P + t[:, None] + E * r, R, t


def test_score_counts_strict_inliers_and_sums_their_residuals():
    r = np.array([0.5, 1.0, 2.0 + 1e-9, 2.0 - 1e-9, 3.5, 0.0, 10.0, 1.5, 2.5])  # residual norms; thr = 2
    n = len(r)
    P, Q, R, t = _pairs_at_residuals(6, r)
    cnt, res = rs._score(P, Q, n, R, t, 4.0)
    inl = r < 2.0
    assert cnt == inl.sum() == 5
    assert np.isclose(res, r[inl].sum(), rtol=1e-12)
    cnt, res = rs._score(P, Q, 6, R, t, 4.0)  # only the first n columns count
    assert cnt == (r[:6] < 2.0).sum() and np.isclose(res, r[:6][r[:6] < 2.0].sum())


def test_mask_writes_the_strict_inliers_at_their_rows():
    r = np.array([0.5, 2.0 + 1e-9, 3.0, 2.0 - 1e-9, 0.0, 7.0])
    n = len(r)
    P, Q, R, t = _pairs_at_residuals(8, r)
    idx = np.array([7, 1, 4, 0, 9, 3])
    mask = np.zeros(10, np.bool_)
    mask[[2, 5]] = True  # rows outside idx are left as they are
    rs._mask(P, Q, n, R, t, 4.0, idx, mask)
    want = np.zeros(10, bool)
    want[[2, 5]] = True
    want[idx[r < 2.0]] = True
    assert mask.tolist() == want.tolist()


# ---- fits: conditioning, scale and position ------------------------------------------------------


@pytest.mark.parametrize("p, q", [(0, 1), (0, 2), (1, 2)])
def test_sym3_eig_one_off_diagonal_pair_on_a_zero_diagonal(p, q):
    """Only A[p, q] = A[q, p] non-zero, the diagonal zero: one rotation diagonalises it; the
    convergence test has to see that very entry (eigenvalues +-3 and 0)."""
    A = np.zeros((3, 3))
    A[p, q] = A[q, p] = 3.0
    W, E = A.copy(), np.empty((3, 3))
    lam = np.array(rs._sym3_eig(W, E))
    np.testing.assert_allclose(np.sort(lam), [-3.0, 0.0, 3.0], atol=1e-14)
    np.testing.assert_allclose(A @ E, E * lam, atol=1e-14)
    np.testing.assert_allclose(E.T @ E, np.eye(3), atol=1e-14)


@pytest.mark.parametrize("scale", [1e-3, 1e-6, 1e-12])
def test_sym3_eig_small_matrices(scale):
    """The convergence threshold is relative: a matrix of tiny entries (H H^T of points 0.01 mm
    apart is ~1e-8) is diagonalised as precisely as one of order 1."""
    rng = np.random.default_rng(21)
    for _ in range(3):
        A = rng.normal(0, scale, (3, 3))
        A = A + A.T
        W, E = A.copy(), np.empty((3, 3))
        lam = np.array(rs._sym3_eig(W, E))
        ref = np.linalg.eigvalsh(A)
        s = np.abs(ref).max()
        np.testing.assert_allclose(np.sort(lam), ref, atol=1e-13 * s)
        np.testing.assert_allclose(A @ E, E * lam, atol=1e-12 * s)


def _pose(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    return R, np.random.default_rng(seed).normal(0, 100, 3)


@pytest.mark.parametrize("offset", [0.0, 1e5, -3e5])
def test_fits_do_not_depend_on_where_the_points_are(offset):
    """Both clouds 100 m (1e5 mm) from the origin along a slanted axis: _fit and _fit3 still equal
    scipy's fit of the same (float64) points to 1e-10, as at the origin (both centre first)."""
    rng = np.random.default_rng(7)
    R0, t0 = _pose(7)
    s = rng.normal(0, 10, (6, 3))
    d = s @ R0.T + t0 + rng.normal(0, 0.1, (6, 3))
    shift = offset * np.array([0.6, -0.48, 0.64])
    s, d = s + shift, d - 0.5 * shift
    R_ref, t_ref = svd_fit(s, d)
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(s, d, np.arange(6), 6, R, t, work)
    np.testing.assert_allclose(R, R_ref, atol=1e-10)
    np.testing.assert_allclose(s @ R.T + t, s @ R_ref.T + t_ref, atol=1e-5)
    R3_ref, t3_ref = svd_fit(s[[5, 0, 2]], d[[5, 0, 2]])
    assert rs._fit3(s, d, 5, 0, 2, R, t)
    np.testing.assert_allclose(R, R3_ref, atol=1e-10)
    np.testing.assert_allclose(s @ R.T + t, s @ R3_ref.T + t3_ref, atol=1e-5)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_fit_does_not_depend_on_the_unit(scale):
    """Points 0.01 mm apart (or 10 m): the rotation is the one of the same points in mm, and t
    scales with them (H and H H^T are ~1e-4 and ~1e-8 at the small end)."""
    rng = np.random.default_rng(12)
    R0, t0 = _pose(12)
    s = rng.normal(0, 10, (6, 3))
    d = s @ R0.T + t0 + rng.normal(0, 0.2, (6, 3))
    R_ref, t_ref = svd_fit(s, d)
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(s * scale, d * scale, np.arange(6), 6, R, t, work)
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    np.testing.assert_allclose(t, t_ref * scale, atol=1e-10 * scale)


def test_fit_of_axis_aligned_points_is_exact():
    """Points on the coordinate axes: H is diagonal, its eigenvectors are the axes exactly (so
    v1, v2 have exact zero components); the fit is R = I, t exact."""
    s = np.array([[3.0, 0, 0], [-3, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 1], [0, 0, -1]])
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(s, s + [1.0, 2.0, 3.0], np.arange(6), 6, R, t, work)
    np.testing.assert_array_equal(R, np.eye(3))
    np.testing.assert_array_equal(t, [1.0, 2.0, 3.0])


@pytest.mark.parametrize("axes", list(itertools.permutations(range(3), 2)))
def test_fit_collinearity_test_for_every_eigenvalue_order(axes):
    """Points on a line along axis a with a small bump along axis b (H diagonal, so the Jacobi
    eigenvalues come back in axis order: every ordering of largest / middle / zero is met).
    Kept iff lam2 > 1e-10 lam1 with lam1 the largest eigenvalue of H H^T: the bump 0.1 is kept
    (ratio 1.6e-5... of 1e-10), 1e-3 is not (1.6e-13)."""
    a, b = axes
    x = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    y = np.array([1.0, -1.0, 0.0, -1.0, 1.0])  # sum y = sum x y = 0: H = diag(10, 4 eps^2, 0)
    for eps, ok in ((0.1, True), (1e-3, False)):
        s = np.zeros((5, 3))
        s[:, a], s[:, b] = x, eps * y
        lam1, lam2 = 100.0, 16 * eps**4
        assert (lam2 > 1e-10 * lam1) == ok
        R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
        assert rs._fit(s, s + 5.0, np.arange(5), 5, R, t, work) == ok, eps
        if ok:
            np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(t, 5.0, atol=1e-12)


def test_fit_near_the_collinearity_threshold_is_still_a_rotation():
    """lam2 ~ 2e-10 lam1 (just kept): the eigenvector error makes v1.v2 ~ 1e-11 before the
    Gram-Schmidt step; after it R is orthonormal to rounding and equals the exact rotation."""
    R0 = Rotation.from_euler("xyz", [0.4, -0.7, 1.9]).as_matrix()
    thin = np.outer(np.arange(6.0), [1.0, 2.0, -1.0]) + [10.0, 0.0, 5.0]
    thin[::2, 2] += 0.036
    c = thin - thin.mean(0)
    lam = np.linalg.eigvalsh((c.T @ c) @ (c.T @ c).T)
    assert 1e-10 < lam[1] / lam[2] < 1e-9
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit(thin, thin @ R0.T, np.arange(6), 6, R, t, work)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
    np.testing.assert_allclose(R, R0, atol=1e-11)


def test_fit_of_non_finite_points_does_not_raise():
    """A NaN point (numba kernels cannot raise): _fit returns, and no finite pose comes back
    as a success."""
    rng = np.random.default_rng(2)
    s = rng.normal(0, 10, (5, 3))
    s[3, 1] = np.nan
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    ok = rs._fit(s, s + 1.0, np.arange(5), 5, R, t, work)
    assert not ok or not np.isfinite(R).all()


@pytest.mark.parametrize("seed", range(4))
def test_fit3_nearly_collinear_scene_is_still_a_rotation(seed):
    """Scene triangle collinear to 2e-9 (kept: l2 > 1e-10 l1): the closed-form v2 then has a
    component along v1 of up to ~1e-7; the Gram-Schmidt step leaves R orthonormal to rounding."""
    rng = np.random.default_rng(seed)
    src = rng.normal(0, 50, (3, 3))
    a, b = rng.normal(0, 100, (2, 3))
    u = (b - a) / np.linalg.norm(b - a)
    off = rng.normal(0, 1, 3)
    off -= (off @ u) * u  # off the line by 2e-9 of its length
    dst = np.stack([a, b, a + 0.37 * (b - a) + 2e-9 * np.linalg.norm(b - a) * off / np.linalg.norm(off)])
    R, t = np.empty((3, 3)), np.empty(3)
    assert rs._fit3(src, dst, 0, 1, 2, R, t)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
    assert np.isclose(np.linalg.det(R), 1.0, atol=1e-13)


@pytest.mark.parametrize("w", [1e-9, 1e-10])
def test_fit3_rejects_a_needle_scene_triangle(w):
    """Scene triangle 100 mm long and w wide (l2 / l1 = s2 / s1 of H ~ 1e-11, 1e-12, below
    1e-10), with a source triangle of 100 mm sides: rejected whatever the size of l1 (~1e4)."""
    R0 = Rotation.from_euler("xyz", [0.4, -0.7, 1.9]).as_matrix()
    tri = np.array([[0.0, 0, 0], [100, 0, 0], [30, 80, 0]])
    needle = np.array([[0.0, 0, 0], [100, 0, 0], [50, w, 0]]) @ R0.T + [10, 20, 30]
    sv = np.linalg.svd((tri - tri.mean(0)).T @ (needle - needle.mean(0)), compute_uv=False)
    assert sv[1] < 1e-10 * sv[0] and sv[0] > 1e3
    R, t = np.empty((3, 3)), np.empty(3)
    assert not rs._fit3(tri, needle, 0, 1, 2, R, t)


def test_score_and_mask_at_exactly_the_threshold():
    """A residual exactly tau is not an inlier (strict <, as documented): integer points, R = I."""
    P = np.array([[0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0]])
    Q = P + np.array([[2.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, -2.5]])  # 2, 1, 2, 2.5
    R, t = np.eye(3), np.zeros(3)
    cnt, res = rs._score(P, Q, 4, R, t, 4.0)
    assert cnt == 1 and res == 1.0
    mask = np.zeros(4, np.bool_)
    rs._mask(P, Q, 4, R, t, 4.0, np.arange(4), mask)
    assert mask.tolist() == [False, True, False, False]
    cnt, _ = rs._score(P, Q, 4, R, t, 6.25)  # 2.5 < 2.5 neither
    assert cnt == 3


# ---- the search: skipped samples, ties, refits -----------------------------------------------------


def _seed_drawing_first(n, first, then=None, iterations=5):
    """The smallest seed whose problem-0 stream draws a permutation of `first` first (and, if
    given, a triple that is not in `then` later), by the reference streams."""
    for seed in range(10_000):
        state, tri = draw_triple(splitmix_seed(seed, 0), n)
        if set(tri) != set(first):
            continue
        later = []
        for _ in range(iterations - 1):
            state, tri = draw_triple(state, n)
            later.append(set(tri))
        if then is None or any(tr != set(then) for tr in later):
            return seed
    raise AssertionError("no seed")


def _one(src, dst, tau, **kw):
    kw = {"min_inliers": 3, "backend": "numba", **kw}
    return ransac_kabsch(src[None], dst[None], np.ones((1, len(src)), bool), tau, **kw)


@pytest.mark.parametrize("thin_cloud", ["src", "dst"])
def test_sample_degenerate_in_either_cloud_is_skipped(thin_cloud):
    """A 3-point problem whose triangle is below the area threshold in one cloud only (doubled
    area 0.5 mm^2 < 0.01 tau^2 = 1, the other 1.5): the only sample is skipped, no pose; with
    tau = 6 (0.01 tau^2 = 0.36) both are above it and the exact pose is found."""
    R0, t0 = _pose(3)
    base = np.array([[0.0, 0, 0], [100, 0, 0], [40, 0.005, 0]])
    fat = base * [1.0, 3.0, 1.0]
    s, d = (base, fat) if thin_cloud == "src" else (fat, base)
    d = d @ R0.T + t0
    for tau, n in ((10.0, 0), (6.0, 3)):
        min_area2 = (2 * 0.005 * tau**2) ** 2
        areas = [np.sum(np.cross(p[1] - p[0], p[2] - p[0]) ** 2) for p in (s, d)]
        assert (min(areas) < min_area2) == (n == 0) and max(areas) > min_area2
        res = _one(s, d, tau, iterations=3, refit=False)
        assert res.n_inliers[0] == n, tau
        if n == 0:
            np.testing.assert_array_equal(res.T_scene_from_model[0], np.eye(4))


def test_degenerate_first_sample_does_not_end_the_search():
    """Rows 0-2 are a degenerate triangle (doubled area 0.1 < 1): the seed's first draw is
    that triangle; the next draws fit the exact pose of all 4 rows."""
    R0, t0 = _pose(5)
    s = np.array([[0.0, 0, 0], [100, 0, 0], [50, 0.001, 0], [0, 80, 30]])
    seed = _seed_drawing_first(4, (0, 1, 2), then=(0, 1, 2), iterations=4)
    res = _one(s, s @ R0.T + t0, 10.0, iterations=4, refit=False, seed=seed)
    assert res.n_inliers[0] == 4
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R0, atol=1e-9)


def test_sample_rejected_by_fit3_does_not_end_the_search():
    """Rows 0-2 are a needle 1 m long and 1e-8 mm wide: above the area threshold for tau = 0.01
    (doubled area 1e-5 mm^2 > 1e-6) but collinear for _fit3 (l2 / l1 ~ 1e-22); drawn first, it
    is skipped and the next draws fit the exact pose (all 4 rows within 0.01 mm)."""
    R0, t0 = _pose(6)
    s = np.array([[0.0, 0, 0], [1000, 0, 0], [500, 1e-8, 0], [0, 500, 200]])
    d = s @ R0.T + t0
    tau = 0.01
    for p in (s, d):
        assert np.sum(np.cross(p[1] - p[0], p[2] - p[0]) ** 2) > (2 * 0.005 * tau**2) ** 2
    R, t = np.empty((3, 3)), np.empty(3)
    assert not rs._fit3(s, d, 0, 1, 2, R, t)
    seed = _seed_drawing_first(4, (0, 1, 2), then=(0, 1, 2), iterations=4)
    res = _one(s, d, tau, iterations=4, refit=False, seed=seed)
    assert res.n_inliers[0] == 4
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R0, atol=1e-9)


def test_samples_without_inliers_give_no_pose_and_no_division():
    """The triangles do not match (scene 3x the model): every sample has 0 inliers, so no pose and
    no mean residual 0 / 0 (numba raises ZeroDivisionError for it; numpy warns)."""
    s = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [30, 30, 60]])
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="invalid value", category=RuntimeWarning)
        warnings.filterwarnings("error", message="divide by zero", category=RuntimeWarning)
        res = _one(s, 3.0 * s, 5.0, iterations=6, refit=True)
    assert res.n_inliers[0] == 0 and not res.inlier_mask.any()
    np.testing.assert_array_equal(res.T_scene_from_model[0], np.eye(4))


def _noisy_problems(seed, B, N, noise):
    """B problems: N points ~50 mm apart, a random rigid motion, Gaussian noise (mm)."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(B, random_state=int(rng.integers(1 << 30))).as_matrix()
    t = rng.normal(0, 200, (B, 3))
    src = rng.normal(0, 50, (B, N, 3))
    return src, np.einsum("bij,bnj->bni", R, src) + t[:, None] + rng.normal(0, noise, (B, N, 3))


def _replay_samples(src, dst, tau, seed, b, iterations):
    """The documented search of problem b, with scipy fits: most inliers, ties to the lower mean
    inlier residual, the first drawn on equal keys; degenerate triangles skipped. Also says
    whether a count tie was decided by the residual."""
    state, best, by_residual = splitmix_seed(seed, b), None, False
    min_area2 = (2 * 0.005 * tau**2) ** 2
    for _ in range(iterations):
        state, tri = draw_triple(state, len(src))
        tri = list(tri)
        if any(np.sum(np.cross(p[tri[1]] - p[tri[0]], p[tri[2]] - p[tri[0]]) ** 2) < min_area2 for p in (src, dst)):
            continue
        R, t = svd_fit(src[tri], dst[tri])
        r = _residuals(src, dst, R, t)
        c = int((r < tau).sum())
        if c == 0:
            continue
        key = (-c, r[r < tau].mean())
        if best is not None and key[0] == best[0][0] and key[1] != best[0][1]:
            by_residual |= key[1] < best[0][1] or True
        if best is None or key < best[0]:
            best = (key, R, t)
    return best, by_residual


def test_ties_of_one_inlier_go_to_the_lower_mean_residual():
    """Noise 12 mm against tau = 5: most samples keep 1 inlier; among equal counts (1 included)
    the lower mean inlier residual wins (replayed with scipy on the reference streams)."""
    src, dst = _noisy_problems(0, 16, 4, 12.0)
    res = ransac_kabsch(src, dst, np.ones((16, 4), bool), 5.0, iterations=8, refit=False, seed=0,
                        min_inliers=1, backend="numba")
    ties_of_one = 0
    for b in range(16):
        best, tie = _replay_samples(src[b], dst[b], 5.0, 0, b, 8)
        if best is None:
            assert res.n_inliers[b] == 0
            continue
        (negc, _), R, t = best
        assert res.n_inliers[b] == -negc, b
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, :3], R, atol=1e-9, err_msg=str(b))
        np.testing.assert_allclose(res.T_scene_from_model[b, :3, 3], t, atol=1e-6, err_msg=str(b))
        ties_of_one += tie and negc == -1
    assert ties_of_one >= 2  # the rule is exercised at count 1


def test_refit_starts_from_exactly_three_inliers():
    """Noise 4 mm against tau = 5, 3 iterations: several best samples keep exactly 3 inliers
    that are not all their own points; the refit (Kabsch on those 3, kept as it loses none)
    moves the pose. The documented loop replayed with scipy from refit=False's pose."""
    src, dst = _noisy_problems(0, 16, 8, 4.0)
    valid = np.ones((16, 8), bool)
    kw = dict(iterations=3, seed=0, min_inliers=3, backend="numba")
    raw = ransac_kabsch(src, dst, valid, 5.0, refit=False, **kw)
    res = ransac_kabsch(src, dst, valid, 5.0, refit=True, **kw)
    moved_from_three = 0
    for b in range(16):
        T, mask = reference_refit(src[b], dst[b], raw.T_scene_from_model[b], raw.inlier_mask[b], 5.0, fit=svd_fit)
        np.testing.assert_array_equal(res.inlier_mask[b], mask, err_msg=str(b))
        np.testing.assert_allclose(res.T_scene_from_model[b], T, atol=1e-8, err_msg=str(b))
        moved_from_three += raw.n_inliers[b] == 3 and np.abs(T - raw.T_scene_from_model[b]).max() > 1e-3
    assert moved_from_three >= 1


def test_thin_sample_that_the_refit_calls_collinear_keeps_its_pose():
    """A triangle 1000 mm long and 0.1 mm wide: _fit3 keeps it (l2 / l1 ~ 1e-8 > 1e-10), _fit on
    the same 3 inliers does not (lam2 / lam1 ~ 1e-16 < 1e-10): the refit stops, the sample's
    exact pose and its 3 inliers stay."""
    R0, t0 = _pose(9)
    s = np.array([[0.0, 0, 0], [1000, 0, 0], [400, 0.1, 0]])
    d = s @ R0.T + t0
    R, t, work = np.empty((3, 3)), np.empty(3), np.empty((12, 3))
    assert rs._fit3(s, d, 0, 1, 2, R, t) and not rs._fit(s, d, np.arange(3), 3, R, t, work)
    res = _one(s, d, 10.0, iterations=2, refit=True)
    assert res.n_inliers[0] == 3 and res.inlier_mask[0].all()
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, :3], R0, atol=1e-9)
    np.testing.assert_allclose(res.T_scene_from_model[0, :3, 3], t0, atol=1e-6)
