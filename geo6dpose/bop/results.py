"""BOP'19 pose result files (CSV), read and written as bop_toolkit's ``inout`` does.

Format (bop_toolkit ``load_bop_results`` / ``save_bop_results``): header
``scene_id,im_id,obj_id,score,R,t,time``, one estimate per line, ``R`` the 9 numbers of the
rotation row-major separated by spaces, ``t`` 3 numbers (mm), ``time`` the run time of the whole
image in seconds (-1 = unknown), identical (to 1 ms, bop_toolkit's ``check_bop_results``) for all
rows of an image. File name ``{method}_{dataset}-{split}.csv``; the method must not contain ``_``.

Floats are written with Python's shortest round-trip ``repr`` (what bop_toolkit's ``str`` gives),
so a written file reads back bit-exactly.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.io import atomic_write

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
FIELDS = HEADER.split(",")
TIME_TOLERANCE_S = 1e-3  # bop_toolkit check_consistent_timings
# Max |R R^T - I| entry. bop_toolkit itself does not check; LM-O's official GT rotations (from the
# original LineMOD annotations) deviate by up to 9.6e-3, so the bound only rejects non-rotations.
ROTATION_TOLERANCE = 0.05


@dataclass(frozen=True)
class PoseEstimate:
    """One pose estimate (one CSV row).

    Attributes:
        scene_id, im_id, obj_id: which image and object.
        score: confidence (higher = better).
        R: (3x3) float64 rotation of ``T_cam_from_obj``.
        t: (3,) float64 translation of ``T_cam_from_obj``, mm.
        time: run time of the whole image in seconds (-1 = unknown).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    @property
    def T_cam_from_obj(self) -> np.ndarray:
        """(4x4) float64 pose."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


@dataclass
class ResultTable:
    """Column arrays of a result file (N rows).

    Attributes:
        scene_id, im_id, obj_id: (N,) int64.
        score: (N,) float64.
        R: (Nx3x3) float64.
        t: (Nx3) float64, mm.
        time: (N,) float64, s.
    """

    scene_id: np.ndarray
    im_id: np.ndarray
    obj_id: np.ndarray
    score: np.ndarray
    R: np.ndarray
    t: np.ndarray
    time: np.ndarray

    def __len__(self) -> int:
        return len(self.scene_id)

    def rows(self) -> list[PoseEstimate]:
        return [PoseEstimate(int(s), int(i), int(o), float(c), R.copy(), t.copy(), float(tm))
                for s, i, o, c, R, t, tm in zip(self.scene_id, self.im_id, self.obj_id,
                                                self.score, self.R, self.t, self.time)]

    @classmethod
    def from_estimates(cls, estimates: Iterable[PoseEstimate]) -> "ResultTable":
        est = list(estimates)
        return cls(
            np.array([e.scene_id for e in est], dtype=np.int64),
            np.array([e.im_id for e in est], dtype=np.int64),
            np.array([e.obj_id for e in est], dtype=np.int64),
            np.array([e.score for e in est], dtype=np.float64),
            np.array([np.asarray(e.R, dtype=np.float64).reshape(3, 3) for e in est]).reshape(-1, 3, 3),
            np.array([np.asarray(e.t, dtype=np.float64).reshape(3) for e in est]).reshape(-1, 3),
            np.array([e.time for e in est], dtype=np.float64),
        )


def result_filename(method: str, dataset: str, split: str) -> str:
    """``{method}_{dataset}-{split}.csv``, the name bop_toolkit's evaluation parses."""
    for label, value, forbidden in (("method", method, "_."), ("dataset", dataset, "_-."),
                                    ("split", split, "_-.")):
        bad = [c for c in forbidden if c in value]
        if not value or bad or "/" in value:
            raise ConfigError(f"{label} '{value}' cannot be part of a BOP result file name "
                              f"(must be non-empty without {' '.join(repr(c) for c in forbidden + '/')})")
    return f"{method}_{dataset}-{split}.csv"


def parse_result_filename(name: str | Path) -> tuple[str, str, str]:
    """(method, dataset, split) of a result file name, by bop_toolkit's rule.

    bop_toolkit (``eval_bop19_pose.py``): ``stem = basename.split('.')[0]``, ``parts =
    stem.split('_')``, method = parts[0], ``dataset, split = parts[1].split('-')[:2]`` (a third
    ``-`` field is the split type, e.g. ``tless-test-primesense``; it is not returned).
    """
    base = Path(name).name
    parts = base.split(".")[0].split("_")
    info = parts[1].split("-") if len(parts) >= 2 else []
    if len(info) < 2 or not parts[0] or not info[0] or not info[1]:
        raise DataError(name, "result file name must look like METHOD_DATASET-SPLIT[_ANYTHING].csv "
                              "(bop_toolkit splits the stem at '_' and the second part at '-')")
    return parts[0], info[0], info[1]


def _check_times(scene_id: np.ndarray, im_id: np.ndarray, time: np.ndarray) -> int | None:
    """Index of the first row whose time differs from the first row of its image, else None."""
    if len(time) == 0:
        return None
    key = scene_id.astype(np.int64) * (1 << 32) + im_id.astype(np.int64)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    bad = np.flatnonzero(np.abs(time - time[first][inverse]) > TIME_TOLERANCE_S)
    return int(bad[0]) if bad.size else None


def _rotation_errors(R: np.ndarray) -> np.ndarray:
    """(N,) max |R R^T - I| entry, +inf where det(R) <= 0 (reflections are no poses)."""
    if len(R) == 0:
        return np.zeros(0)
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-1, -2))
    return np.where(np.linalg.det(R) > 0, err, np.inf)


