"""GT-mask runs of the estimator under geometry variants: what each fidelity change does to AR.

One run = onboard the objects (template cache), estimate every target image with the GT visible
masks, score with the BOP evaluator. The variants toggle the three scene/template geometry
settings (template distance rule, crop scale reference, patch depth); ``before`` reproduces the
geometry of the releases before they existed. The oracle backbone
(:mod:`geo6dpose.features.oracle`) isolates geometry from appearance.

    python -m geo6dpose.diagnostics.fidelity --data lmo_rgb --backbone classical --out results/fidelity
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, config_hash, to_dict
from geo6dpose.datagen.sources import lmo_image_source, lmo_rgb_source, synthetic_source
from geo6dpose.errors import ConfigError
from geo6dpose.features.oracle import OracleDataset
from geo6dpose.pipeline import DatasetRun, run_dataset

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
    """(BopDataset, targets or None, label) of a named data set (:mod:`geo6dpose.datagen.sources`)."""
    if data not in DATA:
        raise ConfigError(f"unknown data {data!r}; one of {DATA}")
    src = {"real3": lmo_image_source, "lmo_rgb": lambda r: lmo_rgb_source(r, selection=None),
           "synth": synthetic_source}[data](results)
    if src is None:
        raise ConfigError(f"{data}: ../shared/data is absent here")
    ds = src.dataset()
    return ds, (ds.targets(src.targets_path) if src.targets_path else None), src.label


def gt_mask_run(dataset, targets, onboarding: OnboardingConfig, inference: InferenceConfig, out_dir: Path,
                backbone=None, log=print) -> dict:
    """Onboard, estimate with GT masks, evaluate (:func:`geo6dpose.pipeline.run_dataset`).
    ``targets``: those to run (None: the dataset's). ``backbone``: a loaded backbone (the oracle)
    instead of the one ``onboarding.backbone`` names. Returns scores, fallbacks and times."""
    view = OracleDataset(dataset) if onboarding.backbone.name == "oracle" else dataset
    images = None if targets is None else tuple(sorted({(t.scene_id, t.im_id) for t in targets}))
    run = DatasetRun("gt", onboarding, inference, images=images)
    res = run_dataset(dataset, run, out_dir, view=view, backbone=backbone, log=log)
    info, est = res.info, res.estimator
    return {"scores": res.scores, "n_images": info["n_images"], "n_instances": info["n_estimates"],
            "n_targets": len(res.targets), "fallbacks": info["fallbacks"], "n_fallbacks": info["n_fallbacks"],
            "time_per_image_s": info["mean_time_per_image_s"], "onboarding_s": res.stage_s["onboard"],
            "surface_to_centre_mm": {o: est.databases[o].meta.get("surface_to_centre_mm") for o in res.obj_ids}}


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
    p = argparse.ArgumentParser(prog="python -m geo6dpose.diagnostics.fidelity", description=__doc__.splitlines()[0])
    p.add_argument("--data", default="lmo_rgb", choices=DATA)
    p.add_argument("--backbone", default="classical", help="classical | oracle | a DINO name (weights needed)")
    p.add_argument("--variants", default=None, help="comma-separated names (default: all of VARIANTS)")
    p.add_argument("--out", type=Path, default=Path("results"))
    a = p.parse_args(argv)
    run_variants(a.data, a.backbone, a.out, a.variants.split(",") if a.variants else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
