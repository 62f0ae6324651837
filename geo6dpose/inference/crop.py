"""Exact virtual crop camera (FoundPose's construction) for any image size and any K.

The virtual camera shares the real camera's centre and is rotated (minimal rotation) so its
optical axis passes through the centre of the instance's mask box; its focal length makes the
object appear at the template scale. The crop is then a homography of the image,
``H_crop_from_image = K_crop R_crop_from_cam K^-1`` -- no approximation, whatever the box's
position in the image. All 3D quantities stay in the real camera frame: crop pixels are mapped
back through ``H^-1`` to read the real depth.

Scale: a template shows the object (diameter d) with its model-box centre at distance z_R and
focal f_R, i.e. d_px = f_R d / z_R pixels across. The instance whose centre is at range rho
appears equally large in the crop when ``f_crop = d_px rho / d``. The depth only measures the
visible surface, which lies nearer than the centre: rho = the median range of the masked depth
plus the object's ``surface_to_centre_mm`` (the median of the same gap over its templates, stored
at onboarding), so crop and template share one reference point. Without valid depth the mask box
is used instead: its longer side maps to ``BOX_FRACTION * d_px`` pixels.

Patch depth: a scene patch's 3D point is its centre pixel back-projected with the median of the
valid, in-mask depths sampled over the patch (a 4x4 grid), so one missing or bleeding depth pixel
at the patch centre neither drops the patch nor moves its point onto the background.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from geo6dpose.geometry import backproject

BOX_FRACTION = 0.75  # typical ratio of a template's box side to d_px (views vary ~0.55-1.0)
# Smallest crop focal, as a fraction of the crop size S: a near-zero range (depth 1e-30 mm) would
# give f ~ 0, a crop spanning ~180 degrees and a singular homography. 0.05 S caps the crop's field of
# view at 2 atan(10) ~ 169 degrees; no real instance comes near it (LM-O crops: f ~ 3-8 S).
MIN_FOCAL_FRACTION = 0.05
PATCH_DEPTH_SAMPLES = 4  # per side: a 4x4 grid of cell centres tiling the whole patch
PATCH_DEPTH_SPAN = 1.0  # fraction of the patch side the grid spans (1.0: the whole patch, samples at
#                          +-1/8 and +-3/8 of the side from the centre; 0.5 would be the central half)


@dataclass(frozen=True)
class CropCamera:
    """A virtual camera looking at one instance.

    Attributes:
        K_crop: (3x3) intrinsics of the SxS crop.
        R_crop_from_cam: (3x3) rotation of the real camera frame into the virtual one.
        H_crop_from_image: (3x3) homography from real image pixels to crop pixels.
        size: S.
        range_mm: rho, the estimated range of the model centre used for the scale (None when
            the box gave the scale).
    """

    K_crop: np.ndarray
    R_crop_from_cam: np.ndarray
    H_crop_from_image: np.ndarray
    size: int
    range_mm: float | None

    def crop_to_image(self, uv_crop: np.ndarray) -> np.ndarray:
        """Crop pixels ``(Nx2)`` -> real image pixels ``(Nx2)``."""
        h = np.concatenate([uv_crop, np.ones((len(uv_crop), 1))], 1) @ np.linalg.inv(self.H_crop_from_image).T
        return h[:, :2] / h[:, 2:3]


def rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation ``(3x3)`` taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """(u_min, v_min, u_max, v_max) pixel extents of a mask, None when empty."""
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    if len(rows) == 0:
        return None
    return float(cols[0]), float(rows[0]), float(cols[-1]), float(rows[-1])


def valid_depth(depth: np.ndarray | None) -> np.ndarray | None:
    """(HxW) bool of finite, positive depth; None when there is no depth at all."""
    if depth is None:
        return None
    return np.isfinite(depth) & (depth > 0)


def crop_camera(K: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, diameter: float,
                object_px: float, size: int, surface_to_centre_mm: float = 0.0) -> CropCamera | None:
    """Virtual camera for the instance in ``mask (HxW bool)``; None for an empty mask.

    ``surface_to_centre_mm``: added to the visible surface's median range to estimate the model
    centre's range (module docstring; 0 reproduces the surface-referenced scale)."""
    box = mask_box(mask)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    centre = np.array([(u0 + u1) / 2, (v0 + v1) / 2, 1.0])
    Kinv = np.linalg.inv(K)
    ray = Kinv @ centre
    R_cam_from_crop = rotation_onto(np.array([0.0, 0.0, 1.0]), ray)
    R_crop_from_cam = R_cam_from_crop.T
    rho = None
    ok = valid_depth(depth)
    if ok is not None:
        sel = mask & ok
        if sel.any():
            vs, us = np.nonzero(sel)
            pts = backproject(K, np.stack([us, vs], 1).astype(np.float64), depth[vs, us].astype(np.float64))
            rho = float(np.median(np.linalg.norm(pts, axis=1))) + float(surface_to_centre_mm)
    if rho is not None:
        f = object_px * rho / diameter
    else:
        f_img = 0.5 * (K[0, 0] + K[1, 1])
        f = f_img * BOX_FRACTION * object_px / max(u1 - u0 + 1, v1 - v0 + 1)
    f = max(f, MIN_FOCAL_FRACTION * size)
    c = (size - 1) / 2.0
    K_crop = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    H = K_crop @ R_crop_from_cam @ Kinv
    return CropCamera(K_crop, R_crop_from_cam, H / H[2, 2], size, rho)


