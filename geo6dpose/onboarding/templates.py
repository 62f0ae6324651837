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
  No ground truth enters: the distance is a published property of the split (BOP core datasets),
  the generator's own camera-distance setting (synthetic sets), or given by the user
  (``OnboardingConfig.scene_distance_mm``); any other folder gets the paper rule, and onboarding
  says so.

The template camera ``K_R`` has that focal length and its principal point at the image centre.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import DataError
from geo6dpose.geometry import make_transform
from geo6dpose.io import read_json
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


#: The bop_toolkit revision :data:`TEST_DEPTH_RANGE_MM` is copied from: thodan/bop_toolkit
#: ``bop_toolkit_lib/dataset_params.py`` at this commit, ``get_split_params``, ``p["depth_range"]``
#: of each ``test`` split (all eight ranges checked against that file). FoundPose pins bop_toolkit
#: e7ba9f2 (``e7ba9f2389d48d721856df8147fb133c0145e99c``, its ``external/bop_toolkit`` submodule);
#: that revision's file was not readable here, but a FoundPose fork's vendored copy of it has the
#: same ranges except TUD-L, (851.29, 2016.14): TUD-L's range was recomputed after FoundPose's pin,
#: so FoundPose's TUD-L templates sit at 1433.7 mm, these at 1282.6 mm. Before issue 28 this table
#: mixed revisions: TUD-L (851.29, 2016.14), HB (420.0, 1430.0), YCB-V (610.09, 1250.11) (the 2019
#: file) and no ITODD range (the paper rule applied).
BOP_TOOLKIT_REVISION = "08c39301f7cc37ec030746f0bbef193da0c435b8"

#: Range (mm) of the camera-object distances in each BOP test split, as bop_toolkit
#: :data:`BOP_TOOLKIT_REVISION` documents it (computed by the BOP organisers, also for ITODD and
#: HB, whose test GT is withheld). FoundPose renders its templates at the middle of it. bop_toolkit
#: gives HB's full set and its BOP'19 subset (``hb`` / ``hbs``) the same range.
TEST_DEPTH_RANGE_MM: dict[str, tuple[float, float]] = {
    "lm": (600.90, 1102.35), "lmo": (346.31, 1499.84), "tless": (649.89, 940.04), "tudl": (569.88, 1995.27),
    "icbin": (454.56, 1076.29), "itodd": (638.38, 775.97), "hb": (438.24, 1416.97), "ycbv": (612.92, 1243.59),
}
TEMPLATE_DISTANCE_RULES = ("scene", "paper")

#: The settings file the synthetic generator (:func:`geo6dpose.datagen.synthetic.generate_dataset`)
#: writes at a dataset's root; its ``camera_distance_range_mm`` is a generator parameter, not GT.
GENERATOR_SETTINGS_FILE = "synthetic_config.json"


def generated_distance_range(root) -> tuple[float, float] | None:
    """(lo, hi) mm: the camera-distance range a generated set states in
    :data:`GENERATOR_SETTINGS_FILE` (read without any ``scene_gt``); None for a folder without it.

    Sets written before the generator stated the range (their settings hold no
    ``camera_distance_range_mm``) get it the way the generator has always drawn it
    (:func:`geo6dpose.datagen.synthetic.camera_distance_range`): ``distance_diameters`` times the median
    model diameter of ``models/models_info.json`` (object metadata, not GT), rounded as the
    generator writes it -- the same number a regenerated set states.

    Raises:
        DataError: the file states neither the range nor ``distance_diameters``, or (old sets) the
            models' diameters are missing.
    """
    path = Path(root) / GENERATOR_SETTINGS_FILE
    if not path.is_file():
        return None
    settings = read_json(path)
    rng = settings.get("camera_distance_range_mm")
    if rng is None and _pair(settings.get("distance_diameters")):
        info = Path(root) / "models" / "models_info.json"
        diam = [v.get("diameter") for v in read_json(info).values()] if info.is_file() else []
        if not diam or not all(isinstance(d, (int, float)) for d in diam):
            raise DataError(info, f"{GENERATOR_SETTINGS_FILE} states no camera_distance_range_mm and the "
                            "models' diameters (from which it follows) are missing: regenerate the set "
                            "(data_scripts/make_synthetic.py; the grid's: delete <results>/synthetic/synth)")
        scale = float(np.median([float(d) for d in diam]))
        rng = [round(float(v) * scale, 3) for v in settings["distance_diameters"]]
    if not _pair(rng):
        raise DataError(path, "states no camera_distance_range_mm [lo, hi] (nor distance_diameters): "
                        "regenerate the set (data_scripts/make_synthetic.py; the grid's: delete "
                        "<results>/synthetic/synth) or delete the file to use the paper rule")
    return float(rng[0]), float(rng[1])


def _pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)


def scene_distance(dataset) -> tuple[float | None, str]:
    """The typical object distance (mm) of a dataset's test images, and where it came from.

    Never from ground truth (the CNOS protocols must run GT-free):

    * a folder the synthetic generator wrote (it holds :data:`GENERATOR_SETTINGS_FILE`): the
      middle of the generator's camera-distance range (:func:`generated_distance_range`),
      whatever the folder's name;
    * BOP core datasets: the middle of bop_toolkit's documented ``depth_range``
      (:data:`TEST_DEPTH_RANGE_MM`, a two-number property of the split);
    * anything else: (None, why) -- the caller falls back to the paper rule, unless the user gives
      the distance (``OnboardingConfig.scene_distance_mm``; ``onboard-mesh --working-distance-mm``).
    """
    name = getattr(dataset, "name", None)
    root = getattr(dataset, "path", None)
    gen = generated_distance_range(root) if root is not None else None
    if gen is not None:
        return 0.5 * (gen[0] + gen[1]), f"synthetic generator's camera distance range of {name} {gen} mm"
    if name in TEST_DEPTH_RANGE_MM:
        rng = TEST_DEPTH_RANGE_MM[name]
        return 0.5 * (rng[0] + rng[1]), f"bop_toolkit {BOP_TOOLKIT_REVISION[:7]} depth_range of {name} test {rng}"
    return None, (f"{name}: no documented test depth range (not a BOP core dataset nor a generated set); "
                  f"set OnboardingConfig.scene_distance_mm (onboard-mesh: --working-distance-mm) to use the scene rule")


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
