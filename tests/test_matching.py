"""Mutual nearest neighbours, template scores and top-k against a plain numpy brute force."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from geo6dpose.errors import ConfigError
from geo6dpose.inference.matching import (
    correspondences,
    l2_normalize,
    match_layout,
    mutual_nearest_neighbours,
    pack_flat,
    template_scores,
    top_k_templates,
)


def brute_force(scene, tmpl, valid):
    """Per template, per scene patch: argmax over valid rows, mutual check (numpy, float64)."""
    V, _, _ = tmpl.shape
    ns = len(scene)
    s2t = -np.ones((V, ns), np.int64)
    sim = np.full((V, ns), -np.inf)
    mutual = np.zeros((V, ns), bool)
    for v in range(V):
        q = np.flatnonzero(valid[v])
        if len(q) == 0 or ns == 0:
            continue
        S = scene @ tmpl[v, q].T
        qs, js = S.argmax(1), S.argmax(0)
        s2t[v] = q[qs]
        sim[v] = S[np.arange(ns), qs]
        mutual[v] = js[qs] == np.arange(ns)
    count = mutual.sum(1)
    mean_sim = np.where(mutual, sim, 0).sum(1) / np.maximum(count, 1)
    return s2t, sim, mutual, count, mean_sim


def integer_problem(rng, ns, V, nmax, D=8, p_valid=0.7, prefix=False):
    """Small-integer descriptors: every dot product is exact in fp32 and bf16 and ties abound."""
    scene = rng.integers(-2, 3, (ns, D)).astype(np.float64)
    tmpl = rng.integers(-2, 3, (V, nmax, D)).astype(np.float64)
    if prefix:
        valid = np.arange(nmax)[None] < rng.integers(0, nmax + 1, V)[:, None]
    else:
        valid = rng.random((V, nmax)) < p_valid
    tmpl[~valid] = 50.0  # padding that would win every argmax if it were not masked
    return scene, tmpl, valid


def check(res, ref):
    s2t, sim, mutual, count, mean_sim = ref
    np.testing.assert_array_equal(res.scene_to_template.cpu().numpy(), s2t)
    np.testing.assert_array_equal(res.mutual.cpu().numpy(), mutual)
    np.testing.assert_array_equal(res.similarity.cpu().numpy(), sim.astype(np.float32))
    np.testing.assert_array_equal(res.count.cpu().numpy(), count)
    np.testing.assert_allclose(res.mean_sim.cpu().numpy(), mean_sim, rtol=1e-6)


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("chunk", [None, 1, 3])
def test_exact_against_brute_force_with_ties_and_padding(backend, dtype, chunk):
    rng = np.random.default_rng(1)
    shapes = [(0, 3, 5), (1, 4, 6), (1, 1, 1), (7, 1, 1), (25, 9, 30), (40, 5, 17), (13, 6, 1)]
    for trial, (ns, V, nmax) in enumerate(shapes * 2):
        scene, tmpl, valid = integer_problem(rng, ns, V, nmax, prefix=trial % 2 == 1)
        valid[0] = False  # a template without any valid patch
        res = mutual_nearest_neighbours(torch.tensor(scene, dtype=torch.float32),
                                        torch.tensor(tmpl, dtype=torch.float32), torch.tensor(valid),
                                        chunk=chunk, dtype=dtype, normalize=False, backend=backend)
        check(res, brute_force(scene, tmpl, valid))


def test_cosine_similarity_on_random_descriptors(device):
    """normalize=True: cosine similarity of unnormalised float descriptors, vs a float64 oracle."""
    rng = np.random.default_rng(2)
    ns, V, nmax, D = 60, 11, 40, 32
    scene = rng.normal(size=(ns, D)) * rng.uniform(0.5, 3, (ns, 1))
    tmpl = rng.normal(size=(V, nmax, D)) * rng.uniform(0.5, 3, (V, nmax, 1))
    valid = rng.random((V, nmax)) < 0.8
    tmpl[~valid] = 0.0  # zero padding: cosine 0 would beat every negative similarity
    sn = scene / np.linalg.norm(scene, axis=1, keepdims=True)
    tn = tmpl / np.maximum(np.linalg.norm(tmpl, axis=2, keepdims=True), 1e-300)
    ref = brute_force(sn, tn, valid)
    for backend in (["numba", "torch"] if device == "cpu" else ["torch"]):
        res = mutual_nearest_neighbours(torch.tensor(scene, device=device),
                                        torch.tensor(tmpl, device=device),
                                        torch.tensor(valid, device=device), backend=backend)
        np.testing.assert_array_equal(res.scene_to_template.cpu().numpy(), ref[0])
        np.testing.assert_array_equal(res.mutual.cpu().numpy(), ref[2])
        np.testing.assert_allclose(res.similarity.cpu().numpy(), ref[1], atol=1e-6)
        np.testing.assert_allclose(res.mean_sim.cpu().numpy(), ref[4], atol=1e-6)


def test_identical_template_is_all_mutual_with_similarity_one():
    rng = np.random.default_rng(3)
    scene = l2_normalize(torch.tensor(rng.normal(size=(20, 16)), dtype=torch.float32))
    tmpl = torch.zeros(2, 25, 16)
    tmpl[0, :20] = scene.flip(0)  # the scene itself, reversed
    tmpl[1, :5] = scene[:5]
    valid = torch.zeros(2, 25, dtype=torch.bool)
    valid[0, :20] = True
    valid[1, :5] = True
    res = mutual_nearest_neighbours(scene, tmpl, valid)
    assert res.count.tolist()[0] == 20 and torch.equal(res.scene_to_template[0], torch.arange(19, -1, -1))
    assert torch.allclose(res.mean_sim[0], torch.tensor(1.0), atol=1e-6)
    sc, tp = correspondences(res, 1)
    assert torch.equal(sc, tp) and sc.tolist() == [0, 1, 2, 3, 4]


def test_template_scores_formula():
    rng = np.random.default_rng(4)
    scene, tmpl, valid = integer_problem(rng, 30, 8, 20)
    res = mutual_nearest_neighbours(torch.tensor(scene), torch.tensor(tmpl), torch.tensor(valid),
                                    normalize=False)
    _, _, _, count, mean_sim = brute_force(scene, tmpl, valid)
    gamma = 0.3
    expect = gamma * count / 30 + (1 - gamma) * mean_sim
    np.testing.assert_allclose(template_scores(res, 30, gamma).numpy(), expect, rtol=1e-6)


def test_top_k_order_ties_and_k_larger_than_v():
    s = torch.tensor([0.5, 0.9, 0.5, 0.1, 0.9])
    assert top_k_templates(s, 3).tolist() == [1, 4, 0]
    assert top_k_templates(s, 10).tolist() == [1, 4, 0, 2, 3]
    assert top_k_templates(s, 0).tolist() == []
    with pytest.raises(ConfigError):
        top_k_templates(s, -1)


def test_bad_shapes_and_backend_are_reported():
    with pytest.raises(ValueError, match="Nmax"):
        mutual_nearest_neighbours(torch.zeros(3, 4), torch.zeros(2, 5, 4), torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="D"):
        mutual_nearest_neighbours(torch.zeros(3, 4), torch.zeros(2, 5, 3), torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ConfigError, match="backend"):
        mutual_nearest_neighbours(torch.zeros(3, 4), torch.zeros(2, 5, 4),
                                  torch.ones(2, 5, dtype=torch.bool), backend="cuda")


# --- the estimator's single packed copy: pack_flat + match_layout ---------------------------

def _flat(tmpl, valid):
    """Flat (P x D) rows + offsets of a prefix-valid padded bank (TemplateDatabase layout)."""
    counts = valid.sum(1)
    rows = np.concatenate([tmpl[v, :c] for v, c in enumerate(counts)]) if counts.sum() else np.zeros((0, tmpl.shape[2]))
    return rows, np.concatenate([[0], np.cumsum(counts)])


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("store,dtype", [(torch.float32, torch.float32), (torch.float16, torch.float32),
                                         (torch.bfloat16, torch.bfloat16)])
def test_flat_layout_equals_padded_matching(backend, store, dtype):
    rng = np.random.default_rng(5)
    scene, tmpl, valid = integer_problem(rng, 37, 9, 13, prefix=True)
    tmpl[~valid] = 0.0
    rows, offsets = _flat(tmpl, valid)
    # small integers are exact in every storage dtype: the result must equal the brute force
    lay = pack_flat(torch.tensor(rows, dtype=torch.float32).to(store), offsets, store)
    assert lay.desc.dtype == store and lay.rows is None
    res = match_layout(torch.tensor(scene, dtype=torch.float32), lay, dtype=dtype, chunk=2, backend=backend)
    check(res, brute_force(scene, tmpl, valid))
    # numpy (memory-mapped database) input packs the same
    lay_np = pack_flat(rows.astype(np.float32), offsets, store)
    assert torch.equal(lay_np.desc, lay.desc) and np.array_equal(lay_np.order, lay.order)


def test_float16_storage_upcast_gives_the_float32_similarities():
    """The estimator keeps the database's float16 and upcasts per chunk: bit-identical to
    matching a float32 copy of the same float16 values (random unit vectors, many chunks)."""
    g = torch.Generator().manual_seed(0)
    counts = torch.randint(1, 40, (30,), generator=g)
    offsets = np.concatenate([[0], np.cumsum(counts.numpy())])
    rows16 = l2_normalize(torch.randn(int(counts.sum()), 32, generator=g)).half()
    scene = l2_normalize(torch.randn(50, 32, generator=g))
    a = match_layout(scene, pack_flat(rows16, offsets, torch.float16), dtype=torch.float32, chunk=3)
    b = match_layout(scene, pack_flat(rows16.float(), offsets, torch.float32), dtype=torch.float32, chunk=3)
    for f in ("count", "scene_to_template", "mutual", "similarity"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert a.count.sum() > 0


def _random_database(seed: int = 0, V: int = 12, D: int = 16):
    from geo6dpose.features.pca import PCAProjection
    from geo6dpose.onboarding.database import TemplateDatabase

    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 30, V)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    P = int(offsets[-1])
    desc = l2_normalize(torch.tensor(rng.normal(size=(P, D)), dtype=torch.float32)).numpy().astype(np.float16)
    T = np.tile(np.eye(4), (V, 1, 1))
    T[:, 2, 3] = 500.0
    pca = PCAProjection(np.zeros(D, np.float32), None, np.ones(D, np.float32), float(D))
    return TemplateDatabase(1, desc, rng.normal(size=(P, 3)).astype(np.float32), np.zeros(P, np.int16), offsets, T,
                            np.eye(3), pca, {"config": {"object_px": 336.0}})


@pytest.mark.parametrize("matching_dtype,store", [("float32", torch.float16), ("bfloat16", torch.bfloat16)])
def test_estimator_keeps_one_packed_copy_that_matches_like_the_padded_one(matching_dtype, store):
    from geo6dpose.config import InferenceConfig
    from geo6dpose.inference.estimator import Geo6DPoseEstimator, ObjectModel

    from oracle import OracleBackbone

    db = _random_database()
    obj = {1: ObjectModel(100.0, np.zeros((10, 3)), np.zeros(3))}
    est = Geo6DPoseEstimator({1: db}, obj, OracleBackbone(dim=16), InferenceConfig(matching_dtype=matching_dtype))
    layout, geo = est.templates(1)
    assert est.templates(1)[0] is layout  # made once
    assert layout.desc.dtype == store and layout.desc.shape == db.descriptors.shape and geo.descriptors is None
    dt = est.matching_dtype
    scene = l2_normalize(torch.randn(40, 16, generator=torch.Generator().manual_seed(1)))
    pad = db.padded(dtype=dt)  # the former inference path: a padded copy in the matching dtype
    ref = mutual_nearest_neighbours(scene, pad.descriptors, pad.valid, dtype=dt, normalize=False)
    got = match_layout(scene, layout, dtype=dt)
    for f in ("count", "scene_to_template", "mutual", "similarity"):
        assert torch.equal(getattr(got, f), getattr(ref, f)), f
    assert torch.equal(geo.points_model, pad.points_model) and torch.equal(geo.valid, pad.valid)


def test_inference_dtypes_are_validated():
    from geo6dpose.config import InferenceConfig
    from geo6dpose.inference.estimator import Geo6DPoseEstimator, ObjectModel

    from oracle import OracleBackbone

    obj = {1: ObjectModel(100.0, np.zeros((10, 3)), np.zeros(3))}
    for kw in ({"matching_dtype": "float16"}, {"dtype": "fp32"}):
        with pytest.raises(ConfigError, match=next(iter(kw))):
            Geo6DPoseEstimator({1: _random_database()}, obj, OracleBackbone(dim=16), InferenceConfig(**kw))
