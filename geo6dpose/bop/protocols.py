"""Detection priors of the paper's Table 2: which instance masks pose estimation starts from.

* **CNOS-tgt** (:func:`cnos_tgt`): per BOP target (image, object), the ``inst_count`` CNOS
  detections of that object with the highest score.
* **CNOS-conf** (:func:`cnos_conf`): every CNOS detection with score > 0.5; no target list.
* **GT masks** (:func:`gt_masks`): the dataset's ``mask_visib`` of the targets' GT instances, or,
  where a dataset has none (LM-O here), the mask bop_toolkit's ``calc_gt_masks.py`` computes:
  the model rendered alone in its GT pose, kept where it is at most ``delta`` mm behind the
  measured surface or the depth is missing (:func:`geo6dpose.bop.metrics.visib_mask_gt`).
* optional size gate (:func:`filter_by_size`), see :func:`mask_size_check` for the rule.

No ground truth can reach inference through the CNOS protocols: :func:`cnos_tgt` and
:func:`cnos_conf` receive only detections (and, for CNOS-tgt, the public target list), never a
dataset; only :func:`gt_masks` reads GT, and its priors are labelled ``source="gt-..."``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Collection, Iterable

import numpy as np

from geo6dpose.bop import metrics as M
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.detections import Detection
from geo6dpose.bop.scoring import bop19_valid_gt
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import ConfigError, DataError

CNOS_CONF_MIN_SCORE = 0.5
SIZE_GATE_MAX_RATIO = 1.5
SOURCE_CNOS_TGT = "cnos-tgt"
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
        source: which protocol produced it (``cnos-tgt``, ``cnos-conf``, ``gt-mask_visib``,
            ``gt-rendered``).
    """

    scene_id: int
    im_id: int
    obj_id: int
    mask: np.ndarray
    score: float
    source: str


def _prior(d: Detection, source: str) -> InstancePrior:
    return InstancePrior(int(d.scene_id), int(d.im_id), int(d.obj_id), d.mask, float(d.score), source)


def _by_image_and_score(dets: list[Detection]) -> list[Detection]:
    """Stable order: image by image, descending score inside an image."""
    return sorted(dets, key=lambda d: (d.scene_id, d.im_id, -d.score))


def cnos_tgt(detections: Iterable[Detection], targets: Iterable[Target]) -> list[InstancePrior]:
    """CNOS-tgt: for each target, its object's ``inst_count`` best-scored detections in the image.

    Detections of objects or images without a target are dropped. Priors come target by target
    (targets' order), best score first; ties keep the detections' order.
    """
    per_key: dict[tuple[int, int, int], list[Detection]] = {}
    for d in detections:
        per_key.setdefault((int(d.scene_id), int(d.im_id), int(d.obj_id)), []).append(d)
    out = []
    for t in targets:
        dets = sorted(per_key.get((t.scene_id, t.im_id, t.obj_id), []), key=lambda d: -d.score)
        out.extend(_prior(d, SOURCE_CNOS_TGT) for d in dets[: t.inst_count])
    return out


def cnos_conf(detections: Iterable[Detection], min_score: float = CNOS_CONF_MIN_SCORE,
              obj_ids: Collection[int] | None = None) -> list[InstancePrior]:
    """CNOS-conf: every detection with ``score > min_score`` (no target list).

    Args:
        obj_ids: if given, drop detections of other object ids (the dataset's objects; no GT).

    Priors come image by image, best score first.
    """
    keep = [d for d in detections if d.score > min_score and (obj_ids is None or d.obj_id in obj_ids)]
    return [_prior(d, SOURCE_CNOS_CONF) for d in _by_image_and_score(keep)]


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


PROTOCOLS = ("cnos-tgt", "cnos-conf", "gt")


def build_priors(dataset: BopDataset, protocol: str, *, detections_path=None,
                 targets: Iterable[Target] | None = None, size_gate: bool = False
                 ) -> dict[tuple[int, int], list[InstancePrior]]:
    """The priors of one protocol, grouped by image: ``{(scene_id, im_id): [InstancePrior]}``.

    ``gt`` reads the dataset's GT; the CNOS protocols read only ``detections_path`` (a CNOS JSON)
    and, for ``cnos-tgt``, the public target list. ``targets`` also restricts which images are
    processed (default: the dataset's ``test_targets_bop19.json``).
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
        priors = (cnos_tgt(dets, targets) if protocol == "cnos-tgt"
                  else cnos_conf(dets, obj_ids=set(dataset.obj_ids)))
    if size_gate:
        diameters = {o: i.diameter for o, i in dataset.models_info.items()}
        priors = filter_by_size(priors, dataset.depth, dataset.camera, diameters)
    out: dict[tuple[int, int], list[InstancePrior]] = {k: [] for k in images}
    for p in priors:
        out.setdefault((p.scene_id, p.im_id), []).append(p)
    return out
