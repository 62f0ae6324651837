"""Templates and the template database against geometry that does not depend on them."""
import numpy as np
import pytest
import torch
import trimesh

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.features.patches import foreground_patches, patch_centres, patch_points
from geo6dpose.features.pca import fit_pca
from geo6dpose.geometry import backproject, invert_transform, transform_points
from geo6dpose.onboarding.database import TemplateDatabase
from geo6dpose.onboarding.onboard import onboard_dataset, onboard_object
from geo6dpose.onboarding.templates import model_centre, render_templates, template_camera, template_poses
from geo6dpose.render import Renderer
from geo6dpose.datagen.objects import procedural_objects

from oracle import OracleBackbone, oracle_onboarding

CAM = CameraIntrinsics(np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]]), 640, 480)


@pytest.fixture(scope="module")
def box():
    return procedural_objects(0)[1]


@pytest.fixture(scope="module")
def views(box):
    K_R = template_camera(CAM, 420)
    poses = template_poses(box, box.diameter, K_R, 45, 60, 336.0)
    with Renderer(420, 420) as r:
        return K_R, list(render_templates(box, poses[::7], K_R, r, supersample=2))


def test_object_fits_and_sits_on_the_axis(box, views):
    K_R, vs = views
    for v in vs:
        ys, xs = np.nonzero(v.mask)
        assert xs.min() > 0 and ys.min() > 0 and xs.max() < 419 and ys.max() < 419  # never cropped
        # the model's bounding-box centre is on the optical axis at z = f d / d_px ...
        centre_cam = v.T_cam_from_obj[:3, :3] @ model_centre(box) + v.T_cam_from_obj[:3, 3]
        np.testing.assert_allclose(centre_cam[:2], 0.0, atol=1e-9)
        assert centre_cam[2] == pytest.approx(K_R.f_mean * box.diameter / 336.0, rel=1e-12)
        # ... so it projects to the principal point, and the rendered object is centred around it
        np.testing.assert_allclose(K_R.K[:2, 2], (419 / 2, 419 / 2))
        box_centre = np.array([xs.min() + xs.max(), ys.min() + ys.max()]) / 2
        assert np.all(np.abs(box_centre - 419 / 2) < 0.1 * 336), box_centre


def test_template_xyz_lies_on_the_model_surface(box, views):
    _, vs = views
    from scipy.spatial import cKDTree

    tm = trimesh.Trimesh(box.vertices, box.faces, process=False)
    surface = cKDTree(trimesh.sample.sample_surface(tm, 300_000, seed=0)[0])  # ~0.3 mm spacing
    for v in vs[:4]:
        pts_cam = v.xyz[v.mask]
        pts_obj = transform_points(invert_transform(v.T_cam_from_obj), pts_cam.astype(np.float64))
        dist, _ = surface.query(pts_obj[np.random.default_rng(0).choice(len(pts_obj), 2000, replace=False)])
        assert dist.mean() < 1.0, dist.mean()


def test_patch_centres_agree_with_rendered_depth(views):
    K_R, vs = views
    uv = patch_centres(30, 14)
    for v in vs[:4]:
        fg = foreground_patches(v.mask, 30, 14)
        pts = patch_points(v.xyz, fg, 30, 14)[fg]
        # the same centres back-projected from the depth at the 2x2 centre pixels
        z = np.stack([v.depth[(uv[fg, 1] + dv).astype(int), (uv[fg, 0] + du).astype(int)]
                      for dv in (-0.5, 0.5) for du in (-0.5, 0.5)]).mean(0)
        ref = backproject(K_R.K, uv[fg] + 0.5, z)  # renderer samples pixel u at u + 0.5 (BOP convention)
        assert np.abs(pts - ref).max() < 1.0


def test_pca_is_seeded_and_deterministic(rng):
    x = rng.normal(size=(5000, 40)).astype(np.float32) @ rng.normal(size=(40, 40)).astype(np.float32)
    a, b = fit_pca(x, 16, seed=3, max_samples=2000), fit_pca(x, 16, seed=3, max_samples=2000)
    assert np.array_equal(a.components, b.components)
    full = fit_pca(x, 16)
    # components span the top-16 eigenvectors of the covariance
    evals, evecs = np.linalg.eigh(np.cov(x.T.astype(np.float64)))
    proj = np.abs(full.components.T @ evecs[:, ::-1][:, :16])
    assert np.allclose(np.linalg.svd(proj)[1], 1, atol=1e-3)
    y = full.project(torch.from_numpy(x[:10]))
    assert y.shape == (10, 16) and torch.allclose(y.norm(dim=-1), torch.ones(10))


def test_database_round_trip(tmp_path, box):
    with Renderer(420, 420) as r:
        db = onboard_object(box, 1, box.diameter, CAM, oracle_onboarding(), OracleBackbone(), r, progress=False)
    assert db.num_templates == 120 and (db.counts() > 20).all()
    folder = db.save(tmp_path / "obj_000001")
    back = TemplateDatabase.load(folder)
    for name in ("descriptors", "points_cam", "offsets", "T_cam_from_obj", "K_R", "patch_index"):
        assert np.array_equal(np.asarray(getattr(back, name)), getattr(db, name)), name
    assert back.meta["config_hash"] == db.meta["config_hash"]
    pad = back.padded()
    assert pad.descriptors.shape[:2] == pad.valid.shape == (120, int(db.counts().max()))
    assert int(pad.valid.sum()) == len(db.descriptors)
    # padded model-frame points map back onto the template camera points
    i = 5
    T = torch.from_numpy(db.T_cam_from_obj[i]).float()
    n = int(db.counts()[i])
    back_cam = pad.points_model[i, :n] @ T[:3, :3].T + T[:3, 3]
    assert torch.allclose(back_cam, pad.points_cam[i, :n], atol=1e-3)
    assert back.storage_bytes() == db.storage_bytes() > 0


