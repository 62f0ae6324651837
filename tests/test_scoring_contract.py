"""BOP'19 scoring contract on a tiny BOP folder written here (no rendering, no shared data).

Oracles: hand-computed errors of pure translations (MSSD = |dt| / diameter; MSPD = f |dx| / z_near
scaled by 640 / image width), bop_toolkit's rules for the valid GT (the ``inst_count`` most
visible), the top-``inst_count`` estimates, recall = matched / number of targets, and the score
files' keys. VSD's plumbing (jobs, pairs, context arguments, progress bar) is checked with a
recording stand-in for the renderer-backed context; the real VSD numbers are in test_scoring.py.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from geo6dpose.bop import metrics as M
from geo6dpose.bop import scoring as S
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.results import ResultTable
from geo6dpose.errors import ConfigError, DataError

SIDES = {1: 40.0, 2: 20.0}  # mm, cubes (no symmetry)
DIAM = {o: float(np.sqrt(3) * s) for o, s in SIDES.items()}
# image id -> (width, height, f); the same field of view, two resolutions
IMAGES = {0: (640, 480, 500.0), 1: (320, 240, 250.0)}
# image id -> GT instances (obj_id, t, visib_fract) in scene_gt order, all with R = I
GT = {0: [(1, (60.0, 0.0, 500.0), 0.05), (1, (0.0, 0.0, 500.0), 0.9), (2, (-80.0, 0.0, 400.0), 0.5)],
      1: [(1, (40.0, 0.0, 300.0), 1.0), (2, (0.0, 0.0, 300.0), 1.0)]}
TARGETS = [(1, 0, 1, 1), (1, 0, 2, 1), (1, 1, 2, 1)]  # scene, image, obj, inst_count
# estimates (scene, image, obj, score, t, time), R = I
ESTIMATES = [
    (1, 0, 1, 0.9, (10.0, 0.0, 500.0), 0.5),  # 10 mm off the valid (most visible) obj-1 GT
    (1, 0, 1, 0.3, (0.0, 0.0, 500.0), 0.5),  # exact, but only the top inst_count = 1 counts
    (1, 0, 2, 0.8, (-79.0, 0.0, 400.0), 0.5),  # 1 mm off
    (1, 1, 2, 0.7, (8.0, 0.0, 300.0), 1.5),  # 8 mm off
    (1, 1, 1, 0.6, (40.0, 0.0, 300.0), 1.5),  # exact, but obj 1 is no target of image 1
    (1, 2, 2, 0.6, (0.0, 0.0, 300.0), 4.0),  # image 2 is no target image (counts for time only)
]
# hand-computed errors of the three kept estimates against their valid GT
MSSD_BY_HAND = [10.0 / DIAM[1], 1.0 / DIAM[2], 8.0 / DIAM[2]]
# max image shift of a cube moved by dx at depth Z: f dx / (Z - side / 2) (the nearest corners)
MSPD_BY_HAND = [500.0 * 10.0 / 480.0, 500.0 * 1.0 / 390.0, 250.0 * 8.0 / 290.0 * 640 / 320]


def write_tiny(root: Path, name: str = "tiny", depth_images=(0, 1), split: str = "test") -> Path:
    ds = root / name
    (ds / "models").mkdir(parents=True)
    info = {}
    for o, s in SIDES.items():
        trimesh.creation.box(extents=(s,) * 3).export(ds / "models" / f"obj_{o:06d}.ply")
        info[str(o)] = {"diameter": DIAM[o], "min_x": -s / 2, "min_y": -s / 2, "min_z": -s / 2,
                        "size_x": s, "size_y": s, "size_z": s}
    (ds / "models" / "models_info.json").write_text(json.dumps(info))
    scene = ds / split / "000001"
    (scene / "rgb").mkdir(parents=True)
    (scene / "depth").mkdir()
    cams, gts, infos = {}, {}, {}
    for im, (w, h, f) in IMAGES.items():
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), np.zeros((h, w, 3), np.uint8))
        if im in depth_images:
            cv2.imwrite(str(scene / "depth" / f"{im:06d}.png"), np.full((h, w), 1000 * (im + 1), np.uint16))
        cams[str(im)] = {"cam_K": [f, 0, w / 2, 0, f, h / 2, 0, 0, 1], "depth_scale": 0.1}
        gts[str(im)] = [{"obj_id": o, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": list(t)}
                        for o, t, _ in GT[im]]
        infos[str(im)] = [{"visib_fract": v} for _, _, v in GT[im]]
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_gt_info.json").write_text(json.dumps(infos))
    (ds / "test_targets_bop19.json").write_text(json.dumps(
        [dict(zip(("scene_id", "im_id", "obj_id", "inst_count"), t)) for t in TARGETS]))
    return ds


def table(rows) -> ResultTable:
    n = len(rows)
    return ResultTable(np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.int64),
                       np.array([r[2] for r in rows], np.int64), np.array([r[3] for r in rows], float),
                       np.tile(np.eye(3), (n, 1, 1)), np.array([r[4] for r in rows], float).reshape(n, 3),
                       np.array([r[5] for r in rows], float))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> BopDataset:
    root = tmp_path_factory.mktemp("bop")
    write_tiny(root)
    return BopDataset(root, "tiny")


@pytest.fixture
def results() -> ResultTable:
    return table(ESTIMATES)


def expected_tp(errors, thresholds) -> np.ndarray:
    return (np.asarray(errors)[:, None] < np.asarray(thresholds)[None]).sum(0)


# ---- evaluate: recalls by hand -----------------------------------------------------------------


def test_mssd_and_mspd_recalls_equal_the_hand_computed_ones(tiny, results):
    r = S.evaluate(tiny, results, metrics=("mssd", "mspd"), progress=False)
    assert (r.dataset, r.split) == ("tiny", "test")
    assert r.targets_count == 3 and r.object_targets == {1: 1, 2: 2}
    assert r.estimates_evaluated == 3  # top inst_count per (image, object) of the target images
    assert r.average_time_per_image == pytest.approx((0.5 + 1.5 + 4.0) / 3)  # every image of the file
    for m, errs, th in (("mssd", MSSD_BY_HAND, M.MSSD_THRESHOLDS), ("mspd", MSPD_BY_HAND, M.MSPD_THRESHOLDS)):
        rec = r.metrics[m]
        assert rec.metric == m
        tp = expected_tp(errs, th)
        np.testing.assert_array_equal(rec.tp_counts, tp[None])
        np.testing.assert_allclose(rec.recalls, tp[None] / 3.0, rtol=0, atol=1e-15)
        assert rec.average_recall == pytest.approx(tp.sum() / 30.0, abs=1e-15)
        assert rec.thresholds.dtype == np.float64 and rec.thresholds.tolist() == np.asarray(th, float).tolist()
        assert rec.taus.shape == (1,) and np.isnan(rec.taus).all()
        # per object: obj 1 has one target, obj 2 two
        np.testing.assert_array_equal(rec.object_recalls[1], expected_tp(errs[:1], th)[None] / 1.0)
        np.testing.assert_array_equal(rec.object_recalls[2], expected_tp(errs[1:], th)[None] / 2.0)
        assert rec.object_average_recall(2) == pytest.approx(expected_tp(errs[1:], th).mean() / 2.0)
    # the hand values sit on both sides of the thresholds (the test can tell a shifted rule)
    assert 0 < r.metrics["mssd"].average_recall < 1 and 0 < r.metrics["mspd"].average_recall < 1
    assert r.average_recall is None
    assert r.scores() == {"bop19_average_recall_mssd": r.metrics["mssd"].average_recall,
                          "bop19_average_recall_mspd": r.metrics["mspd"].average_recall,
                          "bop19_average_time_per_image": r.average_time_per_image}


def test_pair_errors_by_hand(tiny, results):
    p = S._build_problem(tiny, results, tiny.targets())
    # pairs: the kept obj-1 estimate against both obj-1 GT of image 0 (invalid, far one first),
    # the obj-2 estimates against their one GT
    assert p.gt_valid == [False, True, True, False, True]
    assert p.gt_obj == [1, 1, 2, 1, 2] and p.gt_image == [0, 0, 0, 1, 1]
    assert [results.t[p.est_rows[e], 0] for e in p.pair_est] == [10.0, 10.0, -79.0, 8.0]
    assert p.pair_gt == [0, 1, 2, 4]
    mssd = S.mssd_errors(p, results, tiny)
    np.testing.assert_allclose(mssd[:, 0], [50.0 / DIAM[1]] + MSSD_BY_HAND, rtol=1e-12)
    mspd = S.mspd_errors(p, results, tiny)
    np.testing.assert_allclose(mspd[:, 0], [500.0 * 50.0 / 480.0] + MSPD_BY_HAND, rtol=1e-12)
    assert mssd.shape == mspd.shape == (4, 1) and mssd.dtype == mspd.dtype == np.float64
    # MSSD is inf (bop_toolkit) where the centres are at least a diameter apart
    far = table([(1, 0, 1, 1.0, (200.0, 0.0, 500.0), 1.0), (1, 0, 2, 1.0, (-80.0, 0.0, 400.0 + 1.5 * DIAM[2]), 1.0)])
    pf = S._build_problem(tiny, far, tiny.targets())
    np.testing.assert_array_equal(S.mssd_errors(pf, far, tiny)[:, 0], [np.inf, np.inf, np.inf])


def test_two_instances_are_matched_greedily_in_score_order(tiny):
    """inst_count 2: both obj-1 GT of image 0 are targets, both estimates are kept; the higher
    scored one takes its nearest GT first (bop_toolkit's match_poses)."""
    res = table([(1, 0, 1, 0.3, (0.0, 0.0, 500.0), 1.0),  # exact on GT 1, second by score
                 (1, 0, 1, 0.9, (10.0, 0.0, 500.0), 1.0)])  # 10 mm off GT 1, 50 mm off GT 0
    targets = [Target(1, 0, 1, 2)]
    p = S._build_problem(tiny, res, targets)
    assert p.est_rows == [1, 0] and p.pair_est == [0, 0, 1, 1] and p.pair_gt == [0, 1, 0, 1]
    assert p.gt_valid == [True, True, False]
    np.testing.assert_allclose(S.mssd_errors(p, res, tiny)[:, 0], np.array([50.0, 10.0, 60.0, 0.0]) / DIAM[1])
    r = S.evaluate(tiny, res, targets, metrics=("mssd",), progress=False)
    # above 10 / d the first estimate takes GT 1 and the exact one finds only GT 0, 60 mm away
    # (> 0.5 d); below it the exact one takes GT 1: one of the two targets matched everywhere
    np.testing.assert_array_equal(r.metrics["mssd"].tp_counts, np.ones((1, 10), int))
    assert r.targets_count == 2 and r.estimates_evaluated == 2


def test_estimates_are_grouped_per_image_and_object_by_descending_score():
    res = table([(1, 0, 2, 0.5, (0, 0, 1), 1.0), (1, 0, 1, 0.3, (0, 0, 1), 1.0),
                 (1, 0, 2, 0.9, (0, 0, 1), 1.0), (1, 0, 1, 0.8, (0, 0, 1), 1.0), (1, 0, 2, 0.9, (0, 0, 1), 1.0)])
    idx = S._index_estimates(res, {1, 2})
    assert {k: v.tolist() for k, v in idx.items()} == {(1, 0, 1): [3, 1], (1, 0, 2): [2, 4, 0]}  # ties: file order


def test_vsd_renders_the_evaluation_models(tmp_path):
    write_tiny(tmp_path)
    ds = BopDataset(tmp_path, "tiny")
    for o in (1, 2):
        np.testing.assert_array_equal(S._eval_meshes(ds, [o])[o].vertices, ds.model(o).vertices)
    (tmp_path / "tiny" / "models_eval").mkdir()
    (tmp_path / "tiny" / "models_eval" / "models_info.json").write_bytes(
        (tmp_path / "tiny" / "models" / "models_info.json").read_bytes())
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=10.0)
    sphere.export(tmp_path / "tiny" / "models_eval" / "obj_000002.ply")
    ds = BopDataset(tmp_path, "tiny")
    (o2,) = S._eval_meshes(ds, [2]).values()
    assert len(o2.vertices) == len(sphere.vertices) != len(ds.model(2).vertices)


