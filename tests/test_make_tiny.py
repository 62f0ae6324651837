"""make_tiny: rebuilding the CI subset from a full download, and its analogue for other datasets."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from geo6dpose.errors import DataError

from data_scripts import make_tiny


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_rebuilds_the_ci_layout_byte_for_byte(bop_root, tmp_path):
    # The CI folder is itself a valid "full" source (its GT covers exactly the target images),
    # so make_tiny must reproduce it exactly: same file list, same bytes.
    out = make_tiny.make_tiny_dataset(bop_root, tmp_path / "tiny", "lmo", n_images=1)
    produced, expected = tree(out), tree(bop_root / "lmo")
    assert sorted(produced) == sorted(expected)
    for name in expected:
        assert produced[name] == expected[name], name
    assert out.stat().st_mode & 0o777 == 0o755
    assert [p.name for p in (tmp_path / "tiny").iterdir()] == ["lmo"]


def _full_source(root: Path, name: str, split: str, colour: str) -> dict:
    """A miniature 'full download': 2 scenes, GT for more images than the targets, models_eval."""
    ds = root / name
    (ds / "models").mkdir(parents=True)
    (ds / "models" / "models_info.json").write_text('{\n "1": {"diameter": 10.0}\n}')
    (ds / "models" / "obj_000001.ply").write_bytes(b"ply\x00binary")
    (ds / "models_eval").mkdir()
    (ds / "models_eval" / "obj_000001.ply").write_bytes(b"eval")
    (ds / "models_eval" / "models_info.json").write_text('{\n "1": {"diameter": 9.5}\n}')
    targets = [
        {"im_id": 7, "inst_count": 1, "obj_id": 1, "scene_id": 1},
        {"im_id": 2, "inst_count": 2, "obj_id": 1, "scene_id": 3},
        {"im_id": 5, "inst_count": 1, "obj_id": 1, "scene_id": 1},
    ]
    (ds / "test_targets_bop19.json").write_text(json.dumps(targets))
    images = {1: [4, 5, 7], 3: [1, 2]}  # 4 and 1 are not targets
    for scene, ims in images.items():
        sd = ds / split / f"{scene:06d}"
        for folder in (colour, "depth"):
            (sd / folder).mkdir(parents=True)
            for im in ims:
                ext = ".tif" if colour == "gray" else ".png"
                (sd / folder / f"{im:06d}{ext if folder != 'depth' else '.png'}").write_bytes(
                    f"{folder}{scene}-{im}".encode())
        (sd / "mask_visib").mkdir()
        (sd / "mask_visib" / f"{ims[0]:06d}_000000.png").write_bytes(b"mask")
        for fname in make_tiny.SCENE_FILES:
            (sd / fname).write_text(json.dumps({str(im): {"f": fname, "im": im} for im in ims}))
    return {"targets": targets}


@pytest.mark.parametrize("name, split, colour", [("lmo", "test", "rgb"), ("tless", "test_primesense", "rgb"),
                                                 ("itodd", "test", "gray")])
def test_analogue_keeps_target_gt_and_first_n_images(tmp_path, name, split, colour):
    src = _full_source(tmp_path / "full", name, split, colour)
    out = make_tiny.make_tiny_dataset(tmp_path / "full", tmp_path / "tiny", name, n_images=2)
    files = sorted(tree(out))
    ext = ".tif" if colour == "gray" else ".png"
    # Target images sorted by (scene, image): (1, 5), (1, 7), (3, 2); the first two get pixels.
    expected = ["models/models_info.json", "models/obj_000001.ply", "models_eval/models_info.json",
                "models_eval/obj_000001.ply", "test_targets_bop19.json"]
    expected += [f"{split}/000001/{colour}/000005{ext}", f"{split}/000001/{colour}/000007{ext}",
                 f"{split}/000001/depth/000005.png", f"{split}/000001/depth/000007.png"]
    expected += [f"{split}/{s:06d}/{f}" for s in (1, 3) for f in make_tiny.SCENE_FILES]
    assert files == sorted(expected)
    assert json.loads((out / "test_targets_bop19.json").read_text()) == src["targets"]
    gt1 = json.loads((out / split / "000001" / "scene_gt.json").read_text())
    assert list(gt1) == ["5", "7"] and gt1["5"] == {"f": "scene_gt.json", "im": 5}
    assert list(json.loads((out / split / "000003" / "scene_camera.json").read_text())) == ["2"]
    assert (out / split / "000001" / colour / f"000007{ext}").read_bytes() == f"{colour}1-7".encode()
    assert (out / "models" / "models_info.json").read_bytes() == (tmp_path / "full" / name / "models" /
                                                                  "models_info.json").read_bytes()


def test_rerun_replaces_the_previous_subset(tmp_path):
    _full_source(tmp_path / "full", "lmo", "test", "rgb")
    make_tiny.make_tiny_dataset(tmp_path / "full", tmp_path / "tiny", "lmo", n_images=3)
    out = make_tiny.make_tiny_dataset(tmp_path / "full", tmp_path / "tiny", "lmo", n_images=0)
    assert not any(p.suffix in (".png", ".tif") for p in out.rglob("*"))


def test_missing_gt_for_a_target_names_the_file(tmp_path):
    _full_source(tmp_path / "full", "lmo", "test", "rgb")
    gt = tmp_path / "full" / "lmo" / "test" / "000003" / "scene_gt.json"
    gt.write_text(json.dumps({"1": {}}))
    with pytest.raises(DataError, match="scene_gt.json.*target image") as exc:
        make_tiny.make_tiny_dataset(tmp_path / "full", tmp_path / "tiny", "lmo")
    assert exc.value.path == gt
    assert not (tmp_path / "tiny" / "lmo").exists() and list((tmp_path / "tiny").iterdir()) == []


def test_cli_reports_a_bad_source_in_one_line(tmp_path, capsys):
    assert make_tiny.main(["--src", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "test_targets_bop19.json: file not found" in err and err.count("\n") == 1