def test_incomplete_database_gives_clear_error(tmp_path, box):
    from geo6dpose.errors import DataError

    (tmp_path / "obj_000001").mkdir()
    with pytest.raises(DataError, match="meta.json"):
        TemplateDatabase.load(tmp_path / "obj_000001")


def test_onboard_dataset_caches_and_rejects_unknown_objects(tmp_path, bop_root):
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.errors import ConfigError

    ds = BopDataset(bop_root, "lmo")
    cfg = oracle_onboarding(alpha=90.0, delta=180.0)  # 1 direction x 2 in-plane = tiny
    logs = []
    first = onboard_dataset(ds, [5], cfg, tmp_path, backbone=OracleBackbone(), progress=False, log=logs.append)
    again = onboard_dataset(ds, [5], cfg, tmp_path, backbone=OracleBackbone(), progress=False, log=logs.append)
    assert first == again and sum("onboarding" in l for l in logs) == 1
    with pytest.raises(ConfigError, match="unknown object"):
        onboard_dataset(ds, [99], cfg, tmp_path, backbone=OracleBackbone(), progress=False)


# --- feature dtype in the config, render-ahead thread, float16 PCA --------------------------

def test_feature_dtype_is_a_config_field_and_keeps_float32_keys():
    from dataclasses import replace

    from geo6dpose.config import config_hash, to_dict
    from geo6dpose.onboarding.onboard import hashed_config, onboarding_key

    cfg = oracle_onboarding()
    # the float32 key is the one computed before the field existed (the dict without it)
    legacy = {k: v for k, v in to_dict(cfg).items() if k != "feature_dtype"}
    assert onboarding_key(cfg, CAM, "lmo") == config_hash({"onboarding": legacy, "f": round(CAM.f_mean, 6),
                                                           "dataset": "lmo"})
    bf = replace(cfg, feature_dtype="bfloat16")
    assert onboarding_key(bf, CAM, "lmo") != onboarding_key(cfg, CAM, "lmo")
    # the former keyword and the field name the same cache
    assert onboarding_key(cfg, CAM, "lmo", feature_dtype="bfloat16") == onboarding_key(bf, CAM, "lmo")
    assert hashed_config(bf)["feature_dtype"] == "bfloat16" and "feature_dtype" not in hashed_config(cfg)


def test_cli_onboard_has_feature_dtype_flag():
    from geo6dpose.cli import build_parser

    a = build_parser().parse_args(["onboard", "--dataset", "lmo", "--out", "x", "--feature-dtype", "bfloat16"])
    assert a.feature_dtype == "bfloat16"
    assert build_parser().parse_args(["onboard", "--dataset", "lmo", "--out", "x"]).feature_dtype == "float32"


def test_render_ahead_gives_the_same_database_and_frees_the_renderer(box):
    # prefetch=None would pick False here (CPU backbone): both ways forced
    from geo6dpose.config import config_hash, to_dict

    cfg = oracle_onboarding(alpha=90.0, delta=120.0)
    with Renderer(420, 420) as r:
        a = onboard_object(box, 1, box.diameter, CAM, cfg, OracleBackbone(), r, batch_size=3, prefetch=True,
                           progress=False)
        b = onboard_object(box, 1, box.diameter, CAM, cfg, OracleBackbone(), r, batch_size=3, prefetch=False,
                           progress=False)
        # the calling thread renders again after the render thread is done
        assert r.render([box], a.T_cam_from_obj[:1], a.K_R).mask(0).any()
    for name in ("descriptors", "points_cam", "patch_index", "offsets"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    legacy = {k: v for k, v in to_dict(cfg).items() if k != "feature_dtype"}  # float32: the former hash
    assert a.meta["config_hash"] == b.meta["config_hash"] == config_hash(legacy)


def test_render_thread_errors_reach_the_caller(box):
    with Renderer(420, 420) as r:
        real = r.render

        def fail_third(*args, _n=[0], **kw):
            _n[0] += 1
            if _n[0] == 3:
                raise RuntimeError("render failed in the thread")
            return real(*args, **kw)

        r.render = fail_third
        with pytest.raises(RuntimeError, match="in the thread"):
            onboard_object(box, 1, box.diameter, CAM, oracle_onboarding(alpha=90.0, delta=120.0), OracleBackbone(), r,
                           batch_size=2, prefetch=True, progress=False)
        r.render = real  # the thread released the context: this thread renders again
        assert r.render([box], _front(box)[None], template_camera(CAM, 420).K).depth.max() > 0


def _front(box):
    T = np.eye(4)
    T[2, 3] = 3 * box.diameter
    return T


def test_pca_on_float16_descriptors_matches_float32(rng):
    x16 = (rng.normal(size=(20000, 24)) @ rng.normal(size=(24, 24))).astype(np.float16)
    a, b = fit_pca(x16, 8), fit_pca(x16.astype(np.float32), 8)
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-6)
    np.testing.assert_allclose(np.abs(a.components.T @ b.components), np.eye(8), atol=1e-5)
    ya = a.project(torch.from_numpy(x16))  # float16 in: float32 chunks
    yb = a.project(torch.from_numpy(x16.astype(np.float32)))
    assert ya.dtype == torch.float32 and torch.allclose(ya, yb, atol=1e-6)
    mean_t, comp_t = a.tensors("cpu")
    assert a.tensors("cpu")[1] is comp_t  # made once per device
