"""ICP refinement after WAE selection (geo6dpose.inference.refine, InferenceConfig.refine).

* oracles: our iterated point-to-plane step equals open3d's own ``registration_icp``; on
  noise-free data it recovers the exact transform;
* synthetic rendered scene (known GT, simulated depth noise): perturbed GT poses get much closer,
  a correct pose never becomes incorrect, the trust region rejects what it should;
* the pipeline hook (oracle descriptors): the refine stage is timed and recorded, poses stay good;
* the real LM-O image 3 with GT masks: perturbed GT poses of the visible objects get closer to GT.
"""
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geo6dpose.bop.metrics import mssd
from geo6dpose.config import InferenceConfig
from geo6dpose.errors import ConfigError
from geo6dpose.geometry import invert_transform, make_transform, project, transform_points
from geo6dpose.inference.crop import scene_cloud
from geo6dpose.inference.refine import (IcpParams, facing_camera, icp_point_to_plane, max_displacement,
                                        refine_pose, surface_samples)
from geo6dpose.inference.wae import weighted_alignment_error
from geo6dpose.render import Renderer
from geo6dpose.datagen.objects import procedural_objects

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
W, H = 640, 480
IDENTITY_SYM = np.eye(4)[None]


def _open3d():
    """open3d (the ICP oracle): skips when it is not installed, fails under ``CI=true`` (as the data fixtures)."""
    try:
        import open3d
    except ImportError as e:  # open3d also needs libusb-1.0 (make system-deps)
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"open3d (the ICP oracle) does not import: {e} (CI=true: it must)")
        pytest.skip(f"open3d does not import: {e}")
    return open3d


def perturb(T: np.ndarray, rng: np.random.Generator, max_deg: float, max_mm: float) -> np.ndarray:
    """T with a random rotation (uniform axis, angle up to ``max_deg``) about the model origin and a
    random translation (up to ``max_mm``)."""
    axis = rng.normal(size=3)
    rot = Rotation.from_rotvec(np.deg2rad(rng.uniform(0, max_deg)) * axis / np.linalg.norm(axis)).as_matrix()
    dt = rng.normal(size=3)
    out = T.copy()
    out[:3, :3] = rot @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + dt / np.linalg.norm(dt) * rng.uniform(0, max_mm)
    return out


def mssd_of(T, T_gt, pts, syms=IDENTITY_SYM) -> float:
    return float(mssd(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts, syms))


# ---- small pure pieces -------------------------------------------------------------------------

def test_surface_samples_lie_on_the_box_with_outward_unit_normals():
    box = procedural_objects(0)[1]  # 90 x 60 x 35 box centred at the origin
    pts, n = surface_samples(box.vertices, box.faces, 3000, seed=1)
    half = np.array([45.0, 30.0, 17.5])
    assert pts.shape == n.shape == (3000, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    on_face = np.isclose(np.abs(pts), half, atol=1e-3)  # each point on (at least) one face plane
    assert on_face.any(1).all() and (np.abs(pts) <= half + 1e-3).all()
    assert (np.einsum("ij,ij->i", pts, n) > 0).all()  # outward: convex body centred at 0
    # area-uniform: the share of points on the +-z faces is their share of the area (binomial 5 sigma)
    area = 2 * np.array([60 * 35, 90 * 35, 90 * 60])
    share_z = area[2] / area.sum()
    frac_z = np.mean(np.abs(n[:, 2]) > 0.5)
    assert abs(frac_z - share_z) < 5 * np.sqrt(share_z * (1 - share_z) / 3000)
    again, _ = surface_samples(box.vertices, box.faces, 3000, seed=1)
    np.testing.assert_array_equal(pts, again)  # seeded


def test_facing_camera_keeps_the_near_face_of_a_box():
    box = procedural_objects(0)[1]
    pts, n = surface_samples(box.vertices, box.faces, 2000, seed=0)
    T = make_transform(np.eye(3), np.array([0.0, 0.0, 600.0]))  # camera looks at the -z face
    front = facing_camera(T, pts, n)
    assert front.any()
    assert np.all(n[front][:, 2] < 0.5)  # never the far (+z) face
    assert np.all(front[n[:, 2] < -0.5])  # always the near (-z) face


def test_max_displacement_of_a_pure_translation_is_its_length():
    T0 = make_transform(np.eye(3), np.zeros(3))
    T1 = make_transform(np.eye(3), np.array([3.0, 4.0, 0.0]))
    assert max_displacement(T1, T0, np.random.default_rng(0).normal(size=(50, 3))) == pytest.approx(5.0)


def test_icp_params_defaults_are_the_config_defaults():
    assert IcpParams() == IcpParams.from_config(InferenceConfig())


# ---- oracles -----------------------------------------------------------------------------------

def _box_cloud(seed=0):
    box = procedural_objects(0)[1]
    pts, n = surface_samples(box.vertices, box.faces, 1500, seed=seed)
    return pts.astype(np.float64), n.astype(np.float64)


def test_icp_step_equals_open3d_registration_icp():
    """Independent computation: open3d's own ICP loop, same iterations, same kernel."""
    o3d = _open3d()

    reg = o3d.pipelines.registration
    tgt, n = _box_cloud(0)
    rng = np.random.default_rng(3)
    T_true = perturb(np.eye(4), rng, 6.0, 5.0)
    src = transform_points(invert_transform(T_true), tgt[::2]) + rng.normal(0, 0.5, (750, 3))
    for its in (1, 7):
        T, fit, rmse, n_it = icp_point_to_plane(src, tgt, n, np.eye(4), 15.0, 3.0, its)
        pc_s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        pc_t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
        pc_t.normals = o3d.utility.Vector3dVector(n)
        ref = reg.registration_icp(pc_s, pc_t, 15.0, np.eye(4), reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=3.0)),
                                   reg.ICPConvergenceCriteria(max_iteration=n_it))
        assert n_it == its
        np.testing.assert_allclose(T, np.asarray(ref.transformation), atol=1e-9)
        assert fit == pytest.approx(ref.fitness, abs=1e-12) and rmse == pytest.approx(ref.inlier_rmse, rel=1e-9)


