"""The documented contract of inference/matching.py beyond the brute-force equality of
tests/test_matching.py: validation messages, backend choice, dtype/device of every output, the
layout cache, block sizing, stable template order and empty inputs (written against the mutants
mutmut left alive, mutation/report.md)."""
from __future__ import annotations

import gc
import re
import signal
import sys
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from geo6dpose.errors import ConfigError
from geo6dpose.inference import matching as MT


def _reference(scene, tmpl, valid):
    """Mutual NN per template from the full similarity matrix (numpy float64, ties -> lowest index)."""
    V, ns = tmpl.shape[0], len(scene)
    s2t, sim = -np.ones((V, ns), np.int64), np.full((V, ns), -np.inf)
    mutual = np.zeros((V, ns), bool)
    for v in range(V):
        q = np.flatnonzero(valid[v])
        if len(q) and ns:
            S = scene @ tmpl[v, q].T
            best_q, best_j = S.argmax(1), S.argmax(0)
            s2t[v], sim[v] = q[best_q], S[np.arange(ns), best_q]
            mutual[v] = best_j[best_q] == np.arange(ns)
    count = mutual.sum(1)
    return s2t, sim, mutual, count, np.where(mutual, sim, 0).sum(1) / np.maximum(count, 1)


def _int_problem(seed, ns, V, nmax, D=6, prefix=True):
    """Small-integer descriptors: exact dot products in every float dtype used here."""
    rng = np.random.default_rng(seed)
    scene = rng.integers(-2, 3, (ns, D)).astype(np.float64)
    tmpl = rng.integers(-2, 3, (V, nmax, D)).astype(np.float64)
    if prefix:
        valid = np.arange(nmax)[None] < rng.integers(1, nmax + 1, V)[:, None]
    else:
        valid = rng.random((V, nmax)) < 0.6
    tmpl[~valid] = 0.0
    return scene, tmpl, valid


def _flat(tmpl, valid):
    counts = valid.sum(1)
    return np.concatenate([tmpl[v, :c] for v, c in enumerate(counts)]), np.concatenate([[0], np.cumsum(counts)])


def _assert_equal(res, ref):
    s2t, sim, mutual, count, mean_sim = ref
    np.testing.assert_array_equal(res.scene_to_template.numpy(), s2t)
    np.testing.assert_array_equal(res.mutual.numpy(), mutual)
    np.testing.assert_array_equal(res.similarity.numpy(), sim.astype(np.float32))
    np.testing.assert_array_equal(res.count.numpy(), count)
    np.testing.assert_allclose(res.mean_sim.numpy(), mean_sim, rtol=1e-6)


def _assert_dtypes(res, V, ns, device="cpu"):
    want = {"count": (torch.int64, (V,)), "mean_sim": (torch.float32, (V,)),
            "scene_to_template": (torch.int64, (V, ns)), "mutual": (torch.bool, (V, ns)),
            "similarity": (torch.float32, (V, ns))}
    for f, (dt, shape) in want.items():
        t = getattr(res, f)
        assert (t.dtype, tuple(t.shape), t.device.type) == (dt, shape, device), f


@contextmanager
def _deadline(seconds=5):
    """Fail instead of hanging when a loop never ends."""
    def boom(*_):
        raise TimeoutError("did not finish")
    old = signal.signal(signal.SIGALRM, boom)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---- small pure functions --------------------------------------------------------------------------

def test_l2_normalize_unit_rows_on_the_last_axis_of_any_rank():
    x = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]], [[0.3, 0.0, 0.4], [0.0, -0.002, 0.0]]])  # (2 x 2 x 3)
    xn = x.double().numpy()
    ref = xn / np.maximum(np.linalg.norm(xn, axis=-1, keepdims=True), 1e-300)
    np.testing.assert_allclose(MT.l2_normalize(x).numpy(), ref, rtol=1e-6)
    assert torch.equal(MT.l2_normalize(x)[0, 1], torch.zeros(3))  # zero rows stay zero


