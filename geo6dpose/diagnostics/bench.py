"""``geo6dpose bench`` / ``make bench``: every stage timed next to its compute floor, on this machine.

Floors are measured in the same run, never assumed: matmul GFLOP/s of ``torch.mm`` at the shapes
the pipeline uses (matching block, ViT-B qkv and MLP), per dtype, and memory bandwidth of a large
copy. A stage's floor is ``max(FLOPs / peak matmul rate, bytes / bandwidth)`` with FLOPs counted
analytically:

* backbone (ViT, per crop, ``N`` tokens, width ``D``, ``L`` blocks run):
  ``L (24 N D^2 + 4 N^2 D) + 2 (N - 1) 3 p^2 D`` (qkv, attention, projection, MLP ratio 4, patch
  embedding); the classical backbone (SIFT) has no FLOP model (floor null).
* pca: ``2 N_s D D_pca``.  matching: ``2 N_s sum(N_i) D_pca`` (the MNN matmul; its byte floor
  is one read of the template descriptors).
* ransac: per problem and iteration ``21 C + 300`` (one rigid transform + squared residual per
  correspondence, plus the 3-point fit), at the fp32 matmul rate: a lower bound, since scoring
  is the same multiply-adds a GEMM does, with worse reuse.
* wae: per hypothesis ``21 P`` (transform + project the P model points) plus per
  correspondence ``21 + 8 ceil(log2 M)`` (one distance per kd-tree level), at the fp32 rate.
* crop: bytes of the warped crops and masks (written once, source read once) over the bandwidth.

Precision (``PRECISIONS``): on LM-O image 3 (GT masks) each backbone / matching dtype pair is
compared with fp32: templates chosen, rotation / translation / MSSD deltas and AR (classical,
real poses), and, where poses are all fallbacks (ViT-B with random weights), the matching itself
(top-k overlap, identical nearest neighbours and mutual flags).

The machine may be shared: each number is the best of several repeats and the load average is
recorded. Timings of CUDA work call ``torch.cuda.synchronize``. Outputs: ``<out>/results.json``,
``<out>/results.md`` (``results_cuda.*`` on a GPU) and, for full runs,
``<out>/history/<date>-<device>.json``. ``bench/gpu_check.sh`` is the prepared GPU check.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, torch_dtype
from geo6dpose.errors import ConfigError
from geo6dpose.io import atomic_write, write_json
from geo6dpose.runtime import retain_freed_memory

SCENE, IMAGE = 2, 3  # the LM-O image with RGB-D
TOP_K = InferenceConfig().top_k
VITB = BackboneConfig(name="dinov2_vitb14", layer=9, random_init=True)
CLASSICAL = BackboneConfig(name="classical", layer=1)
TIMING_ONLY = "random weights, timing only"
STAGE_NAMES = ("crop", "backbone", "pca", "matching", "ransac", "wae")


# --------------------------------------------------------------------------- timing helpers
class Timer:
    """Best-of-``repeats`` wall time of a callable on ``device`` (synchronised on CUDA)."""

    def __init__(self, device: torch.device):
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def paired(self, fn, ref, repeats: int) -> tuple[float, float]:
        """Best times of ``fn`` and of a reference ``ref`` run alternately, so that load from
        other processes hits both alike."""
        a, b = math.inf, math.inf
        fn(), ref()
        for _ in range(max(1, repeats)):
            b = min(b, self.best(ref, 3, warmup=0))
            a = min(a, self.best(fn, 1, warmup=0))
        return a, b

    def best(self, fn, repeats: int, warmup: int = 1) -> float:
        for _ in range(warmup):
            fn()
        self.sync()
        best = math.inf
        for _ in range(max(1, repeats)):
            t = time.perf_counter()
            fn()
            self.sync()
            best = min(best, time.perf_counter() - t)
        return best


def record(seconds: float, flops: float | None, bytes_: float | None, rate: float | None, bw: float,
           **extra) -> dict:
    """One stage: its time, its floor ``max(flops / rate, bytes / bw)`` and their ratio."""
    floors = []
    if flops is not None and rate:
        floors.append(flops / rate)
    if bytes_ is not None and bw:
        floors.append(bytes_ / bw)
    floor = max(floors) if floors else None
    return {"seconds": float(seconds), "floor_seconds": floor,
            "ratio": float(seconds / floor) if floor else None,
            "flops": None if flops is None else float(flops),
            "bytes": None if bytes_ is None else float(bytes_), **extra}


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# --------------------------------------------------------------------------- machine floors
def vit_flops(tokens: int, dim: int, blocks: int, patch: int = 14) -> float:
    """FLOPs of one ViT forward through ``blocks`` blocks (see module docstring)."""
    per_block = 24 * tokens * dim ** 2 + 4 * tokens ** 2 * dim
    return float(blocks * per_block + 2 * (tokens - 1) * 3 * patch ** 2 * dim)


def machine_rates(device: torch.device, timer: Timer, quick: bool) -> dict:
    """Measured matmul GFLOP/s per dtype at the pipeline's shapes, and copy bandwidth (GB/s)."""
    g = torch.Generator().manual_seed(0)
    tokens = 901 * (2 if quick else 8)  # a batch of 420 px crops: 900 patches + cls
    shapes = {"matching 900x256 @ 256x2400": (900, 256, 2400),
              f"vit qkv {tokens}x768 @ 768x2304": (tokens, 768, 2304),
              f"vit mlp {tokens}x768 @ 768x3072": (tokens, 768, 3072)}
    rates = {}
    for name in ("float32", "bfloat16"):
        dt, per = torch_dtype("bench dtype", name), {}
        for label, (m, k, n) in shapes.items():
            a = torch.randn(m, k, generator=g).to(device, dt)
            b = torch.randn(n, k, generator=g).to(device, dt)
            t = timer.best(lambda a=a, b=b: torch.mm(a, b.T), 3 if quick else 10)
            per[label] = 2 * m * k * n / t / 1e9
        rates[name] = {"per_shape_gflops": per, "peak_gflops": max(per.values())}
    n = (32 if quick else 128) << 20  # floats
    src = torch.ones(n, device=device)
    dst = torch.empty_like(src)
    t = timer.best(lambda: dst.copy_(src), 3 if quick else 8)
    return {"matmul": rates, "copy_bandwidth_gbs": 2 * n * 4 / t / 1e9, "copy_mib": n * 4 / 2**20}


