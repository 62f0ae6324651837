"""LM-O real RGB, rendered depth (geo6dpose.datagen.lmo_rgb, data_scripts/make_lmo_rgb.py)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.errors import DataError
from geo6dpose.datagen import sources
from geo6dpose.datagen.lmo_rgb import LABEL, available_images, build_lmo_rgb, is_rendered_depth
from geo6dpose.datagen.sources import nearest_frames
from geo6dpose.report.paper import NAMED_LMO_IMAGES

from data_scripts import make_lmo_rgb


def _tree(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(shared_data, tmp_path_factory):
    ids = available_images(shared_data)
    assert len(ids) == 100 and ids[0] == 3
    out = tmp_path_factory.mktemp("lmo_rgb")
    return shared_data, ids[:3], build_lmo_rgb(shared_data, out, ids[:3], progress=False)


def test_all_100_images_hold_717_targets(shared_data):
    ids = set(available_images(shared_data))
    targets = json.loads((shared_data / "bop" / "lmo" / "test_targets_bop19.json").read_text())
    assert sum(t["im_id"] in ids for t in targets) == 717


def test_a_valid_bop_folder_with_real_rgb_and_rendered_depth(small):
    shared, ids, folder = small
    ds = BopDataset(folder.parent, "lmo")
    prov = json.loads((folder / "provenance.json").read_text())
    assert prov["label"] == LABEL == "LM-O real RGB, rendered depth" and prov["images_with_real_depth"] == [3]
    assert sorted(i for s in ds.scene_ids for i in ds.image_ids(s)) == ids
    for im in ids:  # colour: the real bytes
        assert (folder / "test/000002/rgb" / f"{im:06d}.png").read_bytes() == \
            (shared / "lmo_rgb/rgb" / f"{im:06d}.png").read_bytes()
    # image 3 keeps its real Kinect depth; the others are rendered from the GT poses
    assert (folder / "test/000002/depth/000003.png").read_bytes() == \
        (shared / "bop/lmo/test/000002/depth/000003.png").read_bytes()
    assert not is_rendered_depth(folder, 3) and is_rendered_depth(folder, ids[1])
    im = ids[1]
    depth = ds.depth(2, im)
    assert depth.shape == (480, 640) and cv2.imread(str(folder / f"test/000002/depth/{im:06d}.png"), -1).dtype == np.uint16
    gts = ds.gt(2, im)
    from geo6dpose.render import Renderer

    cam = ds.camera(2, im)
    with Renderer(640, 480) as r:
        clean = r.render([ds.model(g.obj_id) for g in gts], np.stack([g.T_cam_from_obj for g in gts]), cam.K,
                         depth_only=True).depth
    both = (clean > 0) & (depth > 0)
    assert not (depth[clean == 0] > 0).any()  # clutter and table: no depth
    assert both.sum() > 0.8 * (clean > 0).sum()  # most object pixels measured (holes, edge dropout)
    err = depth[both] - clean[both]
    assert abs(np.median(err)) < 1.0 and 1.0 < np.std(err) < 6.0  # Kinect-like noise at ~1 m, whole mm
    assert np.all(depth == np.rint(depth))
    # targets restricted to these images; GT-mask priors build (visible masks from the rendered depth)
    assert all(t.im_id in ids for t in ds.targets())
    priors = protocols.build_priors(ds, "gt", targets=[t for t in ds.targets() if t.im_id == im])
    assert sum(len(v) for v in priors.values()) > 0


def test_rebuild_is_byte_identical_and_an_up_to_date_folder_is_kept(small, tmp_path):
    shared, ids, folder = small
    again = build_lmo_rgb(shared, tmp_path, ids, progress=False)
    assert _tree(again) == _tree(folder)
    stamp = (again / "provenance.json").stat().st_mtime_ns
    assert build_lmo_rgb(shared, tmp_path, ids, progress=False) == again
    assert (again / "provenance.json").stat().st_mtime_ns == stamp  # kept, not rebuilt


def test_script_errors_in_one_line(shared_data, tmp_path, capsys):
    assert make_lmo_rgb.main(["--src", str(shared_data), "--out", str(tmp_path), "--images", "4"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no real RGB image for id(s) [4]" in err
    with pytest.raises(DataError, match="not found"):
        build_lmo_rgb(tmp_path / "nowhere", tmp_path / "o")


def test_nearest_frames_replace_a_missing_id_by_its_neighbours():
    assert nearest_frames(5, [3, 5, 9]) == [5]
    assert nearest_frames(6, [3, 5, 9]) == [5, 9]
    assert nearest_frames(1, [3, 5]) == [3] and nearest_frames(12, [3, 5]) == [5]
    assert nearest_frames(4, []) == []


def test_the_paper_named_images_come_as_their_nearest_real_frames(shared_data, tmp_path, monkeypatch):
    """2-124, 2-221 and 2-903 (the paper's supplementary LM-O figure) are not among the 100 real RGB
    images; their neighbouring frames are, and the source holds exactly those frames' targets."""
    named = sorted(i for _, i in NAMED_LMO_IMAGES)
    have = available_images(shared_data)
    assert not set(named) & set(have)
    frames = [119, 126, 219, 224, 902, 904]
    root = build_lmo_rgb(shared_data, tmp_path / "built", frames, progress=False).parent
    every = sources.DataSource("lmo", root, LABEL, None, None, "none")
    monkeypatch.setattr(sources, "shared_data_root", lambda: shared_data)
    monkeypatch.setattr(sources, "lmo_rgb_source", lambda results, selection: every)
    src, shown = sources.named_lmo_images_source(tmp_path, "tiny", named)
    assert shown == {124: [119, 126], 221: [219, 224], 903: [902, 904]}
    assert sorted({t["im_id"] for t in json.loads(src.targets_path.read_text())}) == frames
    assert LABEL in src.label and "nearest" in src.label
    assert {(g.obj_id) for g in src.dataset().gt(2, 902)} >= {6, 11}  # the cat and the glue are there