def test_template_scores_paper_default_gamma_and_tiny_scenes():
    m = MT.MatchResult(torch.tensor([1, 0, 1]), torch.tensor([0.8, 0.0, -0.5]), None, None, None)
    # paper Sec. 3.4: gamma = 0.3; score = gamma C / Ns + (1 - gamma) s
    np.testing.assert_allclose(MT.template_scores(m, 1).numpy(), [0.3 + 0.7 * 0.8, 0.0, 0.3 - 0.7 * 0.5], rtol=1e-6)
    np.testing.assert_allclose(MT.template_scores(m, 4, gamma=1.0).numpy(), [0.25, 0.0, 0.25], rtol=1e-6)
    zero = MT.MatchResult(torch.zeros(2, dtype=torch.int64), torch.zeros(2), None, None, None)
    assert MT.template_scores(zero, 0).tolist() == [0.0, 0.0]


def test_chunks_explicit_count_and_its_validation():
    lens = np.array([5, 5, 4, 2, 1])
    assert MT._chunks(lens, 10, 4, 1 << 20, 2) == [(0, 2), (2, 4), (4, 5)]
    assert MT._chunks(lens, 10, 4, 1 << 20, 7) == [(0, 5)]
    with pytest.raises(ConfigError, match=r"^chunk must be >= 1 template, got 0$"):
        MT._chunks(lens, 10, 4, 1 << 20, 0)


@pytest.mark.parametrize("lens,ns,itemsize,budget,expect", [
    # cols = budget // (itemsize ns) = 9; 9 // 3 = 3 templates, rounded down to an even 2
    ([3] * 6, 1, 1, 9, [(0, 2), (2, 4), (4, 6)]),
    # cols = 16 (ns = 1 counts once): 16 // 4 = 4 templates per block
    ([4] * 4, 1, 1, 16, [(0, 4)]),
    # one-patch templates: cols = 24 // (2 * 2) = 6 templates per block
    ([1] * 8, 2, 2, 24, [(0, 6), (6, 8)]),
    # the block width follows the first (largest) template of each block: 12 // 6 = 2, 12 // 2 = 6
    ([6, 6, 2, 2, 2, 2, 2, 2, 1], 3, 4, 144, [(0, 2), (2, 8), (8, 9)]),
    # a budget below one column still advances by 2 templates
    ([5, 5, 5], 100, 4, 8, [(0, 2), (2, 3)]),
])
def test_chunks_auto_sizing_worked_examples(lens, ns, itemsize, budget, expect):
    with _deadline():
        got = MT._chunks(np.array(lens), ns, itemsize, budget, None)
    assert got == expect
    assert all(type(a) is int and type(b) is int for a, b in got)


# ---- validation ----------------------------------------------------------------------------------

def test_shape_and_backend_errors_name_the_shapes():
    tmpl, valid = torch.zeros(2, 5, 4), torch.ones(2, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"^expected scene \(Ns x D\) and templates \(V x Nmax x D\), "
                                         r"got \(4,\) and \(2, 5, 4\)$"):
        MT.mutual_nearest_neighbours(torch.zeros(4), tmpl, valid)
    with pytest.raises(ValueError, match=r"^template_valid \(2, 4\) must be \(V x Nmax\) = \(2, 5\)$"):
        MT.mutual_nearest_neighbours(torch.zeros(3, 4), tmpl, torch.ones(2, 4, dtype=torch.bool))
    lay = MT.pack_flat(torch.ones(3, 4), [0, 1, 3], torch.float32)
    for scene in (torch.zeros(3, 5), torch.zeros(3, 4, 1)):
        with pytest.raises(ValueError, match="^" + re.escape(f"expected scene (Ns x 4), got {tuple(scene.shape)}") + "$"):
            MT.match_layout(scene, lay)
    with pytest.raises(ConfigError, match=r"^unknown matching backend 'gpu' \(auto, numba, torch\)$"):
        MT.match_layout(torch.zeros(3, 4), lay, backend="gpu")
    with pytest.raises(ConfigError, match=r"^chunk must be >= 1 template, got 0$"):
        MT.mutual_nearest_neighbours(torch.zeros(3, 4), tmpl, valid, chunk=0)


