"""Synthetic BOP data: procedural objects vs analytic geometry, BOP visibility on constructed
occlusions, written files vs re-rendered GT, the BOP readers, determinism."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
import trimesh

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.detections import load_cnos_detections
from geo6dpose.errors import ConfigError
from geo6dpose.mesh import Mesh, load_ply
from geo6dpose.render import Renderer
from geo6dpose.datagen.objects import (make_box, make_cylinder, make_torus, procedural_objects, procedural_texture,
                                       write_models)
from geo6dpose.datagen.synthetic import (SceneConfig, convex_polygons_overlap, detections_filename,
                                         generate_dataset, instance_gt)

SMALL = SceneConfig(n_scenes=1, images_per_scene=2, width=320, height=240, seed=3)


def _tex(seed=0):
    return procedural_texture(np.random.default_rng(seed), 64)


@pytest.mark.parametrize("mesh, volume, diameter", [
    (make_box((90.0, 60.0, 35.0), _tex()), 90 * 60 * 35, np.sqrt(90 ** 2 + 60 ** 2 + 35 ** 2)),
    # 64-gon cross-section: area = 32 r^2 sin(2 pi / 64)
    (make_cylinder(30.0, 80.0, _tex()), 32 * 30 ** 2 * np.sin(2 * np.pi / 64) * 80, np.hypot(60, 80)),
    (make_torus(40.0, 12.0, _tex()), None, 2 * (40 + 12)),
])
def test_procedural_objects_are_closed_outward_and_exact(mesh, volume, diameter):
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    signed = tm.volume
    assert signed > 0  # outward winding: the renderer's normals point out
    if volume is not None:
        assert signed == pytest.approx(volume, rel=1e-9)
    else:  # torus: polygonal approximation of 2 pi^2 R r^2 from inside
        assert 0.97 < signed / (2 * np.pi ** 2 * 40 * 12 ** 2) < 1.0
    assert mesh.diameter == pytest.approx(diameter, rel=1e-9)
    assert mesh.uv is not None and mesh.uv.min() >= 0 and mesh.uv.max() <= 1


def test_models_round_trip_through_ply(tmp_path):
    meshes = procedural_objects(0)
    write_models(tmp_path, meshes, {3: {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}})
    for obj_id, m in meshes.items():
        back = load_ply(tmp_path / f"obj_{obj_id:06d}.ply")
        np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-4)
        np.testing.assert_array_equal(back.faces, m.faces)
        np.testing.assert_allclose(back.uv, m.uv, atol=1e-6)
        np.testing.assert_array_equal(back.texture, m.texture)
    from geo6dpose.io import read_json

    info = read_json(tmp_path / "models_info.json")
    assert info["1"]["diameter"] == pytest.approx(np.sqrt(90 ** 2 + 60 ** 2 + 35 ** 2))
    assert info["3"]["symmetries_continuous"][0]["axis"] == [0, 0, 1]
    assert info["2"]["size_z"] == pytest.approx(110.0)
    assert len({m.texture.tobytes() for m in meshes.values()}) == 5  # distinct textures


def test_separating_axis_overlap():
    sq = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]])
    assert convex_polygons_overlap(sq, sq + 0.5)
    assert not convex_polygons_overlap(sq, sq + [1.5, 0])
    assert convex_polygons_overlap(sq, sq + [1.5, 0], margin=0.6)
    diamond = np.array([[2.2, 0.5], [1.7, 1.0], [1.2, 0.5], [1.7, 0.0]])  # AABBs overlap, shapes do not
    assert not convex_polygons_overlap(sq, diamond + [0.05, 0])


# ------------------------------------------------------------------------- BOP visibility

W, H = 200, 160
K = np.array([[200.0, 0, 99.5], [0, 200.0, 79.5], [0, 0, 1]])


def _pose(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def renderer():
    with Renderer(W, H) as r:
        yield r


def test_visib_fract_unoccluded_half_hidden_and_truncated(renderer):
    box = make_box((60.0, 60.0, 20.0), _tex())
    T = _pose((0, 0, 300))
    # Occluder: a plane 100 mm in front covering x < 0 (the left half of the box's face).
    occ = Mesh(np.array([[-500.0, -500, 0], [0, -500, 0], [0, 500, 0], [-500, 500, 0]]),
               np.array([[0, 2, 1], [0, 3, 2]]))
    T_occ = _pose((0, 0, 190))
    alone = renderer.render([box], T, K, depth_only=True).depth
    g1 = instance_gt(renderer, box, T, K, alone, alone, 15.0)
    assert g1.info["visib_fract"] == 1.0 and g1.info["px_count_all"] == g1.mask.sum() > 1000
    assert g1.info["px_count_valid"] == g1.info["px_count_all"]
    scene = renderer.render([box, occ], np.stack([T, T_occ]), K, depth_only=True).depth
    g2 = instance_gt(renderer, box, T, K, scene, scene, 15.0)
    assert g2.info["visib_fract"] == pytest.approx(0.5, abs=0.03)
    assert g2.info["px_count_visib"] == g2.mask_visib.sum()
    ys, xs = np.nonzero(g2.mask_visib)
    assert g2.info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
    # BOP visibility tolerance: an occluder within delta (10 mm in front) does not hide.
    near = renderer.render([box, occ], np.stack([T, _pose((0, 0, 280))]), K, depth_only=True).depth
    assert instance_gt(renderer, box, T, K, near, near, 15.0).info["visib_fract"] > 0.99
    # Truncation: a 60 mm square centred on the left image border (40 x 40 px at 300 mm); the 3x
    # canvas still counts all its pixels.
    square = Mesh(np.array([[-30.0, -30, 0], [30, -30, 0], [30, 30, 0], [-30, 30, 0]]),
                  np.array([[0, 2, 1], [0, 3, 2]]))
    x_edge = (-0.5 - K[0, 2]) / K[0, 0] * 300
    Tt = _pose((x_edge, 0, 300))
    d = renderer.render([square], Tt, K, depth_only=True).depth
    g3 = instance_gt(renderer, square, Tt, K, d, d, 15.0)
    assert g3.info["px_count_all"] == pytest.approx(1600, abs=81)
    assert g3.info["visib_fract"] == pytest.approx(0.5, abs=0.03)
    assert g3.info["bbox_obj"][0] < 0 and g3.info["bbox_visib"][0] == 0
    # Missing measurements: px_count_valid counts only pixels with written depth.
    holed = alone.copy()
    holed[:, : W // 2] = 0
    g4 = instance_gt(renderer, box, T, K, alone, holed, 15.0)
    assert g4.info["px_count_valid"] == pytest.approx(0.5 * g4.info["px_count_all"], rel=0.05)


# ------------------------------------------------------------------------- generated datasets

@pytest.fixture(scope="module")
def clean_ds(tmp_path_factory):
    cfg = dataclasses.replace(SMALL, depth_noise=None, detection_noise=None, rgb_noise_std=0.0)
    root = tmp_path_factory.mktemp("clean")
    generate_dataset(root, "synth-clean", None, cfg)
    return BopDataset(root, "synth-clean"), cfg


@pytest.fixture(scope="module")
def noisy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("noisy")
    generate_dataset(root, "synth", None, SMALL)
    return root


def _rerender(ds: BopDataset, scene_id, im_id, renderer):
    gts = ds.gt(scene_id, im_id)
    cam = ds.camera(scene_id, im_id)
    return gts, renderer.render([ds.model(g.obj_id) for g in gts], np.stack([g.T_cam_from_obj for g in gts]),
                                cam.K, width=cam.width, height=cam.height)


def test_clean_depth_matches_rerendered_gt(clean_ds):
    ds, cfg = clean_ds
    with Renderer(cfg.width, cfg.height) as r:
        for scene_id in ds.scene_ids:
            for im_id in ds.image_ids(scene_id):
                gts, res = _rerender(ds, scene_id, im_id, r)
                depth = ds.depth(scene_id, im_id)
                assert depth.shape == (cfg.height, cfg.width) and (depth > 0).mean() > 0.5  # table
                for g in gts:
                    mv = ds.mask_visib(scene_id, im_id, g.gt_index)
                    # Pixels visible both in the written mask and the re-render (the table behind
                    # and occluders within delta are not part of the objects-only re-render).
                    both = mv & res.mask(g.gt_index)
                    assert both.sum() >= 0.95 * mv.sum()
                    err = np.abs(depth[both] - res.depth[both])
                    assert err.max() <= cfg.depth_scale / 2 + 1e-3
                info = ds.gt_info(scene_id, im_id)
                for g, i in zip(gts, info):
                    mv = ds.mask_visib(scene_id, im_id, g.gt_index)
                    assert i["px_count_visib"] == mv.sum()
                    assert i["visib_fract"] == pytest.approx(i["px_count_visib"] / i["px_count_all"])
                    assert g.visib_fract == pytest.approx(i["visib_fract"])


def test_clean_detections_are_the_visible_masks(clean_ds):
    ds, _ = clean_ds
    dets = load_cnos_detections(ds.path / "detections" / detections_filename("synth-clean"))
    by_image = {}
    for d in dets:
        by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    for scene_id in ds.scene_ids:
        for im_id in ds.image_ids(scene_id):
            gts = ds.gt(scene_id, im_id)
            got = by_image[(scene_id, im_id)]
            masks = [ds.mask_visib(scene_id, im_id, g.gt_index) for g in gts]
            assert len(got) == sum(m.any() for m in masks)
            for d in got:
                assert d.score == 1.0
                assert any(np.array_equal(d.mask, m) for m in masks)


def test_noisy_dataset_reads_back_and_is_realistic(noisy_root):
    ds = BopDataset(noisy_root, "synth")
    assert ds.obj_ids == [1, 2, 3, 4, 5]
    assert ds.models_info[1].diameter == pytest.approx(np.sqrt(90 ** 2 + 60 ** 2 + 35 ** 2))
    targets = ds.targets()
    assert targets and all(t.inst_count >= 1 for t in targets)
    visib = [g.visib_fract for s in ds.scene_ids for i in ds.image_ids(s) for g in ds.gt(s, i)]
    assert min(visib) < 0.9  # clutter produces occlusion
    n_targets = sum(t.inst_count for t in targets)
    assert n_targets == sum(v >= SMALL.min_visib_fract for v in visib)
    with Renderer(SMALL.width, SMALL.height) as r:
        gts, res = _rerender(ds, 1, 0, r)
    depth = ds.depth(1, 0)
    fg = res.instance >= 0
    valid = fg & (depth > 0)
    assert 0.6 < valid.sum() / fg.sum() < 0.995  # holes and edge dropout remove some
    err = depth[valid] - res.depth[valid]
    assert 0.5 < np.median(np.abs(err)) < 3.0  # Kinect-like sigma of 1-2 mm
    rgb = ds.rgb(1, 0)
    assert rgb.shape == (SMALL.height, SMALL.width, 3) and rgb.std() > 10
    dets = load_cnos_detections(noisy_root / "synth" / "detections" / detections_filename("synth"))
    assert dets and all(0 < d.score <= 1 for d in dets)


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path, noisy_root):
    generate_dataset(tmp_path, "synth", None, SMALL)
    a, b = _digest(noisy_root / "synth"), _digest(tmp_path / "synth")
    assert a == b and len(a) > 20
    generate_dataset(tmp_path / "other", "synth", None, dataclasses.replace(SMALL, seed=4))
    c = _digest(tmp_path / "other" / "synth")
    assert c["test/000001/rgb/000000.png"] != a["test/000001/rgb/000000.png"]


def test_bop_models_folder_and_cli(tmp_path, shared_data, capsys):
    from data_scripts.make_synthetic import main

    rc = main(["--out", str(tmp_path), "--name", "lmosynth", "--scenes", "1", "--images-per-scene", "1",
               "--width", "160", "--height", "120", "--models", str(shared_data / "bop" / "lmo" / "models"),
               str(shared_data / "models_textured" / "hope_obj2")])
    assert rc == 0 and "wrote 1 images" in capsys.readouterr().out
    ds = BopDataset(tmp_path, "lmosynth")
    assert ds.obj_ids == [1, 2, 5, 6, 8, 9, 10, 11, 12]
    assert ds.models_info[10].symmetries_discrete.shape == (1, 4, 4)  # copied from LM-O
    assert ds.model(2).texture is not None  # the HOPE model keeps its texture
    assert main(["--out", str(tmp_path), "--name", "bad_name"]) == 2
    assert "bad_name" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        SceneConfig(objects_per_scene=(3, 2))