def test_noise_free_point_to_plane_recovers_the_exact_transform():
    """Scene points = model surface points at T_true: ICP from a perturbed pose lands on T_true.

    Only well-posed views: point-to-plane cannot see a slide along a plane, so the visible box
    faces must span all three normal directions (one or two faces leave 1-3 dof free).
    """
    pts, n = _box_cloud(0)
    rng = np.random.default_rng(0)
    tried = 0
    while tried < 5:
        T_true = make_transform(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(),
                                np.array([20.0, -10.0, 700.0]))
        p_cam = transform_points(T_true, pts)
        cos = -np.einsum("ij,ij->i", n @ T_true[:3, :3].T, p_cam / np.linalg.norm(p_cam, axis=1, keepdims=True))
        # faces seen at a grazing angle could flip to back-facing at the perturbed start and leave the
        # target; keep clearly visible ones so the noise-free scene is a subset of the target
        seen = cos > 0.2
        if np.linalg.eigvalsh(n[seen].T @ n[seen] / seen.sum())[0] < 0.1:
            continue
        tried += 1
        scene = p_cam[seen]
        T0 = perturb(T_true, rng, 4.0, 4.0)
        r = refine_pose(T0, pts, n, scene, 115.0, IcpParams(iterations=100))
        assert r.applied, r.reason
        assert max_displacement(r.T_cam_from_obj, T_true, pts) < 1e-3  # mm
        assert r.fitness == pytest.approx(1.0) and r.rmse < 1e-3


# ---- synthetic rendered scene with known GT --------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_scene():
    """Two boxes on a rendered RGB-D image with Kinect-like axial depth noise (sigma 1.5 mm)."""
    objs = procedural_objects(0)
    meshes = {1: objs[1], 2: objs[2]}
    rot = Rotation.from_euler("xyz", [[30, -20, 60], [-70, 10, 200]], degrees=True).as_matrix()
    poses = {1: make_transform(rot[0], np.array([-60.0, 10.0, 650.0])),
             2: make_transform(rot[1], np.array([55.0, -5.0, 600.0]))}
    with Renderer(W, H) as r:
        res = r.render([meshes[1], meshes[2]], np.stack([poses[1], poses[2]]), K, depth_only=True)
    rng = np.random.default_rng(0)
    depth = np.where(res.depth > 0, res.depth + rng.normal(0, 1.5, res.depth.shape), 0).astype(np.float32)
    out = {}
    for i, o in enumerate((1, 2)):
        m = meshes[o]
        pts, n = surface_samples(m.vertices, m.faces, 2000, seed=0)
        out[o] = dict(mesh=m, T_gt=poses[o], mask=res.mask(i), d=m.diameter, pts=pts, normals=n,
                      cloud=scene_cloud(res.mask(i), depth, K, 4000, seed=0))
    return out