def test_no_estimates_score_zero_with_integer_counts(tiny):
    empty = table([])
    r = S.evaluate(tiny, empty, metrics=("mssd", "mspd"), progress=False)
    assert r.estimates_evaluated == 0 and r.targets_count == 3
    assert r.average_time_per_image == -1.0
    for m in ("mssd", "mspd"):
        rec = r.metrics[m]
        assert rec.tp_counts.dtype.kind == "i" and rec.tp_counts.tolist() == [[0] * 10]
        assert rec.recalls.tolist() == [[0.0] * 10]
    p = S._build_problem(tiny, empty, tiny.targets())
    for err in (S.mssd_errors(p, empty, tiny), S.mspd_errors(p, empty, tiny)):
        assert err.shape == (0, 1) and err.dtype == np.float64


def test_targets_without_valid_gt_give_zero_recall_not_nan(tiny, results):
    with np.errstate(all="raise"):
        r = S.evaluate(tiny, results, [Target(1, 1, 2, 0)], metrics=("mssd",), progress=False)
    assert r.targets_count == 0 and r.object_targets == {} and r.estimates_evaluated == 0
    assert r.metrics["mssd"].recalls.tolist() == [[0.0] * 10]
    assert r.metrics["mssd"].object_recalls == {}


def test_an_empty_target_list_scores_zero(tiny, results):
    r = S.evaluate(tiny, results, [], metrics=("mssd", "mspd"), progress=False)
    assert r.targets_count == 0 and r.object_targets == {} and r.estimates_evaluated == 0
    assert r.metrics["mspd"].recalls.tolist() == [[0.0] * 10] and r.metrics["mspd"].object_recalls == {}


