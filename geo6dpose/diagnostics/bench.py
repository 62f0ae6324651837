"""``geo6dpose bench`` / ``make bench``: every stage timed next to its compute floor, on this machine.

The command (:func:`bench_command`) runs, in order, the sections of its sibling modules and writes
their report (:func:`markdown`, :func:`targets`):

1. ``bench_floors``: the machine's measured matmul rates and copy bandwidth; how floors are counted
   (``max(FLOPs / peak matmul rate, bytes / bandwidth)``, FLOPs analytic, rates from this run).
2. ``bench_synthetic``: the matching kernel and its scaling with N_V and N_s; 3. RANSAC + WAE per
   instance (synthetic problems).
4. ``bench_onboarding``: onboarding of one LM-O object, fresh.
5. ``bench_image``: the real LM-O image 3 (GT masks), per stage, per backbone and precision.
6. memory and the report.

Inference-kernel backends (naive vs chunked MNN, numba vs torch, compile time, open3d) are compared
by ``python -m geo6dpose.diagnostics.bench_kernels``, apart from this command.

The machine may be shared: each number is the best of several repeats and the load average is
recorded. Timings of CUDA work call ``torch.cuda.synchronize``. Outputs: ``<out>/results.json``,
``<out>/results.md`` (``results_cuda.*`` on a GPU) and, for full runs,
``<out>/history/<date>-<device>.json``. ``bench/gpu_check.sh`` is the prepared GPU check.
"""
from __future__ import annotations

import datetime as _dt
import os
import resource
import tempfile
import time
from pathlib import Path

import torch

from geo6dpose.diagnostics.bench_floors import STAGE_NAMES, TOP_K, Timer, machine_rates, record, vit_flops
from geo6dpose.diagnostics.bench_image import IMAGE, PRECISIONS, SCENE, TIMING_ONLY, bench_image, lmo_dataset
from geo6dpose.diagnostics.bench_onboarding import bench_onboarding
from geo6dpose.diagnostics.bench_synthetic import bench_matching, bench_ransac_wae
from geo6dpose.errors import ConfigError
from geo6dpose.io import atomic_write, write_json
from geo6dpose.paths import templates_cache
from geo6dpose.provenance import provenance
from geo6dpose.runtime import retain_freed_memory

# the command and its report; STAGE_NAMES, record and vit_flops (bench_floors) are kept importable from here
__all__ = ["STAGE_NAMES", "bench_command", "markdown", "peak_rss_mib", "record", "targets", "vit_flops"]


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# --------------------------------------------------------------------------- report
def targets(res: dict) -> dict:
    t = {}
    m = res["matching"]["reference"]["float32"]
    t[f"mnn_fp32_ratio_to_floor ({m['n_s']} x {m['n_v']} templates)"] = {"value": m["ratio"], "target": 1.5, "met": m["ratio"] <= 1.5}
    rw = res["ransac_wae"]["ransac_plus_wae_seconds"]
    t["ransac_plus_wae_s_per_instance"] = {"value": rw, "target": 0.05, "met": rw < 0.05}
    img = res.get("image") or {}
    k = img.get("dinov2_vitb14/bf16 backbone")
    if k:
        v = k["total"]["per_instance_seconds"]
        t["vitb_bf16_backbone_s_per_instance"] = {"value": v, "target": 1.0, "met": v < 1.0, "weights": TIMING_ONLY}
    onb = (res.get("onboarding") or {}).get("dinov2_vitb14")
    if onb:
        t["onboarding_vitb_s"] = {"value": onb["wall"], "target": 60.0, "met": onb["wall"] < 60.0}
    return t


def _fmt(x, scale=1e3, nd=1):
    return "-" if x is None else f"{x * scale:.{nd}f}"


