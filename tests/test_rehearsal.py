"""The user's whole path, rehearsed at test scale against a local BOP server (127.0.0.1).

``data_scripts/fake_bop_server.py`` builds the seven core datasets' archives with BOP's real names
and layouts (synthetic content, each dataset's quirks), the CNOS detections under their published
names and a random-weight DINOv2 ViT-B/14 checkpoint in the official format, and serves them. Then,
as a user would:

1. ``make data DATASETS="lmo tless tudl icbin itodd hb ycbv"`` (twice: the second run fetches
   nothing), with the test-only ``GEO6D_URL_BASE`` / ``GEO6D_TEST_HASHES`` (``registry.py``);
2. Tables 1 and 2 with ``GEO6D_SUBSET=full`` through ``grid.make_tables`` before the weights
   are there: every DINOv2-B row says so and its weight-free stand-in runs, on every dataset;
3. ``make weights`` and Table 1's LM-O row on the ViT-B path from the downloaded checkpoint.

``GEO6D_TEST_SCALE`` (test only, ``grid.at_test_scale``) onboards 2 templates per object at 112 px
so that this fits CI; rows are labelled ``[test scale: ...]``. Any registry or layout mistake
(a file name, a URL path, a folder inside an archive, a model folder, a marker) fails a step here.

The fast tests at the end check the one-line errors of a dataset folder missing a part.
"""
from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from geo6dpose.bop.dataset import BopDataset, models_dir
from geo6dpose.errors import ConfigError, DataError

REPO = Path(__file__).resolve().parents[1]
CORE = ("lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv")
TEST_SCALE = "alpha_deg=120,delta_deg=360,image_size=112"
NO_GT = {"hb", "itodd"}


def _make(target: str, env: dict, *args: str) -> subprocess.CompletedProcess:
    r = subprocess.run(["make", "-s", target, *args], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, f"make {target} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory):
    """Build and serve the fake BOP server; ``make data`` and (later) ``make weights`` from it."""
    from data_scripts import fake_bop_server as F

    base = tmp_path_factory.mktemp("rehearsal")
    t0 = time.perf_counter()
    built = F.build(base / "server", CORE)
    times = {"build": time.perf_counter() - t0}
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEO6D_")}
    env.update(GEO6D_DATASETS=str(base / "bop"), GEO6D_WEIGHTS=str(base / "weights"),
               GEO6D_CACHE=str(base / "cache"), GEO6D_TEST_HASHES=str(base / "server" / "manifest.json"),
               GEO6D_TEST_SCALE=TEST_SCALE, GEO6D_SUBSET="full")
    with F.FakeServer(base / "server") as server:
        env["GEO6D_URL_BASE"] = server.url
        t0 = time.perf_counter()
        first = _make("data", env, f"DATASETS={' '.join(CORE)}")
        second = _make("data", env, f"DATASETS={' '.join(CORE)}")
        times["make data"] = time.perf_counter() - t0
        yield dict(base=base, env=env, built=built, server=server, first=first, second=second, times=times,
                   make=lambda target, *a: _make(target, env, *a))


def test_make_data_installs_the_bop_layout(rehearsal):
    root = rehearsal["base"] / "bop"
    assert "skip" not in rehearsal["first"].stdout
    # the second run fetches nothing: every archive's marker is where the registry says
    assert "fetching" not in rehearsal["second"].stdout, rehearsal["second"].stdout[-2000:]
    for name in CORE:
        ds = BopDataset(root, name)
        assert ds.split_path.name == ("test_primesense" if name in ("tless", "hb") else "test")
        assert ds.models_path.name == ("models_cad" if name == "tless" else "models")
        assert ds.eval_models_path.name == "models_eval"
        assert ds.models_path == models_dir(ds.path, name) and ds.models_path.is_dir()
        assert not (ds.path / "models").exists() if name == "tless" else True
        assert ds.has_gt == (name not in NO_GT)
        assert (root / "detections" / "cnos-fastsam" / f"cnos-fastsam_{name}-test.json").is_file()
        s = ds.scene_ids[0]
        im = ds.image_ids(s)[0]
        rgb, depth, cam = ds.rgb(s, im), ds.depth(s, im), ds.camera(s, im)
        assert rgb.shape == (cam.height, cam.width, 3) and depth is not None and depth.shape == rgb.shape[:2]
        assert len(ds.targets()) > 0 and ds.models_info
    itodd = BopDataset(root, "itodd")
    assert itodd.image_path(1, 0).parent.name == "gray" and itodd.image_path(1, 0).suffix == ".tif"
    assert itodd.spec.vsd_delta == 5.0 and (itodd.camera(1, 0).width, itodd.camera(1, 0).height) == (1280, 960)
    ycbv = BopDataset(root, "ycbv")
    assert ycbv.camera(1, 0).K[0, 0] != ycbv.camera(2, 0).K[0, 0]  # two cameras
    icbin = BopDataset(root, "icbin")
    assert max(t.inst_count for t in icbin.targets()) > 1  # several instances of one object


def _rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.startswith("| ") and not ln.startswith("| row")]


