"""Template rendering (paper Sec. 3.3).

Every template shows the object's box centre on the optical axis at the same distance ``z = f d /
d_px`` (f the template focal length, d the diameter, d_px its apparent size in pixels), so it fits
the S x S render for every rotation and all templates share one scale. Two rules fix the pair
(f, z) (``OnboardingConfig.template_distance``):

* ``"paper"`` -- the paper's literal reading: f = the dataset camera's mean focal length, hence
  z = f d / d_px. On LM-O that is ~1.7 d (the ape at 174 mm), far nearer than the test objects
  (350-1500 mm), so templates have a much stronger perspective than the scene crops: near parts
  are magnified ~1.8x relative to far parts, against ~1.1-1.2x in the real crops.
* ``"scene"`` (default) -- FoundPose's rule (``scripts/gen_templates.py``: the view sphere's radius
  is the middle of the test split's depth range): z = the typical object distance of the test
  images (:func:`scene_distance`), and f = d_px z / d, so the object still spans d_px pixels and
  the templates have the scene's perspective. ``geo6dpose consistency`` measures the difference.

The template camera ``K_R`` has that focal length and its principal point at the image centre.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.geometry import make_transform
from geo6dpose.mesh import Mesh
from geo6dpose.onboarding.views import view_rotations


@dataclass(frozen=True)
class TemplateView:
    """One rendered template.

    Attributes:
        rgb: (SxSx3) uint8.  depth: (SxS) float32 mm.  mask: (SxS) bool.
        xyz: (SxSx3) float32 camera-frame points (mm).  T_cam_from_obj: (4x4) float64.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    xyz: np.ndarray
    T_cam_from_obj: np.ndarray


#: Range (mm) of the GT object distances in each BOP test split, as bop_toolkit documents it
#: (``dataset_params.get_split_params``, ``depth_range``); FoundPose renders its templates at the
#: middle of it. ITODD's is not published (its test GT is withheld).
TEST_DEPTH_RANGE_MM: dict[str, tuple[float, float] | None] = {
    "lm": (600.90, 1102.35), "lmo": (346.31, 1499.84), "tless": (649.89, 940.04), "tudl": (851.29, 2016.14),
    "icbin": (454.56, 1076.29), "itodd": None, "hb": (420.0, 1430.0), "ycbv": (610.09, 1250.11),
}
TEMPLATE_DISTANCE_RULES = ("scene", "paper")


def scene_distance(dataset) -> tuple[float | None, str]:
    """The typical object distance (mm) of a dataset's test images, and where it came from.

    BOP core datasets: the middle of bop_toolkit's documented ``depth_range`` (a two-number
    property of the split, the same for every image and object: no instance's GT reaches the
    estimator through it). Other BOP-format folders (the synthetic scenes, your own): the middle
    of the range of GT distances ``t_z`` over the split's ``scene_gt`` -- how bop_toolkit's ranges
    were made. (None, why) when neither exists (ITODD: the paper rule is used then).
    """
    name = getattr(dataset, "name", None)
    if name in TEST_DEPTH_RANGE_MM:
        rng = TEST_DEPTH_RANGE_MM[name]
        if rng is None:
            return None, f"{name}: no documented test depth range"
        return 0.5 * (rng[0] + rng[1]), f"bop_toolkit depth_range of {name} test {rng}"
    z = [g.T_cam_from_obj[2, 3] for s in dataset.scene_ids for i in dataset.image_ids(s)
         for g in (dataset.gt(s, i) if dataset.has_gt else [])]
    if not z:
        return None, f"{name}: no GT distances to take a depth range from"
    lo, hi = float(np.min(z)), float(np.max(z))
    return 0.5 * (lo + hi), f"range of GT t_z over {name} test ({lo:.1f}, {hi:.1f})"


def template_focal(camera: CameraIntrinsics, diameter: float, rule: str, object_px: float,
                   scene_distance_mm: float | None) -> float:
    """Template focal length f (px): the dataset's under the ``paper`` rule (or when no scene
    distance is known), else ``d_px z / d`` with z the scene distance."""
    if rule not in TEMPLATE_DISTANCE_RULES:
        from geo6dpose.errors import ConfigError

        raise ConfigError(f"OnboardingConfig.template_distance must be one of {TEMPLATE_DISTANCE_RULES}, got {rule!r}")
    if rule == "paper" or scene_distance_mm is None:
        return camera.f_mean
    return object_px * float(scene_distance_mm) / diameter


def template_camera(camera: CameraIntrinsics, size: int, focal: float | None = None) -> CameraIntrinsics:
    """``K_R``: focal length ``focal`` (default the dataset's mean), principal point at the centre
    of an SxS image."""
    f = camera.f_mean if focal is None else float(focal)
    c = (size - 1) / 2.0
    return CameraIntrinsics(np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]]), size, size)


def model_centre(mesh: Mesh) -> np.ndarray:
    """Centre of the model's axis-aligned bounding box (mm): the point templates look at."""
    v = mesh.vertices
    return 0.5 * (v.min(0) + v.max(0))


def template_poses(mesh: Mesh, diameter: float, K_R: CameraIntrinsics, alpha_deg: float,
                   delta_deg: float, object_px: float) -> np.ndarray:
    """``T_cam_from_obj (N_V x 4 x 4)`` of all templates: rotation of each view, model centre on
    the optical axis at ``z = f d / d_px``."""
    R = view_rotations(alpha_deg, delta_deg)
    z = K_R.f_mean * diameter / object_px
    t = np.array([0.0, 0.0, z])[None, :] - R @ model_centre(mesh)
    return make_transform(R, t)


def surface_to_centre_mm(xyz: np.ndarray, mask: np.ndarray, T_cam_from_obj: np.ndarray,
                         centre: np.ndarray) -> float:
    """Range of the model centre minus the median range of the visible surface of one view (mm).

    ``xyz (SxSx3)`` camera-frame points, ``mask (SxS)``. Templates are scaled by the distance of
    the model centre, the scene crop by the range of the visible surface it can measure: adding
    the templates' median of this gap to the measured range puts both on the same reference.
    """
    if not mask.any():
        return 0.0
    rng = np.linalg.norm(xyz[mask], axis=1)
    c = T_cam_from_obj[:3, :3] @ centre + T_cam_from_obj[:3, 3]
    return float(np.linalg.norm(c) - np.median(rng))


def render_templates(mesh: Mesh, poses: np.ndarray, K_R: CameraIntrinsics, renderer, *,
                     supersample: int = 2, ambient: float = 0.3,
                     light_intensity: float | None = None) -> Iterator[TemplateView]:
    """Render each pose in ``poses (N x 4 x 4)``: light at the camera plus ambient, supersampled."""
    light = {} if light_intensity is None else {"light_intensity": light_intensity}
    for T in poses:
        r = renderer.render([mesh], T[None], K_R.K, width=K_R.width, height=K_R.height,
                            ambient=ambient, supersample=supersample, **light)
        yield TemplateView(r.rgb, r.depth, r.mask(0), r.xyz, T)
