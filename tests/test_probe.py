"""The ablation pages' probe (geo6dpose.diagnostics.probe) against the estimator it mirrors."""
from dataclasses import replace

import numpy as np
import pytest

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.protocols import build_priors
from geo6dpose.experiments import grid
from geo6dpose.diagnostics.probe import probe_instance, scene_stage, scores_at_dims
from geo6dpose.inference.estimator import InstanceInput
from geo6dpose.inference.runner import load_estimator
from geo6dpose.io import read_json
from geo6dpose.datagen.lmo_rgb import available_images, build_lmo_rgb
from geo6dpose.onboarding.onboard import onboard_dataset


@pytest.fixture(scope="module")
def duck_setup(bop_root, tmp_path_factory):
    shared = bop_root.parent
    spec = next(s for s in grid.with_weight_free_standins(grid.table_specs("6", [grid.LMO_RGB], "tiny"),
                                                          grid.weights_available)
                if s.backbone == grid.CLASSICAL and s.inference.selector == "wae")
    # one real-RGB image of the tiny selection with the duck (building all 100 would cost a minute)
    gt = read_json(bop_root / "lmo" / "test" / "000002" / "scene_gt.json")
    im = next(i for i in available_images(shared)[1::5] if any(g["obj_id"] == 9 for g in gt[str(i)]))
    ds = BopDataset(build_lmo_rgb(shared, tmp_path_factory.mktemp("lmo_rgb"), [im], progress=False).parent,
                    "lmo", "test")
    priors = build_priors(ds, "gt", targets=[t for t in ds.targets() if t.obj_id == 9])
    # a coarse onboarding (few templates) keeps the test cheap; the mirror does not depend on N_V
    onb = replace(spec.onboarding, alpha_deg=90.0, delta_deg=120.0)
    tdirs = onboard_dataset(ds, [9], onb, tmp_path_factory.mktemp("tpl"), progress=False, log=lambda *a: None)
    est = load_estimator(ds, next(iter(tdirs.values())).parent, replace(spec.inference, top_k=4), [9])
    (scene_id, im_id), ps = sorted(priors.items())[0]
    return est, ds, scene_id, im_id, ps[0]


def test_probe_choice_is_the_estimators_pose(duck_setup):
    est, ds, scene_id, im_id, prior = duck_setup
    rgb, depth, K = ds.rgb(scene_id, im_id), ds.depth(scene_id, im_id), ds.camera(scene_id, im_id).K
    scores, R_crop, probe = probe_instance(est, rgb, depth, K, prior.obj_id, prior.mask)
    assert probe is not None and scores.shape == (est.databases[9].num_templates,)
    res = est.estimate_image(rgb, depth, K, [InstanceInput(prior.obj_id, prior.mask, 1.0)]).poses[0]
    assert res.fallback is None
    best = probe.choice("wae")
    assert probe.top[best] == res.template_index and probe.n_inliers[best] == res.n_inliers
    np.testing.assert_allclose(probe.T_hyp[best], res.T_cam_from_obj, atol=1e-6)
    np.testing.assert_allclose(probe.wae[best], res.wae, rtol=1e-9)
    # the two WAE terms: a mean distance (mm) and a fraction of model points
    assert np.all(probe.wae_den[probe.valid] > 0) and np.all(probe.wae_den <= 1)
    assert np.all(probe.wae_num[np.isfinite(probe.wae_num)] >= 0)
    assert probe.top[0] == int(np.argmax(scores))
    np.testing.assert_allclose(R_crop @ R_crop.T, np.eye(3), atol=1e-9)


def test_truncated_pca_scores(duck_setup):
    """Cutting both sides to all stored components reproduces the estimator's scores; fewer
    components give scores of the same shape."""
    est, ds, scene_id, im_id, prior = duck_setup
    rgb, depth, K = ds.rgb(scene_id, im_id), ds.depth(scene_id, im_id), ds.camera(scene_id, im_id).K
    stage = scene_stage(est, rgb, depth, K, prior.obj_id, prior.mask)
    scores, _, _ = probe_instance(est, rgb, depth, K, prior.obj_id, prior.mask, ransac=False, stage=stage)
    full = est.databases[9].pca.out_dim
    by_dim = scores_at_dims(est, 9, stage[1], [full, 8])
    np.testing.assert_allclose(by_dim[full], scores, atol=2e-3)
    assert by_dim[8].shape == scores.shape and not np.allclose(by_dim[8], scores, atol=2e-3)
