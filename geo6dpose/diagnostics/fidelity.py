"""GT-mask runs of the estimator under geometry variants: what each fidelity change does to AR.

One run = onboard the objects (template cache), estimate every target image with the GT visible
masks, score with the BOP evaluator. The variants toggle the three scene/template geometry
settings (template distance rule, crop scale reference, patch depth); ``before`` reproduces the
geometry of the releases before they existed. The oracle backbone
(:mod:`geo6dpose.features.oracle`) isolates geometry from appearance.

    python -m geo6dpose.experiments.fidelity --data lmo_rgb --backbone classical --out results/fidelity
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, config_hash, to_dict

#: name -> (template_distance, crop_reference, patch_depth)
VARIANTS = {
    "before": ("paper", "surface", "centre"),
    "scene templates": ("scene", "surface", "centre"),
    "+ centre reference": ("scene", "centre", "centre"),
    "+ median patch depth (default)": ("scene", "centre", "median"),
    "paper templates, new crop": ("paper", "centre", "median"),
    "scene templates + median patch depth": ("scene", "surface", "median"),
}
DATA = ("real3", "lmo_rgb", "synth")


def dataset_for(data: str, results: Path):
    """(BopDataset, targets or None, label) of a named data set (built on first use)."""
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.paths import shared_data_root

    if data == "real3":
        ds = BopDataset(shared_data_root() / "bop", "lmo")
        return ds, [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)], "LM-O image 3 (real RGB-D)"
    if data == "lmo_rgb":
        from geo6dpose.lmo_rgb import LABEL, build_lmo_rgb

        root = build_lmo_rgb(shared_data_root(), results / "lmo_rgb", progress=False).parent
        return BopDataset(root, "lmo"), None, f"{LABEL} (100 images)"
    if data == "synth":
        from geo6dpose.experiments.grid import SYNTHETIC, SYNTHETIC_SCENES
        from geo6dpose.synthetic import SceneConfig, generate_dataset

        root = results / "synthetic"
        if not (root / SYNTHETIC / "test").is_dir():
            generate_dataset(root, SYNTHETIC, cfg=SceneConfig(**SYNTHETIC_SCENES))
        return BopDataset(root, SYNTHETIC), None, "synthetic procedural scenes (the tiny grid's)"
    raise ValueError(f"unknown data {data!r}; one of {DATA}")


def gt_mask_run(dataset, targets, onboarding: OnboardingConfig, inference: InferenceConfig, out_dir: Path,
                backbone=None, log=print) -> dict:
    """Onboard, estimate with GT masks, evaluate. ``backbone``: a loaded backbone (the oracle)
    instead of the one ``onboarding.backbone`` names. Returns scores, fallbacks and times."""
    from geo6dpose.bop import protocols
    from geo6dpose.bop.results import result_filename
    from geo6dpose.bop.scoring import run_evaluation
    from geo6dpose.features.oracle import OracleDataset
    from geo6dpose.inference.runner import estimate_dataset, load_estimator
    from geo6dpose.io import write_json
    from geo6dpose.onboarding.onboard import onboard_dataset
    from geo6dpose.paths import templates_cache

    real = dataset
    view = OracleDataset(dataset) if onboarding.backbone.name == "oracle" else dataset
    targets = real.targets() if targets is None else targets
    priors = protocols.build_priors(real, "gt", targets=targets)
    obj_ids = sorted({p.obj_id for ps in priors.values() for p in ps})
    t0 = time.perf_counter()
    dirs = onboard_dataset(view, obj_ids, onboarding, templates_cache(), backbone=backbone, progress=False, log=log)
    t_onb = time.perf_counter() - t0
    est = load_estimator(view, next(iter(dirs.values())).parent, inference, obj_ids, backbone=backbone)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv = out_dir / result_filename("geo6d", real.name, "test")
    tpath = out_dir / "targets.json"
    write_json(tpath, [vars(t) for t in targets])
    info = estimate_dataset(view, est, priors, csv, progress=False, log=None)
    scores = run_evaluation(real.path.parent, real.name, "test", csv,
                            targets_path=tpath, out_dir=out_dir, progress=False)
    n_inst = sum(len(v) for v in priors.values())
    return {"scores": scores, "n_images": info["n_images"], "n_instances": n_inst, "n_targets": len(targets),
            "fallbacks": info["fallbacks"], "n_fallbacks": info["n_fallbacks"],
            "time_per_image_s": info["mean_time_per_image_s"], "onboarding_s": t_onb,
            "surface_to_centre_mm": {o: est.databases[o].meta.get("surface_to_centre_mm") for o in obj_ids}}


def run_variants(data: str, backbone: str, results: Path, variants=None, log=print) -> dict:
    from geo6dpose.io import write_json
    from geo6dpose.provenance import provenance

    ds, targets, label = dataset_for(data, results)
    bb = None
    if backbone == "oracle":
        from geo6dpose.features.oracle import OracleBackbone, oracle_onboarding

        bb, onb0 = OracleBackbone(), oracle_onboarding()
    else:
        onb0 = OnboardingConfig(backbone=BackboneConfig(name=backbone, layer=1 if backbone == "classical" else 9))
    out = {"data": label, "backbone": backbone, "variants": {}, **provenance()}
    for name in variants or VARIANTS:
        rule, ref, pdepth = VARIANTS[name]
        onb = replace(onb0, template_distance=rule)
        inf = replace(InferenceConfig(), crop_reference=ref, patch_depth=pdepth)
        key = config_hash({"data": data, "onb": to_dict(onb), "inf": to_dict(inf)})
        r = gt_mask_run(ds, targets, onb, inf, results / "fidelity" / "runs" / key, backbone=bb, log=log)
        r["settings"] = {"template_distance": rule, "crop_reference": ref, "patch_depth": pdepth}
        out["variants"][name] = r
        s = r["scores"]
        log(f"{data} {backbone} {name:32s} AR {s['bop19_average_recall']:.4f} (VSD {s['bop19_average_recall_vsd']:.4f} "
            f"MSSD {s['bop19_average_recall_mssd']:.4f} MSPD {s['bop19_average_recall_mspd']:.4f})  "
            f"{r['n_instances']} inst, {r['n_fallbacks']} fallbacks {r['fallbacks']}, {r['time_per_image_s']:.3f} s/img")
    write_json(results / "fidelity" / f"{data}_{backbone}.json", out)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m geo6dpose.experiments.fidelity", description=__doc__.splitlines()[0])
    p.add_argument("--data", default="lmo_rgb", choices=DATA)
    p.add_argument("--backbone", default="classical", help="classical | oracle | a DINO name (weights needed)")
    p.add_argument("--variants", default=None, help="comma-separated names (default: all of VARIANTS)")
    p.add_argument("--out", type=Path, default=Path("results"))
    a = p.parse_args(argv)
    run_variants(a.data, a.backbone, a.out, a.variants.split(",") if a.variants else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