# --------------------------------------------------------------------------- matching kernel
def synthetic_bank(V: int, D: int, seed: int, nmax: int = 400, lo: int = 200):
    """V templates with U(lo, nmax) unit-norm random descriptors each (a worst case for bf16)."""
    from geo6dpose.inference.matching import l2_normalize

    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(lo, nmax + 1, (V,), generator=g)
    valid = torch.arange(nmax)[None] < counts[:, None]
    return l2_normalize(torch.randn(V, nmax, D, generator=g)), valid, int(counts.sum())


def bench_matching(device, timer, machine, quick: bool, log) -> dict:
    from geo6dpose.inference.matching import l2_normalize, mutual_nearest_neighbours

    D = 256
    bw = machine["copy_bandwidth_gbs"] * 1e9
    nvs = (20, 60) if quick else (120, 270, 360, 396, 618, 1464)
    nss = (100,) if quick else (100, 300, 600, 900)
    ref_v, ref_ns = (60, 300) if quick else (396, 900)
    reps = 2 if quick else 4
    out = {"reference": {}, "scaling_nv": [], "scaling_ns": []}

    def one(V, ns, name, seed=0):
        tmpl, valid, total = synthetic_bank(V, D, seed)
        dt = torch_dtype("bench dtype", name)
        tmpl, valid = tmpl.to(device, dt), valid.to(device)
        g = torch.Generator().manual_seed(seed + 1)
        scene = l2_normalize(torch.randn(ns, D, generator=g)).to(device)
        fn = lambda: mutual_nearest_neighbours(scene, tmpl, valid, dtype=dt, normalize=False)
        a, b = ref[name]
        t, t_ref = timer.paired(fn, lambda: torch.mm(a, b.T), reps)
        paired_rate = 2 * a.shape[0] * D * b.shape[0] / t_ref
        rate = max(machine["matmul"][name]["peak_gflops"] * 1e9, paired_rate)
        return record(t, 2.0 * ns * total * D, float(total * D * tmpl.element_size()), rate, bw,
                      n_v=V, n_s=ns, sum_n_i=total, d=D, paired_reference_gflops=paired_rate / 1e9)

    g = torch.Generator().manual_seed(2)
    ref = {}
    for n in ("float32", "bfloat16"):
        dt = torch_dtype("bench dtype", n)
        ref[n] = (torch.randn(900, D, generator=g).to(device, dt), torch.randn(2400, D, generator=g).to(device, dt))

    def matmul_only(V, ns, name, seed=0):
        """The chunked matmuls of the same problem alone (what MNN adds to them is the kernel):
        a same-duration floor, so load from other processes biases neither side."""
        from geo6dpose.inference.matching import _BLOCK_BYTES, _chunks, pack_templates

        tmpl, valid, _ = synthetic_bank(V, D, seed)
        dt = torch_dtype("bench dtype", name)
        lay = pack_templates(tmpl.to(device, dt), valid.to(device), dt, normalize=False)
        scene = torch.randn(ns, D, generator=torch.Generator().manual_seed(seed + 1)).to(device, dt)
        chunks = _chunks(np.diff(lay.offsets), ns, dt.itemsize, _BLOCK_BYTES.get(device.type, _BLOCK_BYTES["cuda"]),
                         None)
        width = max(int(lay.offsets[b] - lay.offsets[a]) for a, b in chunks)
        buf = torch.empty(ns * width, dtype=dt, device=device)

        def run():
            for a, b in chunks:
                o0, o1 = int(lay.offsets[a]), int(lay.offsets[b])
                torch.mm(scene, lay.desc[o0:o1].T, out=buf[: ns * (o1 - o0)].view(ns, o1 - o0))

        return timer.best(run, reps)

    def float16_storage(V, ns, seed=0):
        """What the estimator runs: the flat float16 database packed once (pack_flat) and upcast
        per chunk for float32 matmuls, paired with the packed-float32 call it replaced."""
        from geo6dpose.inference.matching import match_layout, pack_flat

        tmpl, valid, total = synthetic_bank(V, D, seed)
        counts = valid.sum(1).numpy()
        flat = tmpl[valid].half()  # prefix-valid rows in template order = the database layout
        lay = pack_flat(flat, np.concatenate([[0], np.cumsum(counts)]), torch.float16, device)
        scene = l2_normalize(torch.randn(ns, D, generator=torch.Generator().manual_seed(seed + 1))).to(device)
        t16 = tmpl.to(device)
        ref32 = lambda: mutual_nearest_neighbours(scene, t16, valid.to(device), normalize=False)
        t, t32 = timer.paired(lambda: match_layout(scene, lay), ref32, reps)
        return {"seconds": t, "packed_float32_seconds": t32, "ratio_to_packed_float32": t / t32,
                "mib": lay.desc.numel() * 2 / 2**20, "packed_float32_mib": lay.desc.numel() * 4 / 2**20}

    for name in ("float32", "bfloat16"):
        r = one(ref_v, ref_ns, name)
        r["matmul_only_seconds"] = matmul_only(ref_v, ref_ns, name)
        r["ratio_to_matmul_only"] = r["seconds"] / r["matmul_only_seconds"]
        out["reference"][name] = r
        log(f"  matching {ref_ns} x {ref_v} templates ({r['sum_n_i']} patches) {name}: {r['seconds'] * 1e3:.1f} ms, "
            f"floor {r['floor_seconds'] * 1e3:.1f} ms ({r['ratio']:.2f}x); its chunked matmuls alone "
            f"{r['matmul_only_seconds'] * 1e3:.1f} ms ({r['ratio_to_matmul_only']:.2f}x)")
        for V in nvs:
            out["scaling_nv"].append({"dtype": name, **one(V, ref_ns, name)})
        for ns in nss:
            out["scaling_ns"].append({"dtype": name, **one(ref_v, ns, name)})
    out["reference_float16_storage"] = float16_storage(ref_v, ref_ns)
    a = synthetic_bank(ref_v, D, 0)
    scene = l2_normalize(torch.randn(ref_ns, D, generator=torch.Generator().manual_seed(1)))
    m32 = mutual_nearest_neighbours(scene, a[0], a[1], normalize=False)
    m16 = mutual_nearest_neighbours(scene, a[0].bfloat16(), a[1], dtype=torch.bfloat16, normalize=False)
    out["bf16_vs_fp32_random_descriptors"] = {
        "nearest_identical": float((m32.scene_to_template == m16.scene_to_template).float().mean()),
        "mutual_identical": float((m32.mutual == m16.mutual).float().mean())}
    return out