def warp(image: np.ndarray, crop: CropCamera, nearest: bool = False) -> np.ndarray:
    """Resample ``image (HxW[xC])`` into the SxS crop (outside the image: zeros)."""
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = image.astype(np.uint8) if image.dtype == bool else image
    out = cv2.warpPerspective(src, crop.H_crop_from_image, (crop.size, crop.size), flags=flags,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool) if image.dtype == bool else out


def _image_pixels(crop: CropCamera, uv_crop: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest real pixels ``(N x 2) int`` of crop pixels ``uv_crop (Nx2)`` and whether each is inside."""
    H, W = shape
    uv = np.rint(crop.crop_to_image(uv_crop)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return np.stack([np.clip(uv[:, 0], 0, W - 1), np.clip(uv[:, 1], 0, H - 1)], 1), inside


def scene_patch_points(crop: CropCamera, uv_crop: np.ndarray, mask: np.ndarray, depth: np.ndarray | None,
                       K: np.ndarray, patch_size: int | None = None,
                       samples: int = PATCH_DEPTH_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """3D points (real camera frame) of the patches centred at crop pixels ``uv_crop (Nx2)``.

    Each patch centre is mapped to the nearest real pixel (which must be inside the image and the
    mask). Its depth is the median of the valid in-mask depths at the real pixels of a
    ``samples x samples`` grid over the ``patch_size`` patch (module docstring);
    ``patch_size=None`` reads the centre pixel only. Returns ``(valid (N,), xyz (Nx3))``.
    """
    uv, inside = _image_pixels(crop, uv_crop, mask.shape)
    valid = inside & mask[uv[:, 1], uv[:, 0]]
    xyz = np.zeros((len(uv), 3), np.float32)
    ok = valid_depth(depth)
    if ok is None:
        return np.zeros(len(uv), bool), xyz
    if patch_size is None:
        offsets = np.zeros((1, 2))
    else:
        q = (np.arange(samples) + 0.5) / samples - 0.5  # cell centres in (-0.5, 0.5)
        offsets = PATCH_DEPTH_SPAN * patch_size * np.stack(np.meshgrid(q, q, indexing="ij"), -1).reshape(-1, 2)
    n, m = len(uv_crop), len(offsets)
    suv, sin = _image_pixels(crop, (uv_crop[:, None, :] + offsets[None]).reshape(-1, 2), mask.shape)
    su, sv = suv[:, 0], suv[:, 1]
    good = (sin & mask[sv, su] & ok[sv, su]).reshape(n, m)
    z = np.where(good, depth[sv, su].reshape(n, m), np.nan)
    with warnings.catch_warnings():  # all-NaN rows: no valid sample, the patch is dropped
        warnings.simplefilter("ignore", RuntimeWarning)
        zmed = np.nanmedian(z, axis=1) if m > 1 else z[:, 0]
    valid &= np.isfinite(zmed)
    if valid.any():
        xyz[valid] = backproject(K, uv[valid].astype(np.float64), zmed[valid].astype(np.float64))
    return valid, xyz


def scene_cloud(mask: np.ndarray, depth: np.ndarray | None, K: np.ndarray, max_points: int,
                seed: int = 0) -> np.ndarray:
    """The lifted scene cloud S (paper's WAE): masked pixels with valid depth ``(Mx3)``, seeded subsample."""
    ok = valid_depth(depth)
    if ok is None:
        return np.zeros((0, 3), np.float32)
    vs, us = np.nonzero(mask & ok)
    if len(vs) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(vs), max_points, replace=False))
        vs, us = vs[keep], us[keep]
    return backproject(K, np.stack([us, vs], 1).astype(np.float64), depth[vs, us].astype(np.float64)).astype(np.float32)
