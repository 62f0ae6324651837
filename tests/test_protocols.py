"""Detection priors (geo6dpose.bop.protocols): CNOS selection rules by hand, rendered GT masks
against BOP's own visible-pixel counts (scene_gt_info px_count_visib), and the size gate."""
from __future__ import annotations

import dataclasses
import inspect
import json

import cv2
import numpy as np
import pytest

from geo6dpose.bop import protocols as P
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.detections import Detection
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import DataError


def det(im_id, obj_id, score, scene_id=2) -> Detection:
    mask = np.zeros((4, 5), bool)
    mask[1, 1] = True
    return Detection(scene_id, im_id, obj_id, score, np.array([1.0, 1, 1, 1]), mask)


DETS = [det(3, 1, 0.4), det(3, 1, 0.9), det(3, 1, 0.7), det(3, 5, 0.5), det(3, 6, 0.51), det(4, 1, 0.99)]


def test_cnos_count_keeps_the_inst_count_best_detections_per_target():
    priors = P.cnos_count(DETS, [Target(2, 3, 1, 2), Target(2, 3, 5, 1), Target(2, 3, 8, 1)], open_masks=False)
    assert [(p.obj_id, p.score) for p in priors] == [(1, 0.9), (1, 0.7), (5, 0.5)]
    assert {p.source for p in priors} == {P.SOURCE_CNOS_COUNT}
    assert priors[0].mask is DETS[1].mask
    # opened (the default): the one-pixel masks vanish, the selection is the same
    opened = P.cnos_count(DETS, [Target(2, 3, 1, 2), Target(2, 3, 5, 1), Target(2, 3, 8, 1)])
    assert [(p.obj_id, p.score) for p in opened] == [(1, 0.9), (1, 0.7), (5, 0.5)]
    assert not any(p.mask.any() for p in opened)


def test_cnos_conf_keeps_scores_strictly_above_half():
    priors = P.cnos_conf(DETS, open_masks=False)
    assert [(p.im_id, p.obj_id, p.score) for p in priors] == [(3, 1, 0.9), (3, 1, 0.7), (3, 6, 0.51),
                                                               (4, 1, 0.99)]
    assert [p.obj_id for p in P.cnos_conf(DETS, obj_ids={6})] == [6]
    assert {p.source for p in priors} == {P.SOURCE_CNOS_CONF}


def test_cnos_protocols_cannot_receive_ground_truth():
    # CNOS-count / CNOS-conf: detections (+ the public target list) only, no dataset, no GT.
    assert list(inspect.signature(P.cnos_count).parameters) == ["detections", "targets", "open_masks"]
    assert list(inspect.signature(P.cnos_conf).parameters) == ["detections", "min_score", "obj_ids", "open_masks"]
    # CNOS-tgt: in addition GtOverlap records only (boxes, visible fractions/masks; no poses)
    assert list(inspect.signature(P.cnos_tgt).parameters) == ["detections", "targets", "gt", "min_iou",
                                                              "min_visib", "overlap", "open_masks"]
    assert [f.name for f in dataclasses.fields(P.GtOverlap)] == ["bbox_obj", "visib_fract", "mask_visib"]


@pytest.fixture(scope="module")
def lmo(bop_root):
    return BopDataset(bop_root, "lmo")


def test_rendered_gt_masks_match_bop_visible_pixel_counts(lmo):
    targets = [t for t in lmo.targets() if t.im_id == 3]
    priors = P.gt_masks(lmo, targets)
    assert [p.obj_id for p in priors] == [t.obj_id for t in targets]
    gts, infos = lmo.gt(2, 3), lmo.gt_info(2, 3)
    for p in priors:
        assert p.source == P.SOURCE_GT_RENDERED and p.score == 1.0 and p.mask.shape == (480, 640)
        i = next(g.gt_index for g in gts if g.obj_id == p.obj_id)
        bop = infos[i]["px_count_visib"]  # computed by bop_toolkit with its own renderer
        assert abs(int(p.mask.sum()) - bop) <= max(5, 0.005 * bop), (p.obj_id, p.mask.sum(), bop)