# --------------------------------------------------------------------------- RANSAC + WAE
def synthetic_instance(rng, B=TOP_K, n_corr=(100, 300), n_scene=4000, outliers=0.5, tau=5.0):
    """Top-k correspondence sets of one instance, its scene cloud, model points and mask."""
    N = n_corr[1]
    src = rng.normal(0, 30, (B, N, 3))
    t = np.array([10.0, -20.0, 700.0])
    dst = src + t + rng.normal(0, 1.0, src.shape)
    out = rng.random((B, N)) < outliers
    dst[out] += rng.normal(0, 40, (out.sum(), 3))
    valid = np.arange(N)[None] < rng.integers(n_corr[0], n_corr[1] + 1, B)[:, None]
    scene = rng.normal(0, 30, (n_scene, 3)) + t
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    mask = np.zeros((480, 640), bool)
    mask[190:300, 270:380] = True
    return src, dst, valid, tau, scene, rng.normal(0, 30, (1000, 3)), mask, K


def ransac_flops(iterations: int, corr: np.ndarray) -> float:
    return float(iterations * (21 * np.sum(corr) + 300 * len(corr)))


def wae_flops(n_hyp: int, n_model: int, n_corr: float, n_scene: int) -> float:
    return float(n_hyp * 21 * n_model + n_corr * (21 + 8 * math.ceil(math.log2(max(n_scene, 2)))))


