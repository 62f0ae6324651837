"""Detection priors of the paper's Table 2: which instance masks pose estimation starts from.

* **CNOS-tgt** (:func:`cnos_tgt`), the paper's protocol for Table 1 (Sec. 4.2: detections
  "filtered by valid object IDs, expected instance counts, and bounding box overlap with the
  ground-truth amodal boxes using an IoU threshold", "functionally equivalent to the evaluation
  code released by FoundPose"). Order of operations as FoundPose's released code
  (``scripts/infer.py`` and ``utils/infer_pose_util.get_instances_for_pose_estimation``, read in
  facebookresearch/foundpose): per BOP target (image, object, ``inst_count``)

  1. the target is skipped when no GT instance of its object is visible more than
     :data:`CNOS_TGT_MIN_VISIB` (FoundPose's ``min_visibility = 0.1``);
  2. the object's detections in the image are ranked by score and the ``inst_count`` best kept
     (``num_preds_factor = 1``);
  3. each mask is opened with a 3x3 rectangle (:func:`open_mask`, FoundPose's
     ``cv2.MORPH_OPEN`` "to remove isolated pixels");
  4. a kept detection is dropped when its best IoU with the object's GT instances is below
     :data:`CNOS_TGT_MIN_IOU` = 0.05 (FoundPose's threshold). The overlap is the paper's: the
     detection box against the GT **amodal** boxes (``scene_gt_info`` ``bbox_obj``);
     ``overlap="mask"`` gives FoundPose's literal rule (opened mask against ``mask_visib``).

  **CNOS-tgt uses ground truth by design**: the GT amodal boxes (or visible masks) of the
  target objects and their visible fractions, nothing else (no poses). They only *remove*
  detections; every surviving mask and score is CNOS's. On splits without public GT (HB and
  ITODD test) steps 1 and 4 cannot run and CNOS-tgt is CNOS-count, as in FoundPose's code (its
  GT check is skipped when an image has no annotation).
* **CNOS-count** (:func:`cnos_count`): steps 2-3 only (the target list's object ids and
  instance counts; no GT).
* **CNOS-conf** (:func:`cnos_conf`): every CNOS detection with score > 0.5 (opened likewise);
  no target list, no GT.
* **GT masks** (:func:`gt_masks`): the dataset's ``mask_visib`` of the targets' GT instances, or,
  where a dataset has none (LM-O here), the mask bop_toolkit's ``calc_gt_masks.py`` computes:
  the model rendered alone in its GT pose, kept where it is at most ``delta`` mm behind the
  measured surface or the depth is missing (:func:`geo6dpose.bop.metrics.visib_mask_gt`).
* optional size gate (:func:`filter_by_size`), see :func:`mask_size_check` for the rule.

No other ground truth can reach inference: :func:`cnos_count` and :func:`cnos_conf` receive only
detections (and the public target list), never a dataset; :func:`cnos_tgt` receives in addition
only :class:`GtOverlap` records (boxes, visible masks, visible fractions); only :func:`gt_masks`
reads GT masks as priors, and they are labelled ``source="gt-..."``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Collection, Iterable, Mapping

import numpy as np

from geo6dpose.bop import metrics as M
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.detections import Detection
from geo6dpose.bop.scoring import bop19_valid_gt
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import ConfigError, DataError

CNOS_CONF_MIN_SCORE = 0.5
CNOS_TGT_MIN_IOU = 0.05  # FoundPose scripts/infer.py: "if mask_iou < 0.05: continue"
CNOS_TGT_MIN_VISIB = 0.1  # FoundPose InferOpts.min_visibility (GT instances visible more than this)
OPENING_KERNEL_PX = 3  # FoundPose: cv2.MORPH_OPEN with a 3x3 rectangle on every CNOS mask
SIZE_GATE_MAX_RATIO = 1.5
SOURCE_CNOS_TGT = "cnos-tgt"
SOURCE_CNOS_COUNT = "cnos-count"
SOURCE_CNOS_CONF = "cnos-conf"
SOURCE_GT_MASK = "gt-mask_visib"  # the dataset's mask_visib file
SOURCE_GT_RENDERED = "gt-rendered"  # rendered from the GT pose and the measured depth


@dataclass(frozen=True)
class InstancePrior:
    """One instance to estimate the pose of.

    Attributes:
        scene_id, im_id, obj_id: image and object.
        mask: (HxW) bool visible mask.
        score: detector confidence (1.0 for GT masks).
        source: which protocol produced it (``cnos-tgt``, ``cnos-count``, ``cnos-conf``,
            ``gt-mask_visib``, ``gt-rendered``).
    """

    scene_id: int
    im_id: int
    obj_id: int
    mask: np.ndarray
    score: float
    source: str


def open_mask(mask: np.ndarray) -> np.ndarray:
    """(HxW) bool morphological opening with a 3x3 rectangle (FoundPose's treatment of CNOS masks:
    isolated pixels and one-pixel spurs go; shapes wider than 3 px stay as they are)."""
    import cv2

    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (OPENING_KERNEL_PX, OPENING_KERNEL_PX))
    return cv2.morphologyEx(np.asarray(mask, np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)


def _prior(d: Detection, source: str, opened: bool = True) -> InstancePrior:
    mask = open_mask(d.mask) if opened else d.mask
    return InstancePrior(int(d.scene_id), int(d.im_id), int(d.obj_id), mask, float(d.score), source)


def _by_image_and_score(dets: list[Detection]) -> list[Detection]:
    """Stable order: image by image, descending score inside an image."""
    return sorted(dets, key=lambda d: (d.scene_id, d.im_id, -d.score))


def _per_target(detections: Iterable[Detection]) -> dict[tuple[int, int, int], list[Detection]]:
    per_key: dict[tuple[int, int, int], list[Detection]] = {}
    for d in detections:
        per_key.setdefault((int(d.scene_id), int(d.im_id), int(d.obj_id)), []).append(d)
    return per_key


def _best_scored(dets: list[Detection], n: int) -> list[Detection]:
    """The ``n`` best-scored detections (stable: ties keep the file order)."""
    return sorted(dets, key=lambda d: -d.score)[:n]


def cnos_count(detections: Iterable[Detection], targets: Iterable[Target],
               open_masks: bool = True) -> list[InstancePrior]:
    """CNOS-count: for each target, its object's ``inst_count`` best-scored detections in the image.

    Detections of objects or images without a target are dropped. Priors come target by target
    (targets' order), best score first; ties keep the detections' order. ``open_masks``:
    :func:`open_mask` on each kept mask.
    """
    per_key = _per_target(detections)
    out = []
    for t in targets:
        dets = _best_scored(per_key.get((t.scene_id, t.im_id, t.obj_id), []), t.inst_count)
        out.extend(_prior(d, SOURCE_CNOS_COUNT, open_masks) for d in dets)
    return out


@dataclass(frozen=True)
class GtOverlap:
    """What CNOS-tgt may see of one GT instance: where it is, not its pose.

    Attributes:
        bbox_obj: (4,) amodal box (x, y, w, h), px (``scene_gt_info`` ``bbox_obj``).
        visib_fract: visible fraction (None when unknown: treated as visible).
        mask_visib: (HxW) bool visible mask, only for ``overlap="mask"`` (else None).
    """

    bbox_obj: np.ndarray
    visib_fract: float | None
    mask_visib: np.ndarray | None = None


def box_iou_xywh(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x, y, w, h) boxes (continuous coordinates; empty union -> 0)."""
    ax0, ay0, aw, ah = (float(v) for v in a)
    bx0, by0, bw, bh = (float(v) for v in b)
    iw = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    ih = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = iw * ih
    union = max(aw, 0.0) * max(ah, 0.0) + max(bw, 0.0) * max(bh, 0.0) - inter
    return inter / union if union > 0 else 0.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (HxW) bool masks (empty union -> 0, as FoundPose's ``eval_errors.mask_iou``)."""
    union = int(np.logical_or(a, b).sum())
    return int(np.logical_and(a, b).sum()) / union if union else 0.0


def cnos_tgt(detections: Iterable[Detection], targets: Iterable[Target],
             gt: Mapping[tuple[int, int], Mapping[int, list[GtOverlap]]] | None,
             min_iou: float = CNOS_TGT_MIN_IOU, min_visib: float = CNOS_TGT_MIN_VISIB,
             overlap: str = "box", open_masks: bool = True) -> list[InstancePrior]:
    """CNOS-tgt, the paper's filter (module docstring: steps 1-4, FoundPose's order).

    Args:
        gt: ``(scene_id, im_id) -> {obj_id: [GtOverlap]}`` for the target images that have GT;
            images absent from it (or ``gt=None``: a split without public GT) get CNOS-count.
        min_iou: a detection whose best IoU is below this is dropped.
        min_visib: GT instances visible at most this much do not count (step 1).
        overlap: ``box`` (detection box vs GT amodal box, the paper) or ``mask`` (opened
            detection mask vs GT visible mask, FoundPose's code).

    Priors come target by target, best score first; their ``source`` is ``cnos-tgt``.
    """
    if overlap not in ("box", "mask"):
        raise ConfigError(f"cnos-tgt overlap must be 'box' or 'mask', got {overlap!r}")
    per_key = _per_target(detections)
    gt = gt or {}
    out = []
    for t in targets:
        dets = _best_scored(per_key.get((t.scene_id, t.im_id, t.obj_id), []), t.inst_count)
        if (t.scene_id, t.im_id) not in gt:  # no public GT: count-only
            out.extend(_prior(d, SOURCE_CNOS_TGT, open_masks) for d in dets)
            continue
        refs = [g for g in gt[(t.scene_id, t.im_id)].get(t.obj_id, [])
                if g.visib_fract is None or g.visib_fract > min_visib]
        if not refs:
            continue  # step 1: FoundPose skips the target
        for d in dets:
            p = _prior(d, SOURCE_CNOS_TGT, open_masks)
            if overlap == "box":
                best = max(box_iou_xywh(d.bbox_xywh, g.bbox_obj) for g in refs)
            else:
                if any(g.mask_visib is None for g in refs):
                    raise ConfigError("cnos-tgt overlap='mask' needs the GT visible masks (mask_visib)")
                best = max(mask_iou(p.mask, g.mask_visib) for g in refs)
            if best >= min_iou:
                out.append(p)
    return out


def gt_overlaps(dataset: BopDataset, targets: Iterable[Target], with_masks: bool = False
                ) -> dict[tuple[int, int], dict[int, list[GtOverlap]]] | None:
    """The :class:`GtOverlap` records CNOS-tgt needs for ``targets``' images, keyed by image (images
    of scenes without ``scene_gt.json`` are left out; None: no GT at all, e.g. HB / ITODD test). Needs ``scene_gt_info.json``: ``bbox_obj``, or, in files
    that lack it, ``bbox_visib`` (the visible part's box, contained in the amodal one)."""
    out: dict[tuple[int, int], dict[int, list[GtOverlap]]] = {}
    for scene_id, im_id in sorted({(t.scene_id, t.im_id) for t in targets}):
        if not (dataset.split_path / f"{scene_id:06d}" / "scene_gt.json").is_file():
            continue  # a scene without public GT: its images get CNOS-count
        per_obj = out.setdefault((scene_id, im_id), {})
        for g in dataset.gt(scene_id, im_id):
            box = g.bbox_obj if g.bbox_obj is not None else g.bbox_visib
            if box is None:
                raise DataError(dataset.split_path / f"{scene_id:06d}" / "scene_gt_info.json",
                                f"image {im_id}: no 'bbox_obj' (GT amodal box) for instance {g.gt_index}; "
                                f"cnos-tgt needs it (file missing or incomplete)")
            mask = dataset.mask_visib(scene_id, im_id, g.gt_index) if with_masks else None
            per_obj.setdefault(g.obj_id, []).append(
                GtOverlap(np.asarray(box, np.float64), g.visib_fract, mask))
    return out or None


def cnos_conf(detections: Iterable[Detection], min_score: float = CNOS_CONF_MIN_SCORE,
              obj_ids: Collection[int] | None = None, open_masks: bool = True) -> list[InstancePrior]:
    """CNOS-conf: every detection with ``score > min_score`` (no target list).

    Args:
        obj_ids: if given, drop detections of other object ids (the dataset's objects; no GT).
        open_masks: :func:`open_mask` on each kept mask (as for the other CNOS protocols).

    Priors come image by image, best score first.
    """
    keep = [d for d in detections if d.score > min_score and (obj_ids is None or d.obj_id in obj_ids)]
    return [_prior(d, SOURCE_CNOS_CONF, open_masks) for d in _by_image_and_score(keep)]


def gt_masks(dataset: BopDataset, targets: Iterable[Target] | None = None,
             renderer=None) -> list[InstancePrior]:
    """GT-mask priors of the targets' GT instances (the ``inst_count`` most visible per target,
    the instances BOP scores).

    Masks come from ``mask_visib`` when the dataset has the file, else they are rendered from the
    GT pose and the measured depth (module docstring; ``delta`` = the dataset's VSD delta, the
    tolerance bop_toolkit uses for its masks). Rendering an image without depth raises
    :class:`DataError` naming the image.

    Args:
        targets: default the dataset's ``test_targets_bop19.json``.
        renderer: a :class:`geo6dpose.render.Renderer` to reuse (one is created when needed).
    """
    targets = dataset.targets() if targets is None else list(targets)
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    own_renderer = None
    out = []
    try:
        for (scene_id, im_id), wanted in by_image.items():
            gts = dataset.gt(scene_id, im_id)
            valid = bop19_valid_gt([g.visib_fract for g in gts], [g.obj_id for g in gts], wanted)
            dist_test = None
            for g, ok in zip(gts, valid):
                if not ok:
                    continue
                mask = dataset.mask_visib(scene_id, im_id, g.gt_index)
                source = SOURCE_GT_MASK
                if mask is None:
                    cam = dataset.camera(scene_id, im_id)
                    if dist_test is None:
                        depth = dataset.depth(scene_id, im_id)
                        if depth is None:
                            raise DataError(dataset.split_path / f"{scene_id:06d}",
                                            f"image {im_id}: no mask_visib file and no depth image "
                                            f"to render the visible mask of GT instance {g.gt_index} from")
                        dist_test = M.depth_to_distance(depth, cam.K)
                    if renderer is None:
                        from geo6dpose.render import Renderer

                        renderer = own_renderer = Renderer(cam.width, cam.height)
                    dist_gt = M.render_distance(renderer, dataset.model(g.obj_id), g.T_cam_from_obj,
                                                cam.K, cam.width, cam.height)
                    mask = M.visib_mask_gt(dist_test, dist_gt, float(dataset.spec.vsd_delta))
                    source = SOURCE_GT_RENDERED
                out.append(InstancePrior(scene_id, im_id, g.obj_id, mask, 1.0, source))
    finally:
        if own_renderer is not None:
            own_renderer.close()
    return out


@dataclass(frozen=True)
class SizeCheck:
    """Outcome of :func:`mask_size_check`.

    Attributes:
        plausible: the mask passes the gate.
        extent_px: max(bbox width, bbox height) of the mask, px.
        expected_px: ``f * diameter / median_depth``, px (None without valid depth in the mask).
        median_depth: median measured depth inside the mask, mm (None without valid depth).
    """

    plausible: bool
    extent_px: float
    expected_px: float | None
    median_depth: float | None


def mask_size_check(mask: np.ndarray, depth: np.ndarray | None, camera: CameraIntrinsics,
                    diameter: float, max_ratio: float = SIZE_GATE_MAX_RATIO,
                    min_ratio: float = 0.0) -> SizeCheck:
    """Is a mask's size plausible for an object of ``diameter`` mm at the depth measured in it?

    Rule: with ``z`` the median of the valid (> 0) measured depths inside the mask and
    ``D = f_mean * diameter / z`` the projected diameter of the object at that depth, the mask
    is implausible iff ``extent > max_ratio * D`` or ``extent < min_ratio * D``, where
    ``extent = max(bbox width, bbox height)`` (a lower bound of the mask's own diameter, so a
    visible part of the object never exceeds ``D`` up to perspective: the default 1.5 leaves
    room for the near half of the object, which projects larger than its centre, and for mask
    noise). ``min_ratio`` is 0 by default because occluded objects legitimately give small
    masks. An empty mask is implausible; a mask without valid depth passes (nothing to judge by).
    """
    if max_ratio <= 0 or min_ratio < 0 or min_ratio > max_ratio:
        raise ConfigError(f"size gate: need 0 <= min_ratio <= max_ratio and max_ratio > 0, "
                          f"got min_ratio={min_ratio}, max_ratio={max_ratio}")
    mask = np.asarray(mask, dtype=bool)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if rows.size == 0:
        return SizeCheck(False, 0.0, None, None)
    extent = float(max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1))
    z = None if depth is None else depth[mask]
    z = None if z is None else z[z > 0]
    if z is None or z.size == 0:
        return SizeCheck(True, extent, None, None)
    z_med = float(np.median(z))
    expected = camera.f_mean * diameter / z_med
    ok = min_ratio * expected <= extent <= max_ratio * expected
    return SizeCheck(bool(ok), extent, float(expected), z_med)


def filter_by_size(priors: Iterable[InstancePrior],
                   depth_of: Callable[[int, int], np.ndarray | None],
                   camera_of: Callable[[int, int], CameraIntrinsics],
                   diameters: dict[int, float], max_ratio: float = SIZE_GATE_MAX_RATIO,
                   min_ratio: float = 0.0) -> list[InstancePrior]:
    """Priors whose mask passes :func:`mask_size_check`.

    Args:
        depth_of, camera_of: ``(scene_id, im_id) ->`` measured depth (mm, or None) and camera,
            e.g. ``dataset.depth`` and ``dataset.camera`` (no GT is involved).
        diameters: obj_id -> diameter (mm), e.g. from ``models_info``.
    """
    out = []
    cache: dict[tuple[int, int], tuple] = {}
    for p in priors:
        key = (p.scene_id, p.im_id)
        if key not in cache:
            cache = {key: (depth_of(*key), camera_of(*key))}  # priors come image by image
        if p.obj_id not in diameters:
            raise ConfigError(f"size gate: no diameter for object id {p.obj_id} "
                              f"(known: {sorted(diameters)})")
        depth, cam = cache[key]
        if mask_size_check(p.mask, depth, cam, diameters[p.obj_id], max_ratio, min_ratio).plausible:
            out.append(p)
    return out


PROTOCOLS = ("cnos-tgt", "cnos-count", "cnos-conf", "gt")
PROTOCOL_TITLES = {
    "cnos-tgt": "CNOS-tgt (paper's filter: targets + GT amodal-box IoU >= 0.05)",
    "cnos-count": "CNOS-count (targets' object ids and instance counts only)",
    "cnos-conf": "CNOS-conf (CNOS score > 0.5, no targets)",
    "gt": "GT masks (BOP targets' visible masks)",
}


def build_priors(dataset: BopDataset, protocol: str, *, detections_path=None,
                 targets: Iterable[Target] | None = None, size_gate: bool = False
                 ) -> dict[tuple[int, int], list[InstancePrior]]:
    """The priors of one protocol, grouped by image: ``{(scene_id, im_id): [InstancePrior]}``.

    ``gt`` reads the dataset's GT masks; the CNOS protocols read ``detections_path`` (a CNOS
    JSON), ``cnos-count`` and ``cnos-tgt`` the public target list, and ``cnos-tgt`` also the GT
    amodal boxes and visible fractions (:func:`gt_overlaps`; none on splits without GT).
    ``targets`` also restricts which images are processed (default: the dataset's
    ``test_targets_bop19.json``).
    """
    from geo6dpose.bop.detections import load_cnos_detections

    if protocol not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; choose from {list(PROTOCOLS)}")
    targets = list(dataset.targets() if targets is None else targets)
    images = sorted({(t.scene_id, t.im_id) for t in targets})
    if protocol == "gt":
        priors = gt_masks(dataset, targets)
    else:
        if detections_path is None:
            raise ConfigError(f"protocol {protocol} needs a CNOS detections JSON")
        dets = load_cnos_detections(detections_path, images=images, obj_ids=dataset.obj_ids)
        if protocol == "cnos-tgt":
            priors = cnos_tgt(dets, targets, gt_overlaps(dataset, targets))
        elif protocol == "cnos-count":
            priors = cnos_count(dets, targets)
        else:
            priors = cnos_conf(dets, obj_ids=set(dataset.obj_ids))
    if size_gate:
        diameters = {o: i.diameter for o, i in dataset.models_info.items()}
        priors = filter_by_size(priors, dataset.depth, dataset.camera, diameters)
    out: dict[tuple[int, int], list[InstancePrior]] = {k: [] for k in images}
    for p in priors:
        out.setdefault((p.scene_id, p.im_id), []).append(p)
    return out
