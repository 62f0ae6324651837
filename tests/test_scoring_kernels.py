"""scoring.py's numba kernel ``_greedy_match``, called directly, against bop_toolkit's greedy
``match_poses`` rule written out in Python, for several error variants (K) and thresholds (T),
groups of different sizes at offsets, invalid and shared GT.

These are the tests of ``make mutation``'s "scoring.py (numba kernels)" row, where the kernel runs
as plain Python: a few dozen groups."""
from __future__ import annotations

import numpy as np
import pytest

from geo6dpose.bop import scoring as S

from test_scoring import match_poses_reference  # bop_toolkit's match_poses, written out once


def _layout(groups, K, pad_gt=0):
    """The kernel's arrays for groups of (errs (n_est x n_gt x K), valid (n_gt,)), with pad_gt
    unused GT rows before each group (their flags must stay False)."""
    err, pair_start, n_est, gt_start, n_gt, gt_valid = [], [], [], [], [], []
    for e, v in groups:
        ne, ng = e.shape[:2]
        gt_valid.extend([True] * pad_gt)
        pair_start.append(sum(len(x) for x in err))
        err.append(e.reshape(ne * ng, K))
        n_est.append(ne)
        gt_start.append(len(gt_valid))
        n_gt.append(ng)
        gt_valid.extend(v)
    i64 = lambda x: np.asarray(x, np.int64)
    err = np.concatenate(err) if err else np.zeros((0, K))
    return err, i64(pair_start), i64(n_est), i64(gt_start), i64(n_gt), np.asarray(gt_valid, np.bool_)


@pytest.mark.parametrize("seed, pad_gt", [(0, 0), (1, 2), (2, 1)])
def test_greedy_match_is_bop_toolkit_match_poses(seed, pad_gt):
    rng = np.random.default_rng(seed)
    K = 3
    th = np.array([0.15, 0.3, 0.45, 0.6])
    groups = []
    for _ in range(30):
        ne, ng = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        e = np.round(rng.uniform(0, 0.7, (ne, ng, K)), 1)  # ties and errors equal to a threshold
        groups.append((e, rng.random(ng) < 0.8))
    err, ps, ne, gs, ng, gv = _layout(groups, K, pad_gt)
    m = S._greedy_match(err, ps, ne, gs, ng, gv, th)
    assert m.shape == (len(gv), K, len(th)) and m.dtype == np.bool_
    want = np.zeros_like(m)
    for (e, v), g0 in zip(groups, gs):
        for k in range(K):
            for t, thr in enumerate(th):
                # the kernel's estimates are already in score order: distinct descending scores
                matched = match_poses_reference(e[:, :, k], np.arange(len(e))[::-1], v, thr)
                want[g0:g0 + len(v), k, t] = [j in matched for j in range(len(v))]
    np.testing.assert_array_equal(m, want)


def test_greedy_match_by_hand():
    """est 0 takes GT 1 (0.1), est 1 then GT 0 (0.2 < 0.25); at 0.15 est 1 finds nothing; an error
    equal to the threshold is not a match; in the second variant (k = 1) est 0 takes GT 1 (0.0)
    and est 1's 0.5 to GT 0 is too far."""
    e = np.array([[[0.3, 0.9], [0.1, 0.0]], [[0.2, 0.5], [0.05, 0.9]]])  # (n_est x n_gt x K)
    err, ps, ne, gs, ng, gv = _layout([(e, [True, True])], 2)
    m = S._greedy_match(err, ps, ne, gs, ng, gv, np.array([0.25, 0.15, 0.2]))
    assert m[:, 0].tolist() == [[True, False, False], [True, True, True]]
    assert m[:, 1].tolist() == [[False, False, False], [True, True, True]]
    gv[1] = False  # GT 1 invalid: est 0 takes GT 0 at 0.31 (0.3), at 0.3 it leaves it to est 1 (0.2)
    m = S._greedy_match(err, ps, ne, gs, ng, gv, np.array([0.31, 0.3, 0.2]))
    assert m[:, 0].tolist() == [[True, True, False], [False, False, False]]


def test_greedy_match_no_groups_and_empty_thresholds():
    err, ps, ne, gs, ng, gv = _layout([], 2)
    gv = np.zeros(3, np.bool_)
    assert S._greedy_match(err, ps, ne, gs, ng, gv, np.array([0.5])).shape == (3, 2, 1)
    e = np.zeros((1, 2, 1))
    err, ps, ne, gs, ng, gv = _layout([(e, [True, True])], 1)
    assert S._greedy_match(err, ps, ne, gs, ng, gv, np.zeros(0)).shape == (2, 1, 0)