def markdown(res: dict) -> str:
    m = res["machine"]
    L = [f"# geo6dpose bench ({res['created']}, device {res['device']}{', quick' if res['quick'] else ''})", "",
         f"Machine: {res['provenance']['hardware']['cpu']}, {res['provenance']['hardware']['torch_threads']} torch "
         f"threads; GPU: {res['gpu']}. Load average start {res['load_average']['start'][0]:.2f}, "
         f"end {res['load_average']['end'][0]:.2f} (shared machine: best of repeats).", "",
         "Measured floors: " + ", ".join(f"{k} matmul peak {v['peak_gflops']:.0f} GFLOP/s"
                                         for k, v in m["matmul"].items())
         + f"; copy bandwidth {m['copy_bandwidth_gbs']:.1f} GB/s.", ""]
    img = res.get("image")
    if img:
        L += ["## LM-O image 3, GT masks, per stage (ms per image; floor = max(FLOPs/peak, bytes/bandwidth))", "",
              "| backbone / dtype | " + " | ".join(STAGE_NAMES) + " | total | per instance |",
              "|---" * (len(STAGE_NAMES) + 3) + "|"]
        for key, v in img.items():
            if not isinstance(v, dict) or "total" not in v:
                continue
            cells = [f"{_fmt(v[s]['seconds'])} / {_fmt(v[s]['floor_seconds'], nd=2)}"
                     + (f" ({v[s]['ratio']:.1f}x)" if v[s]["ratio"] else "") for s in STAGE_NAMES]
            L.append(f"| {key} ({v['weights']}) | " + " | ".join(cells)
                     + f" | {_fmt(v['total']['seconds'])} | {_fmt(v['total']['per_instance_seconds'])} |")
        L += ["", f"{img['instances']} instances, {img['templates_per_object']} templates per object. "
              "Cells: time / floor (ratio).", ""]
        L += ["### Precision vs fp32 on this image (GT masks)", "",
              "Template descriptors are stored float16 in every row (the database format) and upcast "
              "for float32 matching, which is exact (tests/test_matching.py). The classical backbone is "
              "numpy, so for it only the matching precision varies. The ViT-B rows use random weights: "
              "they show how far each precision moves this pipeline's choices, not accuracy.", "",
              "| backbone | variant (backbone / matching) | same template | max rotation deg | "
              "max translation mm | max MSSD mm | AR |", "|---|---|---|---|---|---|---|"]
        for key, study in img.items():
            if not key.endswith("/precision"):
                continue
            for name, v in study.items():
                bdt, mdt = PRECISIONS[name]
                L.append(f"| {key.split('/')[0]} | {name} ({bdt} / {mdt}) | {v['same_template']}/{v['n']} | "
                         f"{v['max_rotation_deg']:.3f} | {v['max_translation_mm']:.3f} | {v['max_mssd_mm']:.3f} | "
                         + ("-" if v["ar"] is None else f"{100 * v['ar']:.1f}") + " |")
        L.append("")
        vit = img.get("dinov2_vitb14/precision")
        if vit:
            L += [f"ViT-B (random weights) poses are fallbacks in every variant "
                  f"({', '.join(str(v['fallbacks']) for v in vit.values())} of 1), so its matching is compared "
                  f"instead, against fp32 (top-{TOP_K} template overlap, identical nearest template patch / "
                  "mutual flag over all templates x scene patches, mutual matches):", "",
                  "| variant | top-k overlap | same best template | nearest identical | mutual identical | "
                  "mutual matches (fp32) |", "|---|---|---|---|---|---|"]
            for name, v in vit.items():
                a = v["matching_vs_fp32"]
                L.append(f"| {name} | {a['top_k_overlap']:.2f} | {a['same_best_template']} | "
                         f"{a['nearest_identical']:.4f} | {a['mutual_identical']:.4f} | "
                         f"{a['mutual_matches']} ({a['mutual_matches_fp32']}) |")
            L.append("")
    mt = res["matching"]
    L += ["## Matching kernel (synthetic banks, D = 256)", "", "| dtype | N_V | N_s | sum N_i | ms | floor ms | ratio |",
          "|---|---|---|---|---|---|---|"]
    for row in [dict(r, dtype=k) for k, r in mt["reference"].items()] + mt["scaling_nv"] + mt["scaling_ns"]:
        L.append(f"| {row['dtype']} | {row['n_v']} | {row['n_s']} | {row['sum_n_i']} | {_fmt(row['seconds'])} | "
                 f"{_fmt(row['floor_seconds'], nd=2)} | {row['ratio']:.2f} |")
    L += ["", "Reference problem vs its own chunked matmuls timed alone (same duration, so machine load "
          "biases both alike): " + ", ".join(f"{k} {v['seconds'] * 1e3:.0f} ms vs {v['matmul_only_seconds'] * 1e3:.0f} ms "
                                            f"({v['ratio_to_matmul_only']:.2f}x)" for k, v in mt["reference"].items()) + "."]
    f16 = mt.get("reference_float16_storage")
    if f16:
        L += ["", f"Float32 matching on float16 storage (what inference keeps: {f16['mib']:.0f} MiB instead of "
              f"{f16['packed_float32_mib']:.0f} MiB, upcast per chunk): {f16['seconds'] * 1e3:.0f} ms vs "
              f"{f16['packed_float32_seconds'] * 1e3:.0f} ms on a packed float32 copy "
              f"({f16['ratio_to_packed_float32']:.2f}x), identical matches."]
    rw = res["ransac_wae"]
    L += ["", "## RANSAC + WAE (synthetic top-15, 1000 iterations)", "",
          f"RANSAC {_fmt(rw['ransac']['seconds'])} ms (floor {_fmt(rw['ransac']['floor_seconds'], nd=2)} ms), "
          f"WAE {_fmt(rw['wae']['seconds'])} ms (floor {_fmt(rw['wae']['floor_seconds'], nd=2)} ms).", ""]
    onb = res.get("onboarding")
    if onb:
        L += ["## Onboarding of one LM-O object", "", "| backbone | templates | render s | features s | pca s | total s |",
              "|---|---|---|---|---|---|"]
        for k, v in onb.items():
            if isinstance(v, dict) and "templates" in v:
                L.append(f"| {k} ({v['weights']}, {v['feature_dtype']}) | {v['templates']} | {v['render']:.1f} | "
                         f"{v['features']:.1f} | {v['pca']:.1f} | {v['wall']:.1f} |")
        vf = (onb.get("dinov2_vitb14") or {}).get("features_per_template")
        if vf:
            L += ["", "ViT-B backbone per 420 px template (batch of 8, layer 9): "
                  + ", ".join(f"{k} {v['seconds'] * 1e3:.0f} ms (floor {v['floor_seconds'] * 1e3:.0f} ms, "
                              f"{v['ratio']:.1f}x)" for k, v in vf.items() if isinstance(v, dict))
                  + ". Floor = FLOPs / matmul peak; attention's softmax (88 M exponentials per template "
                  "at layer 9) is not in it."
                  + (f" Page faults per bf16 template: {vf['bfloat16_page_faults_per_template']:.0f} (glibc keeps "
                     f"freed memory, geo6dpose.runtime: {'yes' if vf['freed_memory_retained'] else 'no'})."
                     if "bfloat16_page_faults_per_template" in vf else "")]
        rp = onb["render_profile_s"]
        L += ["", "Render of one 420 px template: geometry pass " + _fmt(rp["geometry_only"]) + " ms, with colour 1x "
              + _fmt(rp["colour_1x"]) + " ms, 2x supersampled " + _fmt(rp["colour_2x"]) + " ms"
              + (f" (pyrender's own renderer and shader, same pixels: {_fmt(rp['colour_2x_stock_pyrender'])} ms)"
                 if "colour_2x_stock_pyrender" in rp else "") + ".", ""]
    mem = res["memory"]
    L += ["## Memory", "", f"Peak RSS {mem['peak_rss_mib']:.0f} MiB. Template storage per object (on disk): "
          + ", ".join(f"{k} {v:.1f} MiB" for k, v in mem.get("template_storage_mib", {}).items()) + ".", "",
          "## Targets", "", "| target | value | goal | met |", "|---|---|---|---|"]
    for k, v in res["targets"].items():
        L.append(f"| {k} | {v['value']:.3f} | {v['target']} | {'yes' if v['met'] else 'no'} |")
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------- the command
def bench_command(out: Path, device: str = "cpu", quick: bool = False, log=print) -> dict:
    """Run the benchmark and write ``results.json`` / ``results.md`` (and a history entry) to ``out``."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: torch.cuda.is_available() is False on this machine "
                          "(CPU-only torch or no GPU); run the bench with --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"bench --device must be cpu or cuda, got {device!r}")
    out = Path(out)
    t0 = time.perf_counter()
    retain_freed_memory()  # as the command line does (geo6dpose.runtime): the bench times what users run
    torch.manual_seed(0)
    timer = Timer(dev)
    res = {"created": _dt.datetime.now().isoformat(timespec="seconds"), "device": str(dev), "quick": quick,
           "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else
           "none available on this machine (CUDA path import-safe, untested here)",
           "load_average": {"start": list(os.getloadavg())}}
    log(f"[bench 1/6] machine floors (matmul GFLOP/s, copy bandwidth) on {dev}")
    res["machine"] = machine_rates(dev, timer, quick)
    log("[bench 2/6] matching kernel and its scaling with N_V and N_s")
    res["matching"] = bench_matching(dev, timer, res["machine"], quick, log)
    log("[bench 3/6] RANSAC + WAE per instance")
    res["ransac_wae"] = bench_ransac_wae(dev, timer, res["machine"], quick, log)
    ds = lmo_dataset()
    scratch = tempfile.TemporaryDirectory(prefix="geo6d-bench-")
    cache = Path(scratch.name) if quick else templates_cache()  # quick: tiny throw-away templates
    if ds is None:
        log("[bench 4/6] real LM-O image not found: onboarding and image sections skipped")
        res["image"] = res["onboarding"] = None
    else:
        with tempfile.TemporaryDirectory(prefix="geo6d-bench-vit-") as keep:
            log("[bench 4/6] onboarding of one LM-O object (fresh)")
            res["onboarding"], vit_dir = bench_onboarding(ds, dev, timer, res["machine"], quick, Path(keep), log)
            log(f"[bench 5/6] real LM-O image {SCENE}/{IMAGE}, GT masks, per stage")
            res["image"] = bench_image(ds, dev, timer, res["machine"], quick, cache, vit_dir, log)
    scratch.cleanup()
    log("[bench 6/6] memory and report")
    storage = {}
    if res["onboarding"]:
        storage = {k: v["storage_mib"] for k, v in res["onboarding"].items() if isinstance(v, dict) and "storage_mib" in v}
    res["memory"] = {"peak_rss_mib": peak_rss_mib(), "template_storage_mib": storage,
                     # inference keeps one descriptor copy per object, packed float16 (was: a padded
                     # float32 copy, V x N_max x 256 x 4 B, plus a packed float32 one)
                     "packed_descriptors_mib_per_object": {k: v["templates"] * v["mean_patches"] * 256 * 2 / 2**20
                                                           for k, v in (res["onboarding"] or {}).items()
                                                           if isinstance(v, dict) and "mean_patches" in v}}
    res["targets"] = targets(res)
    res["load_average"]["end"] = list(os.getloadavg())
    res["bench_seconds"] = time.perf_counter() - t0
    res["provenance"] = provenance()
    stem = "results" if dev.type == "cpu" else f"results_{dev.type}"  # CPU and GPU numbers side by side
    write_json(out / f"{stem}.json", res)
    with atomic_write(out / f"{stem}.md") as f:
        f.write(markdown(res))
    if not quick:  # a second run on the same day keeps the first: history entries are records
        hist = out / "history" / f"{res['created'][:10]}-{dev.type}.json"
        if hist.exists():
            hist = hist.with_name(f"{res['created'][:10]}-{res['created'][11:19].replace(':', '')}-{dev.type}.json")
        write_json(hist, res)
    log(f"wrote {out / stem}.json and {out / stem}.md in {res['bench_seconds']:.0f} s")
    return res
