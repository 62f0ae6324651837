"""matching.py's numba kernel ``_mnn_block``, called directly, against brute force (numpy argmax
with first-index ties, the mutual test written out), for float32 and bfloat16 similarity bits.

These are the tests of ``make mutation``'s "matching.py (numba kernels)" row, where the kernel
runs as plain Python: the blocks stay a few rows by a few columns."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from geo6dpose.inference import matching as MT
from geo6dpose.inference.matching import mutual_nearest_neighbours


def _bits(S: torch.Tensor):
    """The kernel's inputs for a similarity block: integer bits, sign mask and lowest key."""
    if S.dtype == torch.float32:
        bits, nb_dtype = S.numpy().view(np.int32), np.int32
    else:
        bits, nb_dtype = S.view(torch.int16).numpy(), np.int16
    neg = nb_dtype(0x7FFFFFFF if nb_dtype == np.int32 else 0x7FFF)
    return bits, neg, np.array([np.iinfo(nb_dtype).min], nb_dtype)


def _brute(S: np.ndarray, col_off, lens):
    """Per template t: row argmax over its columns (first index on ties), the maximum, and
    mutual = that column's own argmax over the scene rows (first index) is the row."""
    rows, vals, mut = [], [], []
    for o, L in zip(col_off, lens):
        blk = S[:, o:o + L]
        r = blk.argmax(1)
        rows.append(r)
        vals.append(blk.max(1))
        col = blk.argmax(0)
        mut.append(col[r] == np.arange(S.shape[0]))
    return np.array(rows), np.array(vals), np.array(mut)


def _values(dtype, rng, ns, C):
    """Similarities with negatives, ties inside rows and columns, and exact repeats."""
    v = rng.choice(np.array([-0.75, -0.5, -0.125, 0.25, 0.5, 0.625, 0.875, 1.0], np.float32), (ns, C))
    v[:, 3] = v[:, 1]  # a tied column
    v[2] = v[0]  # a tied row
    v[4, :] = -1.0  # an all-negative row
    return torch.from_numpy(v).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mnn_block_is_the_brute_force_row_col_argmax(dtype, seed):
    rng = np.random.default_rng(seed)
    ns, lens = 7, np.array([4, 1, 3, 5])
    col_off = np.concatenate([[0], np.cumsum(lens)[:-1]])
    S = _values(dtype, rng, ns, int(lens.sum()))
    bits, neg, lowest = _bits(S)
    V = 6
    out_rows = np.array([5, 0, 3, 2])
    row_idx = np.full((V, ns), -7, np.int32)
    row_key = np.full((V, ns), 11, bits.dtype)
    mutual = np.ones((V, ns), np.bool_)
    MT._mnn_block(bits, col_off, lens, out_rows, neg, lowest, row_idx, row_key, mutual)
    r_ref, v_ref, m_ref = _brute(S.float().numpy(), col_off, lens)
    np.testing.assert_array_equal(row_idx[out_rows], r_ref)
    np.testing.assert_array_equal(MT._keys_to_float(row_key[out_rows]), v_ref)
    np.testing.assert_array_equal(mutual[out_rows], m_ref)
    for r in (1, 4):  # rows of templates outside this block are left as they were
        assert (row_idx[r] == -7).all() and (row_key[r] == 11).all() and mutual[r].all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_mnn_block_orders_random_floats_like_floats(dtype):
    """Random signed similarities of mixed magnitudes (no ties): the ordered-integer keys give the
    float argmax and the float maximum back."""
    rng = np.random.default_rng(9)
    ns, lens = 6, np.array([5, 2, 6])
    col_off = np.array([0, 5, 7])
    S = torch.from_numpy((rng.normal(0, 1, (ns, 13)) * 10.0 ** rng.integers(-3, 3, (ns, 13))).astype(np.float32))
    S = S.to(dtype)
    bits, neg, lowest = _bits(S)
    row_idx = np.zeros((3, ns), np.int32)
    row_key = np.zeros((3, ns), bits.dtype)
    mutual = np.zeros((3, ns), np.bool_)
    MT._mnn_block(bits, col_off, lens, np.arange(3), neg, lowest, row_idx, row_key, mutual)
    r_ref, v_ref, m_ref = _brute(S.float().numpy(), col_off, lens)
    np.testing.assert_array_equal(row_idx, r_ref)
    np.testing.assert_array_equal(MT._keys_to_float(row_key), v_ref)
    np.testing.assert_array_equal(mutual, m_ref)