def test_refinement_pulls_perturbed_gt_poses_close(synthetic_scene):
    """A few degrees / mm off GT (inside the ICP basin): MSSD drops by a large factor."""
    rng = np.random.default_rng(1)
    before, after = [], []
    for o, s in synthetic_scene.items():
        for _ in range(8):
            T0 = perturb(s["T_gt"], rng, 6.0, 6.0)
            r = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"])
            assert r.applied, r.reason
            before.append(mssd_of(T0, s["T_gt"], s["mesh"].vertices) / s["d"])
            after.append(mssd_of(r.T_cam_from_obj, s["T_gt"], s["mesh"].vertices) / s["d"])
    before, after = np.array(before), np.array(after)
    assert np.median(after) < 0.25 * np.median(before), (before, after)
    assert after.max() < 0.02, after  # 1.5 mm depth noise on a ~110 mm box: ~2 mm at worst
    assert (after < before).all()


def test_correct_pose_never_becomes_incorrect(synthetic_scene):
    """A seeded set of correct coarse poses (MSSD < 0.1 d), some near the limit: none ends >= 0.1 d."""
    rng = np.random.default_rng(2)
    n_correct = 0
    for o, s in synthetic_scene.items():
        for _ in range(20):
            T0 = perturb(s["T_gt"], rng, 12.0, 0.08 * s["d"])
            e0 = mssd_of(T0, s["T_gt"], s["mesh"].vertices) / s["d"]
            if e0 >= 0.1:
                continue
            n_correct += 1
            r = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"])
            e1 = mssd_of(r.T_cam_from_obj, s["T_gt"], s["mesh"].vertices) / s["d"]
            assert e1 < 0.1, (o, e0, e1, r.status, r.reason)
    assert n_correct >= 15  # the set really holds correct poses


def test_trust_region_rejects_far_moves_or_returns_no_worse(synthetic_scene):
    """60-120 degrees off GT, far outside the basin: ICP would drag the pose tens of mm; the trust
    region rejects that and keeps the coarse pose. The rare pose it lets through moved at most
    0.25 d and ends no worse than the coarse one (up to 1 % of d: ICP fits the depth, not GT)."""
    rejected = 0
    for o, s in synthetic_scene.items():
        rng = np.random.default_rng(4)
        for _ in range(10):
            axis = rng.normal(size=3)
            R = Rotation.from_rotvec(np.deg2rad(rng.uniform(60, 120)) * axis / np.linalg.norm(axis)).as_matrix()
            T0 = s["T_gt"].copy()
            T0[:3, :3] = R @ T0[:3, :3]
            r = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"])
            e0 = mssd_of(T0, s["T_gt"], s["mesh"].vertices)
            e1 = mssd_of(r.T_cam_from_obj, s["T_gt"], s["mesh"].vertices)
            if r.applied:
                assert r.move_mm <= 0.25 * s["d"] and e1 <= e0 + 0.01 * s["d"], (o, e0, e1, r)
            else:
                rejected += 1
                assert r.status == "rejected" and r.reason.startswith("moves the model"), r
                np.testing.assert_array_equal(r.T_cam_from_obj, T0)  # the coarse pose is kept
    assert rejected >= 16, rejected


def test_trust_region_reasons(synthetic_scene):
    s = synthetic_scene[2]
    T0 = perturb(s["T_gt"], np.random.default_rng(5), 6.0, 6.0)
    tight = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"], IcpParams(max_move_fraction=1e-4))
    assert tight.status == "rejected" and tight.reason.startswith("moves the model")
    assert tight.move_mm > 1e-4 * s["d"]
    np.testing.assert_array_equal(tight.T_cam_from_obj, T0)
    worse = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"], wae_of=lambda T: 2.0, wae_coarse=1.0)
    assert worse.status == "rejected" and worse.reason.startswith("raises the WAE")
    within = refine_pose(T0, s["pts"], s["normals"], s["cloud"], s["d"], wae_of=lambda T: 1.05, wae_coarse=1.0)
    assert within.applied and within.wae == 1.05  # inside the default 10 % tolerance


