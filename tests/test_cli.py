"""The command line end to end on a synthetic BOP dataset (no downloads), and its error contract."""
import json
import subprocess
import sys

import numpy as np
import pytest

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.detections import load_cnos_detections
from geo6dpose.bop.results import read_results_csv
from geo6dpose.cli import main

# measured on this scene: AR_VSD 0.774, AR_MSSD 0.50, AR_MSPD 0.46 (5 targets); poses rotated by
# 90 degrees or shifted by a diameter score ~0
AR_FLOOR = 0.2


def run_cli(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "geo6dpose", *map(str, args)], capture_output=True, text=True,
                       timeout=600)
    if check and p.returncode != 0:
        raise AssertionError(f"exit {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from geo6dpose.datagen.synthetic import SceneConfig, generate_dataset

    root = tmp_path_factory.mktemp("datasets")
    generate_dataset(root, "synth", cfg=SceneConfig(n_scenes=1, images_per_scene=1, seed=1, width=320, height=240))
    return root


def test_onboard_estimate_evaluate(synth, tmp_path):
    tpl = tmp_path / "tpl"
    run_cli("onboard", "--dataset-root", synth, "--dataset", "synth", "--backbone", "classical", "--layer", "1",
            "--alpha", "90", "--delta", "120", "--pca-dim", "64", "--out", tpl)
    # idempotent: a second onboarding reuses the cache
    again = run_cli("onboard", "--dataset-root", synth, "--dataset", "synth", "--backbone", "classical", "--layer", "1",
                    "--alpha", "90", "--delta", "120", "--pca-dim", "64", "--out", tpl)
    assert "onboarding" not in again.stdout
    csv = tmp_path / "out" / "geo6dtest_synth-test.csv"
    run_cli("estimate", "--dataset-root", synth, "--dataset", "synth", "--detections", "gt", "--templates", tpl,
            "--out", csv)
    info = json.loads((tmp_path / "out" / "geo6dtest_synth-test.csv.info.json").read_text())
    assert info["n_estimates"] > 0 and set(info["mean_stage_s"]) >= {"backbone", "matching", "ransac", "wae"}
    assert info["backbone_weights"].startswith("weight-free")
    assert info["n_depth_pixels_set_to_0"] == 0  # synthetic depth PNGs: nothing to clean
    assert info["images"][0]["depth_pixels_set_to_0"] == {"non_finite": 0, "negative": 0, "beyond_100_m": 0}
    det = next((synth / "synth" / "detections").glob("*.json"))
    csv2 = tmp_path / "out" / "geo6dcnos_synth-test.csv"
    run_cli("estimate", "--dataset-root", synth, "--dataset", "synth", "--detections", det, "--protocol", "cnos-conf",
            "--templates", tpl, "--out", csv2)
    ds = BopDataset(synth, "synth")
    gt_rows = read_results_csv(csv)
    # gt protocol: one estimate per target instance, of the target's object
    want = sorted(o for t in ds.targets() for o in [t.obj_id] * t.inst_count)
    assert sorted(gt_rows.obj_id.tolist()) == want
    # cnos-conf: one estimate per detection scored > 0.5, of the detection's object, one time per image
    dets = [d for d in load_cnos_detections(det) if d.score > 0.5]
    conf = read_results_csv(csv2)
    assert len(dets) > 0 and sorted(conf.obj_id.tolist()) == sorted(d.obj_id for d in dets)
    assert set(zip(conf.scene_id.tolist(), conf.im_id.tolist())) == {(d.scene_id, d.im_id) for d in dets}
    assert np.all((conf.score > 0) & (conf.score <= 1)) and len(set(conf.time.tolist())) == 1
    assert json.loads((tmp_path / "out" / "geo6dcnos_synth-test.csv.info.json").read_text())["protocol"] == "cnos-conf"
    run_cli("evaluate", "--dataset-root", synth, "--dataset", "synth", "--result", csv, "--out", tmp_path / "ev")
    scores = json.loads((tmp_path / "ev" / "scores_bop19.json").read_text())
    assert set(scores) == {"bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                           "bop19_average_recall_mspd", "bop19_average_time_per_image"}
    ars = [scores[f"bop19_average_recall_{m}"] for m in ("vsd", "mssd", "mspd")]
    assert scores["bop19_average_recall"] == pytest.approx(np.mean(ars), abs=1e-12)
    assert scores["bop19_average_time_per_image"] == pytest.approx(gt_rows.time[0])
    # the weight-free backbone on exact synthetic depth and GT masks finds about half the poses
    # (AR_FLOOR); a broken stage (pose, CSV, evaluation plumbing) drops them to ~0
    assert min(ars) > AR_FLOOR, scores


def test_evaluate_gt_file_scores_one(bop_root, shared_data, tmp_path):
    res = shared_data / "bop_results" / "gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv"
    assert main(["evaluate", "--dataset-root", str(bop_root), "--dataset", "lmo", "--result", str(res),
                 "--metrics", "mssd,mspd", "--out", str(tmp_path)]) == 0
    scores = json.loads((tmp_path / "scores_bop19.json").read_text())
    assert scores["bop19_average_recall_mssd"] == 1.0 and scores["bop19_average_recall_mspd"] == 1.0
    assert "bop19_average_recall" not in scores and "bop19_average_recall_vsd" not in scores


def test_features_command(tmp_path, bop_root):
    png = bop_root / "lmo" / "test" / "000002" / "rgb" / "000003.png"
    run_cli("features", "--backbone", "classical", "--layer", "1", "--image", png, "--out", tmp_path / "f.npy")
    f = np.load(tmp_path / "f.npy")
    assert f.shape[:2] == (30, 30) and f.dtype == np.float32


@pytest.mark.parametrize("args,needle", [
    (["onboard", "--dataset-root", "/nonexistent", "--dataset", "lmo", "--out", "x"], "not found"),
    (["estimate", "--dataset-root", "/nonexistent", "--dataset", "lmo", "--templates", "t", "--out", "bad_name.csv"],
     "bad_name.csv"),
    (["features", "--backbone", "dinov9_vitx", "--image", "x.png", "--out", "f.npy"], "dinov9_vitx"),
    (["features", "--backbone", "dinov2_vitb14", "--weights", "/nonexistent.pth", "--image", "x.png", "--out", "f.npy"],
     "nonexistent"),
])
def test_errors_are_one_line(args, needle, tmp_path, monkeypatch):
    import cv2

    monkeypatch.chdir(tmp_path)
    cv2.imwrite("x.png", np.zeros((8, 8, 3), np.uint8))
    p = run_cli(*args, check=False)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