def test_recalls_divide_by_the_valid_gt_count_per_object():
    p = S._Problem(gt_obj=[1, 1, 2, 2, 2], gt_valid=[True, False, True, True, False])
    matched = np.zeros((5, 1, 2), bool)
    matched[0, 0, :] = True  # obj 1: 1 of 1 valid
    matched[2, 0, 1] = True  # obj 2: 0 then 1 of 2 valid
    r = S._recalls("mssd", p, matched, np.array([np.nan]), [0.1, 0.2])
    assert r.metric == "mssd"
    np.testing.assert_array_equal(r.tp_counts, [[1, 2]])
    np.testing.assert_array_equal(r.recalls, [[1 / 3, 2 / 3]])
    np.testing.assert_array_equal(r.object_recalls[1], [[1.0, 1.0]])
    np.testing.assert_array_equal(r.object_recalls[2], [[0.0, 0.5]])


def test_valid_gt_prefers_a_known_visibility_to_a_missing_one():
    # a missing visib_fract sorts below every known one (its key -1 is below any fraction in [0, 1])
    assert S.bop19_valid_gt([None, 0.0, 0.3], [1, 1, 1], {1: 1}) == [False, False, True]
    assert S.bop19_valid_gt([None, 0.0], [1, 1], {1: 1}) == [False, True]
    # the most visible first whatever its place in scene_gt
    assert S.bop19_valid_gt([0.9, 0.1, 0.5], [1, 1, 1], {1: 2}) == [True, False, True]


