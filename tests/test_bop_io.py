"""BOP data layer: datasets, result CSVs and CNOS detections, checked against independent readers.

Oracles: the raw JSON (``json``), PIL for image bytes, the model's own projection for the pose
layout (``bbox_obj`` of scene_gt_info is BOP's projected-model box), a bop_toolkit-style per-row
``float()`` parse for the CSV, pycocotools' own encoder for RLE, hand-counted run lengths.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from geo6dpose.bop.dataset import BopDataset, DATASET_SPECS, dataset_spec
from geo6dpose.bop.detections import (Detection, load_cnos_detections, mask_to_rle, rle_to_mask,
                                      save_cnos_detections)
from geo6dpose.bop.results import (PoseEstimate, ResultTable, parse_result_filename,
                                   read_results_csv, result_filename, write_results_csv)
from geo6dpose.errors import ConfigError, DataError, Geo6DError
from geo6dpose.geometry import project, transform_points

LMO_SCENE = 2
LMO_IMAGE = 3
COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def _one_line_error(excinfo, *needles: str) -> str:
    msg = str(excinfo.value)
    assert isinstance(excinfo.value, Geo6DError) and "\n" not in msg
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


@pytest.fixture(scope="module")
def lmo(bop_root) -> BopDataset:
    return BopDataset(bop_root, "lmo", "test")


@pytest.fixture(scope="module")
def lmo_scene_dir(bop_root) -> Path:
    return bop_root / "lmo" / "test" / f"{LMO_SCENE:06d}"


# ---- real LM-O ---------------------------------------------------------------------------------


def test_lmo_camera_rgb_and_depth_in_mm(lmo, lmo_scene_dir):
    raw = json.loads((lmo_scene_dir / "scene_camera.json").read_text())[str(LMO_IMAGE)]
    cam = lmo.camera(LMO_SCENE, LMO_IMAGE)
    np.testing.assert_array_equal(cam.K, np.array(raw["cam_K"]).reshape(3, 3))
    assert (cam.width, cam.height) == (640, 480)
    assert lmo.depth_scale(LMO_SCENE, LMO_IMAGE) == raw["depth_scale"]

    depth = lmo.depth(LMO_SCENE, LMO_IMAGE)
    depth_raw = np.asarray(Image.open(lmo_scene_dir / "depth" / f"{LMO_IMAGE:06d}.png"))
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    np.testing.assert_array_equal(depth, depth_raw.astype(np.float32) * raw["depth_scale"])
    valid = depth[depth > 0]
    assert 300 < np.median(valid) < 2000  # a tabletop scene about a metre away, in mm

    rgb = lmo.rgb(LMO_SCENE, LMO_IMAGE)
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, np.asarray(Image.open(lmo_scene_dir / "rgb" / "000003.png").convert("RGB")))

    assert len(lmo.image_ids(LMO_SCENE)) == 200 and lmo.scene_ids == [LMO_SCENE]
    assert lmo.depth_path(LMO_SCENE, LMO_IMAGE) == lmo_scene_dir / "depth" / "000003.png"
    assert lmo.depth(LMO_SCENE, 8) is None  # listed in scene_camera, no pixels shipped
    assert lmo.depth_path(LMO_SCENE, 8) is None and lmo.image_path(LMO_SCENE, 8) is None
    assert lmo.mask_visib(LMO_SCENE, LMO_IMAGE, 0) is None


def test_lmo_gt_image3_matches_projected_model_boxes(lmo, lmo_scene_dir):
    gts = lmo.gt(LMO_SCENE, LMO_IMAGE)
    raw_gt = json.loads((lmo_scene_dir / "scene_gt.json").read_text())[str(LMO_IMAGE)]
    raw_info = json.loads((lmo_scene_dir / "scene_gt_info.json").read_text())[str(LMO_IMAGE)]
    assert len(gts) == 8 and lmo.has_gt
    assert [g.obj_id for g in gts] == [1, 5, 6, 8, 9, 10, 11, 12]
    assert [g.gt_index for g in gts] == list(range(8))
    K = lmo.camera(LMO_SCENE, LMO_IMAGE).K
    for g, r, info in zip(gts, raw_gt, raw_info):
        np.testing.assert_array_equal(g.T_cam_from_obj[:3, :3], np.reshape(r["cam_R_m2c"], (3, 3)))
        assert g.visib_fract == info["visib_fract"] and g.bbox_visib == tuple(info["bbox_visib"])
        # BOP's bbox_obj is the box of the model rendered with this pose: a row-major R and a
        # translation in mm put the projected vertices in the same box (to the pixel raster).
        uv = project(K, transform_points(g.T_cam_from_obj, lmo.model_eval_points(g.obj_id)))
        x, y, w, h = info["bbox_obj"]
        np.testing.assert_allclose([uv[:, 0].min(), uv[:, 1].min()], [x, y], atol=2.0)
        np.testing.assert_allclose([uv[:, 0].max(), uv[:, 1].max()], [x + w, y + h], atol=2.0)


def test_lmo_targets_and_models_info(lmo, bop_root):
    targets = lmo.targets()
    raw = json.loads((bop_root / "lmo" / "test_targets_bop19.json").read_text())
    assert len(targets) == 1445 == len(raw)
    assert sum(t.inst_count for t in targets) == sum(r["inst_count"] for r in raw)
    assert (targets[0].scene_id, targets[0].im_id, targets[0].obj_id) == (2, 3, 1)
    assert {t.obj_id for t in targets} == set(lmo.obj_ids) == {1, 5, 6, 8, 9, 10, 11, 12}

    info = lmo.models_info
    raw_info = json.loads((bop_root / "lmo" / "models" / "models_info.json").read_text())
    np.testing.assert_array_equal(info[10].symmetries_discrete,
                                  np.reshape(raw_info["10"]["symmetries_discrete"], (1, 4, 4)))
    assert info[1].symmetries_discrete.shape == (0, 4, 4) and info[1].symmetries_continuous == ()
    np.testing.assert_array_equal(info[1].bbox_size, [raw_info["1"][f"size_{a}"] for a in "xyz"])
    # diameter of models_info = largest vertex distance of the mesh (independent computation)
    assert info[1].diameter == pytest.approx(lmo.model(1).diameter, rel=1e-3)
    assert lmo.model(1) is lmo.model(1)  # cached


def test_lmo_unknown_ids_are_one_line_errors(lmo, bop_root):
    with pytest.raises(ConfigError) as e:
        lmo.model(2)
    _one_line_error(e, "unknown object id 2")
    with pytest.raises(DataError) as e:
        lmo.camera(LMO_SCENE, 1)
    _one_line_error(e, "image 1", "scene_camera.json")
    with pytest.raises(DataError) as e:
        lmo.gt(7, 3)
    _one_line_error(e, "scene 7")
    with pytest.raises(ConfigError) as e:
        BopDataset(bop_root, "nosuchset")
    _one_line_error(e, "nosuchset")
    with pytest.raises(DataError) as e:
        BopDataset(bop_root, "lmo", "val")
    _one_line_error(e, "split 'val'")


# ---- result CSV ---------------------------------------------------------------------------------


def _bop_toolkit_style_parse(path: Path) -> dict[str, np.ndarray]:
    """What bop_toolkit's load_bop_results does, row by row with int() and float()."""
    rows = path.read_text().splitlines()[1:]
    cols = {k: [] for k in COLUMNS}
    for line in rows:
        e = line.split(",")
        assert len(e) == 7
        for k, v in zip(COLUMNS, e):
            cols[k].append(int(v) if k.endswith("id") else [float(x) for x in v.split()])
    return {k: np.array(v, dtype=np.int64 if k.endswith("id") else np.float64).squeeze(-1)
            if k in ("score", "time") else np.array(v) for k, v in cols.items()}


