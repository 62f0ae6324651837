"""The book's walk-through record (geo6dpose.report.walkthrough) against the estimator it mirrors,
on the real LM-O image 2/3 (its most visible GT instance; classical backbone, coarse onboarding)."""
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.protocols import build_priors
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.inference.estimator import InstanceInput
from geo6dpose.inference.runner import load_estimator
from geo6dpose.onboarding.onboard import onboard_dataset
from geo6dpose.report.walkthrough import walkthrough

SCENE, IM = 2, 3


@pytest.fixture(scope="module")
def setup(bop_root, tmp_path_factory):
    ds = BopDataset(bop_root, "lmo")
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (SCENE, IM)]
    priors = build_priors(ds, "gt", targets=targets)[(SCENE, IM)]
    visib = {g.obj_id: g.visib_fract for g in ds.gt(SCENE, IM)}
    prior = max(priors, key=lambda p: visib[p.obj_id])
    # a coarse onboarding (few templates) keeps the test cheap; the mirror does not depend on N_V
    onb = replace(OnboardingConfig(), backbone=BackboneConfig(name="classical", layer=1), alpha_deg=90.0,
                  delta_deg=120.0)
    tdirs = onboard_dataset(ds, [prior.obj_id], onb, tmp_path_factory.mktemp("tpl"), progress=False,
                            log=lambda *a: None)
    est = load_estimator(ds, next(iter(tdirs.values())).parent, replace(InferenceConfig(), top_k=4), [prior.obj_id])
    return est, ds, prior


def test_walkthrough_pose_is_the_estimators(setup):
    est, ds, prior = setup
    rgb, depth, K = ds.rgb(SCENE, IM), ds.depth(SCENE, IM), ds.camera(SCENE, IM).K
    w = walkthrough(est, rgb, depth, K, prior.obj_id, prior.mask)
    res = est.estimate_image(rgb, depth, K, [InstanceInput(prior.obj_id, prior.mask)]).poses[0]
    assert res.fallback is None and w.fallback is None
    assert w.template_index == res.template_index and w.n_scene == res.n_scene_points
    np.testing.assert_allclose(w.T_cam_from_obj, res.T_cam_from_obj, atol=1e-9)
    np.testing.assert_allclose(w.wae[w.selected], res.wae, rtol=1e-9)
    assert int(w.hypotheses.ransac.n_inliers[w.selected]) == res.n_inliers
    assert int(w.hypotheses.valid[w.selected].sum()) == res.n_correspondences
    # shapes of the record (g = grid, N = described patches, V = templates, k = top-k)
    g, S, V = est.backbone.grid, est.backbone.input_size, est.databases[prior.obj_id].num_templates
    N, k = len(w.scene_idx), len(w.top)
    assert w.crop_rgb.shape == (S, S, 3) and w.use.shape == (g * g,) and w.xyz.shape == (g * g, 3)
    assert tuple(w.desc.shape[:1]) == (N,) and w.scores.shape == (V,) and k == min(4, V)
    assert w.top[0] == int(np.argmax(w.scores)) and w.wae.shape == (k,)
    assert tuple(w.hypotheses.src.shape) == (k, N, 3) and tuple(w.dst.shape) == (k, N, 3)
    # the other selector is the max-inliers estimator's choice
    alt = walkthrough(est, rgb, depth, K, prior.obj_id, prior.mask, selector="max_inliers")
    n_inl = np.asarray(w.hypotheses.ransac.n_inliers)
    assert n_inl[alt.selected] == n_inl[np.asarray(w.hypotheses.ransac.valid)].max()
    with pytest.raises(FrozenInstanceError):
        w.selected = 0


def test_walkthrough_stops_where_the_estimator_falls_back(setup):
    est, ds, prior = setup
    rgb, K = ds.rgb(SCENE, IM), ds.camera(SCENE, IM).K
    w = walkthrough(est, rgb, None, K, prior.obj_id, prior.mask)  # no depth: no scene point
    res = est.estimate_image(rgb, None, K, [InstanceInput(prior.obj_id, prior.mask)]).poses[0]
    assert res.fallback is not None and w.fallback == res.fallback
    assert w.hypotheses is None and w.T_cam_from_obj is None and w.template_index is None
    assert walkthrough(est, rgb, None, K, prior.obj_id, np.zeros_like(prior.mask)) is None
