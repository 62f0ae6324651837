"""Smoke test of ``geo6dpose bench --quick``: it runs and writes the JSON/markdown report with the
expected keys. No timing asserts (the machine is shared); the floors are checked for consistency."""
from __future__ import annotations

import json
import math

import pytest

from geo6dpose.errors import ConfigError
from geo6dpose.diagnostics.bench import STAGE_NAMES, bench_command, record, vit_flops


def test_vit_flops_counts_the_vit_b_shapes():
    # one block of ViT-B at 901 tokens: qkv 3, attention 2, projection 1, MLP 8 (x 2 N D^2)
    n, d = 901, 768
    block = 2 * n * d * 3 * d + 2 * 2 * n * n * d + 2 * n * d * d + 2 * 2 * n * d * 4 * d
    assert vit_flops(n, d, 9) == 9 * block + 2 * 900 * 3 * 14 * 14 * d


def test_record_floor_is_the_larger_of_compute_and_memory():
    r = record(2.0, flops=1e9, bytes_=4e9, rate=1e9, bw=1e9)
    assert r["floor_seconds"] == 4.0 and r["ratio"] == 0.5
    assert record(1.0, None, None, None, 0)["floor_seconds"] is None


def test_cuda_request_without_gpu_is_a_clear_error(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(ConfigError, match="cuda"):
        bench_command(tmp_path, device="cuda", quick=True, log=lambda m: None)


def test_quick_bench_writes_report(tmp_path, shared_data):
    lines = []
    res = bench_command(tmp_path, device="cpu", quick=True, log=lines.append)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["quick"] is True and data["device"] == "cpu"
    assert len(data["load_average"]["start"]) == 3 and len(data["load_average"]["end"]) == 3
    for dt in ("float32", "bfloat16"):
        m = data["machine"]["matmul"][dt]
        assert m["peak_gflops"] == max(m["per_shape_gflops"].values()) > 0
        ref = data["matching"]["reference"][dt]
        assert ref["floor_seconds"] > 0 and math.isclose(ref["ratio"], ref["seconds"] / ref["floor_seconds"])
        assert ref["flops"] == 2.0 * ref["n_s"] * ref["sum_n_i"] * ref["d"]
    assert data["machine"]["copy_bandwidth_gbs"] > 0
    f16 = data["matching"]["reference_float16_storage"]  # what inference keeps: half the float32 bytes
    assert f16["packed_float32_mib"] == 2 * f16["mib"] > 0 and f16["seconds"] > 0
    assert {"ransac", "wae"} <= set(data["ransac_wae"])
    for key in ("classical/float32", "classical/bf16 matching"):
        stages = data["image"][key]
        for s in STAGE_NAMES + ("total",):
            assert {"seconds", "floor_seconds", "ratio"} <= set(stages[s])
        assert stages["matching"]["floor_seconds"] > 0
    study = data["image"]["classical/precision"]
    assert set(study) == {"fp32", "bf16 matching"}
    fp32 = study["fp32"]  # fp32 against itself: no change, and a real AR in [0, 1]
    assert fp32["same_template"] == fp32["n"] and fp32["max_rotation_deg"] < 1e-3 and 0 <= fp32["ar"] <= 1
    diffs = study["bf16 matching"]["instances"]
    assert diffs and {"rotation_deg", "translation_mm", "mssd_mm", "same_template"} <= set(diffs[0])
    onb = data["onboarding"]["classical"]
    assert {"render", "features", "pca", "templates"} <= set(onb) and onb["templates"] == 10
    assert data["memory"]["peak_rss_mib"] > 0 and data["targets"]
    assert (tmp_path / "results.md").read_text().startswith("# geo6dpose bench")
    assert not (tmp_path / "history").exists()  # quick runs are not release numbers
    assert sum(l.startswith("[bench") for l in lines) == 6 and res["quick"]
