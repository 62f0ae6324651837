"""The crash-free sweep (issue 9, part 4) on a small synthetic set: counts, skips, error capture, CLI."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.protocols import build_priors
from geo6dpose.config import BackboneConfig, OnboardingConfig
from geo6dpose.diagnostics import sweep as SW
from geo6dpose.datagen.synthetic import DetectionNoise, SceneConfig, detections_filename, generate_dataset

NAME = "sweeptest"
# What `geo6dpose sweep --alpha 60 --delta 120` builds: the CLI test then reuses the onboarding.
ONBOARDING = replace(OnboardingConfig(), backbone=BackboneConfig(name="classical", layer=1), alpha_deg=60.0,
                     delta_deg=120.0)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep_data")
    cfg = SceneConfig(n_scenes=1, images_per_scene=2, width=320, height=240, objects_per_scene=(2, 3), seed=0,
                      detection_noise=DetectionNoise(false_positives_per_image=0.0))
    generate_dataset(root, NAME, cfg=cfg)
    det = root / NAME / "detections" / detections_filename(NAME)
    src = SW.SweepSource(NAME, root, "synthetic test set", det, "simulated CNOS-format detections")
    cache = tmp_path_factory.mktemp("sweep_cache")
    return dict(root=root, src=src, cache=cache, ds=BopDataset(root, NAME))


def _expected_instances(ds, protocol, det):
    pri = build_priors(ds, protocol, detections_path=None if protocol == "gt" else det)
    return {k: len(v) for k, v in pri.items()}


def test_sweep_counts_every_image_protocol_and_skip(synth, tmp_path):
    src = synth["src"]
    no_det = replace(src, detections=None, detections_label="no detections for this copy")
    out = tmp_path / "sweep"
    s = SW.run_sweep(out, sources=[src, no_det], onboarding=ONBOARDING, templates=synth["cache"] / "templates",
                     progress=False, log=lambda *a: None)
    n_img = len(synth["ds"].image_ids(1))
    expected = {p: _expected_instances(synth["ds"], p, src.detections) for p in SW.PROTOCOLS}
    runs = {(i, r["protocol"]): r for i, r in enumerate(s["runs"])}
    for p in SW.PROTOCOLS:
        r = runs[(SW.PROTOCOLS.index(p), p)]
        assert r["skipped"] is None and r["images"] == n_img and r["n_errors"] == 0
        assert r["instances"] == sum(expected[p].values()) > 0
        assert r["geometric"] + r["n_fallbacks"] == r["instances"]
    # the copy without detections runs GT only and says why the CNOS protocols did not run
    second = s["runs"][len(SW.PROTOCOLS):]
    assert [r["skipped"] for r in second] == [None, "no detections for this copy", "no detections for this copy"]
    t = s["totals"]
    assert t["errors"] == 0 and t["images"] == 2 * n_img and t["image_runs"] == 4 * n_img
    assert t["instances"] == 2 * sum(expected["gt"].values()) + sum(expected["cnos-tgt"].values()) + \
        sum(expected["cnos-conf"].values())
    assert sum(s["fallbacks_by_reason"].values()) == t["fallbacks"]
    on_disk = json.loads((out / SW.SUMMARY_JSON).read_text())
    assert on_disk["totals"] == t and on_disk["runs"] == s["runs"]
    md = (out / SW.SUMMARY_MD).read_text()
    assert "not run: no detections for this copy" in md and f"| {t['errors']} |" in md


def test_sweep_records_a_crash_finishes_and_exits_nonzero(synth, tmp_path, monkeypatch):
    from geo6dpose import cli
    from geo6dpose.inference.estimator import Geo6DPoseEstimator

    real = Geo6DPoseEstimator.estimate_image
    calls = []

    def flaky(self, rgb, depth, K, instances):
        calls.append(1)
        if len(calls) == 2:  # the second image of the first protocol
            raise RuntimeError("simulated crash\nwith a second line that must not reach the summary")
        return real(self, rgb, depth, K, instances)

    monkeypatch.setattr(Geo6DPoseEstimator, "estimate_image", flaky)
    monkeypatch.setattr(SW, "discover_sources", lambda *a, **k: [synth["src"]])
    monkeypatch.setenv("GEO6D_CACHE", str(synth["cache"]))
    out = tmp_path / "cli_sweep"
    rc = cli.main(["sweep", "--out", str(out), "--alpha", "60", "--delta", "120", "--protocols", "gt,cnos-tgt"])
    assert rc == 1
    s = json.loads((out / SW.SUMMARY_JSON).read_text())
    assert s["totals"]["errors"] == 1
    (err,) = s["errors"]
    im2 = synth["ds"].image_ids(1)[1]
    assert (err["dataset"], err["protocol"], err["scene_id"], err["im_id"], err["stage"]) == (NAME, "gt", 1, im2,
                                                                                              "estimate")
    assert err["error"] == "RuntimeError: simulated crash"
    # the sweep went on: both protocols ran on every image
    assert [r["images"] for r in s["runs"]] == [2, 2] and len(calls) == 4
    assert s["runs"][1]["n_errors"] == 0 and s["runs"][1]["instances"] > 0


def test_pose_and_reason_helpers():
    assert SW.fallback_kind("3 valid scene points < 20") == SW.fallback_kind("17 valid scene points < 20")
    assert SW.fallback_kind("empty mask") == "empty mask"
    assert SW.pose_problem(np.eye(4)) is None
    bad = np.eye(4)
    bad[0, 0] = 2.0
    assert "orthonormal" in SW.pose_problem(bad)
    bad[0, 0] = np.nan
    assert "finite" in SW.pose_problem(bad)
    assert SW.one_line(ValueError("a\nb")) == "ValueError: a"
    assert SW.one_line(KeyError()) == "KeyError"