def test_mnn_block_lowest_similarity_everywhere():
    """Every similarity the most negative float32 (-3.4e38): argmax 0, each column's first row."""
    ns, lens = 3, np.array([2, 2])
    S = torch.full((ns, 4), float(np.finfo(np.float32).min))
    bits, neg, lowest = _bits(S)
    row_idx = np.full((2, ns), 9, np.int32)
    row_key = np.zeros((2, ns), np.int32)
    mutual = np.zeros((2, ns), np.bool_)
    MT._mnn_block(bits, np.array([0, 2]), lens, np.arange(2), neg, lowest, row_idx, row_key, mutual)
    assert (row_idx == 0).all()
    assert (MT._keys_to_float(row_key) == np.finfo(np.float32).min).all()
    assert mutual.tolist() == [[True, False, False]] * 2


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_numba_matching_equals_brute_force_mutual_nn(dtype):
    """Through mutual_nearest_neighbours (the numba backend, one template per chunk and all in
    one): matches, similarities and mutual flags equal the torch backend and brute force."""
    g = torch.Generator().manual_seed(3)
    scene = torch.randn(6, 8, generator=g)
    tmpl = torch.randn(4, 5, 8, generator=g)
    valid = torch.ones(4, 5, dtype=torch.bool)
    valid[1, 3:] = False
    valid[2, 1:] = False
    for chunk in (1, None):
        a = mutual_nearest_neighbours(scene, tmpl, valid, chunk=chunk, dtype=dtype, backend="numba")
        b = mutual_nearest_neighbours(scene, tmpl, valid, chunk=chunk, dtype=dtype, backend="torch")
        assert torch.equal(a.scene_to_template, b.scene_to_template)
        assert torch.equal(a.mutual, b.mutual)
        torch.testing.assert_close(a.similarity, b.similarity)
    s = torch.nn.functional.normalize(scene, dim=1)
    for v in range(4):
        t = torch.nn.functional.normalize(tmpl[v, valid[v]], dim=1)
        S = (s.to(dtype) @ t.to(dtype).T).float()
        r = S.argmax(1)
        assert torch.equal(a.scene_to_template[v], torch.nonzero(valid[v])[:, 0][r])
        assert torch.equal(a.mutual[v], S.argmax(0)[r] == torch.arange(6))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_mnn_block_zero_similarity_ranks_below_positive_ones(dtype):
    """+0.0 has the integer key 0: below every positive similarity, above every negative one
    (only negatives are remapped). Rows of zeros and small positives/negatives around them."""
    S = torch.tensor([[0.0, 0.25, 0.0], [0.0, -0.5, 0.0], [-0.25, 0.0, 0.125], [0.0, 0.0, 0.0]]).to(dtype)
    bits, neg, lowest = _bits(S)
    row_idx = np.zeros((1, 4), np.int32)
    row_key = np.zeros((1, 4), bits.dtype)
    mutual = np.zeros((1, 4), np.bool_)
    MT._mnn_block(bits, np.array([0]), np.array([3]), np.array([0]), neg, lowest, row_idx, row_key, mutual)
    assert row_idx[0].tolist() == [1, 0, 2, 0]
    assert MT._keys_to_float(row_key[0]).tolist() == [0.25, 0.0, 0.125, 0.0]
    # column argmax (first row on ties): col 0 -> row 0, col 1 -> row 0, col 2 -> row 2
    assert mutual[0].tolist() == [True, False, True, False]
    r_ref, v_ref, m_ref = _brute(S.float().numpy(), [0], [3])
    np.testing.assert_array_equal(row_idx, r_ref)
    np.testing.assert_array_equal(mutual, m_ref)