@pytest.mark.parametrize("name", ["gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv",
                                  "cnos-fastsammegapose_lmo-test_16ab01bd-f020-4194-9750-d42fc7f875d2.csv"])
def test_real_result_csv_round_trip_is_bit_exact(shared_data, tmp_path, name):
    src = shared_data / "bop_results" / name
    table = read_results_csv(src)
    ref = _bop_toolkit_style_parse(src)
    assert len(table) == len(ref["scene_id"])
    for k in COLUMNS:
        np.testing.assert_array_equal(getattr(table, k).reshape(len(table), -1),
                                      ref[k].reshape(len(table), -1), err_msg=k)
    out = tmp_path / result_filename("geo6dpose", "lmo", "test")
    write_results_csv(out, table.rows())
    back = read_results_csv(out)
    for k in COLUMNS:
        assert getattr(back, k).dtype == getattr(table, k).dtype
        np.testing.assert_array_equal(getattr(back, k), getattr(table, k), err_msg=k)
    lines = out.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert all(len(ln.split(",")) == 7 for ln in lines)
    assert parse_result_filename(out.name) == ("geo6dpose", "lmo", "test")


def test_real_gt_csv_has_1445_rows_and_matches_scene_gt(shared_data, lmo):
    table = read_results_csv(shared_data / "bop_results" / "gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv")
    assert len(table) == 1445
    sel = np.flatnonzero(table.im_id == LMO_IMAGE)
    gts = {g.obj_id: g.T_cam_from_obj for g in lmo.gt(LMO_SCENE, LMO_IMAGE)}
    assert sorted(table.obj_id[sel]) == sorted(gts)
    for i in sel:
        np.testing.assert_allclose(table.R[i], gts[table.obj_id[i]][:3, :3], atol=1e-7)
        np.testing.assert_allclose(table.t[i], gts[table.obj_id[i]][:3, 3], atol=1e-6)