# ---- evaluate: arguments and wiring ------------------------------------------------------------


def test_evaluate_rejects_bad_arguments(tiny, results):
    with pytest.raises(ConfigError, match=r"workers must be >= 1, got 0"):
        S.evaluate(tiny, results, metrics=("mssd",), workers=0)
    with pytest.raises(ConfigError, match=r"unknown metric\(s\) \[\]; choose from \['vsd', 'mssd', 'mspd'\]"):
        S.evaluate(tiny, results, metrics=())
    with pytest.raises(ConfigError, match=r"unknown metric\(s\) \['add'\]; choose"):
        S.evaluate(tiny, results, metrics=("mssd", "add"))
    with pytest.raises(ConfigError, match=r"target scene 1 image 0: unknown object id 9 \(dataset objects: \[1, 2\]\)"):
        S.evaluate(tiny, results, [Target(1, 0, 9, 1)], metrics=("mssd",))
    bad = table(ESTIMATES[:3] + [(1, 0, 7, 1.0, (0.0, 0.0, 1.0), 1.0)])
    with pytest.raises(ConfigError, match=r"unknown object id\(s\) \[7\] \(first at estimate 3; "
                                          r"dataset objects: \[1, 2\]\)"):
        S.evaluate(tiny, bad, metrics=("mssd",))


def test_evaluate_passes_device_workers_and_progress_on(tiny, results, monkeypatch):
    devices = []
    for name in ("mssd", "mspd"):
        real = getattr(M, name)

        def spy(*a, _real=real, **k):
            devices.append(k.get("device"))
            return _real(*a, **k)

        monkeypatch.setattr(M, name, spy)
    calls = []

    def fake_vsd(p, res, ds, workers=1, progress=True):
        calls.append((workers, progress))
        return np.zeros((len(p.pair_est), len(M.VSD_TAUS)))

    monkeypatch.setattr(S, "vsd_errors", fake_vsd)
    r = S.evaluate(tiny, results, device="cpu")
    assert devices == ["cpu"] * 4  # one call per object, for MSSD and MSPD
    assert calls == [(1, True)]  # the defaults
    S.evaluate(tiny, results, metrics=("vsd",), workers=3, progress=False)
    assert calls[-1] == (3, False)
    vsd = r.metrics["vsd"]  # every kept pair has error 0: each valid GT with an estimate is matched
    np.testing.assert_array_equal(vsd.taus, M.VSD_TAUS)
    np.testing.assert_array_equal(vsd.thresholds, M.VSD_THRESHOLDS)
    assert vsd.recalls.shape == (10, 10) and np.all(vsd.recalls == 1.0)
    assert r.average_recall == pytest.approx(np.mean([1.0, r.metrics["mssd"].average_recall,
                                                      r.metrics["mspd"].average_recall]))


# ---- VSD plumbing (a recording stand-in for the rendering context) -----------------------------


class RecordingContext:
    made: list = []

    def __init__(self, meshes, diameters, delta, taus):
        self.meshes, self.diameters, self.delta, self.taus = meshes, diameters, delta, taus
        self.jobs, self.closed = [], False
        RecordingContext.made.append(self)

    def errors(self, job):
        self.jobs.append(job)
        te, tg = job.est_T[job.pairs[:, 0], :3, 3], job.gt_T[job.pairs[:, 1], :3, 3]
        d = np.linalg.norm(te - tg, axis=1) / 1000.0  # a pair-specific value, checked below
        return np.repeat(d[:, None], len(self.taus), 1) + np.arange(len(self.taus)) * 1e-6

    def close(self):
        self.closed = True


def no_pool(*a, **k):
    raise AssertionError("workers=1 must not start a process pool")