def _validate(table: ResultTable, path, row_label) -> None:
    """DataError naming the row (via ``row_label(i)``) and the field of the first bad value."""
    for field in ("score", "R", "t", "time"):
        a = getattr(table, field)
        a = a.reshape(len(table), int(np.prod(a.shape[1:])))  # not -1: a table may be empty
        bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
        if bad.size:
            raise DataError(path, f"{row_label(bad[0])}: field '{field}' is not finite")
    bad = np.flatnonzero(_rotation_errors(table.R) > ROTATION_TOLERANCE)
    if bad.size:
        raise DataError(path, f"{row_label(bad[0])}: field 'R' is not a rotation "
                              f"(|R R^T - I| > {ROTATION_TOLERANCE} or det <= 0)")
    i = _check_times(table.scene_id, table.im_id, table.time)
    if i is not None:
        raise DataError(path, f"{row_label(i)}: field 'time' differs from the other rows of scene "
                              f"{table.scene_id[i]} image {table.im_id[i]} (must be identical "
                              f"to {TIME_TOLERANCE_S} s)")


def write_results_csv(path: str | Path, estimates: Iterable[PoseEstimate] | ResultTable) -> None:
    """Write a BOP'19 result CSV atomically (DataError on non-finite values, non-rotations or
    per-image times that differ)."""
    table = estimates if isinstance(estimates, ResultTable) else ResultTable.from_estimates(estimates)
    _validate(table, path, lambda i: f"estimate {i}")
    lines = [HEADER]
    for s, i, o, c, R, t, tm in zip(table.scene_id.tolist(), table.im_id.tolist(),
                                    table.obj_id.tolist(), table.score.tolist(),
                                    table.R.reshape(-1, 9).tolist(), table.t.tolist(),
                                    table.time.tolist()):
        lines.append(f"{s},{i},{o},{c!r},{' '.join(map(repr, R))},{' '.join(map(repr, t))},{tm!r}")
    with atomic_write(path, "w", newline="\n") as f:
        f.write("\n".join(lines) + "\n")


def _parse_columns(cols: list[list[str]]) -> ResultTable:
    """Fast path: numpy parses every column at once (raises ValueError on any bad value)."""
    scene, im, obj, score, R, t, time = zip(*cols)
    Rs = [r.split() for r in R]
    ts = [x.split() for x in t]
    if any(len(r) != 9 for r in Rs) or any(len(x) != 3 for x in ts):
        raise ValueError("wrong number count")
    return ResultTable(
        np.array(scene, dtype=np.int64), np.array(im, dtype=np.int64), np.array(obj, dtype=np.int64),
        np.array(score, dtype=np.float64),
        np.array(list(itertools.chain.from_iterable(Rs)), dtype=np.float64).reshape(-1, 3, 3),
        np.array(list(itertools.chain.from_iterable(ts)), dtype=np.float64).reshape(-1, 3),
        np.array(time, dtype=np.float64))


def _parse_rows(cols: list[list[str]], path, line_no) -> ResultTable:
    """Slow path with bop_toolkit's per-row conversions (int(), float()); names the bad field."""
    conv = (int, int, int, float, float, float, float)
    counts = (1, 1, 1, 1, 9, 3, 1)
    out: list[list] = [[] for _ in FIELDS]
    for r, c in enumerate(cols):
        for k, (field, fn, n) in enumerate(zip(FIELDS, conv, counts)):
            items = c[k].split() if n > 1 else [c[k]]
            if len(items) != n:
                raise DataError(path, f"line {line_no(r)}: field '{field}' has {len(items)} "
                                      f"numbers, expected {n}")
            try:
                vals = [fn(x) for x in items]
            except ValueError:
                raise DataError(path, f"line {line_no(r)}: field '{field}' is not "
                                      f"{'an integer' if fn is int else 'a number'}: {c[k]!r:.60}") from None
            out[k].append(vals if n > 1 else vals[0])
    return ResultTable(
        np.array(out[0], dtype=np.int64), np.array(out[1], dtype=np.int64),
        np.array(out[2], dtype=np.int64), np.array(out[3], dtype=np.float64),
        np.array(out[4], dtype=np.float64).reshape(-1, 3, 3),
        np.array(out[5], dtype=np.float64).reshape(-1, 3), np.array(out[6], dtype=np.float64))


def read_results_csv(path: str | Path) -> ResultTable:
    """Read a BOP'19 result CSV (vectorised); DataError names the 1-based line and the field."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise DataError(path, f"not a text file: {e}") from None
    # bop_toolkit skips line 1 only when it contains the header; otherwise line 1 is data.
    skip = 1 if lines and HEADER in lines[0] else 0
    if not skip and lines and lines[0].startswith("scene_id"):
        raise DataError(path, f"line 1: header must be '{HEADER}'")
    body = lines[skip:]

    def line_no(row: int) -> int:
        return int(row) + skip + 1

    cols = [ln.split(",") for ln in body]
    bad = next((r for r, c in enumerate(cols) if len(c) != 7), None)
    if bad is not None:
        raise DataError(path, f"line {line_no(bad)}: {len(cols[bad])} comma-separated fields, "
                              f"expected 7 ({HEADER})")
    if not cols:
        return ResultTable.from_estimates([])
    try:
        table = _parse_columns(cols)
    except ValueError:
        table = _parse_rows(cols, path, line_no)
    _validate(table, path, lambda r: f"line {line_no(r)}")
    return table