@pytest.mark.parametrize("name,expected", [
    ("gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv", ("gt-pbrreal-rgb-mmodel", "lmo", "test")),
    ("cnos-fastsammegapose_lmo-test_16ab01bd.csv", ("cnos-fastsammegapose", "lmo", "test")),
    ("m_tless-test-primesense.csv", ("m", "tless", "test")),
    ("/some/dir/geo6d-dinov2_ycbv-test.csv", ("geo6d-dinov2", "ycbv", "test")),
])
def test_parse_result_filename(name, expected):
    assert parse_result_filename(name) == expected


@pytest.mark.parametrize("name", ["method.csv", "method_lmo.csv", "_lmo-test.csv", "m_-test.csv"])
def test_parse_result_filename_rejects_what_bop_toolkit_cannot_parse(name):
    with pytest.raises(DataError) as e:
        parse_result_filename(name)
    _one_line_error(e, name, "METHOD_DATASET-SPLIT")


def test_result_filename_rejects_underscores():
    assert result_filename("geo6d-wae", "lmo", "test") == "geo6d-wae_lmo-test.csv"
    with pytest.raises(ConfigError) as e:
        result_filename("geo6d_wae", "lmo", "test")
    _one_line_error(e, "geo6d_wae")


R_OK = "1 0 0 0 1 0 0 0 1"
GOOD = f"2,3,1,0.9,{R_OK},1 2 3,0.5"


@pytest.mark.parametrize("body,needles", [
    ([GOOD, "2,3,5,0.9,1 0 0 0 1 0 0 0 1,1 2 3"], ["line 3", "6 comma-separated fields"]),
    ([GOOD, f"2,3,5,nan,{R_OK},1 2 3,0.5"], ["line 3", "'score'", "not finite"]),
    ([GOOD, f"2,3,5,0.9,{R_OK},1 nan 3,0.5"], ["line 3", "'t'", "not finite"]),
    ([GOOD, f"2,3,5,0.9,{R_OK},1 2 3,0.9"], ["line 3", "'time'", "scene 2 image 3"]),
    ([GOOD, "2,3,5,0.9,2 0 0 0 1 0 0 0 1,1 2 3,0.5"], ["line 3", "'R'", "not a rotation"]),
    ([GOOD, "2,3,5,0.9,-1 0 0 0 1 0 0 0 1,1 2 3,0.5"], ["line 3", "'R'", "not a rotation"]),
    ([GOOD, "2,3,5,0.9,1 0 0 0 1 0 0 0,1 2 3,0.5"], ["line 3", "'R'", "8 numbers"]),
    ([GOOD, f"2.5,3,5,0.9,{R_OK},1 2 3,0.5"], ["line 3", "'scene_id'", "integer"]),
    ([GOOD, f"2,3,5,high,{R_OK},1 2 3,0.5"], ["line 3", "'score'", "number"]),
    ([GOOD, ""], ["line 3", "1 comma-separated fields"]),
])
def test_bad_result_csv_names_line_and_field(tmp_path, body, needles):
    path = tmp_path / "m_lmo-test.csv"
    path.write_text("\n".join(["scene_id,im_id,obj_id,score,R,t,time"] + body) + "\n")
    with pytest.raises(DataError) as e:
        read_results_csv(path)
    _one_line_error(e, path.name, *needles)


