"""Crop/template geometry fidelity (paper Sec. 3.3-3.4) on the real LM-O image 3.

* the two template distance rules against the consistency thresholds (non-planar LM-O models at
  their real GT poses and real depth);
* both rules keep the paper's template counts and 30x30 grid, and the object fits every render;
* the robust patch depth puts more scene patch points on the GT-posed surface;
* fallbacks placed at the crop's centre range land nearer the GT than at the surface range.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.config import InferenceConfig, OnboardingConfig
from geo6dpose.diagnostics.consistency import measure_consistency, summarise
from geo6dpose.features.patches import patch_centres
from geo6dpose.inference.crop import crop_camera, scene_patch_points
from geo6dpose.onboarding.templates import (TEST_DEPTH_RANGE_MM, scene_distance, template_camera, template_focal,
                                             template_poses)
from geo6dpose.onboarding.views import num_views
from geo6dpose.render import Renderer


@pytest.fixture(scope="module")
def lmo(bop_root):
    ds = BopDataset(bop_root, "lmo")
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)]
    priors = protocols.build_priors(ds, "gt", targets=targets)[(2, 3)]
    return ds, {g.obj_id: g for g in ds.gt(2, 3)}, priors


def _consistency(ds, rule):
    rows, settings = measure_consistency(ds, replace(OnboardingConfig(), template_distance=rule), max_instances=8,
                                         progress=False)
    return summarise(rows, settings)


def test_scene_rule_passes_the_consistency_thresholds_and_the_paper_rule_does_not(lmo):
    ds = lmo[0]
    scene, paper = _consistency(ds, "scene"), _consistency(ds, "paper")
    assert scene["n_instances"] == paper["n_instances"] == 8
    assert scene["depth_sources"] == {"real": 8}
    # the consistent default: shape and size agree
    assert scene["iou"]["median"] >= 0.95
    assert 0.97 <= scene["scale_ratio"]["median"] <= 1.03
    assert 0.9 <= scene["scale_ratio"]["p10"] and scene["scale_ratio"]["p90"] <= 1.1
    # the paper's literal rule: templates ~1.7 d away have another perspective
    assert paper["iou"]["median"] < 0.93
    assert paper["iou"]["median"] < scene["iou"]["median"] - 0.03
    assert scene["settings"]["scene_distance_mm"] == pytest.approx(sum(TEST_DEPTH_RANGE_MM["lmo"]) / 2, abs=0.01)
    for o in scene["settings"]["objects"].values():
        assert o["z_R_mm"] == pytest.approx(scene["settings"]["scene_distance_mm"], rel=1e-9)


@pytest.mark.parametrize("rule", ["scene", "paper"])
def test_both_rules_keep_the_template_count_grid_and_fit(lmo, rule):
    ds = lmo[0]
    oid = 8  # the driller: the largest extent relative to its diameter's bounding sphere
    mesh, d = ds.model(oid), ds.models_info[oid].diameter
    cfg = replace(OnboardingConfig(), template_distance=rule, scene_distance_mm=923.08)
    cam = ds.camera(2, 3)
    K_R = template_camera(cam, 420, template_focal(cam, d, rule, cfg.object_px, cfg.scene_distance_mm))
    assert (K_R.width, K_R.height) == (420, 420) and 420 // 14 == 30
    assert len(template_poses(mesh, d, K_R, 25.0, 60.0, cfg.object_px)) == num_views(25.0, 60.0) == 396
    z_R = K_R.f_mean * d / cfg.object_px
    assert z_R == pytest.approx(923.08 if rule == "scene" else cam.f_mean * d / cfg.object_px)
    with Renderer(420, 420) as r:
        for T in template_poses(mesh, d, K_R, 25.0, 360.0, cfg.object_px):
            m = r.render([mesh], T[None], K_R.K, depth_only=True).mask(0)
            rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
            assert rows[0] > 0 and cols[0] > 0 and rows[-1] < 419 and cols[-1] < 419  # fits, never cut


def test_scene_distance_sources(tmp_path):
    class Named:
        def __init__(self, name):
            self.name = name

    z, src = scene_distance(Named("lmo"))
    assert z == pytest.approx((346.31 + 1499.84) / 2) and "bop_toolkit" in src
    # ITODD's test GT is withheld, but bop_toolkit publishes its depth range (BOP_TOOLKIT_REVISION)
    assert scene_distance(Named("itodd"))[0] == pytest.approx((638.38 + 775.97) / 2)
    z, why = scene_distance(Named("own-scans"))  # no table entry, no generator settings: paper rule
    assert z is None and "scene_distance_mm" in why


def _surface_distances(ds, gts, priors, patch_size):
    """Per valid scene patch point of image 3: distance (mm) to its GT-posed model surface."""
    K, depth = ds.camera(2, 3).K, ds.depth(2, 3)
    uv = patch_centres(30, 14)
    out = []
    for p in priors:
        g, d = gts[p.obj_id], ds.models_info[p.obj_id].diameter
        cam = crop_camera(K, p.mask, depth, d, 336.0, 420)
        valid, xyz = scene_patch_points(cam, uv, p.mask, depth, K, patch_size=patch_size)
        v = ds.model(p.obj_id).vertices
        surface = v @ g.T_cam_from_obj[:3, :3].T + g.T_cam_from_obj[:3, 3]
        dist, _ = cKDTree(surface).query(xyz[valid])
        out.append(dist)
    return np.concatenate(out)


@pytest.mark.parametrize("corrupt", [False, True])
def test_median_patch_depth_puts_more_points_on_the_surface(lmo, corrupt):
    ds, gts, priors = lmo
    depth = ds.depth(2, 3)
    if corrupt:  # Kinect-like defects on top of the real depth: dropped pixels and edge bleed
        rng = np.random.default_rng(0)
        depth = depth.astype(np.float32)
        depth[rng.uniform(size=depth.shape) < 0.10] = 0
        depth[rng.uniform(size=depth.shape) < 0.03] += 300

    class WithDepth:
        def __getattr__(self, name):
            return getattr(ds, name)

        def depth(self, scene_id, im_id):
            return depth

    centre = _surface_distances(WithDepth(), gts, priors, None)
    median = _surface_distances(WithDepth(), gts, priors, 14)
    near = lambda x: int((x < 5.0).sum())
    far = lambda x: int((x > 20.0).sum())
    print(f"\ncorrupt={corrupt}: centre pixel: {len(centre)} points, {near(centre)} within 5 mm, {far(centre)} beyond "
          f"20 mm; median depth: {len(median)} points, {near(median)} within 5 mm, {far(median)} beyond 20 mm")
    assert near(median) > near(centre)  # holes no longer drop patches
    assert far(median) <= far(centre)  # and no more points off the surface
    if corrupt:
        assert near(median) >= 1.1 * near(centre) and 2 * far(median) < far(centre)


def test_fallback_centre_reference_lands_nearer_the_gt(lmo):
    from geo6dpose.features.oracle import OracleBackbone, coordinate_coloured, oracle_onboarding
    from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput, ObjectModel
    from geo6dpose.onboarding.onboard import onboard_object
    from geo6dpose.onboarding.templates import model_centre

    ds, gts, priors = lmo
    cam = ds.camera(2, 3)
    oids = sorted({p.obj_id for p in priors})
    meshes = {o: coordinate_coloured(ds.model(o)) for o in oids}
    backbone, cfg = OracleBackbone(), oracle_onboarding(alpha=60.0, delta=120.0)
    with Renderer(420, 420) as r:
        dbs = {o: onboard_object(meshes[o], o, ds.models_info[o].diameter, cam, cfg, backbone, r, progress=False)
               for o in oids}
    objects = {o: ObjectModel(ds.models_info[o].diameter, ds.model_eval_points(o)[::20].astype(np.float32),
                              model_centre(meshes[o])) for o in oids}
    rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
    errors = {}
    for ref in ("surface", "centre"):
        inf = replace(InferenceConfig(), min_scene_points=10**6, crop_reference=ref)  # every instance falls back
        est = Geo6DPoseEstimator(dbs, objects, backbone, inf, cfg.object_px)
        res = est.estimate_image(rgb, ds.depth(2, 3), cam.K, [InstanceInput(p.obj_id, p.mask) for p in priors])
        e = []
        for p in res.poses:
            assert p.fallback is not None
            c = objects[p.obj_id].centre
            g = gts[p.obj_id].T_cam_from_obj
            est_c = p.T_cam_from_obj[:3, :3] @ c + p.T_cam_from_obj[:3, 3]
            e.append(np.linalg.norm(est_c - (g[:3, :3] @ c + g[:3, 3])))
        errors[ref] = np.array(e)
    print(f"\nfallback model-centre error (mm): surface {np.round(errors['surface'], 1)} "
          f"mean {errors['surface'].mean():.1f}; centre {np.round(errors['centre'], 1)} mean {errors['centre'].mean():.1f}")
    # Kinect depth and LM-O's GT disagree by up to ~2 cm per object, so single objects go either
    # way (the duck's measured surface already lies behind its GT centre); on average the centre
    # reference removes the systematic "too near" placement.
    assert errors["centre"].mean() < 0.85 * errors["surface"].mean()
    assert errors["centre"].max() < 0.25 * max(o.diameter for o in objects.values())


def test_consistency_command_writes_the_summary(bop_root, tmp_path, capsys):
    from geo6dpose.cli import main
    from geo6dpose.io import read_json

    out = tmp_path / "c.json"
    assert main(["consistency", "--dataset-root", str(bop_root), "--dataset", "lmo", "--out", str(out),
                 "--max-instances", "2", "--quiet"]) == 0
    j = read_json(out)
    for k in ("iou", "scale_ratio", "centre_offset_px"):
        assert set(j[k]) >= {"median", "p10", "p90"} and j[k]["n"] == 2
    assert j["n_instances"] == 2 and j["settings"]["template_distance"] == "scene"
    assert j["settings"]["scene_distance_mm"] == pytest.approx(923.08, abs=0.01)
    assert "scene: 2 instances  IoU median" in capsys.readouterr().out