def bench_ransac_wae(device, timer, machine, quick: bool, log) -> dict:
    from geo6dpose.inference.ransac import ransac_kabsch
    from geo6dpose.inference.wae import weighted_alignment_error

    rng = np.random.default_rng(0)
    src, dst, valid, tau, scene, model, mask, K = synthetic_instance(rng)
    rate = machine["matmul"]["float32"]["peak_gflops"] * 1e9
    bw = machine["copy_bandwidth_gbs"] * 1e9
    it = InferenceConfig().ransac_iterations
    reps = 3 if quick else 10
    ts = lambda a: torch.as_tensor(a).to(device)
    S, Dd, Vv = ts(src), ts(dst), ts(valid)
    run = lambda: ransac_kabsch(S, Dd, Vv, tau, iterations=it)
    t_r = timer.best(run, reps)
    T = torch.as_tensor(run().T_scene_from_model).cpu().numpy()  # the estimator's call: numpy WAE
    wae = lambda: weighted_alignment_error(T, src, valid, scene, model, mask, K)
    t_w = timer.best(wae, reps)
    corr = valid.sum(1)
    out = {"ransac": record(t_r, ransac_flops(it, corr), None, rate, bw, problems=len(src),
                            iterations=it, correspondences=corr.tolist()),
           "wae": record(t_w, wae_flops(len(src), len(model), corr.sum(), len(scene)), None, rate, bw,
                         scene_points=len(scene), model_points=len(model))}
    out["ransac_plus_wae_seconds"] = t_r + t_w
    log(f"  RANSAC {t_r * 1e3:.1f} ms + WAE {t_w * 1e3:.1f} ms per instance (top-{len(src)}, synthetic)")
    return out


# --------------------------------------------------------------------------- real LM-O image
def lmo_dataset():
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.paths import shared_data_root

    root = shared_data_root() / "bop"
    rgb = root / "lmo" / "test" / f"{SCENE:06d}" / "rgb" / f"{IMAGE:06d}.png"
    return BopDataset(root, "lmo") if rgb.is_file() else None


def image_priors(ds, max_instances: int | None):
    from geo6dpose.bop import protocols

    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (SCENE, IMAGE)]
    priors = protocols.build_priors(ds, "gt", targets=targets)[(SCENE, IMAGE)]
    return priors[:max_instances] if max_instances else priors


def onboard_for_image(ds, obj_ids, bcfg: BackboneConfig, onb: OnboardingConfig, device, feature_dtype, cache,
                      log):
    from geo6dpose.onboarding.onboard import onboard_dataset

    return onboard_dataset(ds, obj_ids, replace(onb, backbone=bcfg), cache, device=str(device),
                           feature_dtype=feature_dtype, progress=False, log=lambda m: log("  " + m))


