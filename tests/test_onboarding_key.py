"""The onboarding cache keys are pinned: a refactor must not re-key existing template caches.

Two kinds of template database are cached under their key: a BOP dataset's objects
(``onboard_dataset``: config, template focal, dataset name) and an own object
(``geo6dpose onboard-mesh``: config, template focal, mesh file digest, units). Both are
:func:`geo6dpose.onboarding.onboard.database_key`; the hex values below were computed by the code
before the two key functions (``onboard.onboarding_key``, ``api.onboarding_key``) became one, so
existing caches keep their keys. If a deliberate change (e.g. a new ``OnboardingConfig`` field)
moves them, every cache is re-keyed: update them then.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

import pytest

from geo6dpose.api import Geo6DPose, onboarding_config
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import BackboneConfig, OnboardingConfig
from geo6dpose.errors import ConfigError
from geo6dpose.onboarding.onboard import TemplateSource, database_key, onboarding_key

# LM-O's camera
CAM = CameraIntrinsics(np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]]), 640, 480)


def test_dataset_keys_are_unchanged():
    cfg = OnboardingConfig()
    assert onboarding_key(cfg, CAM, "lmo") == "6db44a04a0e1"
    assert onboarding_key(replace(cfg, feature_dtype="bfloat16"), CAM, "lmo") == "b13aa6ab856b"
    assert onboarding_key(cfg, CAM, "lmo", feature_dtype="bfloat16") == "b13aa6ab856b"
    assert onboarding_key(replace(cfg, scene_distance_mm=923.08), CAM, "ycbv") == "c21d2cba96ca"


def own_object_key(cfg: OnboardingConfig, focal_px: float, digest: str, units: str) -> str:
    return database_key(cfg, float(focal_px), TemplateSource(mesh_digest=digest, units=units))


def test_own_object_keys_are_unchanged():
    quick = onboarding_config(BackboneConfig(name="classical", layer=1), 40.0, 90.0)
    near = onboarding_config(BackboneConfig(), 25.0, 60.0, 500.0)
    assert own_object_key(quick, 600.0, "0123456789abcdef", "mm") == "06b6e5284ea3"
    assert own_object_key(replace(near, feature_dtype="bfloat16"), 615.5, "fedcba9876543210", "m") == "fdd99ea5a2ae"
    assert own_object_key(near, 600, "0123456789abcdef", "mm") == "671a10d82fff"


def test_dataset_key_is_database_key_of_the_dataset():
    cfg = OnboardingConfig()
    assert onboarding_key(cfg, CAM, "lmo") == database_key(cfg, CAM.f_mean, TemplateSource(dataset="lmo"))


def test_a_source_is_a_dataset_or_a_mesh():
    for bad in (TemplateSource, lambda: TemplateSource("lmo", "0123", "mm"), lambda: TemplateSource(mesh_digest="0123"),
                lambda: TemplateSource(dataset="lmo", units="mm")):
        with pytest.raises(ConfigError, match="a dataset name, or a mesh digest and its units"):
            bad()


def test_an_onboarded_object_records_its_key(tmp_path):
    """``object.json``'s key (what ``onboard-mesh`` compares to reuse a folder) is the pinned layout."""
    from geo6dpose.io import file_digest
    from geo6dpose.datagen.objects import procedural_objects, write_ply

    mesh = procedural_objects()[1]
    write_ply(tmp_path / "m.ply", mesh)
    est = Geo6DPose.from_mesh(tmp_path / "m.ply", units="mm", backbone="classical", layer=1, alpha_deg=90.0,
                              delta_deg=180.0, progress=False)
    cfg = onboarding_config(BackboneConfig(name="classical", layer=1), 90.0, 180.0)
    assert est.info["key"] == own_object_key(cfg, 600.0, file_digest(tmp_path / "m.ply"), "mm")
    assert est.info["mesh_digest"] == file_digest(tmp_path / "m.ply")