def test_result_csv_semantics_of_bop_toolkit(tmp_path):
    # no header: line 1 is data (bop_toolkit only skips a line that contains the header)
    p = tmp_path / "a.csv"
    p.write_text(GOOD + "\n" + f"2,3,5,0.8,{R_OK},4 5 6,0.5004")  # times equal to 1 ms; no final newline
    t = read_results_csv(p)
    assert len(t) == 2 and t.obj_id.tolist() == [1, 5] and t.t[1].tolist() == [4, 5, 6]
    p.write_text(GOOD + "\n" + f"2,3,5,0.8,{R_OK},4 5 6,0.7")
    with pytest.raises(DataError) as e:
        read_results_csv(p)
    _one_line_error(e, "line 2", "'time'")
    p.write_text("scene_id,im_id,obj_id,score,R,t\n" + GOOD)
    with pytest.raises(DataError) as e:
        read_results_csv(p)
    _one_line_error(e, "line 1", "header")
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    empty = read_results_csv(p)
    assert len(empty) == 0 and empty.R.shape == (0, 3, 3) and empty.t.shape == (0, 3)
    with pytest.raises(DataError) as e:
        read_results_csv(tmp_path / "missing.csv")
    _one_line_error(e, "missing.csv", "not found")


def test_write_results_checks_times_and_keeps_unknown_time(tmp_path, rng):
    from scipy.spatial.transform import Rotation

    R = Rotation.random(3, random_state=0).as_matrix()
    est = [PoseEstimate(1, 7, o, float(s), R[o], rng.normal(size=3) * 100, -1.0)
           for o, s in zip(range(3), rng.random(3))]
    p = tmp_path / "m_synth-test.csv"
    write_results_csv(p, est)
    back = read_results_csv(p).rows()
    assert [b.time for b in back] == [-1.0] * 3
    for a, b in zip(est, back):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
        assert a.score == b.score
    bad = est[:2] + [PoseEstimate(1, 7, 2, 0.5, R[2], np.zeros(3), 3.0)]
    with pytest.raises(DataError) as e:
        write_results_csv(p, bad)
    _one_line_error(e, "estimate 2", "'time'")
    assert len(read_results_csv(p)) == 3  # atomic: the failed write left the old file intact
    table = ResultTable.from_estimates(est)
    assert len(table) == 3 and table.R.shape == (3, 3, 3)


# ---- CNOS detections ----------------------------------------------------------------------------


HAND_MASK = np.array([[0, 1, 1, 0],
                      [0, 1, 0, 0],
                      [1, 1, 0, 1]], dtype=bool)
# column-major: col0 = 0 0 1, col1 = 1 1 1, col2 = 1 0 0, col3 = 0 0 1
HAND_COUNTS = [2, 5, 4, 1]


def test_rle_encoding_matches_hand_counts_and_pycocotools():
    from pycocotools import mask as mask_utils

    rle = mask_to_rle(HAND_MASK)
    assert rle == {"counts": HAND_COUNTS, "size": [3, 4]}
    assert mask_to_rle(~HAND_MASK)["counts"][0] == 0  # a mask starting with 1 starts with 0 zeros
    np.testing.assert_array_equal(rle_to_mask(rle), HAND_MASK)
    compressed = mask_utils.encode(np.asfortranarray(HAND_MASK.astype(np.uint8)))
    # our uncompressed runs, compressed by pycocotools, equal pycocotools' own encoding
    assert mask_utils.frPyObjects(rle, 3, 4)["counts"] == compressed["counts"]
    np.testing.assert_array_equal(rle_to_mask({"counts": compressed["counts"].decode(), "size": [3, 4]}),
                                  HAND_MASK)