def pose_differences(ds, a, b) -> list[dict]:
    """Per instance: rotation angle (deg), translation distance (mm) and MSSD (mm) between the
    poses of two runs, and each run's MSSD to the GT."""
    from geo6dpose.bop import metrics as M

    gt = {g.obj_id: g.T_cam_from_obj for g in ds.gt(SCENE, IMAGE)}
    out = []
    for pa, pb in zip(a.poses, b.poses):
        info = ds.models_info[pa.obj_id]
        pts = M.hull_points(ds.model_eval_points(pa.obj_id))
        syms = M.symmetry_transforms(info)
        Ta, Tb, Tg = pa.T_cam_from_obj, pb.T_cam_from_obj, gt[pa.obj_id]
        # chordal form ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2): exactly 0 for equal matrices, where
        # the trace form reads float32 non-orthonormality (~1e-7) as a ~0.02 deg rotation
        chord = np.linalg.norm(Ta[:3, :3] - Tb[:3, :3]) / (2 * np.sqrt(2))
        mssd = lambda X, Y: float(M.mssd(X[:3, :3], X[:3, 3], Y[:3, :3], Y[:3, 3], pts, syms))
        out.append({"obj_id": pa.obj_id, "rotation_deg": float(np.degrees(2 * np.arcsin(min(chord, 1.0)))),
                    "translation_mm": float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])),
                    "mssd_mm": mssd(Ta, Tb), "same_template": pa.template_index == pb.template_index,
                    "mssd_to_gt_fp32_mm": mssd(Ta, Tg), "mssd_to_gt_bf16_mm": mssd(Tb, Tg),
                    "diameter_mm": info.diameter})
    return out


def image_floors(res, est, priors, depth, K, machine) -> dict:
    """Per-stage floors of one ``estimate_image`` result (sums over its instances)."""
    from geo6dpose.inference.crop import scene_cloud

    # backbone and matching precisions are separate settings: each stage at its own dtype's peak
    peak_b = machine["matmul"][est.cfg.dtype]["peak_gflops"] * 1e9
    peak = machine["matmul"][est.cfg.matching_dtype]["peak_gflops"] * 1e9
    rate32 = machine["matmul"]["float32"]["peak_gflops"] * 1e9
    bb = est.backbone
    n_crops = len(res.poses)
    S = bb.input_size
    f = {"crop": (None, n_crops * 2.0 * S * S * 4, None)}  # rgb + mask written, source read once
    if bb.spec.family == "classical":
        f["backbone"] = (None, None, None)
    else:
        f["backbone"] = (n_crops * vit_flops(bb.grid ** 2 + 1 + bb.spec.registers, bb.feature_dim, bb.layer),
                         None, peak_b)
    fl = {k: 0.0 for k in ("pca", "matching", "ransac", "wae")}
    by = {k: 0.0 for k in fl}
    it = est.cfg.ransac_iterations
    for p, prior in zip(res.poses, priors):
        db = est.databases[p.obj_id]
        d_in, d_out = db.meta["feature_dim"], db.meta["pca_dim"]
        ns = p.n_scene_points
        fl["pca"] += 2.0 * ns * d_in * d_out
        total = int(db.counts().sum())
        fl["matching"] += 2.0 * ns * total * d_out
        by["matching"] += total * d_out * 2  # packed once in float16 (fp32 matching) or bfloat16
        if p.fallback is None:
            # C of the selected template stands in for the top-k mean (not exposed per template)
            corr = np.full(est.cfg.top_k, p.n_correspondences)
            fl["ransac"] += ransac_flops(it, corr)
            m = len(scene_cloud(prior.mask, depth, K, 4000))
            fl["wae"] += wae_flops(est.cfg.top_k, len(est.objects[p.obj_id].model_points), corr.sum(), m)
    f["pca"] = (fl["pca"], None, rate32)
    f["matching"] = (fl["matching"], by["matching"], peak)
    f["ransac"] = (fl["ransac"], None, rate32)
    f["wae"] = (fl["wae"], None, rate32)
    return f