def test_vsd_errors_hand_each_image_its_job(tiny, results, monkeypatch, capsys):
    RecordingContext.made = []
    monkeypatch.setattr(S, "_VsdContext", RecordingContext)
    monkeypatch.setattr(S.multiprocessing, "get_context", no_pool)
    p = S._build_problem(tiny, results, tiny.targets())
    err = S.vsd_errors(p, results, tiny, progress=False)
    assert capsys.readouterr().err == ""
    (ctx,) = RecordingContext.made
    assert ctx.closed
    assert sorted(ctx.meshes) == [1, 2] and ctx.diameters == DIAM
    for o in (1, 2):
        np.testing.assert_array_equal(ctx.meshes[o].vertices, tiny.model(o).vertices)
    assert ctx.delta == 15.0 and isinstance(ctx.delta, float)
    np.testing.assert_array_equal(ctx.taus, M.VSD_TAUS)
    j0, j1 = ctx.jobs
    for job, im in ((j0, 0), (j1, 1)):
        w, h, f = IMAGES[im]
        assert (job.width, job.height) == (w, h)
        np.testing.assert_array_equal(job.K, [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
        np.testing.assert_array_equal(job.depth, np.full((h, w), 100.0 * (im + 1)))
        assert job.est_T.shape[1:] == (4, 4) and np.all(job.est_T[:, 3] == [0, 0, 0, 1])
    # image 0: one kept obj-1 estimate against GT 0 and 1, the obj-2 estimate against GT 2
    np.testing.assert_array_equal(j0.est_T[:, :3, 3], [[10, 0, 500], [-79, 0, 400]])
    np.testing.assert_array_equal(j0.gt_T[:, :3, 3], [[60, 0, 500], [0, 0, 500], [-80, 0, 400]])
    np.testing.assert_array_equal(j0.gt_obj, [1, 1, 2])
    np.testing.assert_array_equal(j0.pairs, [[0, 0], [0, 1], [1, 2]])
    np.testing.assert_array_equal(j1.est_T[:, :3, 3], [[8, 0, 300]])
    np.testing.assert_array_equal(j1.gt_T[:, :3, 3], [[0, 0, 300]])
    np.testing.assert_array_equal(j1.gt_obj, [2])
    np.testing.assert_array_equal(j1.pairs, [[0, 0]])
    for T in (j0.est_T, j0.gt_T, j1.est_T, j1.gt_T):
        np.testing.assert_array_equal(T[:, :3, :3], np.tile(np.eye(3), (len(T), 1, 1)))
    # each pair's errors land in its row
    np.testing.assert_allclose(err[:, 0], np.array([50.0, 10.0, 1.0, 8.0]) / 1000.0, rtol=1e-12)
    np.testing.assert_allclose(err[:, 9] - err[:, 0], 9e-6, rtol=1e-6)


def test_pool_worker_builds_its_context_once_and_runs_jobs(tiny, results, monkeypatch):
    """What each process of ``vsd_errors(workers > 1)`` runs (the pool itself is exercised by
    test_scoring.py's worker test): the initializer's context, then one job per call."""
    monkeypatch.setattr(S, "_VsdContext", RecordingContext)
    monkeypatch.setattr(S, "_WORKER", None)
    RecordingContext.made = []
    taus = np.array([0.1, 0.2])
    S._worker_init({1: "m1"}, {1: 3.0}, 5.0, taus)
    (ctx,) = RecordingContext.made
    assert S._WORKER is ctx
    assert (ctx.meshes, ctx.diameters, ctx.delta) == ({1: "m1"}, {1: 3.0}, 5.0) and ctx.taus is taus
    p = S._build_problem(tiny, results, tiny.targets())
    (_, job), _ = list(S._vsd_jobs(p, results, tiny))
    out = S._worker_run(job)
    assert ctx.jobs == [job]
    np.testing.assert_allclose(out[:, 0], np.array([50.0, 10.0, 1.0]) / 1000.0, rtol=1e-12)


class InlinePool:
    """multiprocessing's spawn context and Pool, run in this process (records what it is given)."""

    log: list = []

    def __init__(self, method):
        InlinePool.log.append(("context", method))

    def Pool(self, processes, initializer, initargs):
        InlinePool.log.append(("pool", processes))
        initializer(*initargs)
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        InlinePool.log.append(("closed",))

    def apply_async(self, fn, args):
        InlinePool.log.append(("job",))
        out = fn(*args)
        return type("Res", (), {"get": lambda self: out})()


def test_vsd_workers_run_each_image_in_a_spawned_pool(tiny, results, monkeypatch):
    RecordingContext.made, InlinePool.log = [], []
    monkeypatch.setattr(S, "_VsdContext", RecordingContext)
    monkeypatch.setattr(S, "_WORKER", None)
    monkeypatch.setattr(S.multiprocessing, "get_context", InlinePool)
    p = S._build_problem(tiny, results, tiny.targets())
    err = S.vsd_errors(p, results, tiny, workers=2, progress=False)
    assert InlinePool.log == [("context", "spawn"), ("pool", 2), ("job",), ("job",), ("closed",)]
    (ctx,) = RecordingContext.made  # built by the pool initializer with the one-process arguments
    assert S._WORKER is ctx and sorted(ctx.meshes) == [1, 2] and ctx.diameters == DIAM and ctx.delta == 15.0
    np.testing.assert_array_equal(ctx.taus, M.VSD_TAUS)
    assert len(ctx.jobs) == 2
    np.testing.assert_allclose(err[:, 0], np.array([50.0, 10.0, 1.0, 8.0]) / 1000.0, rtol=1e-12)


def test_vsd_progress_bar_counts_images(tiny, results, monkeypatch, capsys):
    RecordingContext.made = []
    monkeypatch.setattr(S, "_VsdContext", RecordingContext)
    monkeypatch.setattr(S.multiprocessing, "get_context", no_pool)
    p = S._build_problem(tiny, results, tiny.targets())
    S.vsd_errors(p, results, tiny)  # progress on by default
    bar = capsys.readouterr().err
    assert "VSD: 100%" in bar and "2/2" in bar and "image/s" in bar


def test_vsd_without_pairs_is_all_ones_and_renders_nothing(tiny, monkeypatch):
    RecordingContext.made = []
    monkeypatch.setattr(S, "_VsdContext", RecordingContext)
    empty = table([])
    p = S._build_problem(tiny, empty, tiny.targets())
    err = S.vsd_errors(p, empty, tiny, progress=False)
    assert err.shape == (0, 10) and RecordingContext.made == []


def test_vsd_context_skips_pairs_whose_spheres_do_not_overlap_and_caches_renders(monkeypatch):
    rendered = []

    class FakeRenderer:
        def __init__(self, w, h, znear, zfar):
            self.args = (w, h, znear, zfar)

        def close(self):
            rendered.append("closed")

    import geo6dpose.render

    monkeypatch.setattr(geo6dpose.render, "Renderer", FakeRenderer)
    w, h = 8, 6
    K = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])

    def fake_render(renderer, mesh, T, K_, width, height):
        assert renderer.args == (w, h, S.VSD_ZNEAR, S.VSD_ZFAR) and (width, height) == (w, h)
        assert mesh == "mesh-1"
        np.testing.assert_array_equal(K_, K)
        rendered.append(T[0, 3])
        d = np.zeros((h, w))
        d[:, : int(T[0, 3])] = 100.0  # columns [0, x) seen at 100 mm
        return d

    monkeypatch.setattr(M, "render_distance", fake_render)
    T = np.tile(np.eye(4), (3, 1, 1))
    # bop_toolkit's pre-check, radius = diameter / 2 = 5 mm: centres at z = 100 overlap iff
    # |dx| < 5 (1/100 + 1/100) * 100 = 10 mm; the third estimate is 20 mm aside (its stand-in
    # silhouette would overlap the GT's: only the pre-check gives it error 1)
    T[:, :3, 3] = [[4, 0, 100], [6, 0, 100], [24, 0, 100]]
    gt = np.tile(np.eye(4), (1, 1, 1))
    gt[0, :3, 3] = [4, 0, 100]
    depth = np.full((h, w), 100.0)
    job = S._VsdJob(depth, K, w, h, T, gt, np.array([1]), np.array([[0, 0], [1, 0], [2, 0]]))
    taus = np.array([0.05, 0.5])
    ctx = S._VsdContext({1: "mesh-1"}, {1: 10.0}, 15.0, taus)
    out = ctx.errors(job)
    dist = M.depth_to_distance(depth, K)
    est = [np.where(np.arange(w) < x, 100.0, 0.0)[None].repeat(h, 0) for x in (4, 6)]
    np.testing.assert_array_equal(out[0], M.vsd_from_distances(dist, est[0], est[0], 15.0, 10.0, taus))
    np.testing.assert_array_equal(out[1], M.vsd_from_distances(dist, est[1], est[0], 15.0, 10.0, taus))
    assert out[0].tolist() == [0.0, 0.0] and 0 < out[1, 0] < 1
    assert out[2].tolist() == [1.0, 1.0]  # pre-check failed: no render, VSD = 1
    assert rendered == [4, 4, 6]  # est 0, GT 0 (cached afterwards), est 1
    ctx.close()
    ctx.close()  # a second close is a no-op
    assert rendered[-1] == "closed" and rendered.count("closed") == 1


