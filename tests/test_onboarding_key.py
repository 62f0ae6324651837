"""The onboarding cache keys are pinned: a refactor must not re-key existing template caches.

Two kinds of template database are cached under their key: a BOP dataset's objects
(``onboard_dataset``: config, template focal, dataset name) and an own object
(``geo6dpose onboard-mesh``: config, template focal, mesh file digest, units). The hex values
below were computed by the code before the two key functions became one; if a deliberate change
(e.g. a new ``OnboardingConfig`` field) moves them, every cache is re-keyed: update them then.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from geo6dpose.api import onboarding_config, onboarding_key as own_object_key
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import BackboneConfig, OnboardingConfig
from geo6dpose.onboarding.onboard import onboarding_key

# LM-O's camera
CAM = CameraIntrinsics(np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]]), 640, 480)


def test_dataset_keys_are_unchanged():
    cfg = OnboardingConfig()
    assert onboarding_key(cfg, CAM, "lmo") == "6db44a04a0e1"
    assert onboarding_key(replace(cfg, feature_dtype="bfloat16"), CAM, "lmo") == "b13aa6ab856b"
    assert onboarding_key(cfg, CAM, "lmo", feature_dtype="bfloat16") == "b13aa6ab856b"
    assert onboarding_key(replace(cfg, scene_distance_mm=923.08), CAM, "ycbv") == "c21d2cba96ca"


def test_own_object_keys_are_unchanged():
    quick = onboarding_config(BackboneConfig(name="classical", layer=1), 40.0, 90.0)
    near = onboarding_config(BackboneConfig(), 25.0, 60.0, 500.0)
    assert own_object_key(quick, 600.0, "0123456789abcdef", "mm") == "06b6e5284ea3"
    assert own_object_key(replace(near, feature_dtype="bfloat16"), 615.5, "fedcba9876543210", "m") == "fdd99ea5a2ae"
    assert own_object_key(near, 600, "0123456789abcdef", "mm") == "671a10d82fff"
