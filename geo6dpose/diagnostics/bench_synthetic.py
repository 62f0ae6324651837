"""``geo6dpose bench`` on synthetic problems: the matching kernel and RANSAC + WAE of one instance.

* Matching (:func:`bench_matching`): mutual nearest neighbours on random unit-norm banks
  (:func:`synthetic_bank`, a worst case for bf16) at the paper's reference size and its scaling
  with N_V and N_s, per dtype, next to the matmul floor; the same problem's chunked matmuls timed
  alone; float32 matching on the float16 storage inference keeps; bf16 vs fp32 agreement.
* RANSAC + WAE (:func:`bench_ransac_wae`): the top-k correspondence sets of one synthetic instance
  (:func:`synthetic_instance`), at the configured iteration count.

Floors as in :mod:`geo6dpose.diagnostics.bench_floors`. Backend comparisons (naive vs chunked
MNN, numba vs torch, numba compile time, open3d) are :mod:`geo6dpose.diagnostics.bench_kernels`.
"""
from __future__ import annotations

import numpy as np
import torch

from geo6dpose.config import InferenceConfig, torch_dtype
from geo6dpose.diagnostics.bench_floors import TOP_K, ransac_flops, record, wae_flops
from geo6dpose.inference.matching import (
    _BLOCK_BYTES,
    _chunks,
    l2_normalize,
    match_layout,
    mutual_nearest_neighbours,
    pack_flat,
    pack_templates,
)
from geo6dpose.inference.ransac import ransac_kabsch
from geo6dpose.inference.wae import weighted_alignment_error


# --------------------------------------------------------------------------- matching kernel
def synthetic_bank(V: int, D: int, seed: int, nmax: int = 400, lo: int = 200):
    """V templates with U(lo, nmax) unit-norm random descriptors each (a worst case for bf16)."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(lo, nmax + 1, (V,), generator=g)
    valid = torch.arange(nmax)[None] < counts[:, None]
    return l2_normalize(torch.randn(V, nmax, D, generator=g)), valid, int(counts.sum())


def bench_matching(device, timer, machine, quick: bool, log) -> dict:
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


def bench_ransac_wae(device, timer, machine, quick: bool, log) -> dict:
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