def test_compressed_strings_parse_to_pycocotools_runs(rng):
    from pycocotools import mask as mask_utils

    from geo6dpose.bop.detections import _string_to_counts

    for shape, p in [((1, 1), 0.5), ((7, 5), 0.3), ((120, 90), 0.02), ((60, 80), 0.9)]:
        m = rng.random(shape) < p
        if shape == (60, 80):
            m[:, 10:70] = True  # long runs need multi-char (and delta-coded) numbers
        runs = mask_to_rle(m)["counts"]
        string = mask_utils.frPyObjects(mask_to_rle(m), *shape)["counts"].decode()
        assert _string_to_counts(string) == runs
    s = mask_utils.encode(np.asfortranarray(HAND_MASK.astype(np.uint8)))["counts"].decode()
    with pytest.raises(DataError) as e:  # claims a larger mask than the runs cover
        rle_to_mask({"counts": s, "size": [4, 4]}, "x.json", "detection 7 segmentation")
    _one_line_error(e, "x.json", "detection 7", "sum to 12", "16")
    with pytest.raises(DataError) as e:  # a continuation bit with nothing after it
        rle_to_mask({"counts": "a", "size": [3, 4]}, "x.json")
    _one_line_error(e, "truncated")


def test_detections_round_trip_both_rle_forms(tmp_path, rng):
    from pycocotools import mask as mask_utils

    masks = [rng.random((48, 64)) > 0.6, np.zeros((48, 64), bool), np.ones((48, 64), bool)]
    dets = [Detection(2, 3 + i, 1 + i, float(rng.random()), np.array([1.5, 2.0, 30.0, 20.25]), m, 0.25)
            for i, m in enumerate(masks)]
    path = tmp_path / "cnos.json"
    save_cnos_detections(path, dets)
    raw = json.loads(path.read_text())
    assert set(raw[0]) == {"scene_id", "image_id", "category_id", "bbox", "score", "time", "segmentation"}
    assert isinstance(raw[0]["segmentation"]["counts"], list)
    back = load_cnos_detections(path)
    for a, b in zip(dets, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.bbox_xywh, b.bbox_xywh)
        np.testing.assert_array_equal(a.mask, b.mask)
        assert b.mask.dtype == bool and b.mask.flags.c_contiguous
    # the same file with pycocotools-compressed string counts decodes to the same masks
    for e, m in zip(raw, masks):
        e["segmentation"]["counts"] = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))["counts"].decode()
    path2 = tmp_path / "cnos_compressed.json.gz"
    import gzip
    path2.write_bytes(gzip.compress(json.dumps(raw).encode()))
    for a, b in zip(dets, load_cnos_detections(path2)):
        np.testing.assert_array_equal(a.mask, b.mask)
    only = load_cnos_detections(path, images=[(2, 4)])
    assert [d.obj_id for d in only] == [2]


@pytest.mark.parametrize("mutate,needles", [
    (lambda e: e.pop("score"), ["detection 0", "'score'"]),
    (lambda e: e["segmentation"].update(counts=[1, 2]), ["detection 0", "sum to 3"]),
    (lambda e: e.update(bbox=[1, 2, 3]), ["detection 0", "'bbox'"]),
    (lambda e: e.update(image_id="3"), ["detection 0", "'image_id'", "integer"]),
])
def test_bad_detections_are_one_line_errors(tmp_path, mutate, needles):
    entry = {"scene_id": 2, "image_id": 3, "category_id": 1, "bbox": [0, 0, 4, 3], "score": 0.5,
             "time": 0.1, "segmentation": mask_to_rle(HAND_MASK)}
    mutate(entry)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps([entry]))
    with pytest.raises(DataError) as e:
        load_cnos_detections(path)
    _one_line_error(e, "bad.json", *needles)


# ---- fabricated datasets: gray ITODD-like, T-LESS split type, synthetic names ---------------------


def _write_box_ply(path: Path, extents) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=extents)
    box.export(path)
    return np.asarray(box.vertices)