def test_auto_backend_is_numba_on_cpu_and_numba_takes_float32_or_bfloat16_only():
    scene, tmpl, valid = _int_problem(0, 9, 4, 5)
    args = torch.tensor(scene, dtype=torch.float32), torch.tensor(tmpl, dtype=torch.float32), torch.tensor(valid)
    for backend in ("auto", "numba"):
        with pytest.raises(ConfigError, match=r"^numba matching supports float32 and bfloat16, not torch.float16$"):
            MT.mutual_nearest_neighbours(*args, dtype=torch.float16, normalize=False, backend=backend)
    # the torch backend runs any matmul dtype, on CPU too
    res = MT.mutual_nearest_neighbours(*args, dtype=torch.float16, normalize=False, backend="torch")
    _assert_equal(res, _reference(scene, tmpl, valid))


def test_numba_backend_refuses_tensors_off_the_cpu():
    lay = MT.pack_flat(torch.ones(3, 4), [0, 1, 3], torch.float32, device="meta")
    with pytest.raises(ConfigError, match=r"^matching backend 'numba' needs CPU tensors$"):
        MT.match_layout(torch.zeros(2, 4, device="meta"), lay, backend="numba")


# ---- outputs: device, dtype, empty inputs ----------------------------------------------------------

@pytest.mark.parametrize("store", [torch.float32, torch.float16])
@pytest.mark.parametrize("chunk", [None, 1])
def test_torch_backend_keeps_every_output_on_the_descriptors_device(store, chunk):
    """The meta device stands in for CUDA: any tensor created on the CPU by mistake fails."""
    rows = torch.randn(10, 4)
    lay = MT.pack_flat(rows, [0, 3, 3, 7, 10], store, device="meta")
    assert lay.desc.device.type == "meta" and lay.desc.dtype == store
    for backend in ("auto", "torch"):  # auto = torch off the CPU
        res = MT.match_layout(torch.randn(5, 4, device="meta"), lay, chunk=chunk, normalize=True, backend=backend)
        _assert_dtypes(res, 4, 5, "meta")


def test_output_dtypes_do_not_follow_the_default_dtype():
    scene, tmpl, valid = _int_problem(1, 7, 3, 4)
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        for backend in ("numba", "torch"):
            res = MT.mutual_nearest_neighbours(torch.tensor(scene, dtype=torch.float32),
                                               torch.tensor(tmpl, dtype=torch.float32), torch.tensor(valid),
                                               normalize=False, backend=backend)
            _assert_dtypes(res, 3, 7)
            _assert_equal(res, _reference(scene, tmpl, valid))
    finally:
        torch.set_default_dtype(old)


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("as_numpy", [False, True])
def test_a_database_without_any_patch(backend, as_numpy):
    rows = np.zeros((0, 4), np.float32)
    lay = MT.pack_flat(rows if as_numpy else torch.from_numpy(rows), np.array([0, 0, 0]), torch.float32)
    assert lay.desc.shape == (0, 4) and len(lay.order) == 0 and lay.offsets.tolist() == [0]
    res = MT.match_layout(torch.randn(3, 4), lay, backend=backend)
    _assert_dtypes(res, 2, 3)
    assert (res.scene_to_template == -1).all() and not res.mutual.any() and res.count.tolist() == [0, 0]
    assert torch.isneginf(res.similarity).all() and res.mean_sim.tolist() == [0.0, 0.0]


# ---- packing -------------------------------------------------------------------------------------

def _stable_decreasing(counts):
    return [i for i in sorted(range(len(counts)), key=lambda i: (-counts[i], i)) if counts[i] > 0]


def test_pack_flat_order_is_a_stable_sort_by_decreasing_count():
    counts = np.random.default_rng(2).integers(0, 4, 60)  # many ties: an unstable sort reorders them
    offsets = np.concatenate([[0], np.cumsum(counts)])
    rows = torch.arange(int(offsets[-1]) * 2, dtype=torch.float32).reshape(-1, 2)
    lay = MT.pack_flat(rows, offsets, torch.float32)
    assert lay.order.tolist() == _stable_decreasing(counts.tolist())
    expect = torch.cat([rows[offsets[i]:offsets[i + 1]] for i in lay.order])
    assert torch.equal(lay.desc, expect) and lay.offsets.tolist() == np.concatenate(
        [[0], np.cumsum(counts[lay.order])]).tolist()
    for dt in (np.int32, np.uint32):  # offsets of any integer dtype: the layout's arrays are int64
        lay_dt = MT.pack_flat(rows, offsets.astype(dt), torch.float32)
        assert lay_dt.counts.dtype == lay_dt.order.dtype == lay_dt.offsets.dtype == np.int64
        assert lay_dt.counts.tolist() == counts.tolist() and lay_dt.order.tolist() == lay.order.tolist()
        assert torch.equal(lay_dt.desc, lay.desc)