def test_missing_depth_for_vsd_is_a_one_line_error(tmp_path, results):
    write_tiny(tmp_path, depth_images=(0,))
    ds = BopDataset(tmp_path, "tiny")
    with pytest.raises(DataError) as e:
        S.evaluate(ds, results, metrics=("vsd",), progress=False)
    msg = str(e.value)
    assert "test/000001/depth/000001.png" in msg
    assert "VSD needs the depth image of scene 1 image 1, which is missing" in msg
    assert "metrics=('mssd', 'mspd')" in msg


# ---- score files -------------------------------------------------------------------------------


def hand_result(with_vsd: bool) -> S.EvaluationResult:
    def mr(name, recalls, taus, th):
        recalls = np.asarray(recalls, float)
        return S.MetricRecalls(name, np.asarray(th, float), np.asarray(taus, float), recalls,
                               (recalls * 4).astype(np.int64),
                               {3: recalls * 0 + 1.0, 7: recalls * 0 + 0.25})

    metrics = {}
    if with_vsd:
        metrics["vsd"] = mr("vsd", [[0.5, 0.75], [0.25, 1.0]], [0.05, 0.1], [0.3, 0.5])
    metrics["mssd"] = mr("mssd", [[0.25, 0.5]], [np.nan], [0.1, 0.2])
    metrics["mspd"] = mr("mspd", [[0.5, 1.0]], [np.nan], [5.0, 10.0])
    return S.EvaluationResult("ds", "val", metrics, 4, {3: 1, 7: 3}, 5, 0.125)


