"""Inference-kernel times next to their floors on this machine.

    .venv/bin/python -m geo6dpose.diagnostics.bench_kernels [--quick] [--no-compile] [--no-open3d]

(formerly ``bench/kernels.py``). Where ``geo6dpose bench``
(:mod:`geo6dpose.diagnostics.bench`) times the pipeline's stages, this compares the kernels'
implementations: the naive full-matrix MNN against the chunked one with numba and torch
reductions, fp32 vs bf16, RANSAC with numba vs torch, numba's compile time, and open3d's RANSAC.

Floors: FLOPs / measured matmul GFLOP/s (best of an in-cache GEMM of the matching shape and the
full one-shot GEMM: the stricter, higher rate) and bytes / measured read bandwidth. Each time is
the minimum over repeats (the machine may be shared; the load average is printed). Problem sizes
follow the paper's defaults: 900 scene patches, 396 templates with 200-400 (mean ~300) valid
patches of 256 dims, top-15 templates with 100-300 correspondences, 1000 RANSAC iterations.
Descriptors are random (a worst case for bf16: random 256-d vectors have small similarity gaps).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from geo6dpose.inference.matching import (
    l2_normalize,
    mutual_nearest_neighbours,
    template_scores,
    top_k_templates,
)
from geo6dpose.inference.ransac import ransac_kabsch
from geo6dpose.inference.wae import weighted_alignment_error
from geo6dpose.paths import REPO



def best_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


class Floor:
    """The reference GEMM (900x256 @ 256x2400, in cache) of one dtype, timed between the runs
    of a kernel so that load from other processes hits both alike."""

    def __init__(self, dtype):
        g = torch.Generator().manual_seed(0)
        self.a = torch.randn(900, 256, generator=g).to(dtype)
        self.b = torch.randn(2400, 256, generator=g).to(dtype)
        self.best = float("inf")

    def sample(self, n: int = 10) -> None:
        for _ in range(n):
            t = time.perf_counter()
            self.a @ self.b.T
            self.best = min(self.best, time.perf_counter() - t)

    @property
    def rate(self) -> float:
        return 2 * 900 * 256 * 2400 / self.best


def paired_time(fn, floor: Floor, repeats: int) -> float:
    """min over repeats of ``fn``, sampling the floor GEMM before each run."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        floor.sample()
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def row(name: str, t: float, floor: float | None = None, note: str = "") -> None:
    ratio = f"{t / floor:6.2f}x" if floor else "       "
    fl = f"{floor * 1e3:9.2f}" if floor else " " * 9
    print(f"{name:<44s} {t * 1e3:9.2f} {fl} {ratio}  {note}")


