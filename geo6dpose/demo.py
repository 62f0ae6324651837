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

import cv2

from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig

from geo6dpose.paths import shared_data_root, templates_cache

DEMO_SCENE, DEMO_IMAGE = 2, 3


def default_backbone(name: str | None, weights: str | None) -> BackboneConfig:
    """DINOv2-B at the paper's layer 9 if weights are available, else the weight-free backbone."""
    from geo6dpose.features.backbones import default_weights_path

    if name:
        return BackboneConfig(name=name, weights=weights)
    if weights or default_weights_path("dinov2_vitb14").is_file():
        return BackboneConfig(name="dinov2_vitb14", layer=9, weights=weights)
    return BackboneConfig(name="classical", layer=1)


def demo_dataset(out: Path, log=print):
    """(datasets_root, name, scene_id, im_id, source label) of the demo image."""
    lmo = shared_data_root() / "bop" / "lmo"
    if (lmo / "test" / f"{DEMO_SCENE:06d}" / "rgb" / f"{DEMO_IMAGE:06d}.png").is_file():
        return lmo.parent, "lmo", DEMO_SCENE, DEMO_IMAGE, f"real LM-O test image {DEMO_SCENE}/{DEMO_IMAGE} ({lmo})"
    from geo6dpose.synthetic import SceneConfig, generate_dataset

    root = out / "synthetic"
    if not (root / "procedural" / "test").is_dir():
        log(f"{lmo} not found: rendering a synthetic scene of procedural objects into {root}")
        generate_dataset(root, "procedural", cfg=SceneConfig(n_scenes=1, images_per_scene=1, seed=0))
    return root, "procedural", *_first_image(root / "procedural"), f"synthetic scene of procedural objects ({root})"


def _first_image(path: Path) -> tuple[int, int]:
    from geo6dpose.bop.dataset import BopDataset

    ds = BopDataset(path.parent, path.name)
    return ds.scene_ids[0], ds.image_ids(ds.scene_ids[0])[0]


def run_demo(out: Path, detections: str | None = None, backbone: str | None = None, weights: str | None = None,
             device: str = "cpu", log=print, refine: str = "none") -> dict:
    from geo6dpose.bop import protocols
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.bop.results import result_filename
    from geo6dpose.bop.scoring import run_evaluation
    from geo6dpose.inference.runner import estimate_dataset, load_estimator
    from geo6dpose.io import atomic_write_bytes
    from geo6dpose.onboarding.onboard import onboard_dataset
    from geo6dpose.render import Renderer
    from geo6dpose.viz import pose_overlay

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    root, name, scene_id, im_id, source = demo_dataset(out, log)
    ds = BopDataset(root, name, "test")
    bcfg = default_backbone(backbone, weights)
    log(f"image: {source}")
    log(f"backbone: {bcfg.name}" + (" (weight-free classical descriptors: NOT DINOv2; accuracy is not the paper's)"
                                     if bcfg.name == "classical" else ""))
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (scene_id, im_id)]
    protocol = "gt" if detections is None else "cnos-tgt"
    log(f"masks: {'GT visible masks' if detections is None else 'CNOS detections ' + detections} (protocol {protocol})")
    priors = protocols.build_priors(ds, protocol, detections_path=detections, targets=targets)
    obj_ids = sorted({p.obj_id for ps in priors.values() for p in ps})
    cfg = replace(OnboardingConfig(), backbone=bcfg)
    tdirs = onboard_dataset(ds, obj_ids, cfg, templates_cache(), device=device)
    est = load_estimator(ds, next(iter(tdirs.values())).parent, InferenceConfig(device=device, refine=refine), obj_ids)
    csv = out / result_filename("geo6ddemo", name, "test")
    info = estimate_dataset(ds, est, priors, csv, extra_info={"protocol": protocol, "image_source": source})
    scores = {}
    if ds.has_gt:
        tpath = out / "targets_demo.json"
        from geo6dpose.io import write_json

        write_json(tpath, [{"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id,
                            "inst_count": t.inst_count} for t in targets])
        scores = run_evaluation(root, name, "test", csv, targets_path=tpath, out_dir=out / "scores")
        for k, v in scores.items():
            log(f"  {k}: {v:.4f}")
    rgb = ds.rgb(scene_id, im_id)
    K = ds.camera(scene_id, im_id).K
    from geo6dpose.bop.results import read_results_csv

    table = read_results_csv(csv)
    with Renderer(rgb.shape[1], rgb.shape[0]) as r:
        rows = table.rows()
        img = pose_overlay(rgb, [ds.model(e.obj_id) for e in rows], [e.T_cam_from_obj for e in rows], K, r)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    atomic_write_bytes(out / "overlay.png", png.tobytes())
    log(f"overlay: {out / 'overlay.png'}   total demo time {time.perf_counter() - t0:.1f} s")
    return {"csv": csv, "scores": scores, "info": info, "overlay": out / "overlay.png"}