def test_pack_templates_layout_fields():
    rng = np.random.default_rng(3)
    V, nmax = 60, 4
    counts = rng.integers(0, nmax + 1, V)
    counts[:2] = [nmax - 1, 0]  # a partial prefix and an empty template
    prefix = np.arange(nmax)[None] < counts[:, None]
    desc = torch.tensor(rng.normal(size=(V, nmax, 3)), dtype=torch.float32)
    lay = MT.pack_templates(desc, torch.tensor(prefix), torch.bfloat16, False)
    assert lay.rows is None  # prefix layout
    assert lay.counts.dtype == np.int64 and lay.counts.tolist() == counts.tolist()
    assert lay.order.tolist() == _stable_decreasing(counts.tolist())
    assert lay.desc.dtype == torch.bfloat16 and lay.desc.is_contiguous()
    assert torch.equal(lay.desc, torch.cat([desc[i, :counts[i]] for i in lay.order]).to(torch.bfloat16))
    holes = prefix.copy()
    holes[0] = [False, True, False, True]  # not a prefix
    lay = MT.pack_templates(desc, torch.tensor(holes), torch.float32, False)
    assert lay.rows is not None and lay.rows[0, :2].tolist() == [1, 3]
    # a 0/1 integer mask means the same as the bool one
    lay_int = MT.pack_templates(desc, torch.tensor(prefix, dtype=torch.int64), torch.float32, False)
    lay_bool = MT.pack_templates(desc, torch.tensor(prefix), torch.float32, False)
    assert torch.equal(lay_int.desc, lay_bool.desc) and lay_int.rows is None


@pytest.mark.parametrize("store", [torch.float32, torch.float16])
def test_bfloat16_matching_of_a_wider_stored_database(store):
    scene, tmpl, valid = _int_problem(4, 21, 6, 7)
    rows, offsets = _flat(tmpl, valid)
    lay = MT.pack_flat(torch.tensor(rows, dtype=torch.float32), offsets, store)
    for backend in ("numba", "torch"):
        res = MT.match_layout(torch.tensor(scene, dtype=torch.float32), lay, dtype=torch.bfloat16, chunk=2,
                              backend=backend)
        _assert_equal(res, _reference(scene, tmpl, valid))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_automatic_blocks_stay_within_the_cpu_budget(monkeypatch, dtype):
    """chunk=None: several similarity blocks, each within the 8 MB CPU budget, same matches."""
    seen = []
    orig = MT._chunks

    def spy(*a):
        seen.append(orig(*a))
        return seen[-1]

    monkeypatch.setattr(MT, "_chunks", spy)
    ns, V, n = 1500, 24, 200
    scene, tmpl, valid = _int_problem(5, ns, V, n, D=4)
    valid[:] = True
    valid[-1, 150:] = False
    tmpl[~valid] = 0.0
    rows, offsets = _flat(tmpl, valid)
    lay = MT.pack_flat(torch.tensor(rows, dtype=torch.float32), offsets, dtype)
    res = MT.match_layout(torch.tensor(scene, dtype=torch.float32), lay, dtype=dtype, backend="numba")
    _assert_equal(res, _reference(scene, tmpl, valid))
    (chunks,) = seen
    item = torch.finfo(dtype).bits // 8
    assert len(chunks) > 1 and chunks[0][0] == 0 and chunks[-1][1] == V
    for (a, b), (c, _) in zip(chunks, chunks[1:] + [(V, None)]):
        assert b == c and (ns * int(lay.offsets[b] - lay.offsets[a]) * item <= 8 << 20 or b - a <= 2)


# ---- the layout cache of mutual_nearest_neighbours -----------------------------------------------

@pytest.fixture
def cache(monkeypatch):
    """An empty layout cache, and a count of the packings done."""
    monkeypatch.setattr(MT, "_layouts", {})
    calls = []
    orig = MT.pack_templates

    def spy(*a):
        calls.append(a[2:])
        return orig(*a)

    monkeypatch.setattr(MT, "pack_templates", spy)
    return calls