def test_write_scores_files_by_hand(tmp_path):
    out = tmp_path / "a" / "b"
    scores = S.write_scores(out, hand_result(True))
    ar = {"vsd": 0.625, "mssd": 0.375, "mspd": 0.75}
    assert scores == {"bop19_average_recall_vsd": 0.625, "bop19_average_recall_mssd": 0.375,
                      "bop19_average_recall_mspd": 0.75, "bop19_average_recall": np.mean(list(ar.values())),
                      "bop19_average_time_per_image": 0.125}
    assert json.loads((out / "scores_bop19.json").read_text()) == scores
    assert (out / "per_object_recalls.csv").read_bytes() == (
        b"obj_id,targets,ar_vsd,ar_mssd,ar_mspd,ar\r\n"
        b"3,1,1.0,1.0,1.0,1.0\r\n"
        b"7,3,0.25,0.25,0.25,0.25\r\n")
    detail = json.loads((out / "recalls_bop19.json").read_text())
    assert detail == {
        "dataset": "ds", "split": "val", "targets_count": 4, "estimates_evaluated": 5,
        "metrics": {
            "vsd": {"thresholds": [0.3, 0.5], "taus": [0.05, 0.1], "recalls": [[0.5, 0.75], [0.25, 1.0]],
                    "tp_counts": [[2, 3], [1, 4]], "average_recall": 0.625},
            "mssd": {"thresholds": [0.1, 0.2], "taus": None, "recalls": [[0.25, 0.5]], "tp_counts": [[1, 2]],
                     "average_recall": 0.375},
            "mspd": {"thresholds": [5.0, 10.0], "taus": None, "recalls": [[0.5, 1.0]], "tp_counts": [[2, 4]],
                     "average_recall": 0.75}}}
    assert sorted(p.name for p in out.iterdir()) == ["per_object_recalls.csv", "recalls_bop19.json",
                                                     "scores_bop19.json"]


def test_write_scores_without_vsd_has_no_overall_average(tmp_path):
    scores = S.write_scores(tmp_path, hand_result(False))
    assert "bop19_average_recall" not in scores and scores["bop19_average_recall_mspd"] == 0.75
    assert (tmp_path / "per_object_recalls.csv").read_text() == (
        "obj_id,targets,ar_mssd,ar_mspd\n3,1,1.0,1.0\n7,3,0.25,0.25\n")