def test_degenerate_inputs_skip_with_a_reason(synthetic_scene):
    s = synthetic_scene[1]
    T = s["T_gt"]
    far = s["normals"][:, 2] > 0.5
    cases = {
        "scene points": refine_pose(T, s["pts"], s["normals"], s["cloud"][:10], s["d"]),
        "normals": refine_pose(T, None, None, s["cloud"], s["d"]),
        "not finite": refine_pose(np.full((4, 4), np.nan), s["pts"], s["normals"], s["cloud"], s["d"]),
        "within reach": refine_pose(T, s["pts"], s["normals"], s["cloud"] + 1000.0, s["d"]),
        "face the camera": refine_pose(make_transform(np.eye(3), np.array([0, 0, 600.0])), s["pts"][far], s["normals"][far],
                                       s["cloud"], s["d"]),  # only the far face of the box
        "behind the camera": refine_pose(make_transform(np.eye(3), np.array([0, 0, -600.0])), s["pts"], s["normals"],
                                         s["cloud"], s["d"]),
        "scene points ": refine_pose(T, s["pts"], s["normals"], np.full((200, 3), np.nan), s["d"]),
    }
    for word, r in cases.items():
        assert r.status == "skipped" and word.strip() in r.reason, (word, r.reason)
        assert r.T_cam_from_obj.shape == (4, 4)


# ---- the pipeline hook -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def oracle_pipeline():
    from geo6dpose.camera import CameraIntrinsics
    from geo6dpose.inference.estimator import Geo6DPoseEstimator, ObjectModel
    from geo6dpose.onboarding.onboard import onboard_object
    from geo6dpose.onboarding.templates import model_centre

    from oracle import FLAT, OracleBackbone, coordinate_coloured, oracle_onboarding

    objs = procedural_objects(0)
    meshes = {1: coordinate_coloured(objs[1]), 2: coordinate_coloured(objs[2])}
    rot = Rotation.from_euler("xyz", [[30, -20, 60], [-70, 10, 200]], degrees=True).as_matrix()
    poses = {1: make_transform(rot[0], np.array([-60.0, 10.0, 650.0])),
             2: make_transform(rot[1], np.array([55.0, -5.0, 600.0]))}
    backbone, cfg = OracleBackbone(), oracle_onboarding(alpha=60.0)
    with Renderer(420, 420) as r:
        dbs = {o: onboard_object(m, o, m.diameter, CameraIntrinsics(K, W, H), cfg, backbone, r, progress=False)
               for o, m in meshes.items()}
    with Renderer(W, H) as r:
        res = r.render([meshes[1], meshes[2]], np.stack([poses[1], poses[2]]), K, **FLAT)
    depth = np.where(res.depth > 0, res.depth + np.random.default_rng(0).normal(0, 1.5, res.depth.shape), 0)
    objects = {}
    for o, m in meshes.items():
        pts, n = surface_samples(m.vertices, m.faces, 2000, seed=0)
        objects[o] = ObjectModel(m.diameter, m.vertices.astype(np.float32), model_centre(m), pts, n)
    make = lambda refine: Geo6DPoseEstimator(dbs, objects, backbone, InferenceConfig(refine=refine), cfg.object_px)
    return dict(make=make, rgb=res.rgb, depth=depth.astype(np.float32), masks={1: res.mask(0), 2: res.mask(1)},
                poses=poses, meshes=meshes)


def test_pipeline_refine_stage_is_timed_recorded_and_no_worse(oracle_pipeline):
    from geo6dpose.inference.estimator import InstanceInput

    p = oracle_pipeline
    inst = [InstanceInput(o, p["masks"][o]) for o in (1, 2)]
    off = p["make"]("none").estimate_image(p["rgb"], p["depth"], K, inst)
    on = p["make"]("icp").estimate_image(p["rgb"], p["depth"], K, inst)
    assert off.stage_s["refine"] == 0.0 and on.stage_s["refine"] > 0.0
    for a, b in zip(off.poses, on.poses):
        assert a.refinement is None and b.refinement is not None
        rr = b.refinement
        assert rr.status in ("applied", "rejected", "skipped") and (rr.reason is None) == rr.applied
        assert rr.time_s > 0 and rr.wae_coarse == pytest.approx(a.wae)
        np.testing.assert_allclose(b.T_cam_from_obj, rr.T_cam_from_obj)
        if not rr.applied:
            np.testing.assert_allclose(b.T_cam_from_obj, a.T_cam_from_obj)
        T_gt, m = p["poses"][b.obj_id], p["meshes"][b.obj_id]
        e_off = mssd_of(a.T_cam_from_obj, T_gt, m.vertices) / m.diameter
        e_on = mssd_of(b.T_cam_from_obj, T_gt, m.vertices) / m.diameter
        assert e_off < 0.05 and e_on <= max(e_off, 0.02), (b.obj_id, e_off, e_on, rr)


