"""Your own object: mesh -> ``onboard-mesh`` -> ``pose`` (CLI and Python API), and every bad-input message.

The scene: the textured HOPE model (``../shared/data/models_textured``) on a textured table,
rendered here at a known pose by the project's renderer with structured-light depth noise and
pixel noise (:func:`geo6dpose.own_object.render_example`), written as the files a user has: a
colour PNG, a 16-bit depth PNG in mm, a mask PNG and a camera JSON. One onboarding with the
weight-free classical backbone and a reduced template set (alpha 50, delta 90: 64 templates)
serves every test of the module.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from geo6dpose.bop.metrics import hull_points, mssd
from geo6dpose.cli import main

ALPHA, DELTA = "50", "90"  # N_V = floor(4 pi / alpha^2) * 360 / delta = 16 * 4 = 64 templates


def _hope(shared_data: Path) -> Path:
    return shared_data / "models_textured" / "hope_obj2" / "hope_000002.ply"


def _mssd_over_d(T_est, T_gt, mesh, d) -> float:
    e = mssd(T_est[:3, :3], T_est[:3, 3], T_gt[:3, :3], T_gt[:3, 3], hull_points(mesh.vertices), np.eye(4)[None])
    return float(e) / d


@pytest.fixture(scope="module")
def scene(shared_data, tmp_path_factory):
    """The files of one synthetic RGB-D view of the HOPE model and its ground truth."""
    from geo6dpose.io import write_json, write_png
    from geo6dpose.own_object import camera_json, load_mesh, render_example

    root = tmp_path_factory.mktemp("own_object")
    mesh, d = load_mesh(_hope(shared_data), "mm")
    v = render_example(mesh, distance_mm=500.0, elevation_deg=50.0, azimuth_deg=30.0, seed=0)
    H, W = v.mask.shape
    files = {"rgb": root / "rgb.png", "depth": root / "depth.png", "mask": root / "mask.png",
             "camera": root / "camera.json"}
    write_png(files["rgb"], v.rgb)
    write_png(files["depth"], np.clip(np.rint(v.depth), 0, 65535).astype(np.uint16))  # mm, scale 1
    write_png(files["mask"], v.mask.astype(np.uint8) * 255)
    write_json(files["camera"], camera_json(v.K, W, H, depth_scale=1.0))
    return {"root": root, "view": v, "mesh": mesh, "d": d, "files": files, "K": v.K}


@pytest.fixture(scope="module")
def database(scene, shared_data):
    """``geo6dpose onboard-mesh`` of the HOPE model (classical backbone, 64 templates)."""
    db = scene["root"] / "hope_db"
    rc = main(["onboard-mesh", "--mesh", str(_hope(shared_data)), "--units", "mm", "--out", str(db),
               "--backbone", "classical", "--alpha", ALPHA, "--delta", DELTA])
    assert rc == 0
    return db


def _pose_args(scene, db, out: Path, **over) -> list[str]:
    f = scene["files"]
    K = scene["K"]
    args = {"--templates": str(db), "--rgb": str(f["rgb"]), "--depth": str(f["depth"]), "--depth-scale": "1.0",
            "--K": f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--mask": str(f["mask"]), "--out": str(out)}
    args.update(over)
    argv = ["pose"]
    for k, v in args.items():
        if v is None:
            continue
        for x in (v if isinstance(v, list) else [v]):
            argv += [k, x]
    return argv


# ------------------------------------------------------------------------------ end to end


def test_cli_mesh_to_pose_recovers_gt(scene, database, capsys):
    out, overlay = scene["root"] / "pose.json", scene["root"] / "overlay.png"
    capsys.readouterr()
    assert main(_pose_args(scene, database, out, **{"--overlay": str(overlay)})) == 0
    printed = capsys.readouterr().out
    assert "mask.png: score" in printed and f"wrote {out}" in printed
    rec = json.loads(out.read_text())
    assert len(rec["poses"]) == 1
    p = rec["poses"][0]
    assert p["fallback"] is None and 0.5 < p["score"] <= 1.0
    T_mm, T_m = np.array(p["T_cam_from_obj_mm"]), np.array(p["T_cam_from_obj_m"])
    np.testing.assert_allclose(T_m[:3, 3] * 1000, T_mm[:3, 3])
    np.testing.assert_allclose(T_m[:3, :3], T_mm[:3, :3])
    err = _mssd_over_d(T_mm, scene["view"].T_cam_from_obj, scene["mesh"], scene["d"])
    print(f"MSSD = {err:.4f} d")
    assert err < 0.1
    assert rec["object"]["units"] == "mm" and abs(rec["object"]["diameter_mm"] - scene["d"]) < 1e-6
    assert {"load", "estimate", "total", "stages"} <= set(rec["timing_s"]) and rec["timing_s"]["stages"]["backbone"] > 0
    img = cv2.imread(str(overlay))
    assert img is not None and img.shape[:2] == scene["view"].mask.shape
    # the outline is drawn (yellow) around the object, not elsewhere
    yellow = (img[..., 2] > 200) & (img[..., 1] > 180) & (img[..., 0] < 80)
    ys, xs = np.nonzero(scene["view"].mask)
    near = np.zeros_like(yellow)
    near[max(ys.min() - 10, 0):ys.max() + 10, max(xs.min() - 10, 0):xs.max() + 10] = True
    assert yellow[near].sum() > 100 and yellow[~near].sum() < 0.05 * yellow.sum()


def test_onboard_mesh_rerun_reuses_database(scene, database, shared_data, capsys):
    before = (database / "object.json").stat().st_mtime_ns
    assert main(["onboard-mesh", "--mesh", str(_hope(shared_data)), "--units", "mm", "--out", str(database),
                 "--backbone", "classical", "--alpha", ALPHA, "--delta", DELTA]) == 0
    assert "reusing it" in capsys.readouterr().out
    assert (database / "object.json").stat().st_mtime_ns == before


def test_camera_json_and_several_masks(scene, database):
    """--camera instead of --K (depth scale from the file), two masks in one call."""
    out = scene["root"] / "pose2.json"
    f = scene["files"]
    assert main(_pose_args(scene, database, out, **{"--K": None, "--depth-scale": None, "--camera": str(f["camera"]),
                                                     "--mask": [str(f["mask"]), str(f["mask"])]})) == 0
    rec = json.loads(out.read_text())
    assert rec["depth_scale_mm_per_unit"] == 1.0 and len(rec["poses"]) == 2
    for p in rec["poses"]:
        assert _mssd_over_d(np.array(p["T_cam_from_obj_mm"]), scene["view"].T_cam_from_obj, scene["mesh"],
                            scene["d"]) < 0.1


def test_python_api(scene, database, shared_data, tmp_path):
    from geo6dpose import Geo6DPose, ObjectPose

    v = scene["view"]
    est = Geo6DPose.load(database)
    calls = []
    extract = est.backbone.extract
    est.backbone.extract = lambda x, **k: calls.append(len(x)) or extract(x, **k)
    pose = est.estimate(v.rgb, v.depth, v.K, v.mask)
    assert isinstance(pose, ObjectPose) and pose.T_cam_from_obj.shape == (4, 4) and pose.fallback is None
    assert _mssd_over_d(pose.T_cam_from_obj, v.T_cam_from_obj, scene["mesh"], scene["d"]) < 0.1
    np.testing.assert_allclose(pose.T_cam_from_obj_m[:3, 3], pose.t_mm / 1000)
    # several masks: one backbone pass, one pose each; depth in metres with depth_scale=1000
    calls.clear()
    poses = est.estimate(v.rgb, v.depth / 1000.0, v.K, [v.mask, v.mask], depth_scale=1000.0)
    assert calls == [2] and len(poses) == 2
    np.testing.assert_allclose(poses[0].T_cam_from_obj, pose.T_cam_from_obj, atol=1e-3)
    assert poses[0].timings_s is poses[1].timings_s or poses[0].timings_s == poses[1].timings_s
    img = est.overlay(v.rgb, v.K, pose, v.mask)
    assert img.shape == v.rgb.shape and (img != v.rgb).any()

    # from_mesh -> save -> load: a textured box given in metres, 10 templates at a 500 mm working distance
    from geo6dpose.datagen.objects import make_box, procedural_texture, write_ply

    box = make_box((0.09, 0.06, 0.035), procedural_texture(np.random.default_rng(0), 64))
    write_ply(tmp_path / "box_m.ply", box)
    small = Geo6DPose.from_mesh(tmp_path / "box_m.ply", units="m", backbone="classical", alpha_deg=90, delta_deg=180,
                                working_distance_mm=500.0, progress=False)
    assert small.database.num_templates == 10 and abs(small.diameter_mm - np.linalg.norm([90, 60, 35])) < 1e-3
    meta = small.database.meta
    if "scene_distance_mm" in meta["config"]:  # templates at the stated working distance
        assert meta["config"]["scene_distance_mm"] == 500.0 and abs(meta["template_distance_mm"] - 500.0) < 1e-6
    small.save(tmp_path / "db")
    again = Geo6DPose.load(tmp_path / "db")
    np.testing.assert_array_equal(np.asarray(again.database.descriptors), small.database.descriptors)
    assert again.mesh.texture is not None and np.allclose(again.mesh.vertices, small.mesh.vertices, atol=1e-3)
    assert isinstance(again.estimate(v.rgb, v.depth, v.K, v.mask), ObjectPose)


def test_api_errors_name_the_input(scene, database):
    from geo6dpose import Geo6DPose
    from geo6dpose.errors import Geo6DError

    v = scene["view"]
    est = Geo6DPose.load(database)
    cases = [
        ((v.rgb, v.depth, v.K, [v.mask, v.mask[:100]]), {}, "masks[1]: mask is 640x100, the image is 640x480"),
        ((v.rgb, v.depth, v.K, np.zeros_like(v.mask)), {}, "mask: empty mask"),
        ((v.rgb, v.depth[:, :320], v.K, v.mask), {}, "depth: depth is 320x480, the image is 640x480"),
        ((v.rgb, v.depth / 1000.0, v.K, v.mask), {}, "is the depth in metres?"),
        ((v.rgb, v.depth, v.K * [[1, 1, 3], [1, 1, 1], [1, 1, 1]], v.mask), {}, "K: principal point"),
        ((v.rgb, v.depth, v.K, v.mask), {"depth_scale": -1.0}, "depth_scale must be a positive number"),
    ]
    for args, kw, msg in cases:
        with pytest.raises(Geo6DError) as e:
            est.estimate(*args, **kw)
        assert msg in str(e.value) and "\n" not in str(e.value), str(e.value)


# ------------------------------------------------------------------------------ mesh formats and units


def _box_files(tmp_path: Path, size_mm=(90.0, 60.0, 35.0)) -> tuple[Path, Path]:
    """A textured box as OBJ (+ MTL + PNG) and GLB, exported by trimesh, in mm."""
    import trimesh
    from PIL import Image

    from geo6dpose.datagen.objects import make_box, procedural_texture

    box = make_box(size_mm, procedural_texture(np.random.default_rng(0), 64))
    vis = trimesh.visual.TextureVisuals(uv=box.uv, image=Image.fromarray(box.texture))
    tm = trimesh.Trimesh(box.vertices, box.faces, visual=vis, process=False)
    obj, glb = tmp_path / "box.obj", tmp_path / "box.glb"
    tm.export(obj)
    tm.export(glb)
    return obj, glb


def test_mesh_formats_and_diameter(tmp_path):
    from geo6dpose.mesh import mesh_diameter
    from geo6dpose.own_object import load_mesh

    obj, glb = _box_files(tmp_path)
    expect = float(np.linalg.norm([90.0, 60.0, 35.0]))
    for path in (obj, glb):
        mesh, d = load_mesh(path, "mm")
        assert abs(d - expect) < 1e-3, path
        assert mesh.texture is not None and mesh.uv is not None, path
    mesh_m, d_m = load_mesh(obj, "mm")
    assert abs(mesh_diameter(mesh_m.vertices) - mesh_m.diameter) < 1e-9  # same as Mesh.diameter


def _cli_error(argv, capsys) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_onboard_mesh_errors(tmp_path, shared_data, capsys):
    from geo6dpose.mesh import Mesh
    from geo6dpose.datagen.objects import write_ply

    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    metres = tmp_path / "box_in_metres.ply"
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.06, 0], [0, 0, 0.03]], float)
    write_ply(metres, Mesh(v, np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])))
    base = ["onboard-mesh", "--backbone", "classical", "--out", str(tmp_path / "db")]
    err = _cli_error(base + ["--mesh", str(bad), "--units", "mm"], capsys)
    assert str(bad) in err and "cannot read mesh" in err
    err = _cli_error(base + ["--mesh", str(tmp_path / "nope.obj"), "--units", "mm"], capsys)
    assert "nope.obj: mesh file not found" in err
    err = _cli_error(base + ["--mesh", str(metres), "--units", "mm"], capsys)
    assert str(metres) in err and "diameter 0.1166 mm is implausible for --units mm" in err and "pass --units m" in err
    err = _cli_error(base + ["--mesh", str(_hope(shared_data)), "--units", "m"], capsys)
    assert "diameter 153.9 m is implausible for --units m" in err and "pass --units mm" in err
    with pytest.raises(SystemExit):  # units are required: argparse refuses
        main(["onboard-mesh", "--mesh", str(metres), "--out", str(tmp_path / "db")])
    assert not (tmp_path / "db").exists()


def test_pose_errors(scene, tmp_path, capsys):
    """Bad inputs stop before the database loads, with one line naming the file at fault."""
    f, v = scene["files"], scene["view"]
    from geo6dpose.io import write_png

    H, W = v.mask.shape
    empty, small, small_depth = tmp_path / "empty.png", tmp_path / "small.png", tmp_path / "small_depth.png"
    write_png(empty, np.zeros((H, W), np.uint8))
    write_png(small, np.full((H // 2, W // 2), 255, np.uint8))
    write_png(small_depth, np.full((H // 2, W // 2), 500, np.uint16))
    metres = tmp_path / "depth_m.npy"
    np.save(metres, v.depth / 1000.0)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 1280, "height": 720}))
    db, out = str(tmp_path / "no_db"), tmp_path / "p.json"
    cases = [
        ({"--mask": str(empty)}, f"{empty}: empty mask"),
        ({"--mask": [str(f["mask"]), str(small)]}, f"{small}: mask is 320x240, the image is 640x480"),
        ({"--depth": str(small_depth)}, f"{small_depth}: depth is 320x240, the image is 640x480"),
        ({"--depth": str(metres)}, f"{metres}: median depth inside the mask is 0."),
        ({"--depth": str(f["rgb"])}, f"{f['rgb']}: depth must be a single-channel image"),
        ({"--K": "600,600,480,640"}, "--K: principal point (cx, cy) = (480, 640) lies outside the 640x480 image"),
        ({"--K": "600,600,320"}, "--K: expected four numbers fx,fy,cx,cy"),
        ({"--K": None, "--camera": str(cam)}, f"{cam}: is for a 1280x720 image, the image is 640x480"),
        ({"--rgb": str(tmp_path / "missing.png")}, "missing.png: file not found"),
        ({}, f"{db}: not found; create it with `geo6dpose onboard-mesh"),
        ({"--device": "cuda:7"}, "device 'cuda:7': no such CUDA device here"),
        ({"--device": "gpu"}, "device 'gpu': not a torch device"),
    ]
    for over, msg in cases:
        err = _cli_error(_pose_args(scene, db, out, **over), capsys)
        assert msg in err, (msg, err)
    assert "is the depth in metres? --depth-scale is mm per depth unit (1000 would give a median of 4" in \
        _cli_error(_pose_args(scene, db, out, **{"--depth": str(metres)}), capsys)
    assert not out.exists()