def _make_dataset(root: Path, name: str, split_dir: str, size_wh, *, gray: bool, ext: str,
                  depth_ext: str = ".png", depth_scale: float = 0.1, with_gt: bool = True,
                  eval_models: bool = False) -> dict:
    """One scene (id 1) with images 0 and 5 at ``size_wh``; returns what was written."""
    rng = np.random.default_rng(0)
    w, h = size_wh
    ds = root / name
    _write_box_ply(ds / "models" / "obj_000003.ply", (10, 20, 30))
    info = {"3": {"diameter": float(np.sqrt(10 ** 2 + 20 ** 2 + 30 ** 2)), "min_x": -5, "min_y": -10,
                  "min_z": -15, "size_x": 10, "size_y": 20, "size_z": 30,
                  "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 2.5]}]}}  # a point on the axis
    (ds / "models" / "models_info.json").write_text(json.dumps(info))
    eval_vertices = None
    if eval_models:
        eval_vertices = _write_box_ply(ds / "models_eval" / "obj_000003.ply", (11, 21, 31))
        (ds / "models_eval" / "models_info.json").write_text(json.dumps(info))
    scene = ds / split_dir / "000001"
    img_dir = scene / ("gray" if gray else "rgb")
    (scene / "depth").mkdir(parents=True)
    img_dir.mkdir(parents=True)
    K = [500.0, 0, w / 2, 0, 500.0, h / 2, 0, 0, 1]
    cams, images, depths = {}, {}, {}
    for im_id in (0, 5):
        im = rng.integers(0, 256, (h, w) if gray else (h, w, 3), dtype=np.uint8)
        d = rng.integers(0, 20000, (h, w), dtype=np.uint16)
        cv2.imwrite(str(img_dir / f"{im_id:06d}{ext}"), im if gray else im[:, :, ::-1])
        cv2.imwrite(str(scene / "depth" / f"{im_id:06d}{depth_ext}"), d)
        cams[str(im_id)] = {"cam_K": K, "depth_scale": depth_scale}
        images[im_id], depths[im_id] = im, d
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    if with_gt:
        gt = {str(i): [{"obj_id": 3, "cam_R_m2c": [0, -1, 0, 1, 0, 0, 0, 0, 1], "cam_t_m2c": [1, 2, 300]}]
              for i in (0, 5)}
        (scene / "scene_gt.json").write_text(json.dumps(gt))
        (scene / "mask_visib").mkdir()
        m = np.zeros((h, w), np.uint8)
        m[2:5, 3:9] = 255
        cv2.imwrite(str(scene / "mask_visib" / "000005_000000.png"), m)
    (ds / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 1, "im_id": 5, "obj_id": 3, "inst_count": 2}]))
    return {"images": images, "depths": depths, "K": K, "eval_vertices": eval_vertices, "scene": scene}


def test_gray_itodd_like_dataset_without_gt(tmp_path):
    made = _make_dataset(tmp_path, "itodd", "test", (1280, 960), gray=True, ext=".tif",
                         depth_ext=".tif", with_gt=False)
    ds = BopDataset(tmp_path, "itodd")
    assert ds.spec.modality == "gray" and ds.spec.vsd_delta == 5.0
    cam = ds.camera(1, 5)
    assert (cam.width, cam.height) == (1280, 960)
    rgb = ds.rgb(1, 5)
    assert rgb.shape == (960, 1280, 3) and rgb.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(rgb[:, :, c], made["images"][5])
    np.testing.assert_array_equal(ds.depth(1, 5), made["depths"][5].astype(np.float32) * np.float32(0.1))
    assert not ds.has_gt and ds.gt_info(1, 5) is None
    with pytest.raises(DataError) as e:
        ds.gt(1, 5)
    _one_line_error(e, "no ground truth", "scene_gt.json")
    assert ds.targets()[0].inst_count == 2 and ds.image_ids(1) == [0, 5]