def _db(seed, V=3, nmax=4, D=4):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(V, nmax, D, generator=g), torch.rand(V, nmax, generator=g) < 0.7


def test_layout_is_packed_once_per_database_dtype_and_normalize(cache):
    desc, valid = _db(0)
    a = MT._cached_layout(desc, valid, torch.float32, True)
    assert MT._cached_layout(desc, valid, torch.float32, True) is a and len(cache) == 1
    b = MT._cached_layout(desc, valid, torch.bfloat16, True)
    c = MT._cached_layout(desc, valid, torch.float32, False)
    assert b.desc.dtype == torch.bfloat16 and a.desc.dtype == c.desc.dtype == torch.float32
    assert len({id(a), id(b), id(c)}) == 3 and len(cache) == 3
    assert MT._cached_layout(desc, valid, torch.bfloat16, True) is b and len(cache) == 3
    # mutual_nearest_neighbours uses the same cache entry for its dtype
    MT.mutual_nearest_neighbours(torch.randn(5, 4), desc, valid, dtype=torch.bfloat16)
    assert len(cache) == 3
    desc.add_(0.0)  # an in-place edit repacks
    assert MT._cached_layout(desc, valid, torch.float32, True) is not a and len(cache) == 4


def test_databases_sharing_one_tensor_keep_their_own_layouts(cache):
    desc_a, valid = _db(1)
    desc_b, _ = _db(2)
    valid_c = torch.ones_like(valid)
    a = MT._cached_layout(desc_a, valid, torch.float32, True)
    b = MT._cached_layout(desc_b, valid, torch.float32, True)  # same mask, other descriptors
    c = MT._cached_layout(desc_a, valid_c, torch.float32, True)  # same descriptors, other mask
    for _ in range(2):
        assert MT._cached_layout(desc_a, valid, torch.float32, True) is a
        assert MT._cached_layout(desc_b, valid, torch.float32, True) is b
        assert MT._cached_layout(desc_a, valid_c, torch.float32, True) is c
    assert len(cache) == 3


def test_cache_entry_dies_with_either_source_tensor(cache, monkeypatch):
    errors = []
    monkeypatch.setattr(sys, "unraisablehook", errors.append)  # exceptions raised in weakref callbacks
    for drop in ("desc", "valid", "both"):
        desc, valid = _db(3)
        MT._cached_layout(desc, valid, torch.float32, True)
        assert len(MT._layouts) == 1
        if drop in ("desc", "both"):
            del desc
        if drop in ("valid", "both"):
            del valid
        assert len(MT._layouts) == 0, drop  # refcounting frees the tensor at once: no gc pass needed
        desc = valid = None
    assert errors == []


def test_cache_entry_of_a_database_freed_by_the_garbage_collector(cache, monkeypatch):
    """Both sources die in one gc pass (a reference cycle), so both weakref callbacks run."""
    errors = []
    monkeypatch.setattr(sys, "unraisablehook", errors.append)

    class Database:
        pass

    db = Database()
    db.desc, db.valid = _db(4)
    db.self = db  # a cycle: only the collector frees it
    MT._cached_layout(db.desc, db.valid, torch.float32, True)
    del db
    gc.collect()
    assert len(MT._layouts) == 0 and errors == []


def test_cache_keeps_the_16_most_recent_databases(cache):
    dbs = [_db(10 + i) for i in range(MT._LAYOUT_CACHE_SIZE + 1)]
    first = [MT._cached_layout(d, v, torch.float32, True) for d, v in dbs[:-1]]
    assert [MT._cached_layout(d, v, torch.float32, True) for d, v in dbs[:-1]] == first  # all 16 kept
    assert all(x is y for x, y in zip(first, [MT._cached_layout(d, v, torch.float32, True) for d, v in dbs[:-1]]))
    n = len(cache)
    MT._cached_layout(*dbs[-1], torch.float32, True)  # the 17th evicts the oldest
    assert len(MT._layouts) == MT._LAYOUT_CACHE_SIZE and len(cache) == n + 1
    assert all(MT._cached_layout(d, v, torch.float32, True) is x for (d, v), x in zip(dbs[1:-1], first[1:]))
    assert len(cache) == n + 1
    assert MT._cached_layout(*dbs[0], torch.float32, True) is not first[0] and len(cache) == n + 2