QUICK_VIEWS = dict(alpha_deg=90.0, delta_deg=180.0)  # 10 templates: the smoke-test size


def timing_only_vit_databases(dbs: dict, feature_dim: int, seed: int = 0) -> dict:
    """ViT-B timing databases from the classical ones: same templates (renders, N_i, points,
    D_pca = 256 descriptors), PCA replaced by a seeded random orthonormal ``feature_dim -> 256``
    projection. Costs depend on these shapes (and, for RANSAC/WAE, on match counts); poses from
    them mean nothing: timing only."""
    from dataclasses import replace as dc_replace

    from geo6dpose.features.pca import PCAProjection

    out = {}
    for oid, db in dbs.items():
        d_out = db.descriptors.shape[1]
        q, _ = np.linalg.qr(np.random.default_rng(seed + oid).normal(size=(feature_dim, d_out)))
        pca = PCAProjection(np.zeros(feature_dim, np.float32), q.astype(np.float32),
                            np.ones(d_out, np.float32), float(d_out))
        meta = {**db.meta, "feature_dim": feature_dim, "pca_dim": d_out}
        out[oid] = dc_replace(db, pca=pca, meta=meta)
    return out


def time_image(est, rgb, depth, K, inst, priors, machine, repeats, label, weights, log) -> tuple:
    """Best-of-``repeats`` per-stage times of ``est`` on one image, next to their floors."""
    bw = machine["copy_bandwidth_gbs"] * 1e9
    est.estimate_image(rgb, depth, K, inst)  # warm-up: numba, padded databases
    best, stages = None, {s: math.inf for s in STAGE_NAMES}
    for _ in range(repeats):
        r = est.estimate_image(rgb, depth, K, inst)
        best = r if best is None or r.time_s < best.time_s else best
        stages = {s: min(stages[s], r.stage_s[s]) for s in STAGE_NAMES}
    floors = image_floors(best, est, priors, depth, K, machine)
    n = len(inst)
    rec = {s: record(stages[s], *floors[s][:2], floors[s][2], bw, per="image",
                     per_instance_seconds=stages[s] / n) for s in STAGE_NAMES}
    t_floor = sum(v["floor_seconds"] or 0 for v in rec.values())
    rec["total"] = record(best.time_s, None, None, None, 0, per="image", per_instance_seconds=best.time_s / n,
                          sum_of_stage_floors=t_floor, fallbacks=sum(p.fallback is not None for p in best.poses))
    rec["weights"] = weights
    rec["instances"] = n
    log(f"  {label}: {best.time_s:.2f} s/image, {best.time_s / n:.3f} s/instance ("
        + ", ".join(f"{s} {stages[s] / n * 1e3:.0f}" for s in STAGE_NAMES) + " ms/instance)")
    return rec, best


#: Precision settings compared on the real image: (backbone dtype, matching dtype). Template
#: descriptors are stored as float16 in every case (the database format) and upcast for float32
#: matching, which is exact (tests/test_matching.py), so storage is not a separate variant.
PRECISIONS = {"fp32": ("float32", "float32"), "bf16 backbone": ("bfloat16", "float32"),
              "bf16 matching": ("float32", "bfloat16"), "bf16 both": ("bfloat16", "bfloat16")}


def image_ar(ds, res) -> float:
    """BOP'19 AR (mean of VSD, MSSD, MSPD recalls) of one ``estimate_image`` result on image 3."""
    from geo6dpose.bop.results import PoseEstimate, ResultTable
    from geo6dpose.bop.scoring import evaluate

    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (SCENE, IMAGE)]
    rows = [PoseEstimate(SCENE, IMAGE, p.obj_id, p.score, p.T_cam_from_obj[:3, :3], p.T_cam_from_obj[:3, 3],
                         res.time_s) for p in res.poses]
    ev = evaluate(ds, ResultTable.from_estimates(rows), targets=targets, progress=False)
    return float(ev.average_recall)


