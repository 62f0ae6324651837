"""Module-level constants pinned against their sources.

mutmut never mutates module-level statements (nor dataclass field defaults), so no mutation row
in mutation/report.md says anything about these numbers: this file is their evidence. Each value
is compared with the source it is copied from, written out here independently:

* BOP'19 protocol: bop_toolkit ``scripts/eval_bop19_pose.py`` (``vsd_deltas``, ``vsd_taus``,
  ``correct_th`` of VSD / MSSD / MSPD), ``scripts/eval_calc_errors.py`` (``max_sym_disc_step``)
  and ``scripts/eval_calc_scores.py`` (MSPD errors times 640 / image width), as summarised in
  /work/shared/GUIDE.md, "Evaluation (BOP'19 ...)": "VSD delta 15 mm (ITODD 5 mm), tau =
  arange(0.05, 0.51, 0.05) times diameter, [...] correctness thresholds arange(0.05, 0.51, 0.05)
  [...]; MSSD thresholds arange(0.05, 0.51, 0.05)*diameter; MSPD thresholds arange(5, 51, 5) px
  after multiplying errors by 640/image_width; [...] continuous axis+offset discretised in
  ceil(pi/0.01)=315 steps".
* The paper (/work/shared/paper/geo6dpose.tex): Sec. 3.3 "Design choices - DINOv2-B -> I_S =
  420px, P_S = 14px. alpha, delta = 25, 60 -> N_V = 396. PCA = 256"; Sec. 3.4 "gamma = 0.3.
  Top-k = 15"; Sec. 3.5 "tau = 0.05 d", "The best hypothesis with at least six inliers"; Sec. 4
  "discard scene point clouds with fewer than 20 points".
* Project choices without an outside source, pinned against the docstrings that state them
  (ransac.py: degenerate below "(0.1 tau)^2 / 2", "at most 4 rounds"; crop.py: "a 4x4 grid of
  cell centres tiling the whole patch").
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from geo6dpose.bop import dataset as D
from geo6dpose.bop import metrics as M
from geo6dpose.config import Geo6DConfig
from geo6dpose.inference import crop, ransac
from geo6dpose.onboarding.views import num_views

# ---- BOP'19 (bop_toolkit scripts/eval_bop19_pose.py) --------------------------------------------

# The decimal values, written out (bop_toolkit's np.arange makes them 0.05 * k in float64).
TENTHS = [0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50]


@pytest.mark.parametrize("name", ["VSD_TAUS", "VSD_THRESHOLDS", "MSSD_THRESHOLDS"])
def test_fraction_of_diameter_thresholds_are_bop19s(name):
    """vsd_taus, VSD correct_th and MSSD correct_th: arange(0.05, 0.51, 0.05), bit for bit (an
    error equal to a threshold is not correct, so the exact float values decide ties)."""
    v = getattr(M, name)
    assert v.dtype == np.float64 and v.shape == (10,)
    np.testing.assert_allclose(v, TENTHS, rtol=1e-15)
    bop = np.arange(0.05, 0.51, 0.05)  # bop_toolkit's own expression
    assert v.tobytes() == bop.tobytes()
    assert v[2] == 0.15000000000000002 and v[2] != 0.15  # the arange value, not the decimal


def test_mspd_thresholds_are_5_to_50_px_at_640_width():
    """MSPD correct_th: arange(5, 51, 5) px, for errors scaled by 640 / image width."""
    assert M.MSPD_THRESHOLDS.tolist() == [5, 10, 15, 20, 25, 30, 35, 40, 45, 50]
    assert M.MSPD_REFERENCE_WIDTH == 640.0
    # an ITODD image (1280 px wide): 10 raw px are 5 px at 640, correct from the second threshold
    raw = 10.0
    scaled = raw * M.MSPD_REFERENCE_WIDTH / D.DATASET_SPECS["itodd"].image_size[0]
    assert scaled == 5.0 and (scaled < M.MSPD_THRESHOLDS).tolist() == [False] + [True] * 9


def test_vsd_delta_is_15_mm_except_itodd_5():
    """vsd_deltas: 15 mm for every BOP core dataset but ITODD (5 mm)."""
    assert M.VSD_DELTA_DEFAULT == 15.0 and D.DatasetSpec().vsd_delta == 15.0
    deltas = {k: s.vsd_delta for k, s in D.DATASET_SPECS.items()}
    assert deltas == {"lmo": 15.0, "tless": 15.0, "tudl": 15.0, "icbin": 15.0, "itodd": 5.0, "hb": 15.0,
                      "ycbv": 15.0}
    import inspect

    assert inspect.signature(M.vsd).parameters["delta"].default == 15.0
    assert inspect.signature(M.vsd).parameters["taus"].default is M.VSD_TAUS


def test_continuous_symmetries_take_315_steps():
    """max_sym_disc_step = 0.01: ceil(pi / 0.01) = 315 rotations per continuous axis."""
    assert M.MAX_SYM_DISC_STEP == 0.01 and math.ceil(math.pi / 0.01) == 315

    class Info:  # a ModelInfo stand-in: one continuous axis, no discrete symmetry
        symmetries_discrete = []
        symmetries_continuous = [((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))]

    assert M.symmetry_transforms(Info()).shape == (315, 4, 4)


# ---- the paper's design choices (config defaults) -------------------------------------------------


def test_config_defaults_are_the_papers_design_choices():
    cfg = Geo6DConfig()
    ob, inf = cfg.onboarding, cfg.inference
    assert ob.backbone.name == "dinov2_vitb14" and ob.backbone.image_size == 420  # I_S = 420 = 30 x 14
    assert ob.backbone.image_size == 30 * 14
    assert (ob.alpha_deg, ob.delta_deg, ob.pca_dim) == (25.0, 60.0, 256)
    assert num_views(ob.alpha_deg, ob.delta_deg) == 396  # N_V
    assert (inf.gamma, inf.top_k) == (0.3, 15)
    assert (inf.tau_diameter_fraction, inf.min_inliers) == (0.05, 6)
    assert inf.min_scene_points == 20
    assert inf.selector == "wae"


# ---- project constants, against the docstrings that state them ------------------------------------


def test_ransac_degeneracy_area_and_refit_rounds():
    """ransac.py: a sample is degenerate below area (0.1 tau)^2 / 2 = 0.005 tau^2; refits repeat
    at most 4 rounds."""
    assert ransac._MIN_AREA_FRACTION == 0.005 and math.isclose(0.005, 0.1**2 / 2)
    assert "(0.1 tau)^2 / 2" in ransac.__doc__ and "at most 4 rounds" in ransac.__doc__
    assert ransac._REFIT_ROUNDS == 4


def test_patch_depth_grid_is_4x4_over_the_whole_patch():
    assert crop.PATCH_DEPTH_SAMPLES == 4 and crop.PATCH_DEPTH_SPAN == 1.0