def test_gt_masks_without_masks_or_depth_is_a_clear_error(lmo):
    target = next(t for t in lmo.targets() if t.im_id != 3)  # only image 3 has depth
    with pytest.raises(DataError, match=f"image {target.im_id}: no mask_visib file and no depth"):
        P.gt_masks(lmo, [target])


def test_gt_masks_read_mask_visib_when_the_dataset_has_it(tmp_path):
    # a minimal BOP dataset: one object, one image with two instances, mask_visib files only
    root = tmp_path / "toy"
    scene = root / "test" / "000001"
    (root / "models").mkdir(parents=True)
    (scene / "mask_visib").mkdir(parents=True)
    (root / "models" / "models_info.json").write_text(json.dumps(
        {"1": {"diameter": 50.0, "min_x": -1, "min_y": -1, "min_z": -1,
               "size_x": 2, "size_y": 2, "size_z": 2}}))
    (scene / "scene_camera.json").write_text(json.dumps(
        {"0": {"cam_K": [500, 0, 15, 0, 500, 10, 0, 0, 1], "depth_scale": 1.0}}))
    pose = {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 500], "obj_id": 1}
    (scene / "scene_gt.json").write_text(json.dumps({"0": [pose, pose]}))
    (scene / "scene_gt_info.json").write_text(json.dumps({"0": [{"visib_fract": 0.3}, {"visib_fract": 0.8}]}))
    masks = [np.zeros((20, 30), np.uint8) for _ in range(2)]
    masks[0][2:5, 2:5] = 255
    masks[1][10:12, 20:29] = 255
    for i, m in enumerate(masks):
        cv2.imwrite(str(scene / "mask_visib" / f"000000_{i:06d}.png"), m)
    ds = BopDataset(tmp_path, "toy")
    priors = P.gt_masks(ds, [Target(1, 0, 1, 1)])
    assert len(priors) == 1 and priors[0].source == P.SOURCE_GT_MASK  # the more visible instance
    np.testing.assert_array_equal(priors[0].mask, masks[1] > 0)


CAM = CameraIntrinsics(np.array([[500.0, 0, 100], [0, 500.0, 100], [0, 0, 1]]), 200, 200)


def square_mask(side: int) -> np.ndarray:
    m = np.zeros((200, 200), bool)
    m[10:10 + side, 20:20 + side // 2] = True  # extent = max(h, w) = side
    return m


def test_size_gate_rule():
    depth = np.full((200, 200), 1000.0, np.float32)  # 100 mm object at 1 m: D = 50 px
    ok = P.mask_size_check(square_mask(74), depth, CAM, diameter=100.0)
    assert ok.plausible and ok.extent_px == 74 and ok.expected_px == pytest.approx(50.0)
    assert ok.median_depth == 1000.0
    assert not P.mask_size_check(square_mask(76), depth, CAM, diameter=100.0).plausible
    assert not P.mask_size_check(square_mask(20), depth, CAM, 100.0, min_ratio=0.5).plausible
    assert P.mask_size_check(square_mask(76), np.zeros_like(depth), CAM, 100.0).plausible  # no depth
    assert not P.mask_size_check(np.zeros((200, 200), bool), depth, CAM, 100.0).plausible


def test_filter_by_size_uses_only_depth_camera_and_diameters():
    depth = np.full((200, 200), 1000.0, np.float32)
    priors = [P.InstancePrior(1, 0, 7, square_mask(s), 0.9, P.SOURCE_CNOS_CONF) for s in (40, 120)]
    kept = P.filter_by_size(priors, lambda s, i: depth, lambda s, i: CAM, {7: 100.0})
    assert len(kept) == 1 and kept[0] is priors[0]
