"""The template database of one object: (P_i, X_i, T_i) for i = 1..N_V (paper Eq. 3).

On disk, one folder per object holding flat ``.npy`` arrays (memory-mapped on load) and a
``meta.json`` with the full onboarding config, backbone label, PCA, versions and config hash:

    descriptors.npy  (P x D_pca) float16   PCA-projected, unit-norm foreground patch descriptors
    points_cam.npy   (P x 3) float32       their 3D centres in the template camera frame (mm)
    patch_index.npy  (P,) int16            position on the grid (row-major), for drawing
    offsets.npy      (N_V + 1,) int64      template i owns rows offsets[i]:offsets[i+1]
    T_cam_from_obj.npy (N_V x 4 x 4) float64
    K_R.npy          (3 x 3) float64       template camera
    pca_mean.npy, pca_components.npy, pca_explained_variance.npy

Flat storage avoids padding on disk. Inference packs the flat descriptors once per object
(:func:`geo6dpose.inference.matching.pack_flat`, kept in float16) and pads only the geometry
(:meth:`TemplateDatabase.padded_geometry`); :meth:`TemplateDatabase.padded` builds the full
(V x N_max) tensors for notebooks and tests.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from geo6dpose.errors import DataError
from geo6dpose.features.pca import PCAProjection
from geo6dpose.geometry import invert_transform, transform_points
from geo6dpose.io import atomic_folder, read_json, require, write_json

_ARRAYS = ("descriptors", "points_cam", "patch_index", "offsets", "T_cam_from_obj", "K_R")


def _load_array(path: Path, mmap_mode: str | None = None) -> np.ndarray:
    """One ``.npy`` of a database, never unpickled; DataError naming the file otherwise."""
    try:
        return np.load(path, mmap_mode=mmap_mode, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(path, "incomplete template database: file not found (onboard the object again)") from None
    except (OSError, ValueError, EOFError) as e:  # truncated, not .npy, or an object (pickle) array
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "allow_pickle" in msg or "Python objects" in msg:  # np.load's words (mmap or not)
            raise DataError(path, "holds pickled Python objects, refused (allow_pickle=False); "
                                  "onboard the object again") from None
        raise DataError(path, f"corrupt template database file ({msg}); onboard the object again") from None


@dataclass(frozen=True)
class PaddedTemplates:
    """All templates of one object as padded tensors for batched matching.

    Attributes:
        descriptors: (V x N_max x D) unit-norm (None from :meth:`TemplateDatabase.padded_geometry`).
        valid: (V x N_max) bool.
        points_model: (V x N_max x 3) template patch centres in the object frame (mm).
        points_cam: (V x N_max x 3) the same in each template's camera frame.
    """

    descriptors: torch.Tensor | None
    valid: torch.Tensor
    points_model: torch.Tensor
    points_cam: torch.Tensor


@dataclass
class TemplateDatabase:
    obj_id: int
    descriptors: np.ndarray
    points_cam: np.ndarray
    patch_index: np.ndarray
    offsets: np.ndarray
    T_cam_from_obj: np.ndarray
    K_R: np.ndarray
    pca: PCAProjection
    meta: dict = field(default_factory=dict)

    @property
    def num_templates(self) -> int:
        return len(self.T_cam_from_obj)

    def counts(self) -> np.ndarray:
        """N_i, foreground patches per template ``(V,)``."""
        return np.diff(self.offsets)

    def template(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P_i (N_i x D), X_i (N_i x 3), patch_index (N_i,)) of template i."""
        s, e = self.offsets[i], self.offsets[i + 1]
        return self.descriptors[s:e], self.points_cam[s:e], self.patch_index[s:e]

    def _padded_index(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(template, slot) of every flat row in the (V x N_max) padding, and N_max (>= 1)."""
        counts = self.counts()
        row = np.repeat(np.arange(self.num_templates), counts)
        return row, np.arange(len(row)) - np.repeat(self.offsets[:-1], counts), int(max(counts.max(initial=0), 1))

    def padded_geometry(self, device: str | torch.device = "cpu") -> PaddedTemplates:
        """:meth:`padded` without the descriptors (``descriptors`` is None): what inference
        needs next to :func:`geo6dpose.inference.matching.pack_flat`'s single descriptor copy."""
        row, col, n_max = self._padded_index()
        V = self.num_templates
        pts = np.zeros((V, n_max, 3), np.float32)
        pts[row, col] = self.points_cam
        valid = np.zeros((V, n_max), bool)
        valid[row, col] = True
        T_obj_from_cam = invert_transform(self.T_cam_from_obj).astype(np.float32)
        pts_model = transform_points(T_obj_from_cam, pts)
        pts_model[~valid] = 0.0
        t = lambda a, dt=None: torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dt)
        return PaddedTemplates(None, t(valid), t(pts_model, torch.float32), t(pts, torch.float32))

    def padded(self, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> PaddedTemplates:
        row, col, n_max = self._padded_index()
        desc = np.zeros((self.num_templates, n_max, self.descriptors.shape[1]), np.float32)
        desc[row, col] = self.descriptors
        geo = self.padded_geometry(device)
        return PaddedTemplates(torch.from_numpy(desc).to(device=device, dtype=dtype), geo.valid, geo.points_model,
                               geo.points_cam)

    def storage_bytes(self) -> int:
        arrays = [self.descriptors, self.points_cam, self.patch_index, self.offsets, self.T_cam_from_obj,
                  self.K_R, self.pca.mean, self.pca.explained_variance]
        if self.pca.components is not None:
            arrays.append(self.pca.components)
        return int(sum(np.asarray(a).nbytes for a in arrays))

    def save(self, folder: str | Path) -> Path:
        """Write atomically (:func:`geo6dpose.io.atomic_folder`): ``folder`` is always absent, the
        old or the new database, never a half-written one."""
        folder = Path(folder)
        with atomic_folder(folder) as tmp:
            for name in _ARRAYS:  # allow_pickle=False: an object array is a bug, not data
                np.save(tmp / f"{name}.npy", np.ascontiguousarray(getattr(self, name)), allow_pickle=False)
            np.save(tmp / "pca_mean.npy", self.pca.mean, allow_pickle=False)
            np.save(tmp / "pca_explained_variance.npy", self.pca.explained_variance, allow_pickle=False)
            if self.pca.components is not None:
                np.save(tmp / "pca_components.npy", self.pca.components, allow_pickle=False)
            write_json(tmp / "meta.json", {**self.meta, "obj_id": self.obj_id,
                                           "pca_total_variance": self.pca.total_variance,
                                           "storage_bytes": self.storage_bytes()})
        return folder

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = True) -> "TemplateDatabase":
        folder = Path(folder)
        meta_path = folder / "meta.json"
        meta = read_json(meta_path)
        if not isinstance(meta, dict):
            raise DataError(meta_path, "expected a JSON object")
        obj_id = require(meta, "obj_id", meta_path)
        if not isinstance(obj_id, int) or isinstance(obj_id, bool):
            raise DataError(meta_path, f"'obj_id' must be an integer, got {obj_id!r:.40}")
        mode = "r" if mmap else None
        arr = {n: _load_array(folder / f"{n}.npy", mode) for n in _ARRAYS}
        comp_path = folder / "pca_components.npy"
        pca = PCAProjection(_load_array(folder / "pca_mean.npy"),
                            _load_array(comp_path) if comp_path.exists() else None,
                            _load_array(folder / "pca_explained_variance.npy"),
                            float(meta.get("pca_total_variance", 0.0)))
        if len(arr["offsets"]) != len(arr["T_cam_from_obj"]) + 1 or arr["offsets"][-1] != len(arr["descriptors"]):
            raise DataError(folder, "template database arrays disagree (offsets vs descriptors)")
        return cls(obj_id, pca=pca, meta=meta, **arr)
