"""``geo6dpose estimate``'s flags and the runner's error paths, in process, on one small synthetic
BOP dataset (2 images of 320 x 240) onboarded once with the weight-free backbone (15 templates per
object). Also: the CSV confidence ordering (geometric estimates above fallbacks) that BOP's
top-``inst_count`` selection relies on, and ``make demo``'s fallback to a synthetic scene."""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from geo6dpose.bop import scoring as S
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.detections import Detection, save_cnos_detections
from geo6dpose.bop.results import ResultTable, read_results_csv
from geo6dpose.cli import build_parser, estimate_from_args, main
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.errors import ConfigError, DataError
from geo6dpose.inference import estimator as E
from geo6dpose.inference.runner import estimate_dataset, load_estimator

OBJS = [1, 3]  # the objects of the scene's targets (object 3 has 4 instances per image)


def small_onboarding() -> OnboardingConfig:
    return replace(OnboardingConfig(), backbone=BackboneConfig(name="classical", layer=1), alpha_deg=90.0,
                   delta_deg=120.0, pca_dim=64)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from geo6dpose.onboarding.onboard import onboard_dataset
    from geo6dpose.datagen.synthetic import SceneConfig, generate_dataset

    root = tmp_path_factory.mktemp("estimate_flags")
    generate_dataset(root, "synth", cfg=SceneConfig(n_scenes=1, images_per_scene=2, seed=1, width=320, height=240))
    ds = BopDataset(root, "synth")
    dirs = onboard_dataset(ds, OBJS, small_onboarding(), root / "tpl", progress=False,
                           log=lambda *a: None)
    return root, ds, next(iter(dirs.values())).parent


def estimate(synth, out: Path, *args) -> dict:
    root, _, tpl = synth
    a = build_parser().parse_args(["estimate", "--dataset-root", str(root), "--dataset", "synth",
                                   "--templates", str(tpl), "--out", str(out), *map(str, args)])
    return estimate_from_args(a)


def images_of(table: ResultTable) -> set:
    return set(zip(table.scene_id.tolist(), table.im_id.tolist()))


