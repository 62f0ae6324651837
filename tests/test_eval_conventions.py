"""BOP conventions of the evaluator in an actual evaluation (``scoring.evaluate`` on small BOP
folders written here): MSPD errors are scaled by 640 / image width, and VSD uses the dataset's
visibility tolerance (ITODD: delta = 5 mm, others 15 mm)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from geo6dpose.bop import metrics as M
from geo6dpose.bop import scoring as S
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.results import ResultTable

SIDE = 40.0  # mm, a cube: no symmetry listed, so the identity is the only GT pose
T_GT = np.array([[1, 0, 0, 5.0], [0, 1, 0, -3.0], [0, 0, 1, 300.0], [0, 0, 0, 1]])


def write_dataset(root: Path, name: str, size_wh, ext: str, depth_mm: np.ndarray | None = None, f: float = 500.0):
    """One scene (id 1), one image (id 0) showing the cube at ``T_GT``; returns K."""
    w, h = size_wh
    ds = root / name
    (ds / "models").mkdir(parents=True)
    trimesh.creation.box(extents=(SIDE,) * 3).export(ds / "models" / "obj_000001.ply")
    info = {"1": {"diameter": float(np.sqrt(3) * SIDE), "min_x": -SIDE / 2, "min_y": -SIDE / 2,
                  "min_z": -SIDE / 2, "size_x": SIDE, "size_y": SIDE, "size_z": SIDE}}
    (ds / "models" / "models_info.json").write_text(json.dumps(info))
    scene = ds / "test" / "000001"
    gray = name == "itodd"
    for d in ("gray" if gray else "rgb", "depth"):
        (scene / d).mkdir(parents=True)
    cv2.imwrite(str(scene / ("gray" if gray else "rgb") / f"000000{ext}"),
                np.zeros((h, w) if gray else (h, w, 3), np.uint8))
    depth = np.zeros((h, w)) if depth_mm is None else depth_mm
    cv2.imwrite(str(scene / "depth" / f"000000{ext}"), np.rint(depth / 0.1).astype(np.uint16))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    (scene / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}}))
    (scene / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": T_GT[:3, :3].ravel().tolist(),
                                                            "cam_t_m2c": T_GT[:3, 3].tolist()}]}))
    (ds / "test_targets_bop19.json").write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1,
                                                             "inst_count": 1}]))
    return K


def one_estimate(T: np.ndarray) -> ResultTable:
    return ResultTable(np.array([1]), np.array([0]), np.array([1]), np.array([1.0]), T[None, :3, :3].copy(),
                       T[None, :3, 3].copy(), np.array([0.5]))


def projected_shift_px(K, dx_mm: float) -> float:
    """Largest image displacement of the cube's corners when it moves by ``dx_mm`` along x (px)."""
    corners = np.array(np.meshgrid(*[[-SIDE / 2, SIDE / 2]] * 3)).reshape(3, -1).T
    a, b = corners + T_GT[:3, 3], corners + T_GT[:3, 3] + [dx_mm, 0, 0]
    pa, pb = (K @ a.T).T, (K @ b.T).T
    return float(np.max(np.linalg.norm(pa[:, :2] / pa[:, 2:] - pb[:, :2] / pb[:, 2:], axis=1)))


@pytest.mark.parametrize("width", [320, 1280])
def test_mspd_is_scaled_to_a_640_px_wide_image(tmp_path, width):
    K = write_dataset(tmp_path, "mspdw", (width, width * 3 // 4), ".png")
    ds = BopDataset(tmp_path, "mspdw")
    assert ds.camera(1, 0).width == width
    T = T_GT.copy()
    T[0, 3] += 8.0  # 8 mm sideways: ~14.8 px on the image whatever its width (same focal length)
    raw = projected_shift_px(K, 8.0)
    assert 14 < raw < 15
    r = S.evaluate(ds, one_estimate(T), metrics=("mspd",), progress=False)
    scaled = raw * 640 / width  # 29.6 px at 320 wide, 7.4 px at 1280 wide
    expected = (scaled < M.MSPD_THRESHOLDS).astype(float)
    np.testing.assert_array_equal(r.metrics["mspd"].recalls[0], expected)
    assert expected.mean() != (raw < M.MSPD_THRESHOLDS).mean()  # the scaling decides the score


@pytest.fixture(scope="module")
def cube_depth():
    """Depth (mm) of the cube alone at ``T_GT`` in a 1280 x 960 image (ITODD's size), f = 500."""
    from geo6dpose.mesh import Mesh
    from geo6dpose.render import Renderer

    box = trimesh.creation.box(extents=(SIDE,) * 3)
    mesh = Mesh(np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64))
    K = np.array([[500.0, 0, 640], [0, 500.0, 480], [0, 0, 1]])
    with Renderer(1280, 960) as r:
        depth = r.render([mesh], T_GT[None], K, width=1280, height=960, supersample=1).depth
    assert (depth > 0).sum() > 1000
    return np.asarray(depth, np.float64)


@pytest.mark.parametrize("name,ext,recall", [("itodd", ".tif", 0.0), ("itodz", ".png", 1.0)])
def test_vsd_uses_the_dataset_visibility_tolerance(tmp_path, cube_depth, name, ext, recall):
    """The measured surface is 10 mm in front of the object everywhere (a thin occluder): within
    the default delta = 15 mm the GT pose is visible and scores 1; within ITODD's 5 mm it is
    occluded, the visible masks are empty and VSD is 1 (wrong) for every tau."""
    measured = np.where(cube_depth > 0, cube_depth - 10.0, 0.0)
    write_dataset(tmp_path, name, (1280, 960), ext, measured)
    ds = BopDataset(tmp_path, name)
    assert ds.spec.vsd_delta == (5.0 if name == "itodd" else 15.0)
    r = S.evaluate(ds, one_estimate(T_GT), metrics=("vsd",), progress=False)
    np.testing.assert_array_equal(r.metrics["vsd"].recalls, np.full((10, 10), recall))
