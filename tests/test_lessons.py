"""geo6dpose.report.lessons: the small measurements of the Table 1 / Table 2 lesson pages (no notebook, seconds)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geo6dpose.report import lessons as L


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_rotation_errors_are_geodesic_and_symmetry_aware():
    assert L.rotation_angle_deg(np.eye(3), _rot_z(30)) == pytest.approx(30)
    half = np.eye(4)
    half[:3, :3] = _rot_z(180)
    syms = np.stack([np.eye(4), half])
    assert L.symmetric_rotation_error_deg(_rot_z(175), np.eye(3), syms) == pytest.approx(5)
    assert L.symmetric_rotation_error_deg(_rot_z(175), np.eye(3), np.eye(4)[None]) == pytest.approx(175)


def test_template_errors_chosen_best_and_pose():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3], T[2, :3, :3] = _rot_z(10), _rot_z(40)
    e = L.template_errors(_rot_z(-10), T, chosen=2, R_pose=_rot_z(2), R_gt=np.eye(3), syms=np.eye(4)[None])
    assert (e.chosen_deg, e.best_deg, e.pose_deg) == pytest.approx((30, 0, 2))
    assert np.isnan(L.template_errors(np.eye(3), T, -1, np.eye(3), np.eye(3), np.eye(4)[None]).chosen_deg)


def test_recall_of_errors_is_strict_and_counts_missing_targets():
    th = np.array([1.0, 2.0])
    assert L.recall_of_errors([1.0, 1.5], th, 2) == pytest.approx((0 + 1.0) / 2)  # 1.0 < 1.0 is false
    assert L.recall_of_errors([0.5], th, 2) == pytest.approx(0.5)  # a target without estimate counts 0


def test_degradations_change_the_iou_as_named():
    m = np.zeros((60, 60), bool)
    m[20:40, 20:40] = True
    other = np.zeros_like(m)
    other[0:10, 0:10] = True
    masks = {1: m, 2: other}
    assert L.erode(m, 3).sum() < m.sum() < L.dilate(m, 3).sum()
    assert L.cut(m, 0.5).sum() == pytest.approx(m.sum() / 2, rel=0.1)
    assert L.add_blob(m, 0.5).sum() > m.sum() and L.add_blob(m, 0.5)[m].all()
    assert L.iou_or_zero(L.neighbour(masks, 1), m) == 0.0
    d = L.degrade(masks, "drop", 0, drop=1)
    assert d[1] is None and (d[2] == other).all()
    assert L.iou_or_zero(None, m) == 0.0
    assert set(L.DEGRADATIONS) >= {"GT mask", "drop one instance"}
    with pytest.raises(ValueError):
        L.degrade(masks, "blur", 1)


def test_count_priors_false_positives_duplicates_and_misses():
    g = np.zeros((20, 20), bool)
    g[5:15, 5:15] = True
    blob = np.zeros_like(g)
    blob[0:3, 0:3] = True
    P = lambda o, m: SimpleNamespace(obj_id=o, mask=m)
    priors = {(1, 1): [P(1, g), P(1, g), P(2, g), P(1, blob)], (1, 2): []}
    gt = {(1, 1): {1: [g]}, (1, 2): {1: [g]}}
    targets = [SimpleNamespace(scene_id=1, im_id=1, obj_id=1, inst_count=1),
               SimpleNamespace(scene_id=1, im_id=2, obj_id=1, inst_count=1)]
    c = L.count_priors(priors, gt, targets)
    # one true positive; the duplicate, the wrong object and the blob are false positives; image 2 missed
    assert (c.priors, c.true_pos, c.false_pos, c.missed, c.targets) == (4, 1, 3, 1, 2)


def test_read_per_object(tmp_path):
    p = tmp_path / "per_object_recalls.csv"
    p.write_text("obj_id,targets,ar_vsd,ar_mssd,ar_mspd,ar\n5,2,0.1,0.2,0.3,0.2\n")
    assert L.read_per_object(p) == {5: {"targets": 2.0, "ar_vsd": 0.1, "ar_mssd": 0.2, "ar_mspd": 0.3, "ar": 0.2}}


def test_harder_detections_add_seeded_false_positives_and_keep_the_true_ones():
    from geo6dpose.bop.detections import Detection

    m = np.zeros((40, 60), bool)
    m[10:20, 10:20] = True
    dets = [Detection(1, 1, 3, 0.9, np.array([10, 10, 10, 10.0]), m, 0.0)]
    hard = L.harder_detections(dets, (40, 60), [3, 4], fp_per_image=2, seed=1)
    assert len(hard) == 3 and (hard[0].mask == m).all() and 0.05 <= hard[0].score <= 1
    assert all(d.obj_id in (3, 4) and d.mask.any() for d in hard[1:])
    again = L.harder_detections(dets, (40, 60), [3, 4], fp_per_image=2, seed=1)
    assert [d.score for d in again] == [d.score for d in hard]
    assert {k: len(v) for k, v in L.by_image(hard, [(1, 1), (1, 2)]).items()} == {(1, 1): 3, (1, 2): 0}


def test_camera_motion_recovers_a_known_camera_move():
    rng = np.random.default_rng(0)
    T_move = np.eye(4)  # T_cam_a_from_cam_b: 7 deg about a tilted axis and 30 mm
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    T_move[:3, :3] = Rotation.from_rotvec(np.deg2rad(7.0) * axis).as_matrix()
    T_move[:3, 3] = [18.0, 0.0, 24.0]
    T_b = {}
    for o in (1, 5, 6):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.uniform(-100, 100, 3) + [0, 0, 800]
        T_b[o] = T
    T_a = {o: T_move @ T for o, T in T_b.items()}
    T_a[9] = np.eye(4)  # only in frame a: ignored
    deg, mm = L.camera_motion(T_a, T_b)
    assert deg == pytest.approx(7.0, abs=1e-9) and mm == pytest.approx(30.0, abs=1e-9)
    assert np.isnan(L.camera_motion({1: np.eye(4)}, {2: np.eye(4)})[0])