def instance_matches(est, rgb, depth, K, inst):
    """The estimator's matching step for one instance, outside it: (MatchResult, scores (V,)).

    Mirrors ``Geo6DPoseEstimator._estimate_instance`` up to the template scores (crop, scene
    patches with depth, backbone in ``est.cfg.dtype``, PCA, MNN in ``est.cfg.matching_dtype``),
    so precision variants can be compared where poses cannot (all fallbacks).
    """
    from geo6dpose.features.patches import foreground_patches
    from geo6dpose.inference import crop as cropping
    from geo6dpose.inference.matching import match_layout, template_scores

    bb, g, P = est.backbone, est.backbone.grid, est.backbone.patch_size
    db = est.databases[inst.obj_id]
    cam = cropping.crop_camera(K, inst.mask, depth, est.objects[inst.obj_id].diameter, est.object_px, bb.input_size)
    crop = torch.from_numpy(cropping.warp(rgb, cam)[None]).permute(0, 3, 1, 2).float() / 255.0
    feat = bb.extract(crop, dtype=est.dtype)[0]
    fg = foreground_patches(cropping.warp(np.asarray(inst.mask, bool), cam, nearest=True), g, P)
    has_depth, _ = cropping.scene_patch_points(cam, est.uv_crop, inst.mask, depth, K)
    idx = torch.from_numpy(np.nonzero(fg & has_depth)[0])
    desc = db.pca.project(feat.reshape(g * g, -1)[idx].float())
    m = match_layout(desc, est.templates(inst.obj_id)[0], dtype=est.matching_dtype)
    return m, template_scores(m, len(idx), est.cfg.gamma)


def match_agreement(ref, other, k: int) -> dict:
    """How much of fp32's matching (``ref = (MatchResult, scores)``) another precision keeps."""
    (ma, sa), (mb, sb) = ref, other
    ta, tb = set(torch.topk(sa, k).indices.tolist()), set(torch.topk(sb, k).indices.tolist())
    return {"nearest_identical": float((ma.scene_to_template == mb.scene_to_template).float().mean()),
            "mutual_identical": float((ma.mutual == mb.mutual).float().mean()),
            "mutual_matches_fp32": int(ma.count.sum()), "mutual_matches": int(mb.count.sum()),
            "top_k_overlap": len(ta & tb) / k, "same_best_template": int(sa.argmax()) == int(sb.argmax())}


def precision_study(ds, runs: dict, ar: bool) -> dict:
    """Each precision variant against fp32: per-instance deltas, summary, and (when ``ar``) AR."""
    out = {}
    for name, res in runs.items():
        d = pose_differences(ds, runs["fp32"], res)
        out[name] = {"instances": d, "same_template": sum(x["same_template"] for x in d), "n": len(d),
                     "max_rotation_deg": max(x["rotation_deg"] for x in d),
                     "max_translation_mm": max(x["translation_mm"] for x in d),
                     "max_mssd_mm": max(x["mssd_mm"] for x in d),
                     "ar": image_ar(ds, res) if ar else None}
    return out