def test_wiring_run_evaluation_matches_evaluate(tmp_path, results, monkeypatch):
    """A wiring test, not an oracle: run_evaluation's scores are compared with ``evaluate``'s (the
    implementation with itself), so it checks the plumbing -- names parsed from the result file,
    explicit dataset / split, targets file, score files next to the results, the defaults handed
    on -- while the numbers themselves are pinned by the hand-computed tests above."""
    root = tmp_path / "bop"
    write_tiny(root)
    rows = ["scene_id,im_id,obj_id,score,R,t,time"] + [
        f"{s},{i},{o},{c},1 0 0 0 1 0 0 0 1,{' '.join(map(str, t))},{tm}" for s, i, o, c, t, tm in ESTIMATES]
    res_dir = tmp_path / "res"
    res_dir.mkdir()
    csv_path = res_dir / "meth_tiny-test.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    ref = S.evaluate(BopDataset(root, "tiny"), results, metrics=("mssd", "mspd"), progress=False).scores()
    scores = S.run_evaluation(root, None, None, csv_path, metrics=("mssd", "mspd"))
    assert scores == ref
    out = res_dir / "eval" / "meth_tiny-test"  # bop_toolkit's eval_path / result_name
    assert json.loads((out / S.SCORES_FILENAME).read_text()) == scores
    with open(out / S.PER_OBJECT_FILENAME) as f:
        assert [r["obj_id"] for r in csv.DictReader(f)] == ["1", "2"]
    # an explicit dataset or split wins over the file name's, the other part is still parsed
    other = res_dir / "meth_nosuch-test.csv"
    other.write_text(csv_path.read_text())
    assert S.run_evaluation(root, "tiny", None, other, metrics=("mssd", "mspd"), out_dir=tmp_path / "o1") == ref
    odd = res_dir / "meth_tiny-nosuch.csv"
    odd.write_text(csv_path.read_text())
    assert S.run_evaluation(root, None, "test", odd, metrics=("mssd", "mspd"), out_dir=tmp_path / "o2") == ref
    assert (tmp_path / "o2" / S.RECALLS_FILENAME).is_file()
    # the split named by the file is the one opened (a root whose only split is "val")
    write_tiny(tmp_path / "bop_val", split="val")
    val = res_dir / "meth_tiny-val.csv"
    val.write_text(csv_path.read_text())
    assert S.run_evaluation(tmp_path / "bop_val", None, None, val, metrics=("mssd", "mspd"),
                            out_dir=tmp_path / "o7") == ref
    # a targets file replaces the dataset's
    tfile = tmp_path / "t.json"
    tfile.write_text(json.dumps([{"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1}]))
    one = S.run_evaluation(root, None, None, csv_path, tfile, metrics=("mssd",), out_dir=tmp_path / "o3")
    assert one["bop19_average_recall_mssd"] == pytest.approx(expected_tp(MSSD_BY_HAND[2:], M.MSSD_THRESHOLDS).mean())
    assert list(one) == ["bop19_average_recall_mssd", "bop19_average_time_per_image"]
    with pytest.raises(ConfigError, match="workers"):
        S.run_evaluation(root, None, None, csv_path, metrics=("mssd",), workers=0, out_dir=tmp_path / "o4")
    # the defaults handed to evaluate: every metric, one process, a progress bar
    seen = []
    monkeypatch.setattr(S, "evaluate", lambda ds, res, targets, **k: seen.append((ds.name, len(res), len(targets), k))
                        or hand_result(False))
    S.run_evaluation(root, None, None, csv_path, out_dir=tmp_path / "o5")
    S.run_evaluation(root, None, None, csv_path, metrics=("mspd",), workers=2, progress=False, out_dir=tmp_path / "o6")
    assert seen == [("tiny", 6, 3, {"metrics": S.METRICS, "workers": 1, "progress": True}),
                    ("tiny", 6, 3, {"metrics": ("mspd",), "workers": 2, "progress": False})]


# ---- time per image ----------------------------------------------------------------------------


def test_average_time_per_image_edge_cases():
    def t(scene, im, time):
        return table([(s, i, 1, 1.0, (0.0, 0.0, 1.0), x) for s, i, x in zip(scene, im, time)])

    assert S.average_time_per_image(t([1], [0], [0.5])) == 0.5  # one estimate
    assert S.average_time_per_image(t([1, 1], [0, 1], [0.0, 0.25])) == 0.125  # zero is a valid time
    assert S.average_time_per_image(t([], [], [])) == -1.0
    assert S.average_time_per_image(t([1, 2], [0, 0], [0.5, -1.0])) == -1.0  # bop_toolkit: unknown
    assert S.average_time_per_image(t([1, 2], [0, 0], [0.5, np.nan])) == -1.0
    assert S.average_time_per_image(t([1, 2], [0, 0], [0.5, np.inf])) == -1.0
    # the same image id in two scenes is two images
    assert S.average_time_per_image(t([1, 2], [5, 5], [0.25, 0.75])) == 0.5


def test_average_time_per_image_keeps_images_of_large_ids_apart():
    """Image ids are not bounded by BOP's (< 2^20): scenes 0 and 1 with image 2^22 are two images.
    (A float key scene / 2^32 + im would merge them: 2^-32 is below half an ulp of 2^22.)"""
    rows = [(s, 2**22, 1, 1.0, (0.0, 0.0, 1.0), x) for s, x in ((0, 1.0), (1, 3.0))]
    assert S.average_time_per_image(table(rows)) == 2.0
    assert S.average_time_per_image(table(rows + [(1, 2**22, 2, 0.5, (0.0, 0.0, 1.0), 7.0)])) == 2.0


def test_average_time_per_image_keeps_images_of_large_scene_ids_apart():
    """The int64 key scene * 2^32 + im is exact for scene ids up to 2^31 - 1: images 0 and 1 of
    scene 2^21 (key 2^53 + im) and of scene 2^30 are four images. (A float64 key would merge
    2^53 and 2^53 + 1: float64 has 53 mantissa bits.)"""
    rows = [(s, i, 1, 1.0, (0.0, 0.0, 1.0), x)
            for s, i, x in ((2**21, 0, 1.0), (2**21, 1, 3.0), (2**30, 0, 5.0), (2**30, 1, 7.0))]
    assert S.average_time_per_image(table(rows)) == 4.0