def test_max_images_and_targets(synth, tmp_path):
    _, ds, _ = synth
    assert len({(t.scene_id, t.im_id) for t in ds.targets()}) == 2
    info = estimate(synth, tmp_path / "geo6dmax_synth-test.csv", "--max-images", "1")
    table = read_results_csv(tmp_path / "geo6dmax_synth-test.csv")
    assert info["n_images"] == 1 and images_of(table) == {(1, 0)}
    assert sorted(table.obj_id.tolist()) == [1, 3, 3, 3, 3]  # the image's targets: 1 x obj 1, 4 x obj 3
    targets = tmp_path / "one_target.json"
    targets.write_text(json.dumps([{"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 1}]))
    estimate(synth, tmp_path / "geo6dtgt_synth-test.csv", "--targets", targets)
    table = read_results_csv(tmp_path / "geo6dtgt_synth-test.csv")
    assert images_of(table) == {(1, 1)} and table.obj_id.tolist() == [1]


def test_top_k_and_selector_reach_the_estimator(synth, tmp_path, monkeypatch):
    seen_k, seen_sel = set(), set()
    top_k, select = E.top_k_templates, E.select_hypothesis

    def spy_top_k(scores, k):
        seen_k.add(k)
        return top_k(scores, k)

    def spy_select(wae, n_inliers, valid, selector="wae"):
        seen_sel.add(selector)
        return select(wae, n_inliers, valid, selector)

    monkeypatch.setattr(E, "top_k_templates", spy_top_k)
    monkeypatch.setattr(E, "select_hypothesis", spy_select)
    info = estimate(synth, tmp_path / "geo6dk_synth-test.csv", "--max-images", "1", "--top-k", "2",
                    "--selector", "max_inliers")
    assert seen_k == {2} and seen_sel == {"max_inliers"}
    assert info["inference_config"]["top_k"] == 2 and info["inference_config"]["selector"] == "max_inliers"


def test_size_gate_drops_implausible_masks(synth, tmp_path):
    root, ds, _ = synth
    gt = ds.gt(1, 0)
    k = next(i for i, g in enumerate(gt) if g.obj_id == 1)
    good = ds.mask_visib(1, 0, k)
    whole = np.ones_like(good)  # 320 px for an object that spans ~50 px at its depth

    def det(mask, score):
        ys, xs = np.nonzero(mask)
        box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)
        return Detection(1, 0, 1, score, box, mask, 0.1)

    path = tmp_path / "dets.json"
    save_cnos_detections(path, [det(good, 0.9), det(whole, 0.8)])
    args = ("--detections", path, "--protocol", "cnos-conf", "--max-images", "1")
    estimate(synth, tmp_path / "geo6dopen_synth-test.csv", *args)
    estimate(synth, tmp_path / "geo6dgate_synth-test.csv", *args, "--size-gate")
    assert read_results_csv(tmp_path / "geo6dopen_synth-test.csv").obj_id.tolist() == [1, 1]
    assert read_results_csv(tmp_path / "geo6dgate_synth-test.csv").obj_id.tolist() == [1]


def test_refine_icp_runs_the_refiner_on_every_geometric_pose(synth, tmp_path):
    info = estimate(synth, tmp_path / "geo6dicp_synth-test.csv", "--max-images", "1", "--refine", "icp")
    inst = info["images"][0]["instances"]
    geometric = [i for i in inst if i["fallback"] is None]
    assert info["inference_config"]["refine"] == "icp" and geometric
    assert all(i["refine"] is not None for i in geometric)
    assert sum(info["refine_outcomes"].values()) == len(geometric)
    assert set(info["refine_outcomes"]) <= {"applied", "rejected", "skipped"}


@dataclass
class Prior:
    obj_id: int
    mask: np.ndarray
    score: float = 1.0


def test_csv_ranks_geometric_estimates_above_fallbacks(synth, tmp_path):
    """BOP keeps the top ``inst_count`` estimates per (image, object) by score: a fallback written
    first must not displace the geometric estimate of the same object."""
    _, ds, tpl = synth
    est = load_estimator(ds, tpl, InferenceConfig(), [1])
    gt = ds.gt(1, 0)
    k = next(i for i, g in enumerate(gt) if g.obj_id == 1)
    good = ds.mask_visib(1, 0, k)
    tiny = np.zeros_like(good)
    ys, xs = np.nonzero(good)
    tiny[ys[0], xs[0]] = True  # one pixel: too few scene points, a fallback
    csv = tmp_path / "geo6dorder_synth-test.csv"
    info = estimate_dataset(ds, est, {(1, 0): [Prior(1, tiny), Prior(1, good)]}, csv, progress=False, log=None)
    fb, geo = info["images"][0]["instances"]
    assert fb["fallback"] and geo["fallback"] is None
    table = read_results_csv(csv)
    assert table.score[1] > table.score[0] > 0  # geometric above the fallback, both positive
    target = [Target(1, 0, 1, 1)]
    both = S.evaluate(ds, table, target, metrics=("mssd",))
    alone = S.evaluate(ds, ResultTable(**{f: getattr(table, f)[1:] for f in
                                          ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")}),
                       target, metrics=("mssd",))
    assert both.estimates_evaluated == 1
    np.testing.assert_array_equal(both.metrics["mssd"].recalls, alone.metrics["mssd"].recalls)
    assert alone.metrics["mssd"].average_recall > 0  # the geometric pose is a real one


# ---- error paths (one line, exit 2) ------------------------------------------------------------


def _cli_error(capsys, *argv) -> str:
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_protocol_and_detections_must_agree(synth, tmp_path, capsys):
    root, _, tpl = synth
    base = ["estimate", "--dataset-root", root, "--dataset", "synth", "--templates", tpl,
            "--out", tmp_path / "geo6dx_synth-test.csv"]
    det = next((root / "synth" / "detections").glob("*.json"))
    assert "--protocol gt goes with --detections gt" in _cli_error(capsys, *base, "--protocol", "cnos-conf")
    assert "--protocol gt goes with --detections gt" in _cli_error(capsys, *base, "--detections", det,
                                                                     "--protocol", "gt")
    assert not (tmp_path / "geo6dx_synth-test.csv").exists()


def test_template_folder_errors(synth, tmp_path, capsys):
    root, ds, tpl = synth
    # several onboardings under one folder: the user must pick one
    two = tmp_path / "two"
    shutil.copytree(tpl, two / tpl.name)
    shutil.copytree(tpl, two / "other")
    err = _cli_error(capsys, "estimate", "--dataset-root", root, "--dataset", "synth", "--templates", two,
                     "--out", tmp_path / "geo6dx_synth-test.csv")
    assert "holds 2 onboardings" in err and tpl.name in err and "other" in err
    # its parent holding exactly one onboarding is accepted
    assert set(load_estimator(ds, tpl.parent, InferenceConfig()).databases) == set(OBJS)
    # databases of different backbones in one folder
    mixed = tmp_path / "mixed"
    shutil.copytree(tpl, mixed)
    meta = mixed / "obj_000003" / "meta.json"
    m = json.loads(meta.read_text())
    m["config"]["backbone"]["layer"] = 2
    meta.write_text(json.dumps(m))
    with pytest.raises(ConfigError, match="different backbones"):
        load_estimator(ds, mixed, InferenceConfig())
    # an object with no database, and a folder with none at all
    with pytest.raises(DataError, match=r"no template database for object\(s\) \[5\]"):
        load_estimator(ds, tpl, InferenceConfig(), [1, 5])
    (tmp_path / "empty").mkdir()
    err = _cli_error(capsys, "estimate", "--dataset-root", root, "--dataset", "synth", "--templates",
                     tmp_path / "empty", "--out", tmp_path / "geo6dx_synth-test.csv")
    assert "no template database found" in err


# ---- make demo without ../shared/data ------------------------------------------------------------


def test_demo_falls_back_to_a_synthetic_scene(synth, tmp_path, monkeypatch):
    """``make demo`` with ``../shared/data`` absent: a synthetic scene is rendered, onboarded,
    estimated (here with its CNOS-format detections and ICP), scored and drawn. Scene size and
    template count are shrunk for the test; the code path is the command's."""
    import geo6dpose.demo as D
    import geo6dpose.datagen.synthetic as SY

    monkeypatch.setenv("GEO6D_SHARED_DATA", str(tmp_path / "no_shared_data"))
    monkeypatch.setenv("GEO6D_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(D, "OnboardingConfig", small_onboarding)
    gen = SY.generate_dataset
    monkeypatch.setattr(SY, "generate_dataset", lambda root, name, cfg: gen(
        root, name, cfg=replace(cfg, width=320, height=240, objects_per_scene=(2, 2))))
    out = tmp_path / "demo_out"
    det = out / "synthetic" / "procedural" / "detections" / SY.detections_filename("procedural")
    log = []
    res = D.run_demo(out, detections=str(det), backbone=None, refine="icp", log=log.append)
    assert any("not found: rendering a synthetic scene" in m for m in log)
    if D.default_backbone(None, None).name == "classical":  # no DINOv2 weights: it says so
        assert any("weight-free" in m for m in log)
    assert res["info"]["image_source"].startswith("synthetic scene") and res["info"]["protocol"] == "cnos-tgt"
    table = read_results_csv(res["csv"])
    assert len(table.obj_id) == res["info"]["n_estimates"] > 0
    assert res["info"]["inference_config"]["refine"] == "icp"
    assert set(res["scores"]) >= {"bop19_average_recall", "bop19_average_recall_vsd"}
    png = cv2.imread(str(res["overlay"]))
    assert png is not None and png.shape == (240, 320, 3)