@pytest.mark.slow
def test_tables_1_and_2_run_every_row_on_the_rehearsal_data(rehearsal, monkeypatch):
    from geo6dpose.experiments import grid

    for k, v in rehearsal["env"].items():
        if k.startswith("GEO6D_"):
            monkeypatch.setenv(k, v)
    out = rehearsal["base"] / "results"
    t0 = time.perf_counter()
    done = grid.make_tables(out, "1,2", "full", executor="serial", log=lambda *a: None)
    rehearsal["times"]["tables 1,2 (weight-free stand-ins)"] = time.perf_counter() - t0
    absent = "not run: dinov2_vitb14 weights absent (make weights BACKBONE=dinov2_vitb14)"
    for table, recs in done.items():
        assert {r.spec.dataset for r in recs} == set(CORE), table  # every dataset found (T-LESS: models_cad)
        for r in recs:
            if r.spec.backbone == "dinov2_vitb14":
                assert r.status == absent, (r.spec.row, r.status)
            elif r.spec.protocol == "gt" and r.spec.dataset in NO_GT:
                assert r.status.startswith("not run: the") and "no public GT" in r.status
            else:  # the stand-in row runs; it is scored wherever the split has GT
                assert r.status == "done", (table, r.spec.row, r.spec.dataset, r.status)
                assert (r.ar is None) == (r.spec.dataset in NO_GT), (r.spec.row, r.spec.dataset, r.ar)
                assert r.n_images > 0 and "[test scale: N_V=2]" in r.spec.row
                csv = next(r.out_dir.glob("geo6d*.csv"))  # the result CSV (not per_object_recalls.csv)
                assert len(csv.read_text().splitlines()) > 1, csv  # estimates were written
        protocols = {r.spec.protocol for r in recs}
        assert protocols == ({"cnos-tgt"} if table == "1" else {"cnos-tgt", "cnos-count", "cnos-conf", "gt"})
    for t in ("1", "2"):
        rows = _rows(out / "tables" / f"table{t}.md")
        assert len(rows) == len(done[t]) and (out / "tables" / f"table{t}.tex").is_file()
    # cnos-tgt keeps no more priors than cnos-count (the same ranked detections, then the IoU filter)
    tgt = {r.spec.dataset: r for r in done["2"] if r.spec.protocol == "cnos-tgt" and r.status == "done"}
    cnt = {r.spec.dataset: r for r in done["2"] if r.spec.protocol == "cnos-count" and r.status == "done"}
    for d in CORE:
        n_tgt = len(next(tgt[d].out_dir.glob("geo6d*.csv")).read_text().splitlines())
        n_cnt = len(next(cnt[d].out_dir.glob("geo6d*.csv")).read_text().splitlines())
        assert n_tgt <= n_cnt, d

    # make weights, then Table 1's LM-O row on the ViT-B path from the downloaded checkpoint
    t0 = time.perf_counter()
    rehearsal["make"]("weights")
    ckpt = rehearsal["base"] / "weights" / "dinov2_vitb14_pretrain.pth"
    assert ckpt.is_file() and ckpt.stat().st_size == rehearsal["built"].files[ckpt.name]["size"]
    specs, srcs = grid.grid_specs("1", "full", out)
    vit = next(s for s in specs if s.dataset == "lmo" and s.backbone == "dinov2_vitb14" and s.inference.refine == "none")
    rec = grid.run(vit, srcs["lmo"], "full", out, log=lambda *a: None)
    rehearsal["times"]["make weights + ViT-B row"] = time.perf_counter() - t0
    assert rec.status == "done" and rec.ar is not None and rec.n_images == 2
    info = json.loads((rec.out_dir / "run.json").read_text())
    assert info["backbone_weights"] == f"official checkpoint {ckpt}"
    assert info["onboarding"]["backbone"]["image_size"] == 112
    print("rehearsal times (s):", {k: round(v, 1) for k, v in rehearsal["times"].items()})