def test_tless_like_split_type_size_masks_and_eval_models(tmp_path):
    made = _make_dataset(tmp_path, "tless", "test_primesense", (720, 540), gray=False, ext=".png",
                         eval_models=True)
    ds = BopDataset(tmp_path, "tless")
    assert ds.split_path.name == "test_primesense"
    assert (ds.camera(1, 0).width, ds.camera(1, 0).height) == (720, 540)
    np.testing.assert_array_equal(ds.rgb(1, 0), made["images"][0])
    np.testing.assert_array_equal(ds.model_eval_points(3), made["eval_vertices"])
    assert ds.model(3).vertices.max() == pytest.approx(15.0)  # models/, not models_eval/
    (axis, offset), = ds.models_info[3].symmetries_continuous
    np.testing.assert_array_equal(axis, [0, 0, 1])
    np.testing.assert_array_equal(offset, [0, 0, 2.5])
    gt, = ds.gt(1, 5)
    np.testing.assert_array_equal(gt.T_cam_from_obj,
                                  [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 300], [0, 0, 0, 1]])
    assert gt.visib_fract is None and gt.bbox_visib is None
    mask = ds.mask_visib(1, 5, 0)
    assert mask.dtype == bool and mask.sum() == 18 and mask[2:5, 3:9].all()
    assert ds.mask_visib(1, 0, 0) is None


def test_synthetic_name_gets_default_spec_and_size_from_file(tmp_path):
    _make_dataset(tmp_path, "mysynth", "test", (100, 70), gray=False, ext=".jpg", depth_scale=1.0)
    assert dataset_spec("mysynth") == dataset_spec("another") and "mysynth" not in DATASET_SPECS
    ds = BopDataset(tmp_path, "mysynth")
    assert (ds.camera(1, 5).width, ds.camera(1, 5).height) == (100, 70)
    assert ds.rgb(1, 5).shape == (70, 100, 3)  # jpg accepted though the spec says png
    (ds.split_path / "000001" / "rgb" / "000005.jpg").unlink()
    with pytest.raises(DataError) as e:
        ds.camera(1, 5)
    _one_line_error(e, "image size", "mysynth")


def test_bad_dataset_files_are_one_line_errors(tmp_path):
    made = _make_dataset(tmp_path, "lmo", "test", (64, 48), gray=False, ext=".png")
    scene: Path = made["scene"]
    ds = BopDataset(tmp_path, "lmo")
    assert ds.camera(1, 0).width == 64
    # parsed once: later edits of a read file do not matter (lazy cache per scene)
    (scene / "scene_camera.json").write_text("{broken")
    assert ds.camera(1, 5).K[0, 0] == 500.0
    fresh = BopDataset(tmp_path, "lmo")
    with pytest.raises(DataError) as e:
        fresh.camera(1, 5)
    _one_line_error(e, "scene_camera.json", "malformed JSON", "line 1")

    (scene / "scene_camera.json").write_text(json.dumps({"0": {"depth_scale": 1.0}, "5": {"cam_K": [1, 2]}}))
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").camera(1, 0)
    _one_line_error(e, "scene_camera.json", "'cam_K'", "image 0")
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").camera(1, 5)
    _one_line_error(e, "cam_K", "9 finite numbers")
    (scene / "scene_camera.json").write_text(json.dumps({str(i): {"cam_K": made["K"], "depth_scale": 1.0}
                                                          for i in (0, 5)}))
    cv2.imwrite(str(scene / "depth" / "000000.png"), np.zeros((48, 64), np.uint8))
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").depth(1, 0)
    _one_line_error(e, "000000.png", "uint16")
    cv2.imwrite(str(scene / "depth" / "000005.png"), np.zeros((40, 64), np.uint16))
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").depth(1, 5)
    _one_line_error(e, "000005.png", "64x40", "64x48")

    (tmp_path / "lmo" / "models" / "models_info.json").write_text(json.dumps({"3": {"diameter": 1.0}}))
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").obj_ids
    _one_line_error(e, "models_info.json", "'min_x'", "object 3")
    (tmp_path / "lmo" / "models" / "models_info.json").unlink()
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").model(3)
    _one_line_error(e, "models_info.json", "not found")
    (tmp_path / "lmo" / "test_targets_bop19.json").write_text(json.dumps([{"scene_id": 1, "im_id": 5}]))
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").targets()
    _one_line_error(e, "test_targets_bop19.json", "'obj_id'", "target 0")
