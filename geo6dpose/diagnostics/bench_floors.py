"""How ``geo6dpose bench`` measures: best-of-repeats timing, this machine's rates, and the floors.

Floors are measured in the same run, never assumed: matmul GFLOP/s of ``torch.mm`` at the shapes
the pipeline uses (matching block, ViT-B qkv and MLP), per dtype, and memory bandwidth of a large
copy (:func:`machine_rates`). A stage's floor is ``max(FLOPs / peak matmul rate, bytes / bandwidth)``
(:func:`record`) with FLOPs counted analytically:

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

The machine may be shared: each number is the best of several repeats (:class:`Timer`). Timings
of CUDA work call ``torch.cuda.synchronize``.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from geo6dpose.config import InferenceConfig, torch_dtype

TOP_K = InferenceConfig().top_k  # templates per instance: the RANSAC / WAE problems of one instance
STAGE_NAMES = ("crop", "backbone", "pca", "matching", "ransac", "wae")  # the stages timed and floored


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


# --------------------------------------------------------------------------- FLOP counts, machine rates
def vit_flops(tokens: int, dim: int, blocks: int, patch: int = 14) -> float:
    """FLOPs of one ViT forward through ``blocks`` blocks (see the module docstring)."""
    per_block = 24 * tokens * dim ** 2 + 4 * tokens ** 2 * dim
    return float(blocks * per_block + 2 * (tokens - 1) * 3 * patch ** 2 * dim)


def ransac_flops(iterations: int, corr: np.ndarray) -> float:
    return float(iterations * (21 * np.sum(corr) + 300 * len(corr)))


def wae_flops(n_hyp: int, n_model: int, n_corr: float, n_scene: int) -> float:
    return float(n_hyp * 21 * n_model + n_corr * (21 + 8 * math.ceil(math.log2(max(n_scene, 2)))))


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
