"""Validation and normalisation of the estimator's inputs (what :meth:`Geo6DPoseEstimator.estimate_image` takes).

The estimator's inner stages assume one canonical form; everything a caller may reasonably
pass is brought to it here, and everything else is rejected with a one-line
:class:`InputError` that names the input at fault (``"depth: ..."``, ``"instances[2].mask: ..."``).

Canonical form:

* ``rgb (HxWx3) uint8``. Accepted: ``HxW`` and ``HxWx1`` grayscale (repeated to 3 channels),
  ``HxWx4`` RGBA (alpha dropped), ``uint16`` (full range scaled to 8 bits, ``v / 257`` rounded,
  as :meth:`geo6dpose.bop.dataset.BopDataset.rgb` reads 16-bit files), other integer types
  whose values fit 0..255, and floats in [0, 1]. A float image with values above 1 is rejected,
  not guessed at: 0..255 floats and 0..1 floats cannot be told apart reliably.
* ``depth (HxW) float32`` mm, 0 = no measurement (BOP's convention), or None. NaN, +-inf,
  negative values and values above :data:`MAX_DEPTH_MM` become 0: sensors and converters use
  all of these to mean "no measurement", and the pipeline already treats 0 as missing. ``HxWx1``
  is squeezed; any other shape that is not the image's is an error.
* ``K (3x3) float64``: finite, ``fx, fy > 0`` (non-square pixels and any principal point,
  even outside the image, are fine), last row ``0 0 1``. A flat 9-vector (BOP ``cam_K``) is
  reshaped.
* masks ``(HxW) bool``: bool or numeric (non-zero = inside); ``HxWx1`` squeezed; float masks
  must be finite. Object ids must be onboarded; detector scores must be finite.

The caller's arrays are never modified (every normalised array is a new one).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from collections.abc import Collection, Sequence

import numpy as np

from geo6dpose.errors import ConfigError, DataError

# 100 m: beyond every RGB-D sensor (structured light and ToF reach ~10 m) and the far plane of
# the VSD renders (geo6dpose.bop.scoring.VSD_ZFAR); larger values are encoding errors, and
# keeping them out bounds every squared distance downstream far from float overflow.
MAX_DEPTH_MM = 1e5


class InputError(DataError):
    """An in-memory input of the estimator is unusable.

    Attributes:
        input: which one (``rgb``, ``depth``, ``K``, ``instances[i].mask``, ...).
    """

    def __init__(self, input_name: str, message: str):
        self.input = input_name
        super().__init__(None, f"{input_name}: {message}")


@dataclass(frozen=True)
class DepthReport:
    """What :func:`normalize_depth` changed: pixels set to 0 (invalid), by cause."""

    non_finite: int = 0
    negative: int = 0
    beyond_max: int = 0

    @property
    def invalidated(self) -> int:
        return self.non_finite + self.negative + self.beyond_max


@dataclass(frozen=True)
class EstimatorInputs:
    """Inputs of one image in canonical form.

    Attributes:
        rgb: (HxWx3) uint8.  depth: (HxW) float32 mm (0 = missing) or None.  K: (3x3) float64.
        instances: the instances with (HxW) bool masks, int obj_id and float det_score.
        depth_report: pixels :func:`normalize_depth` invalidated.
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    instances: list
    depth_report: DepthReport


def _array(x, name: str) -> np.ndarray:
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:  # ragged nested lists and the like
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(name, f"not an array ({first})") from None
    if a.dtype == object or a.dtype.kind in "USVMmc":
        raise InputError(name, f"unsupported dtype {a.dtype} (expected bool, integer or float)")
    return a


