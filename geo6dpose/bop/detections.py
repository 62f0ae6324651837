"""CNOS default detections (BOP'23 2D segmentation format, COCO RLE masks).

File: a JSON list (optionally ``.json.gz``) of ``{scene_id, image_id, category_id, bbox (x, y, w,
h), score, time, segmentation}``, where ``segmentation`` is a COCO RLE ``{counts, size: [h, w]}``
over the column-major (Fortran-order) pixel sequence: ``counts`` a list of run lengths starting
with a run of zeros (uncompressed, what CNOS writes) or pycocotools' compressed string.
"""
from __future__ import annotations

import gzip
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterable

import numpy as np

from geo6dpose.errors import DataError
from geo6dpose.io import atomic_write, read_json, require


@dataclass(frozen=True)
class Detection:
    """One detected instance.

    Attributes:
        scene_id, im_id, obj_id: image and object (COCO ``category_id``).
        score: detector confidence.
        bbox_xywh: (4,) float64 box (x, y, width, height), px.
        mask: (HxW) bool instance mask.
        time: detector run time of the whole image, s (-1 = unknown).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox_xywh: np.ndarray
    mask: np.ndarray
    time: float = -1.0


def mask_to_rle(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE ``{counts: [...], size: [h, w]}`` of a (HxW) bool mask."""
    mask = np.asarray(mask, dtype=bool)
    flat = mask.ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs  # COCO runs start with zeros
    return {"counts": runs, "size": [int(mask.shape[0]), int(mask.shape[1])]}


def _string_to_counts(s: str) -> list[int]:
    """Run lengths of a pycocotools compressed-RLE string (COCO's ``rleFrString``, in Python).

    Parsed here rather than handed to pycocotools as is: its C decoder writes runs without bounds
    checks, so run lengths must be validated against the mask size first.
    """
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_to_mask(rle: dict, path: str | Path | None = None, where: str = "segmentation") -> np.ndarray:
    """(HxW) bool mask of a COCO RLE (list or compressed-string ``counts``), decoded by pycocotools."""
    from pycocotools import mask as mask_utils

    counts = require(rle, "counts", path, where)
    size = require(rle, "size", path, where)
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s >= 0 for s in size)):
        raise DataError(path, f"{where}: 'size' must be [height, width], got {size!r:.60}")
    h, w = size
    if isinstance(counts, str):
        try:
            counts = _string_to_counts(counts)
        except IndexError:
            raise DataError(path, f"{where}: truncated compressed RLE string") from None
    if not isinstance(counts, list):
        raise DataError(path, f"{where}: 'counts' must be a list or a string")
    if not all(isinstance(c, int) and c >= 0 for c in counts):
        raise DataError(path, f"{where}: 'counts' must be non-negative integers")
    if sum(counts) != h * w:
        raise DataError(path, f"{where}: run lengths sum to {sum(counts)}, expected h*w = {h * w}")
    coded = mask_utils.frPyObjects({"counts": counts, "size": [h, w]}, h, w)
    with warnings.catch_warnings():  # pycocotools' numpy-2 copy-keyword notice; harmless
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.ascontiguousarray(mask_utils.decode(coded), dtype=bool)


def _read_json_any(path: Path):
    if path.suffix != ".gz":
        return read_json(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        with gzip.open(path, "rt") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"malformed gzipped JSON: {e}") from None


def _int_field(entry: dict, key: str, path: Path, where: str) -> int:
    v = require(entry, key, path, where)
    if not isinstance(v, int) or isinstance(v, bool):
        raise DataError(path, f"{where}: '{key}' must be an integer, got {v!r:.40}")
    return v


def _float_field(entry: dict, key: str, path: Path, where: str) -> float:
    v = require(entry, key, path, where)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
        raise DataError(path, f"{where}: '{key}' must be a finite number, got {v!r:.40}")
    return float(v)


def load_cnos_detections(path: str | Path,
                         images: Iterable[tuple[int, int]] | None = None,
                         obj_ids: Collection[int] | None = None) -> list[Detection]:
    """Detections of a CNOS JSON file, in file order.

    Args:
        path: ``.json`` or ``.json.gz`` file.
        images: optional (scene_id, im_id) pairs to keep; masks of other images are not decoded
            (a full dataset's masks take GBs).
        obj_ids: the dataset's objects, if given: a detection of any other ``category_id`` (in
            any image) is a DataError -- the file belongs to another dataset, and dropping its
            detections would silently give an empty result.
    """
    path = Path(path)
    raw = _read_json_any(path)
    if not isinstance(raw, list):
        raise DataError(path, "expected a JSON list of detections")
    keep = None if images is None else {(int(s), int(i)) for s, i in images}
    known = None if obj_ids is None else {int(o) for o in obj_ids}
    out = []
    for k, e in enumerate(raw):
        where = f"detection {k}"
        scene_id = _int_field(e, "scene_id", path, where)
        im_id = _int_field(e, "image_id", path, where)
        obj_id = _int_field(e, "category_id", path, where)
        if known is not None and obj_id not in known:
            raise DataError(path, f"{where}: 'category_id' {obj_id} is not an object of the dataset "
                                  f"(objects: {sorted(known)}); detections of another dataset?")
        if keep is not None and (scene_id, im_id) not in keep:
            continue
        bbox = require(e, "bbox", path, where)
        try:
            box = np.asarray(bbox, dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            raise DataError(path, f"{where}: 'bbox' must be 4 numbers (x, y, w, h), got {bbox!r:.60}") from None
        if not np.all(np.isfinite(box)):
            raise DataError(path, f"{where}: 'bbox' is not finite")
        mask = rle_to_mask(require(e, "segmentation", path, where), path, f"{where} segmentation")
        time = _float_field(e, "time", path, where) if "time" in e else -1.0
        out.append(Detection(scene_id, im_id, obj_id, _float_field(e, "score", path, where), box, mask, time))
    return out


def save_cnos_detections(path: str | Path, detections: Iterable[Detection]) -> None:
    """Write detections in the CNOS format (uncompressed RLE), atomically."""
    entries = [{
        "scene_id": int(d.scene_id),
        "image_id": int(d.im_id),
        "category_id": int(d.obj_id),
        "bbox": [float(x) for x in np.asarray(d.bbox_xywh).reshape(4)],
        "score": float(d.score),
        "time": float(d.time),
        "segmentation": mask_to_rle(d.mask),
    } for d in detections]
    path = Path(path)
    if path.suffix == ".gz":
        with atomic_write(path, "wb") as f:
            f.write(gzip.compress(json.dumps(entries).encode()))
    else:
        with atomic_write(path, "w") as f:
            json.dump(entries, f)
