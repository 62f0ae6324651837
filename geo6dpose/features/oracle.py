"""The oracle backbone: descriptors that identify model points exactly (a geometric ceiling).

Meshes are coloured by their normalised model coordinates and rendered unlit (ambient 1, no
light), so a pixel's colour *is* the model point it shows. The oracle backbone turns the colour
at each patch centre into random Fourier features, whose cosine similarity peaks where the model
points coincide. With it, crop geometry, matching, RANSAC and WAE are measured without any
appearance: what the pipeline reaches when descriptors are perfect. It reads the GT poses to draw
its scene images (:class:`OracleDataset`), so it is a measuring instrument, never an estimator.
"""
from __future__ import annotations

import numpy as np
import torch

from geo6dpose.config import BackboneConfig, OnboardingConfig
from geo6dpose.mesh import Mesh

FLAT = dict(ambient=1.0, light_intensity=0.0)  # unlit: colour = albedo = model coordinates


def coordinate_coloured(mesh: Mesh) -> Mesh:
    """The mesh with vertex colours = its model coordinates scaled to 0-255 per axis."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    rgb = np.rint((mesh.vertices - lo) / (hi - lo) * 255).astype(np.uint8)
    return Mesh(mesh.vertices, mesh.faces, rgb, name=mesh.name)


class OracleBackbone:
    """Backbone interface: colour at patch centres -> random Fourier features (D=96)."""

    name = "oracle"
    weights_label = "oracle: model coordinates as colours (measurement only)"
    input_size, patch_size, grid = 420, 14, 30
    device = torch.device("cpu")

    def __init__(self, dim: int = 96, bandwidth: float = 12.0, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.W = torch.randn(3, dim // 2, generator=g) * bandwidth
        self.feature_dim = dim

    def extract(self, images: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
        """``images (B x 3 x S x S)`` in [0, 1] -> ``(B x g x g x D)``."""
        c = torch.arange(self.grid) * self.patch_size + self.patch_size // 2 - 1
        block = images[:, :, c[:, None] + torch.arange(2), :][:, :, :, :, c[:, None] + torch.arange(2)]
        rgb = block.mean((3, 5)).permute(0, 2, 3, 1)  # (B x g x g x 3)
        z = rgb @ self.W
        return torch.cat([torch.cos(z), torch.sin(z)], -1)


def oracle_onboarding(alpha: float = 25.0, delta: float = 60.0, **kw) -> OnboardingConfig:
    """Onboarding settings for the oracle: unlit coordinate renders, no PCA, no supersampling."""
    return OnboardingConfig(backbone=BackboneConfig(name="oracle"), alpha_deg=alpha, delta_deg=delta,
                            pca_dim=None, supersample=1, **FLAT, **kw)


class OracleDataset:
    """A :class:`geo6dpose.bop.dataset.BopDataset` seen by the oracle: models coordinate-coloured,
    and ``rgb`` = the GT-posed annotated objects rendered unlit in those colours (depth, masks,
    GT and cameras are the dataset's own)."""

    def __init__(self, dataset):
        self._ds = dataset
        self._meshes: dict[int, Mesh] = {}
        self._renderer = None

    def __getattr__(self, name):
        return getattr(self._ds, name)

    def model(self, obj_id: int) -> Mesh:
        if obj_id not in self._meshes:
            self._meshes[obj_id] = coordinate_coloured(self._ds.model(obj_id))
        return self._meshes[obj_id]

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        from geo6dpose.render import Renderer

        cam, gts = self._ds.camera(scene_id, im_id), self._ds.gt(scene_id, im_id)
        if self._renderer is None:
            self._renderer = Renderer(cam.width, cam.height)
        if not gts:
            return np.zeros((cam.height, cam.width, 3), np.uint8)
        return self._renderer.render([self.model(g.obj_id) for g in gts], np.stack([g.T_cam_from_obj for g in gts]),
                                     cam.K, width=cam.width, height=cam.height, **FLAT).rgb