def bench_image(ds, device, timer, machine, quick: bool, cache: Path, vit_db_dir: Path | None, log) -> dict:
    """Per-stage times of the estimator on LM-O image 3 (GT masks), per backbone and precision.

    Classical: the real databases of all objects (cached onboarding); its backbone is numpy, so
    "bf16 backbone" is fp32 there and only matching precision is compared. ViT-B (random weights):
    the real ViT-B database of the onboarded object for the precision study and its instance's
    timing, and :func:`timing_only_vit_databases` for the whole image.
    """
    from geo6dpose.features.backbones import load_backbone
    from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput
    from geo6dpose.inference.runner import load_estimator, object_models
    from geo6dpose.onboarding.database import TemplateDatabase

    priors = image_priors(ds, 1 if quick else None)
    obj_ids = sorted({p.obj_id for p in priors})
    rgb, depth, K = ds.rgb(SCENE, IMAGE), ds.depth(SCENE, IMAGE), ds.camera(SCENE, IMAGE).K
    inst = [InstanceInput(p.obj_id, p.mask, float(p.score)) for p in priors]
    onb = replace(OnboardingConfig(), **QUICK_VIEWS) if quick else OnboardingConfig()
    reps = 1 if quick else 3
    out = {"instances": len(inst), "obj_ids": obj_ids}
    log(f"  templates of {len(obj_ids)} objects, classical (cache {cache})")
    dirs = onboard_for_image(ds, obj_ids, CLASSICAL, onb, device, "float32", cache, log)
    runs = {}
    for name in ("fp32", "bf16 matching"):
        bdt, mdt = PRECISIONS[name]
        cfg = InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt)
        est = load_estimator(ds, next(iter(dirs.values())).parent, cfg, obj_ids)
        out["templates_per_object"] = est.databases[obj_ids[0]].num_templates
        key = f"classical/{'float32' if name == 'fp32' else 'bf16 matching'}"
        out[key], runs[name] = time_image(est, rgb, depth, K, inst, priors, machine, reps, key, "weight-free",
                                          log)
    out["classical/precision"] = precision_study(ds, runs, ar=True)
    if quick:
        return out
    vit = load_backbone(VITB, device)
    dbs = {o: TemplateDatabase.load(d) for o, d in dirs.items()}
    objects = object_models(ds, obj_ids, InferenceConfig().wae_model_points, InferenceConfig().seed)
    tdbs = timing_only_vit_databases(dbs, vit.feature_dim)
    label = "dinov2_vitb14"
    for name in ("fp32", "bf16 backbone", "bf16 both"):
        bdt, mdt = PRECISIONS[name]
        est = Geo6DPoseEstimator(tdbs, objects, vit, InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt),
                                 float(onb.object_px))
        out[f"{label}/{name}"], _ = time_image(est, rgb, depth, K, inst, priors, machine, reps,
                                               f"{label}/{name}", TIMING_ONLY + "; matching on the classical "
                                               "templates with a random 768->256 projection", log)
    if vit_db_dir is not None:
        db = TemplateDatabase.load(vit_db_dir)
        one = [i for i in inst if i.obj_id == db.obj_id]
        one_p = [p for p in priors if p.obj_id == db.obj_id]
        obj = {db.obj_id: objects[db.obj_id]}
        res, matches = {}, {}
        for name in PRECISIONS:
            bdt, mdt = PRECISIONS[name]
            est = Geo6DPoseEstimator({db.obj_id: db}, obj, vit,
                                     InferenceConfig(device=str(device), dtype=bdt, matching_dtype=mdt),
                                     float(onb.object_px))
            out[f"{label}/{name}/obj{db.obj_id}_real_db"], res[name] = time_image(
                est, rgb, depth, K, one, one_p, machine, reps, f"{label}/{name} obj {db.obj_id}, its real "
                f"ViT-B database", TIMING_ONLY, log)
            matches[name] = instance_matches(est, rgb, depth, K, one[0])
        study = precision_study(ds, res, ar=False)
        for name in PRECISIONS:  # random weights: every pose is a fallback, so compare the matching
            study[name]["matching_vs_fp32"] = match_agreement(matches["fp32"], matches[name], TOP_K)
            study[name]["fallbacks"] = sum(p.fallback is not None for p in res[name].poses)
        out[f"{label}/precision"] = study
    return out


# --------------------------------------------------------------------------- onboarding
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
    from geo6dpose.features.backbones import load_backbone
    from geo6dpose.onboarding.onboard import onboard_object
    from geo6dpose.render import Renderer

    oid = 1
    onb = replace(OnboardingConfig(), **QUICK_VIEWS) if quick else OnboardingConfig()
    camera = ds.camera(SCENE, IMAGE)
    mesh, diameter = ds.model(oid), ds.models_info[oid].diameter
    out, vit_dir = {"obj_id": oid}, None
    backbones = [("classical", CLASSICAL, "float32")] + ([] if quick else [("dinov2_vitb14", VITB, "bfloat16")])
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
        from geo6dpose.onboarding.templates import template_camera, template_poses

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


def bench_command(out: Path, device: str = "cpu", quick: bool = False, log=print) -> dict:
    """Run the benchmark and write ``results.json`` / ``results.md`` (and a history entry) to ``out``."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: torch.cuda.is_available() is False on this machine "
                          "(CPU-only torch or no GPU); run the bench with --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"bench --device must be cpu or cuda, got {device!r}")
    from geo6dpose.paths import templates_cache
    from geo6dpose.provenance import provenance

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
    log(f"[bench 2/6] matching kernel and its scaling with N_V and N_s")
    res["matching"] = bench_matching(dev, timer, res["machine"], quick, log)
    log(f"[bench 3/6] RANSAC + WAE per instance")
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
    log(f"[bench 6/6] memory and report")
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
