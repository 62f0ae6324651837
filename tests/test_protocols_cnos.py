"""CNOS-tgt (the paper's filter, FoundPose's order of operations), CNOS-count, the mask opening,
and build_priors on a JSON-only BOP folder (no images are needed to select detections).

Hand-made cases: each test pins one rule of the filter so that a change of order, threshold or
overlap definition fails a named test. The opening is checked against scipy.ndimage.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from geo6dpose.bop import protocols as P
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.detections import Detection, save_cnos_detections
from geo6dpose.errors import ConfigError

H, W = 60, 80


def box_mask(x, y, w, h) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y:y + h, x:x + w] = True
    return m


def det(obj_id, score, box, im_id=0, scene_id=1) -> Detection:
    return Detection(scene_id, im_id, obj_id, score, np.asarray(box, float), box_mask(*box))


def gt_ref(box, visib=0.9, with_mask=False) -> P.GtOverlap:
    return P.GtOverlap(np.asarray(box, float), visib, box_mask(*box) if with_mask else None)


def test_box_iou_by_hand():
    assert P.box_iou_xywh([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert P.box_iou_xywh([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert P.box_iou_xywh([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0
    assert P.box_iou_xywh([0, 0, 0, 0], [0, 0, 0, 0]) == 0.0


def test_cnos_tgt_ranks_first_then_drops_by_iou():
    # FoundPose's order: the inst_count best-scored detections are taken, *then* the ones not
    # overlapping a GT instance are dropped; a lower-scored detection is never promoted.
    gt = {(1, 0): {1: [gt_ref([10, 10, 20, 20])]}}
    off = det(1, 0.9, [50, 30, 10, 10])   # background, best score
    on = det(1, 0.8, [10, 10, 20, 20])    # on the GT instance
    assert P.cnos_tgt([off, on], [Target(1, 0, 1, 1)], gt) == []
    kept = P.cnos_tgt([off, on], [Target(1, 0, 1, 2)], gt)
    assert [p.score for p in kept] == [0.8] and kept[0].source == P.SOURCE_CNOS_TGT
    # CNOS-count keeps the background detection
    assert [p.score for p in P.cnos_count([off, on], [Target(1, 0, 1, 1)])] == [0.9]


def test_cnos_tgt_iou_threshold_is_inclusive_at_five_percent():
    gt = {(1, 0): {1: [gt_ref([0, 0, 20, 20])]}}
    # overlap 1 px wide strip of a 20x20 GT box with a 20x20 detection: IoU = 20 / 780 < 0.05
    below = det(1, 0.9, [19, 0, 20, 20])
    # 2 px: IoU = 40 / 760 = 0.0526 >= 0.05
    above = det(1, 0.9, [18, 0, 20, 20])
    assert P.box_iou_xywh(below.bbox_xywh, [0, 0, 20, 20]) < P.CNOS_TGT_MIN_IOU
    assert P.box_iou_xywh(above.bbox_xywh, [0, 0, 20, 20]) >= P.CNOS_TGT_MIN_IOU
    assert P.cnos_tgt([below], [Target(1, 0, 1, 1)], gt) == []
    assert len(P.cnos_tgt([above], [Target(1, 0, 1, 1)], gt)) == 1
    assert P.CNOS_TGT_MIN_IOU == 0.05 and P.CNOS_TGT_MIN_VISIB == 0.1


def test_cnos_tgt_uses_the_amodal_box_of_the_same_object_only():
    # an occluded instance: its amodal box is much larger than the visible part CNOS sees
    gt = {(1, 0): {1: [gt_ref([0, 0, 60, 40])], 2: [gt_ref([40, 30, 20, 20])]}}
    d = det(1, 0.7, [40, 30, 20, 20])  # inside obj 1's amodal box (IoU 400/2400 > 0.05)
    assert len(P.cnos_tgt([d], [Target(1, 0, 1, 1)], gt)) == 1
    # the same box detected as object 2 matches object 2's GT; as object 3 (no GT) nothing
    assert len(P.cnos_tgt([det(2, 0.7, [40, 30, 20, 20])], [Target(1, 0, 2, 1)], gt)) == 1
    assert P.cnos_tgt([det(3, 0.7, [40, 30, 20, 20])], [Target(1, 0, 3, 1)], gt) == []


def test_cnos_tgt_skips_targets_whose_gt_is_barely_visible():
    d = det(1, 0.9, [10, 10, 20, 20])
    barely = {(1, 0): {1: [gt_ref([10, 10, 20, 20], visib=0.1)]}}  # FoundPose: visibility > 0.1
    assert P.cnos_tgt([d], [Target(1, 0, 1, 1)], barely) == []
    unknown = {(1, 0): {1: [gt_ref([10, 10, 20, 20], visib=None)]}}
    assert len(P.cnos_tgt([d], [Target(1, 0, 1, 1)], unknown)) == 1


def test_cnos_tgt_without_gt_is_cnos_count():
    # HB / ITODD test: no public GT, FoundPose's GT check is skipped
    dets = [det(1, 0.9, [50, 30, 10, 10]), det(1, 0.8, [10, 10, 20, 20]), det(2, 0.99, [0, 0, 9, 9])]
    targets = [Target(1, 0, 1, 1)]
    tgt = P.cnos_tgt(dets, targets, None)
    cnt = P.cnos_count(dets, targets)
    assert [(p.obj_id, p.score) for p in tgt] == [(p.obj_id, p.score) for p in cnt] == [(1, 0.9)]
    # an image missing from the GT mapping is count-only too; other images keep the filter
    gt = {(1, 5): {1: []}}
    assert [(p.score) for p in P.cnos_tgt(dets, targets, gt)] == [0.9]


def test_many_instances_absent_objects_and_targets_without_detections():
    # IC-BIN / ITODD: several instances of one object; a detection of an object the image has
    # no target for; a target whose object CNOS missed.
    boxes = [[0, 0, 15, 15], [20, 0, 15, 15], [40, 0, 15, 15]]
    gt = {(1, 0): {1: [gt_ref(b) for b in boxes], 4: [gt_ref([0, 40, 10, 10])]}}
    dets = [det(1, s, b) for s, b in zip((0.5, 0.9, 0.7), boxes)] + [det(1, 0.3, [60, 40, 15, 15])]
    dets.append(det(3, 0.95, [0, 20, 10, 10]))  # object 3: not a target of this image
    targets = [Target(1, 0, 1, 3), Target(1, 0, 4, 1)]
    kept = P.cnos_tgt(dets, targets, gt)
    assert [(p.obj_id, p.score) for p in kept] == [(1, 0.9), (1, 0.7), (1, 0.5)]
    assert [p.score for p in P.cnos_count(dets, targets)] == [0.9, 0.7, 0.5]
    # CNOS-conf has no target list: the absent object's detection stays
    assert [p.obj_id for p in P.cnos_conf(dets)] == [3, 1, 1]


def test_mask_overlap_is_foundposes_literal_rule():
    gt = {(1, 0): {1: [gt_ref([10, 10, 20, 20], with_mask=True)]}}
    d = det(1, 0.9, [10, 10, 20, 20])
    assert len(P.cnos_tgt([d], [Target(1, 0, 1, 1)], gt, overlap="mask")) == 1
    # the box overlaps but the mask does not (an L-shaped detection mask far from the GT pixels)
    far = Detection(1, 0, 1, 0.9, np.array([10, 10, 20, 20.0]), box_mask(60, 40, 10, 10))
    assert P.cnos_tgt([far], [Target(1, 0, 1, 1)], gt, overlap="mask") == []
    assert len(P.cnos_tgt([far], [Target(1, 0, 1, 1)], gt, overlap="box")) == 1
    with pytest.raises(ConfigError, match="mask_visib"):
        P.cnos_tgt([d], [Target(1, 0, 1, 1)], {(1, 0): {1: [gt_ref([10, 10, 20, 20])]}}, overlap="mask")
    with pytest.raises(ConfigError, match="overlap"):
        P.cnos_tgt([d], [Target(1, 0, 1, 1)], gt, overlap="iou")


def test_opening_matches_scipy_and_removes_isolated_pixels():
    rng = np.random.default_rng(0)
    m = np.zeros((H, W), bool)
    m[5:-5, 5:-5] = rng.random((H - 10, W - 10)) > 0.4  # noisy blob away from the border
    m[20:40, 20:45] = True
    ref = ndimage.binary_opening(m, structure=np.ones((3, 3), bool))
    np.testing.assert_array_equal(P.open_mask(m), ref)
    speck = box_mask(30, 30, 10, 10)
    speck[5, 5] = True  # an isolated pixel
    opened = P.open_mask(speck)
    assert not opened[5, 5] and (opened == box_mask(30, 30, 10, 10)).all()
    # every CNOS protocol hands on opened masks; the box used by cnos-tgt is the detection's
    d = Detection(1, 0, 1, 0.9, np.array([30, 30, 10, 10.0]), speck)
    for priors in (P.cnos_count([d], [Target(1, 0, 1, 1)]), P.cnos_conf([d]),
                   P.cnos_tgt([d], [Target(1, 0, 1, 1)], {(1, 0): {1: [gt_ref([30, 30, 10, 10])]}})):
        assert len(priors) == 1 and not priors[0].mask[5, 5] and priors[0].mask.sum() == 100


# ---- build_priors on a BOP folder with JSON only -------------------------------------------------


@pytest.fixture
def toy(tmp_path):
    """One scene, image 0 with GT (two instances of object 1, one of object 2), CNOS detections."""
    root = tmp_path / "toy"
    scene = root / "test" / "000001"
    scene.mkdir(parents=True)
    (root / "models").mkdir()
    info = {"diameter": 50.0, "min_x": -1, "min_y": -1, "min_z": -1, "size_x": 2, "size_y": 2, "size_z": 2}
    (root / "models" / "models_info.json").write_text(json.dumps({"1": info, "2": info, "3": info}))
    (scene / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": [500, 0, 40, 0, 500, 30, 0, 0, 1],
                                                               "depth_scale": 1.0}}))
    pose = {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 500]}
    (scene / "scene_gt.json").write_text(json.dumps({"0": [dict(pose, obj_id=o) for o in (1, 1, 2)]}))
    (scene / "scene_gt_info.json").write_text(json.dumps({"0": [
        {"bbox_obj": [0, 0, 20, 20], "bbox_visib": [0, 0, 20, 10], "visib_fract": 0.5},
        {"bbox_obj": [30, 0, 20, 20], "bbox_visib": [30, 0, 20, 20], "visib_fract": 1.0},
        {"bbox_obj": [0, 30, 20, 20], "bbox_visib": [0, 30, 20, 20], "visib_fract": 0.05}]}))
    (root / "test_targets_bop19.json").write_text(json.dumps([
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 2},
        {"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1}]))
    dets = [det(1, 0.95, [60, 40, 15, 15]),  # background: top score, dropped by cnos-tgt
            det(1, 0.9, [0, 0, 20, 10]), det(1, 0.6, [30, 0, 20, 20]),
            det(2, 0.8, [0, 30, 20, 20]),    # object 2 is visible only 5 %: target skipped
            det(3, 0.7, [60, 0, 10, 10])]    # object 3: no target in this image
    path = root / "cnos.json"
    save_cnos_detections(path, dets)
    return BopDataset(tmp_path, "toy"), path


def _summary(priors):
    return [(p.obj_id, p.score, p.source) for p in priors[(1, 0)]]


def test_build_priors_per_protocol(toy):
    ds, path = toy
    assert _summary(P.build_priors(ds, "cnos-tgt", detections_path=path)) == [
        (1, 0.9, "cnos-tgt")]  # 0.95 (background) took a slot, 0.6 is third: FoundPose's order
    assert _summary(P.build_priors(ds, "cnos-count", detections_path=path)) == [
        (1, 0.95, "cnos-count"), (1, 0.9, "cnos-count"), (2, 0.8, "cnos-count")]
    assert _summary(P.build_priors(ds, "cnos-conf", detections_path=path)) == [
        (1, 0.95, "cnos-conf"), (1, 0.9, "cnos-conf"), (2, 0.8, "cnos-conf"), (3, 0.7, "cnos-conf"),
        (1, 0.6, "cnos-conf")]
    assert set(P.PROTOCOLS) == set(P.PROTOCOL_TITLES) == {"cnos-tgt", "cnos-count", "cnos-conf", "gt"}
    with pytest.raises(ConfigError, match="cnos-count"):
        P.build_priors(ds, "cnos", detections_path=path)


def test_build_priors_cnos_tgt_without_public_gt_is_count_only(toy):
    ds, path = toy
    (ds.split_path / "000001" / "scene_gt.json").unlink()  # as HB / ITODD test ship
    assert P.gt_overlaps(ds, ds.targets()) is None
    tgt = P.build_priors(ds, "cnos-tgt", detections_path=path)
    cnt = P.build_priors(ds, "cnos-count", detections_path=path)
    assert [(o, s) for o, s, _ in _summary(tgt)] == [(o, s) for o, s, _ in _summary(cnt)]