# ---- a dataset folder missing a part: one line, the file, the command ---------------------------


def _toy(root: Path, name: str = "lmo") -> Path:
    ds = root / name
    (ds / "models").mkdir(parents=True)
    (ds / "models" / "models_info.json").write_text(json.dumps(
        {"1": {"diameter": 50.0, "min_x": -1, "min_y": -1, "min_z": -1, "size_x": 2, "size_y": 2, "size_z": 2}}))
    (ds / "test" / "000001").mkdir(parents=True)
    (ds / "test_targets_bop19.json").write_text("[]")
    return ds


def _one_line(err: BaseException, *needles: str) -> None:
    msg = str(err)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


def test_missing_models_folder(tmp_path):
    ds = _toy(tmp_path)
    (ds / "models" / "models_info.json").unlink()
    (ds / "models").rmdir()
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").models_info
    _one_line(e.value, str(ds / "models"), "models folder", "make data DATASETS=lmo")


def test_missing_models_info_and_tless_model_folder(tmp_path):
    ds = _toy(tmp_path, "tless")
    os.rename(ds / "test", ds / "test_primesense")
    (ds / "models" / "models_info.json").unlink()
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "tless").models_info
    _one_line(e.value, "models_info.json", "'diameter'", "make data DATASETS=tless")
    os.rename(ds / "models", ds / "models_cad")
    (ds / "models_eval").mkdir()
    t = BopDataset(tmp_path, "tless")
    assert t.models_path.name == "models_cad" and t.eval_models_path.name == "models_eval"
    with pytest.raises(DataError) as e:
        t.models_info
    _one_line(e.value, str(ds / "models_eval" / "models_info.json"), "make data DATASETS=tless")


def test_missing_targets_file(tmp_path):
    ds = _toy(tmp_path)
    (ds / "test_targets_bop19.json").unlink()
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").targets()
    _one_line(e.value, "test_targets_bop19.json", "inst_count", "make data DATASETS=lmo")


def test_missing_test_split(tmp_path):
    ds = _toy(tmp_path, "hb")
    (ds / "test" / "000001").rmdir()
    (ds / "test").rmdir()
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "hb")
    _one_line(e.value, str(ds / "test_primesense"), "split 'test'", "make data DATASETS=hb")
    with pytest.raises(ConfigError) as e:
        BopDataset(tmp_path, "ycbv")
    _one_line(e.value, "make data DATASETS=ycbv")


def test_missing_model_file(tmp_path):
    _toy(tmp_path)
    with pytest.raises(DataError) as e:
        BopDataset(tmp_path, "lmo").model(1)
    _one_line(e.value, "obj_000001.ply", "model of object 1", "make data DATASETS=lmo")


def test_test_scale_knob_is_labelled_and_strict(monkeypatch):
    from geo6dpose.experiments import grid

    specs = grid.table_specs("1", ["lmo"], "full")
    monkeypatch.delenv(grid.TEST_SCALE_ENV, raising=False)
    assert grid.at_test_scale(specs) == specs
    monkeypatch.setenv(grid.TEST_SCALE_ENV, TEST_SCALE)
    scaled = grid.at_test_scale(specs)
    assert all(s.row.endswith("[test scale: N_V=2, 112 px]") and s.paper_ar is None for s in scaled)
    onb = scaled[0].onboarding
    assert (onb.alpha_deg, onb.delta_deg, onb.backbone.image_size) == (120, 360, 112)
    assert onb.object_px == pytest.approx(specs[0].onboarding.object_px * 112 / 420)
    assert scaled[0].key("full") != specs[0].key("full")  # its own cache entry
    monkeypatch.setenv(grid.TEST_SCALE_ENV, "alpha_deg=120,k=3")
    with pytest.raises(ConfigError, match="unknown field"):
        grid.at_test_scale(specs)
