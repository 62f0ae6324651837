"""``geo6dpose bench``: onboarding of one LM-O object, fresh, split into render / features / PCA.

Also the ViT-B backbone per 420 px template next to its floor (fp32, bf16, bf16 autocast; page
faults of the bf16 path) and a render profile of one template view (geometry pass, colour at 1x
and 2x, and pyrender's own shader on the same pixels).
"""
from __future__ import annotations

import math
import resource
import time
from dataclasses import replace
from pathlib import Path

import torch

from geo6dpose.config import OnboardingConfig
from geo6dpose.diagnostics.bench_floors import vit_flops
from geo6dpose.diagnostics.bench_image import CLASSICAL_CONFIG, IMAGE, QUICK_VIEWS, SCENE, TIMING_ONLY, VITB
from geo6dpose.features.backbones import load_backbone
from geo6dpose.onboarding.onboard import onboard_object
from geo6dpose.onboarding.templates import template_camera, template_poses
from geo6dpose.render import Renderer
from geo6dpose.runtime import retain_freed_memory


def per_template_features(bb, timer, machine) -> dict:
    """Backbone seconds per 420 px template (batch of 8, as onboarding runs) next to the floor:
    fp32, the bf16 path (weights cast once, micro-batches) and plain bf16 autocast of the same
    net (the former path), each with ``vit_flops / peak`` of its dtype."""
    x = torch.rand(8, 3, 420, 420, generator=torch.Generator().manual_seed(0)).to(bb.device)
    flops = vit_flops(bb.grid ** 2 + 1 + bb.spec.registers, bb.feature_dim, bb.layer)

    def autocast():
        with torch.inference_mode(), torch.autocast(bb.device.type, dtype=torch.bfloat16):
            bb._forward(x)

    runs = {"float32": (lambda: bb.extract(x), "float32"),
            "bfloat16": (lambda: bb.extract(x, dtype=torch.bfloat16), "bfloat16"),
            "bfloat16_autocast": (autocast, "bfloat16")}
    best = {"float32": timer.best(runs["float32"][0], 1)}
    for _ in range(4):  # the two bf16 variants interleaved, so load from other processes hits both alike
        for name in ("bfloat16", "bfloat16_autocast"):
            best[name] = min(best.get(name, math.inf), timer.best(runs[name][0], 1, warmup=0))
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    runs["bfloat16"][0]()
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 8
    out = {"bfloat16_page_faults_per_template": faults, "freed_memory_retained": retain_freed_memory()}
    for name, (_, dt) in runs.items():
        t = best[name] / 8
        floor = flops / (machine["matmul"][dt]["peak_gflops"] * 1e9)
        out[name] = {"seconds": t, "floor_seconds": floor, "ratio": t / floor}
    out["flops"] = flops
    return out


def bench_onboarding(ds, device, timer, machine, quick: bool, keep: Path, log) -> tuple[dict, Path | None]:
    """Onboarding of one LM-O object, fresh (no cache), split into render / features / PCA.

    Returns the record and the folder where the ViT-B database was saved (None in quick mode).
    """
    oid = 1
    onb = replace(OnboardingConfig(), **QUICK_VIEWS) if quick else OnboardingConfig()
    camera = ds.camera(SCENE, IMAGE)
    mesh, diameter = ds.model(oid), ds.models_info[oid].diameter
    out, vit_dir = {"obj_id": oid}, None
    backbones = [("classical", CLASSICAL_CONFIG, "float32")] + ([] if quick else [("dinov2_vitb14", VITB, "bfloat16")])
    with Renderer(420, 420) as renderer:
        for label, bcfg, fdt in backbones:
            bb = load_backbone(bcfg, device)
            t = time.perf_counter()
            db = onboard_object(mesh, oid, diameter, camera, replace(onb, backbone=bcfg, feature_dtype=fdt), bb,
                                renderer, progress=False)
            total = time.perf_counter() - t
            out[label] = {**db.meta["timings_s"], "wall": total, "templates": db.num_templates,
                          "feature_dtype": fdt, "storage_mib": db.storage_bytes() / 2**20,
                          "mean_patches": float(db.counts().mean()),
                          "weights": TIMING_ONLY if bcfg.random_init else "weight-free"}
            log(f"  onboarding obj {oid} {label} ({fdt}): {db.num_templates} templates in {total:.1f} s "
                f"(render {db.meta['timings_s']['render']:.1f}, features {db.meta['timings_s']['features']:.1f}, "
                f"pca {db.meta['timings_s']['pca']:.1f})")
            if bcfg.random_init:
                vit_dir = db.save(keep / f"obj_{oid:06d}")
                out[label]["features_per_template"] = per_template_features(bb, timer, machine)
        # render profile of one template view: geometry pass alone, colour at 1x and 2x
        K_R = template_camera(camera, 420)
        T = template_poses(mesh, diameter, K_R, onb.alpha_deg, onb.delta_deg, onb.object_px)[0]
        r = lambda rend=renderer, **kw: rend.render([mesh], T[None], K_R.K, width=420, height=420, **kw)
        reps = 2 if quick else 10
        with Renderer(420, 420, stock_pyrender=True) as stock:  # the same pixels, pyrender's own shader
            out["render_profile_s"] = {"geometry_only": timer.best(lambda: r(depth_only=True), reps),
                                       "colour_1x": timer.best(lambda: r(supersample=1), reps),
                                       "colour_2x": timer.best(lambda: r(supersample=2), reps),
                                       "colour_2x_stock_pyrender": timer.best(lambda: r(stock, supersample=2), reps)}
    return out, vit_dir