def test_unknown_refiner_is_a_config_error(oracle_pipeline):
    with pytest.raises(ConfigError, match="unknown refiner 'gn'"):
        oracle_pipeline["make"]("gn")


# ---- the real LM-O image ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lmo_image(bop_root):
    from geo6dpose.bop import protocols
    from geo6dpose.bop.dataset import BopDataset

    ds = BopDataset(bop_root, "lmo")
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)]
    priors = protocols.build_priors(ds, "gt", targets=targets)[(2, 3)]
    return ds, priors, {g.obj_id: g for g in ds.gt(2, 3)}, ds.camera(2, 3).K, ds.depth(2, 3)


def test_real_lmo_perturbed_gt_poses_get_closer(lmo_image):
    """Real depth and GT masks; the WAE test uses oracle correspondences (the model points that
    project into the mask at GT). LM-O's GT is itself 2-6 mm (0.02-0.065 d) off this depth image,
    so ICP converges to the depth's pose, not GT's: the poses start 0.08-0.2 d off GT and must end
    closer on average and for most of them, none clearly worse. The eggbox (10) is the exception
    that keeps the margin: half hidden, its visible tray surface lets ICP turn ~11 degrees off GT
    at an equal fit (ICP started at GT ends 0.096 d away), so it stays at ~0.1 d; the invariant
    "a correct pose never becomes incorrect" is asserted on the synthetic scene, where GT and
    depth agree, and measured on the real image's pipeline poses in notebook 13."""
    from geo6dpose.bop.metrics import symmetry_transforms

    ds, priors, gts, Kr, depth = lmo_image
    rng = np.random.default_rng(0)
    rows = []
    for p in priors:
        g, info = gts[p.obj_id], ds.models_info[p.obj_id]
        if g.visib_fract < 0.5:
            continue
        d, ev, syms = info.diameter, ds.model_eval_points(p.obj_id), symmetry_transforms(info)
        mesh = ds.model(p.obj_id)
        pts, n = surface_samples(mesh.vertices, mesh.faces, 2000, seed=0)
        wp = ev[np.random.default_rng(0).choice(len(ev), min(1000, len(ev)), replace=False)]
        cloud = scene_cloud(p.mask, depth, Kr, 4000, seed=0)
        uv = np.rint(project(Kr, transform_points(g.T_cam_from_obj, wp))).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        corr = wp[inside][p.mask[uv[inside, 1], uv[inside, 0]]]

        def wae(T):
            return float(weighted_alignment_error(T[None], corr[None], np.ones((1, len(corr)), bool), cloud, wp,
                                                  p.mask, Kr)[0])

        got = 0
        while got < 4:
            T0 = perturb(g.T_cam_from_obj, rng, 10.0, 0.1 * d)
            e0 = mssd_of(T0, g.T_cam_from_obj, ev, syms) / d
            if not 0.08 <= e0 < 0.2:
                continue
            got += 1
            r = refine_pose(T0, pts, n, cloud, d, wae_of=wae, wae_coarse=wae(T0), check_points=wp)
            rows.append((p.obj_id, e0, mssd_of(r.T_cam_from_obj, g.T_cam_from_obj, ev, syms) / d, r.status))
    e0, e1 = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    print("\nobj MSSD/d before -> after")
    for r in rows:
        print(f"{r[0]:3d} {r[1]:.3f} -> {r[2]:.3f} {r[3]}")
    assert len({r[0] for r in rows}) >= 6
    assert np.mean(e1 < e0 - 1e-6) >= 0.75, rows  # most get closer ...
    assert np.mean(e1) < 0.6 * np.mean(e0), rows  # ... by a clear margin on average
    assert (e1 <= e0 + 0.02).all(), rows  # and none gets clearly worse
    good = np.array([r[0] != 10 for r in rows])
    assert not ((e0 < 0.1) & (e1 >= 0.1) & good).any(), rows
