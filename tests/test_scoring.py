"""BOP'19 scoring (geo6dpose.bop.scoring): the matching rule against a transcription of
bop_toolkit's ``match_poses``, and real LM-O results against their published BOP scores."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from geo6dpose.bop import scoring as S
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.results import ResultTable, read_results_csv
from geo6dpose.errors import ConfigError, DataError

MEGAPOSE = "cnos-fastsammegapose_lmo-test_16ab01bd-f020-4194-9750-d42fc7f875d2.csv"
GT_FILE = "gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv"
# BOP website, CNOS (FastSAM) + MegaPose coarse on LM-O (bop_toolkit's regression values).
PUBLISHED_AR_MSSD = 0.4941176471
PUBLISHED_AR_MSPD = 0.6067128028
# VSD of the MegaPose file on image 3 (8 targets): matched (target, tau, theta) cells, as computed
# by this evaluator; a regression pin (no published per-image VSD exists), not an oracle.
VSD_IMAGE3_TP = 391


# ---- matching rule -----------------------------------------------------------------------------


def match_poses_reference(errs, scores, valid, th):
    """bop_toolkit pose_matching.match_poses for one (image, object): ``errs (n_est x n_gt)``."""
    order = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)
    matched = []
    for i in order:
        best, best_e = -1, th
        for j in range(errs.shape[1]):
            if valid[j] and j not in matched and errs[i, j] < best_e:
                best, best_e = j, errs[i, j]
        if best >= 0:
            matched.append(best)
    return {j: True for j in matched}


def problem(groups):
    """A layout of (errs (n_est x n_gt), valid (n_gt,)) groups, estimates already score-sorted."""
    p = S._Problem()
    for errs, valid in groups:
        ne, ng = errs.shape
        gt0, e0 = len(p.gt_valid), len(p.est_rows)
        p.gt_valid.extend(valid)
        p.gt_obj.extend([1] * ng)
        p.est_rows.extend(range(e0, e0 + ne))
        p.group_pair_start.append(len(p.pair_est))
        p.group_n_est.append(ne)
        p.group_gt_start.append(gt0)
        p.group_n_gt.append(ng)
        for i in range(ne):
            p.pair_est.extend([e0 + i] * ng)
            p.pair_gt.extend(range(gt0, gt0 + ng))
    return p


def test_greedy_matching_by_hand():
    # est 0 (best score) is closest to GT 1, est 1 then can only take GT 0
    errs = np.array([[0.3, 0.1], [0.2, 0.05]])
    p = problem([(errs, [True, True])])
    m = S.match_and_count(p, errs.reshape(-1, 1), np.array([0.25, 0.35]))
    np.testing.assert_array_equal(m[:, 0, :], [[True, True], [True, True]])
    m = S.match_and_count(p, errs.reshape(-1, 1), np.array([0.15]))
    np.testing.assert_array_equal(m[:, 0, 0], [False, True])  # est 1 finds GT 1 taken, GT 0 too far
    # an invalid GT is never matched, and a threshold is strict
    m = S.match_and_count(problem([(errs, [True, False])]), errs.reshape(-1, 1), np.array([0.2, 0.21]))
    np.testing.assert_array_equal(m[:, 0, :], [[False, True], [False, False]])


def test_greedy_matching_matches_bop_toolkit_rule(rng):
    groups, refs = [], []
    th = np.array([0.1, 0.3, 0.5])
    for _ in range(200):
        ne, ng = rng.integers(1, 5), rng.integers(1, 5)
        errs = np.round(rng.uniform(0, 0.6, (ne, ng)), 1)  # rounding makes ties common
        valid = list(rng.random(ng) < 0.8)
        groups.append((errs, valid))
        refs.append([match_poses_reference(errs, np.arange(ne)[::-1], valid, t) for t in th])
    p = problem(groups)
    err = np.concatenate([g[0].reshape(-1) for g in groups])[:, None]
    m = S.match_and_count(p, err, th)
    for g, (gt0, ng) in enumerate(zip(p.group_gt_start, p.group_n_gt)):
        for k in range(len(th)):
            expected = [refs[g][k].get(j, False) for j in range(ng)]
            assert m[gt0:gt0 + ng, 0, k].tolist() == expected


def test_valid_gt_is_the_inst_count_most_visible_of_target_objects():
    visib = [0.2, 0.9, 0.5, 0.7, 0.5]
    objs = [1, 1, 1, 2, 3]
    assert S.bop19_valid_gt(visib, objs, {1: 2, 2: 1}) == [False, True, True, True, False]
    # ties and missing visib_fract keep scene_gt order
    assert S.bop19_valid_gt([None, None, None], [1, 1, 1], {1: 2}) == [True, True, False]


def test_average_time_per_image():
    def table(scene, im, time):
        n = len(im)
        return ResultTable(np.array(scene), np.array(im), np.ones(n, int), np.ones(n),
                           np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.array(time, float))

    assert S.average_time_per_image(table([1, 1, 1, 2], [0, 0, 1, 0], [2.0, 2.0, 4.0, 9.0])) == 5.0
    assert S.average_time_per_image(table([1, 1], [0, 1], [2.0, -1.0])) == -1.0


# ---- real LM-O ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lmo(bop_root):
    return BopDataset(bop_root, "lmo")


@pytest.fixture(scope="module")
def megapose(shared_data):
    return read_results_csv(shared_data / "bop_results" / MEGAPOSE)


@pytest.fixture(scope="module")
def gt_results(shared_data):
    return read_results_csv(shared_data / "bop_results" / GT_FILE)


def image3(ds):
    return [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)]


def test_gt_results_score_one_on_all_targets(lmo, gt_results):
    r = S.evaluate(lmo, gt_results, metrics=("mssd", "mspd"))
    assert r.targets_count == 1445 and r.estimates_evaluated == 1445
    assert r.metrics["mssd"].average_recall == 1.0
    assert r.metrics["mspd"].average_recall == 1.0
    assert r.average_recall is None and "bop19_average_recall" not in r.scores()
    assert r.average_time_per_image == 1.0


def test_megapose_reproduces_published_mssd_and_mspd(lmo, megapose):
    r = S.evaluate(lmo, megapose, metrics=("mssd", "mspd"))
    assert r.targets_count == 1445
    # exact: the same number of (target, threshold) matches as bop_toolkit. One match more or less
    # moves AR by 1 / (1445 * 10) = 6.9e-5; the published values carry 10 digits.
    for m, published in (("mssd", PUBLISHED_AR_MSSD), ("mspd", PUBLISHED_AR_MSPD)):
        rec = r.metrics[m]
        n_cells = r.targets_count * rec.tp_counts.size
        assert int(rec.tp_counts.sum()) == round(published * n_cells), m
        assert rec.average_recall == pytest.approx(published, abs=1e-10), m
    # the per-object recalls average, weighted by target counts, to the dataset recall
    per_obj = r.metrics["mssd"].object_recalls
    weighted = sum(per_obj[o] * n for o, n in r.object_targets.items()) / r.targets_count
    np.testing.assert_allclose(weighted, r.metrics["mssd"].recalls)


def test_gt_results_score_one_on_image_3_with_vsd(lmo, gt_results):
    r = S.evaluate(lmo, gt_results, image3(lmo), progress=False)
    assert r.targets_count == 8
    assert r.scores()["bop19_average_recall_vsd"] == 1.0
    assert r.average_recall == 1.0


def _vsd_image3(lmo, megapose, workers=1):
    return S.evaluate(lmo, megapose, image3(lmo), metrics=("vsd",), workers=workers, progress=False).metrics["vsd"]


def test_vsd_on_image_3_for_megapose_is_pinned(lmo, megapose):
    vsd = _vsd_image3(lmo, megapose)
    assert vsd.recalls.shape == (10, 10) and 0 < vsd.average_recall < 1
    # no published VSD exists for one image: this pins the current value at the recall granularity
    # (1 / (8 targets * 100 (tau, theta) cells)), so any changed match is caught.
    np.testing.assert_array_equal(vsd.tp_counts.sum(), VSD_IMAGE3_TP)
    assert vsd.average_recall == pytest.approx(VSD_IMAGE3_TP / 800, abs=1e-12)
    np.testing.assert_array_equal(vsd.tp_counts[:, -1], [2, 4, 4, 5, 5, 5, 5, 6, 6, 6])  # theta = 0.5
    # a larger misalignment tolerance or threshold never lowers the recall
    assert np.all(np.diff(vsd.recalls, axis=0) >= 0) and np.all(np.diff(vsd.recalls, axis=1) >= 0)


def test_vsd_in_worker_processes_gives_the_pinned_counts(lmo, megapose):
    """Two worker processes match the same (target, tau, theta) cells as one process (the pin above)."""
    vsd = _vsd_image3(lmo, megapose, workers=2)
    np.testing.assert_array_equal(vsd.tp_counts.sum(), VSD_IMAGE3_TP)
    np.testing.assert_array_equal(vsd.tp_counts[:, -1], [2, 4, 4, 5, 5, 5, 5, 6, 6, 6])


def test_only_the_top_inst_count_estimates_count(lmo, gt_results):
    target = Target(2, 3, 1, 1)
    row = int(np.flatnonzero((gt_results.im_id == 3) & (gt_results.obj_id == 1))[0])

    def with_extra(score):
        t = ResultTable(**{k: np.concatenate([getattr(gt_results, k), getattr(gt_results, k)[row:row + 1]])
                           for k in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")})
        t.t[-1] += [0.0, 0.0, 500.0]  # a wrong copy of the target's pose
        t.score[-1] = score
        return t

    worse = S.evaluate(lmo, with_extra(2.0), [target], metrics=("mssd",))
    assert worse.metrics["mssd"].average_recall == 0.0  # the wrong estimate has the top score
    kept = S.evaluate(lmo, with_extra(0.5), [target], metrics=("mssd",))
    assert kept.metrics["mssd"].average_recall == 1.0


def test_missing_depth_for_vsd_names_the_file(lmo, megapose):
    targets = [t for t in lmo.targets() if t.im_id in (3, 5, 8)]  # MegaPose has nothing on image 5
    with pytest.raises(DataError, match=r"000002/depth/000008\.png"):
        S.evaluate(lmo, megapose, targets, metrics=("vsd",), progress=False)


def test_unknown_object_ids_are_errors(lmo, gt_results):
    bad = ResultTable(**{k: getattr(gt_results, k).copy() for k in
                         ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")})
    bad.obj_id[7] = 99
    with pytest.raises(ConfigError, match="99"):
        S.evaluate(lmo, bad, metrics=("mssd",))
    with pytest.raises(ConfigError, match="unknown object id 42"):
        S.evaluate(lmo, gt_results, [Target(2, 3, 42, 1)], metrics=("mssd",))
    with pytest.raises(ConfigError, match="metric"):
        S.evaluate(lmo, gt_results, metrics=("add",))


def test_run_evaluation_writes_bop_toolkit_score_files(bop_root, shared_data, tmp_path):
    targets = tmp_path / "targets_im3.json"
    all_targets = json.loads((bop_root / "lmo" / "test_targets_bop19.json").read_text())
    targets.write_text(json.dumps([t for t in all_targets if t["im_id"] == 3]))
    out = tmp_path / "eval"
    scores = S.run_evaluation(bop_root, None, None, shared_data / "bop_results" / MEGAPOSE,
                              targets_path=targets, out_dir=out, progress=False)
    on_disk = json.loads((out / S.SCORES_FILENAME).read_text())
    assert on_disk == scores
    assert list(on_disk) == ["bop19_average_recall_vsd", "bop19_average_recall_mssd",
                             "bop19_average_recall_mspd", "bop19_average_recall",
                             "bop19_average_time_per_image"]
    ars = [on_disk[f"bop19_average_recall_{m}"] for m in S.METRICS]
    assert on_disk["bop19_average_recall"] == pytest.approx(np.mean(ars))
    with open(out / S.PER_OBJECT_FILENAME) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["obj_id"]) for r in rows] == [1, 5, 6, 8, 9, 10, 11, 12]
    # 8 targets with one instance each: per-object means average to the dataset AR
    assert np.mean([float(r["ar_mssd"]) for r in rows]) == pytest.approx(on_disk["bop19_average_recall_mssd"])
    detail = json.loads((out / S.RECALLS_FILENAME).read_text())
    assert np.mean(detail["metrics"]["vsd"]["recalls"]) == pytest.approx(on_disk["bop19_average_recall_vsd"])
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries
