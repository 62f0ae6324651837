"""The CNOS protocols without ground truth run GT-free: onboarding and inference read no GT file.

``pytest -k gt_free`` selects these tests. Two independent proofs on one small synthetic BOP set
(1 scene, 2 images of 320 x 240; objects 1 and 3; 15 templates each with the weight-free
classical backbone):

* with the GT files deleted (``scene_gt*.json``, ``mask/``, ``mask_visib/``), onboarding +
  CNOS-count / CNOS-conf estimation write the same poses and scores as on the intact folder;
* on the intact folder, an audit hook sees no GT file opened by them.

CNOS-tgt is left out by design: it reads the GT amodal boxes and visible fractions (the paper's
filter; ``geo6dpose.bop.protocols``), and without them it is CNOS-count.

Before issue 28 this failed: a folder whose name is not in bop_toolkit's depth-range table (the
synthetic sets) got its template distance from the middle of the GT ``t_z`` range; without
``scene_gt.json`` the paper rule applied instead, so the templates, and the poses, changed.
"""
from __future__ import annotations

import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.results import read_results_csv
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.inference.runner import estimate_dataset, load_estimator
from geo6dpose.onboarding.onboard import onboard_dataset

NAME = "synth"
OBJS = [1, 3]
NO_GT_PROTOCOLS = ("cnos-count", "cnos-conf")
GT_DIRS = ("mask", "mask_visib")


def _is_gt_path(path) -> bool:
    p = Path(str(path))
    return p.name.startswith("scene_gt") or any(part in GT_DIRS for part in p.parts)


class _GtOpenRecorder:
    """Records GT paths opened through Python's ``open`` (audit event ``open``) while active.

    Audit hooks cannot be removed, so the hook stays installed and checks ``active``."""

    def __init__(self):
        self.active, self.opened = False, []
        sys.addaudithook(self._hook)

    def _hook(self, event, args):
        if self.active and event == "open" and args and isinstance(args[0], (str, bytes, Path)) \
                and _is_gt_path(args[0]):
            self.opened.append(str(args[0]))


_RECORDER = _GtOpenRecorder()


def _onboarding() -> OnboardingConfig:
    return replace(OnboardingConfig(), backbone=BackboneConfig(name="classical", layer=1), alpha_deg=90.0,
                   delta_deg=120.0, pca_dim=64)


def _strip_gt(root: Path) -> int:
    """Delete the GT files of a BOP folder's test split; returns how many files went."""
    n = 0
    for scene in sorted((root / "test").iterdir()):
        for f in scene.glob("scene_gt*.json"):
            f.unlink()
            n += 1
        for d in GT_DIRS:
            if (scene / d).is_dir():
                n += sum(1 for _ in (scene / d).iterdir())
                shutil.rmtree(scene / d)
    return n


def _run(datasets_root: Path, work: Path) -> dict[str, tuple[dict, np.ndarray]]:
    """Onboard + estimate with each no-GT protocol; {protocol: (onboarding config, result rows)}."""
    ds = BopDataset(datasets_root, NAME)
    dirs = onboard_dataset(ds, OBJS, _onboarding(), work / "tpl", progress=False, log=lambda *a: None)
    tpl = next(iter(dirs.values())).parent
    det = next((datasets_root / NAME / "detections").glob("*.json"))
    out = {}
    for protocol in NO_GT_PROTOCOLS:
        priors = protocols.build_priors(ds, protocol, detections_path=det)
        est = load_estimator(ds, tpl, replace(InferenceConfig(), device="cpu"))
        csv = work / f"geo6d{protocol.replace('-', '')}_{NAME}-test.csv"
        info = estimate_dataset(ds, est, priors, csv, progress=False, log=None)
        t = read_results_csv(csv)
        rows = np.column_stack([t.scene_id, t.im_id, t.obj_id, t.score, t.R.reshape(len(t.score), 9), t.t])
        out[protocol] = (info["onboarding_config"], rows)
    return out


@pytest.fixture(scope="module")
def synthetic_pair(tmp_path_factory):
    """(intact datasets root, GT-stripped copy's root, number of GT files deleted)."""
    from geo6dpose.datagen.synthetic import SceneConfig, generate_dataset

    base = tmp_path_factory.mktemp("gt_free")
    generate_dataset(base / "intact", NAME, cfg=SceneConfig(n_scenes=1, images_per_scene=2, seed=1, width=320,
                                                             height=240))
    shutil.copytree(base / "intact" / NAME, base / "stripped" / NAME)
    return base / "intact", base / "stripped", _strip_gt(base / "stripped" / NAME), base


def test_gt_free_cnos_modes_give_the_same_poses_without_the_gt_files(synthetic_pair):
    intact, stripped, n_deleted, base = synthetic_pair
    assert n_deleted > 2 and BopDataset(intact, NAME).has_gt and not BopDataset(stripped, NAME).has_gt
    _RECORDER.active, _RECORDER.opened = True, []
    try:
        with_gt = _run(intact, base / "run_intact")
    finally:
        _RECORDER.active = False
    assert _RECORDER.opened == [], f"GT files opened in a no-GT protocol: {_RECORDER.opened[:5]}"
    _RECORDER.active = True  # the hook does see a GT read (so the empty list above means something)
    try:
        BopDataset(intact, NAME).gt(1, 0)
    finally:
        _RECORDER.active = False
    assert any(Path(p).name == "scene_gt.json" for p in _RECORDER.opened)
    without_gt = _run(stripped, base / "run_stripped")
    for protocol in NO_GT_PROTOCOLS:
        cfg_a, rows_a = with_gt[protocol]
        cfg_b, rows_b = without_gt[protocol]
        # the templates sit at the generator's own camera distance (scene rule), in both folders
        assert cfg_a["template_distance"] == "scene" and cfg_a["scene_distance_mm"] is not None
        assert cfg_a == cfg_b
        assert len(rows_a) > 0
        np.testing.assert_array_equal(rows_a, rows_b)  # same poses, scores and order (time excluded)


def test_gt_free_template_distance_is_the_generators(synthetic_pair):
    """The synthetic set's template distance is the middle of the generator's camera-distance
    range (SceneConfig.distance_diameters x median diameter), from the folder's settings and
    models only."""
    from geo6dpose.onboarding.templates import generated_distance_range, scene_distance
    from geo6dpose.datagen.synthetic import SceneConfig

    _, stripped, _, _ = synthetic_pair
    ds = BopDataset(stripped, NAME)
    median_d = float(np.median([i.diameter for i in ds.models_info.values()]))
    lo, hi = SceneConfig().distance_diameters
    z, why = scene_distance(ds)
    assert z == pytest.approx(0.5 * (lo + hi) * median_d, abs=1e-2) and "generator" in why
    assert generated_distance_range(stripped / NAME)[0] == pytest.approx(lo * median_d, abs=1e-2)
    assert generated_distance_range(stripped) is None  # not a generated folder


def test_gt_free_template_distance_of_a_set_written_before_the_range_was_stated(synthetic_pair, tmp_path):
    """A generated set whose settings predate ``camera_distance_range_mm`` gets the same range from
    its ``distance_diameters`` and models' diameters (no GT, no regeneration); a settings file
    with neither is a DataError naming the fix."""
    from geo6dpose.errors import DataError
    from geo6dpose.io import read_json, write_json
    from geo6dpose.onboarding.templates import GENERATOR_SETTINGS_FILE, generated_distance_range

    _, stripped, _, _ = synthetic_pair
    old = tmp_path / NAME
    shutil.copytree(stripped / NAME / "models", old / "models")
    settings = read_json(stripped / NAME / GENERATOR_SETTINGS_FILE)
    write_json(old / GENERATOR_SETTINGS_FILE, {k: v for k, v in settings.items() if k != "camera_distance_range_mm"})
    assert generated_distance_range(old) == generated_distance_range(stripped / NAME)
    write_json(old / GENERATOR_SETTINGS_FILE, {"models": ["procedural"]})
    with pytest.raises(DataError, match="regenerate"):
        generated_distance_range(old)
