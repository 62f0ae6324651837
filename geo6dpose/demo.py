"""``geo6dpose demo``: the main job end to end on an embedded default.

Real LM-O image 3 from ``../shared/data`` when present (else a synthetic scene of the project's
procedural objects), GT visible masks as detections (or a CNOS JSON), DINOv2-B when its
weights are installed (else the weight-free classical backbone, and it says so). Writes the result
CSV, its BOP scores when GT exists, and a PNG overlay of the estimated poses.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.results import read_results_csv
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.datagen.sources import LMO_IMAGE, lmo_image_dataset
from geo6dpose.features.backbones import default_weights_path
from geo6dpose.io import write_png
from geo6dpose.paths import shared_data_root
from geo6dpose.pipeline import DatasetRun, run_dataset
from geo6dpose.render import Renderer
from geo6dpose.datagen import synthetic
from geo6dpose.viz import pose_overlay


def default_backbone(name: str | None, weights: str | None) -> BackboneConfig:
    """DINOv2-B at the paper's layer 9 if weights are available, else the weight-free backbone."""
    if name:
        return BackboneConfig(name=name, weights=weights)
    if weights or default_weights_path("dinov2_vitb14").is_file():
        return BackboneConfig(name="dinov2_vitb14", layer=9, weights=weights)
    return BackboneConfig(name="classical", layer=1)


def demo_dataset(out: Path, log=print):
    """(datasets_root, name, scene_id, im_id, source label) of the demo image."""
    lmo = shared_data_root() / "bop" / "lmo"
    if lmo_image_dataset() is not None:
        scene_id, im_id = LMO_IMAGE
        return lmo.parent, "lmo", scene_id, im_id, f"real LM-O test image {scene_id}/{im_id} ({lmo})"
    root = out / "synthetic"
    if not (root / "procedural" / "test").is_dir():
        log(f"{lmo} not found: rendering a synthetic scene of procedural objects into {root}")
        synthetic.generate_dataset(root, "procedural", cfg=synthetic.SceneConfig(n_scenes=1, images_per_scene=1, seed=0))
    return root, "procedural", *_first_image(root / "procedural"), f"synthetic scene of procedural objects ({root})"


def _first_image(path: Path) -> tuple[int, int]:
    ds = BopDataset(path.parent, path.name)
    return ds.scene_ids[0], ds.image_ids(ds.scene_ids[0])[0]


def run_demo(out: Path, detections: str | None = None, backbone: str | None = None, weights: str | None = None,
             device: str = "cpu", log=print, refine: str = "none") -> dict:
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    root, name, scene_id, im_id, source = demo_dataset(out, log)
    ds = BopDataset(root, name, "test")
    bcfg = default_backbone(backbone, weights)
    log(f"image: {source}")
    log(f"backbone: {bcfg.name}" + (" (weight-free classical descriptors: NOT DINOv2; accuracy is not the paper's)"
                                     if bcfg.name == "classical" else ""))
    protocol = "gt" if detections is None else "cnos-tgt"
    log(f"masks: {'GT visible masks' if detections is None else 'CNOS detections ' + detections} (protocol {protocol})")
    run = DatasetRun(protocol, replace(OnboardingConfig(), backbone=bcfg), InferenceConfig(device=device, refine=refine),
                     detections_path=detections, images=((scene_id, im_id),))
    res = run_dataset(ds, run, out, method="geo6ddemo", extra_info={"image_source": source},
                      scores_dir=out / "scores", progress=True, log=log)
    for k, v in res.scores.items():
        log(f"  {k}: {v:.4f}")
    rgb = ds.rgb(scene_id, im_id)
    K = ds.camera(scene_id, im_id).K
    rows = read_results_csv(res.csv).rows()
    with Renderer(rgb.shape[1], rgb.shape[0]) as r:
        img = pose_overlay(rgb, [ds.model(e.obj_id) for e in rows], [e.T_cam_from_obj for e in rows], K, r)
    write_png(out / "overlay.png", img)
    log(f"overlay: {out / 'overlay.png'}   total demo time {time.perf_counter() - t0:.1f} s")
    return {"csv": res.csv, "scores": res.scores, "info": res.info, "overlay": out / "overlay.png"}