def normalize_rgb(rgb) -> np.ndarray:
    """``rgb`` as ``(HxWx3) uint8`` (see the module docstring for what is accepted)."""
    a = _array(rgb, "rgb")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    elif not (a.ndim == 3 and a.shape[2] == 3):
        raise InputError("rgb", f"shape {a.shape}; expected HxW, HxWx1, HxWx3 or HxWx4")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError("rgb", f"empty image of shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype == np.uint16:
        return (a.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    if a.dtype == bool:
        raise InputError("rgb", "bool image; expected uint8, uint16 or float in [0, 1]")
    if a.dtype.kind in "iu":
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > 255:
            raise InputError("rgb", f"{a.dtype} values in [{lo}, {hi}] do not fit 0..255 "
                                    f"(pass uint8, uint16 or float in [0, 1])")
        return a.astype(np.uint8)
    # floats
    finite = np.isfinite(a)
    if not finite.all():
        raise InputError("rgb", f"{int((~finite).sum())} non-finite value(s) (NaN/inf)")
    lo, hi = float(a.min()), float(a.max())
    if lo < 0.0 or hi > 1.0:
        raise InputError("rgb", f"{a.dtype} values in [{lo:g}, {hi:g}]; float images must be in [0, 1] "
                                f"(pass uint8 for 0..255)")
    return (a.astype(np.float64) * 255.0 + 0.5).astype(np.uint8)


def normalize_depth(depth, shape: tuple[int, int]) -> tuple[np.ndarray | None, DepthReport]:
    """``depth`` as ``(HxW) float32`` mm with invalid values set to 0, and what was set.

    Args:
        depth: (HxW) or (HxWx1), any real dtype, or None.
        shape: (H, W) of the colour image.
    """
    if depth is None:
        return None, DepthReport()
    a = _array(depth, "depth")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.shape != tuple(shape):
        raise InputError("depth", f"shape {a.shape} differs from the image's {tuple(shape)}")
    if a.dtype == bool:
        raise InputError("depth", "bool array; expected depth in mm (integer or float)")
    d = a.astype(np.float64)  # float64 first: int64 / float64 values above float32's range stay comparable
    non_finite = ~np.isfinite(d)
    negative = ~non_finite & (d < 0)
    beyond = ~non_finite & (d > MAX_DEPTH_MM)
    bad = non_finite | negative | beyond
    d[bad] = 0.0
    return d.astype(np.float32), DepthReport(int(non_finite.sum()), int(negative.sum()), int(beyond.sum()))


def validate_K(K) -> np.ndarray:
    """``K`` as ``(3x3) float64``; finite, ``fx, fy > 0``, last row ``0 0 1``."""
    a = _array(K, "K")
    if a.shape == (9,):
        a = a.reshape(3, 3)
    if a.shape != (3, 3):
        raise InputError("K", f"shape {a.shape}; expected 3x3 (or the 9 values of BOP's cam_K)")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise InputError("K", f"non-finite entries {a.ravel().tolist()}")
    if not (a[0, 0] > 0 and a[1, 1] > 0):
        raise InputError("K", f"fx = {a[0, 0]:g}, fy = {a[1, 1]:g}; both must be > 0")
    if not np.array_equal(a[2], [0.0, 0.0, 1.0]):
        raise InputError("K", f"last row {a[2].tolist()}; expected [0, 0, 1]")
    return a


def normalize_mask(mask, shape: tuple[int, int], name: str = "mask") -> np.ndarray:
    """``mask`` as ``(HxW) bool`` (non-zero = inside)."""
    a = _array(mask, name)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.shape != tuple(shape):
        raise InputError(name, f"shape {a.shape} differs from the image's {tuple(shape)}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise InputError(name, "non-finite values (NaN/inf) in a float mask")
    return a.astype(bool)  # always a copy


def validate_instances(instances: Sequence, shape: tuple[int, int], known_obj_ids: Collection[int]) -> list:
    """Instances with canonical masks, int obj_ids and float det_scores (same record type, new objects)."""
    known = {int(o) for o in known_obj_ids}
    out = []
    for i, inst in enumerate(instances):
        name = f"instances[{i}]"
        if not all(hasattr(inst, a) for a in ("obj_id", "mask", "det_score")):
            raise InputError(name, f"{type(inst).__name__} is not an InstanceInput (obj_id, mask, det_score)")
        try:
            oid = int(inst.obj_id)
        except (TypeError, ValueError, AttributeError):
            raise InputError(f"{name}.obj_id", f"{getattr(inst, 'obj_id', None)!r} is not an integer id") from None
        if oid != inst.obj_id:
            raise InputError(f"{name}.obj_id", f"{inst.obj_id!r} is not an integer id")
        if oid not in known:
            raise ConfigError(f"{name}.obj_id: object {oid} is not onboarded (known: {sorted(known)})")
        try:
            score = float(inst.det_score)
        except (TypeError, ValueError):
            raise InputError(f"{name}.det_score", f"{inst.det_score!r} is not a number") from None
        if not np.isfinite(score):
            raise InputError(f"{name}.det_score", f"{score} is not finite")
        mask = normalize_mask(inst.mask, shape, f"{name}.mask")
        try:
            out.append(replace(inst, obj_id=oid, mask=mask, det_score=score))
        except TypeError:
            raise InputError(name, f"{type(inst).__name__} is not an InstanceInput") from None
    return out


def prepare_inputs(rgb, depth, K, instances: Sequence, known_obj_ids: Collection[int]) -> EstimatorInputs:
    """All inputs of one image in canonical form, or the first :class:`InputError` / ConfigError."""
    rgb_n = normalize_rgb(rgb)
    shape = rgb_n.shape[:2]
    depth_n, report = normalize_depth(depth, shape)
    return EstimatorInputs(rgb_n, depth_n, validate_K(K), validate_instances(instances, shape, known_obj_ids),
                           report)