def machine_rates(repeats: int):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(900, 256, generator=g)
    b = torch.randn(2400, 256, generator=g)
    big = torch.randn(396 * 300, 256, generator=g)
    rates = {}
    for dt in (torch.float32, torch.bfloat16):
        aa, bb, BB = a.to(dt), b.to(dt), big.to(dt)
        small = 2 * 900 * 256 * 2400 / best_time(lambda aa=aa, bb=bb: aa @ bb.T, repeats * 20)
        full = 2 * 900 * 256 * BB.shape[0] / best_time(lambda aa=aa, BB=BB: aa @ BB.T, max(2, repeats // 2))
        rates[dt] = (max(small, full), small, full)
    x = torch.empty(64 << 20, dtype=torch.float32).fill_(1.0)
    bw = x.numel() * 4 / best_time(lambda: x.sum(), repeats)
    return rates, bw


def bench_matching(rates, bw, repeats: int):
    g = torch.Generator().manual_seed(0)
    ns, V, nmax, D = 900, 396, 400, 256
    counts = torch.randint(200, 401, (V,), generator=g)
    valid = torch.arange(nmax)[None] < counts[:, None]
    tmpl = l2_normalize(torch.randn(V, nmax, D, generator=g))
    scene = l2_normalize(torch.randn(ns, D, generator=g))
    flops = 2 * ns * D * int(counts.sum())
    print(f"\n# mutual NN: Ns={ns}, V={V}, sum N_i={int(counts.sum())} (mean {counts.float().mean():.0f}),"
          f" D={D}: {flops / 1e9:.1f} GFLOP; database {tmpl.numel() * 4 / 1e6:.0f} MB fp32")
    print(f"{'kernel':<44s} {'ms':>9s} {'floor ms':>9s} {'ratio':>7s}")
    dense = tmpl[valid]

    def naive():  # the whole Ns x sum(N_i) matrix, then two argmax passes over it
        S = scene @ dense.T
        S.max(dim=1)
        S.max(dim=0)

    floors = {torch.float32: Floor(torch.float32), torch.bfloat16: Floor(torch.bfloat16)}
    t_naive = paired_time(naive, floors[torch.float32], max(2, repeats // 2))
    timed = [("naive torch (full matrix, fp32)", torch.float32, t_naive)]
    results = {}
    for dt, name in ((torch.float32, "fp32"), (torch.bfloat16, "bf16")):
        for backend in ("numba", "torch"):
            def fn(dt=dt, backend=backend):
                return mutual_nearest_neighbours(scene, tmpl, valid, dtype=dt, normalize=False,
                                                 backend=backend)

            timed.append((f"MNN chunked, {backend} reductions, {name}", dt,
                          paired_time(fn, floors[dt], repeats)))
        results[name] = mutual_nearest_neighbours(scene, tmpl, valid, dtype=dt, normalize=False)
    for dt, f in floors.items():
        print(f"floor rate {str(dt).split('.')[-1]}: {f.rate / 1e9:.0f} GFLOP/s (best reference GEMM "
              f"sampled between the runs) -> floor {flops / f.rate * 1e3:.1f} ms")
    for name, dt, t in timed:
        row(name, t, flops / floors[dt].rate)
    row("  (reading the fp32 database once)", tmpl.numel() * 4 / bw, None, "bytes / bandwidth")
    a, b = results["fp32"], results["bf16"]
    same_nn = (a.scene_to_template == b.scene_to_template).float().mean().item()
    same_mut = (a.mutual == b.mutual).float().mean().item()
    ka = top_k_templates(template_scores(a, ns), 15).tolist()
    kb = top_k_templates(template_scores(b, ns), 15).tolist()
    print(f"bf16 vs fp32: nearest template patch identical {same_nn:.1%}, mutual flag identical "
          f"{same_mut:.1%}, top-15 overlap {len(set(ka) & set(kb))}/15, "
          f"max |score diff| {(template_scores(a, ns) - template_scores(b, ns)).abs().max():.4f}")


def instance_problem(rng, B=15, n_corr=(100, 300), n_scene=8000, outliers=0.5, tau=5.0):
    """Top-15 correspondence sets of one instance + its scene cloud and mask (synthetic)."""
    N = n_corr[1]
    src = rng.normal(0, 30, (B, N, 3))
    T = np.eye(4)
    T[:3, 3] = [10.0, -20.0, 700.0]
    dst = src + T[:3, 3] + rng.normal(0, 1.0, src.shape)
    out = rng.random((B, N)) < outliers
    dst[out] += rng.normal(0, 40, (out.sum(), 3))
    valid = np.arange(N)[None] < rng.integers(n_corr[0], n_corr[1] + 1, B)[:, None]
    scene = rng.normal(0, 30, (n_scene, 3)) + T[:3, 3]
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    mask = np.zeros((480, 640), bool)
    mask[190:300, 270:380] = True
    model = rng.normal(0, 30, (1000, 3))
    return src, dst, valid, tau, scene, model, mask, K


def bench_ransac_wae(repeats: int, rates):
    rng = np.random.default_rng(0)
    src, dst, valid, tau, scene, model, mask, K = instance_problem(rng)
    B = len(src)
    print(f"\n# RANSAC-Kabsch + WAE per instance: {B} templates, {valid.sum(1).min()}-"
          f"{valid.sum(1).max()} correspondences, 1000 iterations, {len(scene)} scene points, "
          f"{len(model)} model points")
    print(f"{'kernel':<44s} {'ms':>9s} {'floor ms':>9s} {'ratio':>7s}")
    # ~21 flops per residual + ~300 per 3-point fit, at the fp32 GEMM rate: a loose lower bound
    flops = 1000 * (21 * valid.sum() + 300 * B)
    floor = flops / rates[torch.float32][0]
    ran = lambda: ransac_kabsch(src, dst, valid, tau, iterations=1000, backend="numba")
    t_r = best_time(ran, repeats)
    row("RANSAC numba (15 problems)", t_r, floor, "FLOP floor at GEMM rate")
    res = ran()
    T = res.T_scene_from_model
    wae = lambda: weighted_alignment_error(T, src, valid, scene, model, mask, K)
    t_w = best_time(wae, repeats)
    row("WAE (cKDTree build + 15 hypotheses)", t_w)
    row("RANSAC + WAE per instance", t_r + t_w, None, "target < 50 ms")
    ts = torch.from_numpy
    t_t = best_time(lambda: ransac_kabsch(ts(src), ts(dst), ts(valid), tau, backend="torch"),
                    max(2, repeats // 3))
    row("RANSAC torch backend on CPU (for reference)", t_t)


COMPILE_SNIPPET = """
import time, numpy as np, torch
t = time.perf_counter()
from geo6dpose.inference.ransac import ransac_kabsch
from geo6dpose.inference.matching import mutual_nearest_neighbours
rng = np.random.default_rng(0)
s = rng.normal(size=(2, 50, 3)); ransac_kabsch(s, s + 1, np.ones((2, 50), bool), 5.0)
mutual_nearest_neighbours(torch.randn(10, 8), torch.randn(3, 5, 8), torch.ones(3, 5, dtype=torch.bool))
mutual_nearest_neighbours(torch.randn(10, 8), torch.randn(3, 5, 8), torch.ones(3, 5, dtype=torch.bool),
                          dtype=torch.bfloat16)
print(time.perf_counter() - t)
"""


def bench_compile():
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(REPO))
        times = [float(subprocess.run([sys.executable, "-c", COMPILE_SNIPPET], env=env, check=True,
                                      capture_output=True, text=True).stdout.split()[-1])
                 for _ in range(2)]
    print(f"\n# numba first call (imports + all kernels): compile {times[0]:.1f} s, "
          f"from cache {times[1]:.2f} s")


def bench_open3d():
    try:  # local: open3d is a test oracle, not a library dependency, and needs libusb to import
        import open3d as o3d
    except ImportError as e:
        print(f"\n# open3d not importable ({e}); apt-get install -y libusb-1.0-0")
        return
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    rng = np.random.default_rng(1)
    print("\n# vs open3d registration_ransac_based_on_correspondence (1000 iterations, tau 5 mm,"
          " 200 correspondences, inliers recounted with one criterion)")
    for outl, noise in ((0.5, 0.5), (0.7, 0.5), (0.7, 2.0), (0.85, 1.0)):
        src = rng.normal(0, 30, (30, 200, 3))
        dst = src + np.array([10.0, -20, 700]) + rng.normal(0, noise, src.shape)
        out = rng.random(src.shape[:2]) < outl
        dst[out] += rng.normal(0, 60, (out.sum(), 3))
        valid = np.ones(src.shape[:2], bool)
        ours = ransac_kabsch(src, dst, valid, 5.0, iterations=1000).n_inliers
        theirs = []
        t0 = time.perf_counter()
        for b in range(len(src)):
            ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src[b]))
            pd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst[b]))
            corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(src[b]))] * 2, 1))
            r = reg.registration_ransac_based_on_correspondence(
                ps, pd, corr, 5.0, reg.TransformationEstimationPointToPoint(False), 3, [],
                reg.RANSACConvergenceCriteria(1000, 1.0))
            Tm = np.asarray(r.transformation)
            e = np.linalg.norm(src[b] @ Tm[:3, :3].T + Tm[:3, 3] - dst[b], axis=1)
            theirs.append(int((e < 5.0).sum()))
        t_o3d = time.perf_counter() - t0
        theirs = np.array(theirs)
        print(f"outliers {outl:.0%}, noise {noise} mm: ours/open3d mean inliers {ours.mean():.1f}/"
              f"{theirs.mean():.1f}; ours >= open3d on {(ours >= theirs).sum()}/{len(ours)}, "
              f"worst {int((ours - theirs).min()):+d}; open3d {t_o3d / len(ours) * 1e3:.1f} ms/problem")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--no-compile", action="store_true", help="skip the numba compile timing")
    ap.add_argument("--no-open3d", action="store_true", help="skip the open3d comparison")
    args = ap.parse_args()
    repeats = 3 if args.quick else 10
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.2f}")
    rates, bw = machine_rates(repeats)
    for dt, (best, small, full) in rates.items():
        print(f"matmul {str(dt).split('.')[-1]}: {best / 1e9:.0f} GFLOP/s floor rate "
              f"(900x256 @ 256x2400: {small / 1e9:.0f}, 900x256 @ 256x118800: {full / 1e9:.0f})")
    print(f"read bandwidth: {bw / 1e9:.1f} GB/s")
    bench_matching(rates, bw, repeats)
    bench_ransac_wae(repeats, rates)
    if not args.no_compile:
        bench_compile()
    if not args.no_open3d:
        bench_open3d()
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
