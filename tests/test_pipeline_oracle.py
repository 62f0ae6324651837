"""End to end with oracle descriptors: the pipeline must recover the GT poses, and never crash."""
import numpy as np
import pytest

from geo6dpose.bop.metrics import mssd
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import InferenceConfig
from geo6dpose.geometry import make_transform
from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput, ObjectModel
from geo6dpose.onboarding.onboard import onboard_object
from geo6dpose.onboarding.templates import model_centre
from geo6dpose.render import Renderer
from geo6dpose.datagen.objects import procedural_objects
from scipy.spatial.transform import Rotation

from oracle import FLAT, OracleBackbone, coordinate_coloured, oracle_onboarding

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
W, H = 640, 480


@pytest.fixture(scope="module")
def scene():
    objs = procedural_objects(0)
    meshes = {1: coordinate_coloured(objs[1]), 3: coordinate_coloured(objs[3])}
    rot = Rotation.from_euler("xyz", [[30, -20, 60], [-70, 10, 200]], degrees=True).as_matrix()
    poses = {1: make_transform(rot[0], np.array([-60.0, 10.0, 650.0])),
             3: make_transform(rot[1], np.array([45.0, -5.0, 600.0]))}  # in front, partly occluding
    backbone = OracleBackbone()
    cfg = oracle_onboarding()
    cam = CameraIntrinsics(K, W, H)
    with Renderer(420, 420) as r:
        dbs = {o: onboard_object(m, o, m.diameter, cam, cfg, backbone, r, progress=False) for o, m in meshes.items()}
    with Renderer(W, H) as r:
        res = r.render([meshes[1], meshes[3]], np.stack([poses[1], poses[3]]), K, **FLAT)
    objects = {o: ObjectModel(m.diameter, m.vertices[::max(1, len(m.vertices) // 800)].astype(np.float32),
                              model_centre(m)) for o, m in meshes.items()}
    est = Geo6DPoseEstimator(dbs, objects, backbone, InferenceConfig(), cfg.object_px)
    masks = {1: res.mask(0), 3: res.mask(1)}
    return dict(meshes=meshes, poses=poses, rgb=res.rgb, depth=res.depth, masks=masks, est=est)


def test_oracle_recovers_gt_poses(scene):
    est, masks = scene["est"], scene["masks"]
    out = est.estimate_image(scene["rgb"], scene["depth"], K, [InstanceInput(o, masks[o]) for o in (1, 3)])
    for p in out.poses:
        m, T_gt = scene["meshes"][p.obj_id], scene["poses"][p.obj_id]
        err = mssd(p.T_cam_from_obj[:3, :3], p.T_cam_from_obj[:3, 3], T_gt[:3, :3], T_gt[:3, 3],
                   m.vertices, np.eye(4)[None])
        assert p.fallback is None, p.fallback
        assert err < 0.05 * m.diameter, (p.obj_id, err, m.diameter)
        assert p.n_inliers >= 6 and np.isfinite(p.wae)


def test_max_inliers_selector_also_recovers(scene):
    from dataclasses import replace

    est = scene["est"]
    est2 = Geo6DPoseEstimator(est.databases, est.objects, est.backbone, replace(est.cfg, selector="max_inliers"),
                              est.object_px)
    p = est2.estimate_image(scene["rgb"], scene["depth"], K, [InstanceInput(3, scene["masks"][3])]).poses[0]
    T_gt, m = scene["poses"][3], scene["meshes"][3]
    assert mssd(p.T_cam_from_obj[:3, :3], p.T_cam_from_obj[:3, 3], T_gt[:3, :3], T_gt[:3, 3], m.vertices,
                np.eye(4)[None]) < 0.05 * m.diameter


def _bad_inputs(scene):
    m = scene["masks"][1]
    d = scene["depth"]
    border = np.zeros_like(m)
    border[:, :3] = True
    tiny = np.zeros_like(m)
    ys, xs = np.nonzero(m)
    tiny[ys[0], xs[0]] = True
    nan_depth = d.copy()
    nan_depth[m] = np.nan
    line = np.zeros_like(m)
    line[240, 100:400] = True  # collinear support
    huge = np.ones_like(m)  # object "larger than the image"
    return {
        "empty mask": (np.zeros_like(m), d), "border mask": (border, d), "tiny mask": (tiny, d),
        "no depth": (m, None), "NaN depth": (m, nan_depth), "zero depth": (m, np.zeros_like(d)),
        "collinear points": (line, d), "whole image": (huge, d),
    }


@pytest.mark.parametrize("case", ["empty mask", "border mask", "tiny mask", "no depth", "NaN depth", "zero depth",
                                   "collinear points", "whole image"])
def test_never_crashes_on_bad_input(scene, case):
    mask, depth = _bad_inputs(scene)[case]
    out = scene["est"].estimate_image(scene["rgb"], depth, K, [InstanceInput(1, mask)])
    p = out.poses[0]
    assert p.T_cam_from_obj.shape == (4, 4) and np.all(np.isfinite(p.T_cam_from_obj))
    R = p.T_cam_from_obj[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    if case in ("empty mask", "no depth", "NaN depth", "zero depth", "tiny mask"):
        assert p.fallback, case  # flagged with the reason


def test_fallback_places_best_template_at_median_depth(scene):
    m = scene["masks"][1]
    p = scene["est"].estimate_image(scene["rgb"], None, K, [InstanceInput(1, m)]).poses[0]
    assert "valid scene points" in p.fallback
    # the model centre projects near the mask box centre
    c = p.T_cam_from_obj[:3, :3] @ model_centre(scene["meshes"][1]) + p.T_cam_from_obj[:3, 3]
    uv = (K @ c)[:2] / c[2]
    ys, xs = np.nonzero(m)
    assert abs(uv[0] - (xs.min() + xs.max()) / 2) < 2 and abs(uv[1] - (ys.min() + ys.max()) / 2) < 2
