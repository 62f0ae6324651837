"""The experiment grid as a task graph on a local 2-CPU Ray instance (127.0.0.1 only).

A reduced Table 6 on a small synthetic BOP set (classical backbone, 22 templates, 2 objects, GT
masks and simulated CNOS detections, WAE and max-inliers selection, 2 chunks per run):

* on Ray, every run's CSV has the serial path's bytes in every column but ``time`` (the measured
  wall time of each image), the scores are the serial scores (all but the average time), the
  merged CSV is exactly the bytes of its chunks' rows, and the template databases built by Ray's
  workers are the serial path's bytes;
* a worker killed mid-grid fails its task only; the rerun executes only the unfinished tasks,
  leaves every finished output untouched (same inode and mtime), and every output file parses.
"""
from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("ray")

from geo6dpose.bop.results import ResultTable, read_results_csv, write_results_csv  # noqa: E402
from geo6dpose.experiments import grid, ray_grid, tasks  # noqa: E402
from geo6dpose.report import tables
from geo6dpose.io import read_json  # noqa: E402

OBJECTS = (2, 3)
CHUNK = 2  # 3 images per run -> 2 chunks


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> grid.DataSource:
    from geo6dpose.datagen.synthetic import SceneConfig, detections_filename, generate_dataset

    root = tmp_path_factory.mktemp("data")
    generate_dataset(root, "synth", cfg=SceneConfig(n_scenes=1, images_per_scene=3, seed=3, width=320, height=240,
                                                    objects_per_scene=(3, 4)))
    det = root / "synth" / "detections" / detections_filename("synth")
    return grid.DataSource("synth", root, "synthetic test set", None, det, "simulated CNOS-format detections")


def reduced_table6() -> list[grid.RunSpec]:
    onb, inf = grid._cfg(grid.CLASSICAL, pca=256, alpha=60, delta=180)
    return [grid.RunSpec("6", f"{proto} {sel}", "synth", proto, onb, replace(inf, selector=sel), objects=OBJECTS)
            for proto, sel in (("gt", "wae"), ("gt", "max_inliers"), ("cnos-tgt", "wae"))]


@pytest.fixture(scope="module")
def serial(synth, tmp_path_factory):
    """The serial path (``grid.run``) on the reduced grid: {run key: record} and its wall time."""
    base = tmp_path_factory.mktemp("serial")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GEO6D_CACHE", str(base / "cache"))
        t0 = time.perf_counter()
        recs = {s.key("tiny"): grid.run(s, synth, "tiny", base / "results", log=lambda *a: None)
                for s in reduced_table6()}
        wall = time.perf_counter() - t0
    assert all(r.status == "done" for r in recs.values())
    return recs, wall, base / "cache" / "templates"


@pytest.fixture(scope="module")
def local_ray():
    import ray

    assert not ray.is_initialized()
    try:
        startup = ray_grid.start_ray(num_cpus=2, log=lambda *a: None)
    except ray_grid.GridError as e:  # Ray's raylet gives its agents a fixed 15 s: too short under heavy load
        if os.environ.get("CI", "").lower() == "true":
            raise
        pytest.skip(f"{e} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    assert ray.cluster_resources()["CPU"] == 2
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
    yield startup
    ray.shutdown()


def _plan(synth, results: Path, templates: Path) -> tasks.GridPlan:
    import torch

    # the serial path's torch threads: onboarding's PCA fit rounds differently with another count
    return tasks.plan_grid({"6": [(s, synth) for s in reduced_table6()]}, "tiny", results, templates,
                           chunk_images=CHUNK, threads=torch.get_num_threads())


def _without_time(csv: Path) -> list[str]:
    return [line.rsplit(",", 1)[0] for line in csv.read_text().splitlines()]


def _scores_but_time(scores: dict) -> dict:
    return {k: v for k, v in scores.items() if k != "bop19_average_time_per_image"}


def test_ray_grid_matches_serial(synth, serial, local_ray, tmp_path, capsys):
    recs, serial_wall, serial_templates = serial
    plan = _plan(synth, tmp_path / "results", tmp_path / "templates")
    t0 = time.perf_counter()
    res = ray_grid.run_grid(plan, progress=False, log=lambda *a: None)
    ray_wall = time.perf_counter() - t0
    assert not res.failed
    assert res.tasks_cached == 0 and res.tasks_total == sum(res.tasks_run.values())
    assert res.tasks_run == {"onboard": len(OBJECTS), "estimate": 6, "merge": 3, "evaluate": 3}  # onboarding once
    for job, rec in zip(plan.jobs(), res.records["6"]):
        ref = recs[job.key]
        assert rec.status == "done" and job.n_chunks == 2
        serial_csv = ref.out_dir / job.csv.name
        assert _without_time(job.csv) == _without_time(serial_csv)
        assert len(job.csv.read_text().splitlines()) > 1
        chunks = [read_results_csv(job.chunk_csv(i)) for i in range(job.n_chunks)]
        merged = tmp_path / "remerged.csv"
        write_results_csv(merged, ResultTable.from_estimates([e for c in chunks for e in c.rows()]))
        assert merged.read_bytes() == job.csv.read_bytes()
        assert _scores_but_time(rec.scores) == _scores_but_time(ref.scores)
        assert rec.scores["bop19_average_recall"] == ref.scores["bop19_average_recall"]
        info = read_json(str(job.csv) + ".info.json")
        assert info["n_images"] == ref.n_images == 3 and len(info["chunks"]) == 2
    for j in plan.onboard.values():  # Ray's workers built the serial path's template databases
        theirs = serial_templates / j.key / j.folder.name
        for f in sorted(j.folder.glob("*.npy")):
            assert f.read_bytes() == (theirs / f.name).read_bytes(), f.name
    assert (tmp_path / "results" / "runs" / plan.jobs()[0].key / "logs" / "evaluate.log").is_file()
    with capsys.disabled():
        print(f"\n[grid on Ray] reduced Table 6 ({res.tasks_total} tasks): serial {serial_wall:.1f} s, "
              f"Ray {ray_wall:.1f} s (+ {local_ray:.1f} s Ray start-up)")


def _started_unfinished(logs: list[Path]) -> int | None:
    """pid of a task whose log's last ``start`` has no ``done`` after it."""
    for log in logs:
        lines = log.read_text().splitlines()
        starts = [i for i, ln in enumerate(lines) if ": start " in ln]
        if starts and not any(": done in " in ln for ln in lines[starts[-1]:]):
            return int(lines[starts[-1]].split(" pid ")[1].split(":")[0])
    return None


def _snapshot(root: Path) -> dict[Path, tuple[int, int]]:
    outs = [p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".") and p.suffix != ".log"]
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in outs}


def test_killed_worker_rerun_resumes(synth, serial, local_ray, tmp_path):
    recs, _, serial_templates = serial
    results = tmp_path / "results"
    plan = _plan(synth, results, serial_templates)  # the templates exist: 12 tasks, no onboarding
    killed: list[int] = []

    def killer():  # once a task has finished, SIGKILL the worker of one that is running
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            logs = sorted(results.glob("runs/*/logs/*.log"))
            done = any(": done in " in p.read_text() for p in logs)
            pid = _started_unfinished(logs) if done else None
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.02)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    first = ray_grid.run_grid(plan, max_retries=0, progress=False, log=lambda *a: None)
    th.join()
    assert killed, "no task was running to kill"
    assert first.failed and any("Worker" in r or "died" in r for r in first.failed.values()), first.failed
    assert any(r.status.startswith("failed") for r in first.records["6"])
    before = _snapshot(results / "runs")
    assert before  # some tasks had finished

    plan2 = _plan(synth, results, serial_templates)
    second = ray_grid.run_grid(plan2, progress=False, log=lambda *a: None)
    assert not second.failed
    n_first = sum(first.tasks_run.values())
    n_second = sum(second.tasks_run.values())
    assert second.tasks_cached == second.tasks_total - n_second
    # only what had not finished (one less if the killed task had written its output already)
    assert n_second in (first.tasks_total - first.tasks_cached - n_first,
                        first.tasks_total - first.tasks_cached - n_first - 1)
    assert 0 < n_second < first.tasks_total - first.tasks_cached
    after = _snapshot(results / "runs")
    assert all(after[p] == v for p, v in before.items())  # finished outputs were not rewritten
    for p in after:  # and nothing is corrupt
        if p.suffix == ".csv" and p.name != "per_object_recalls.csv":
            read_results_csv(p)
        elif p.suffix == ".json":
            read_json(p)
    for job, rec in zip(plan2.jobs(), second.records["6"]):
        assert rec.status == "done"
        assert _without_time(job.csv) == _without_time(recs[job.key].out_dir / job.csv.name)


def test_task_resources():
    """Backbone tasks of a CUDA run ask for a GPU, everything else for a CPU; memory is stated."""
    job = tasks.RunJob(reduced_table6()[0], None, "tiny", "k", Path("."), (), 0, ())
    for kind in ("onboard", "estimate", "merge", "evaluate"):
        for dev, gpu in (("cpu", 0), ("cuda", 1), ("cuda:1", 1)):
            opts = ray_grid.task_options(tasks.Task("t", kind, None, (job,), dev))
            assert opts.get("num_gpus", 0) == (gpu if kind in ("onboard", "estimate") else 0)
            assert opts["num_cpus"] == 1 and opts["memory"] == tasks.TASK_MEMORY[kind] > 0


def test_dry_run_full_without_data(tmp_path, monkeypatch):
    """``make tables DRY_RUN=1 GEO6D_SUBSET=full`` with no BOP data: every dataset named missing,
    every row says why it cannot run, times estimated from the BOP'19 target counts."""
    monkeypatch.setenv("GEO6D_DATASETS", str(tmp_path / "nothing"))
    text = grid.dry_run(tmp_path / "results", "all", "full", log=lambda *a: None)
    assert "datasets missing: lmo, tless, tudl, icbin, itodd, hb, ycbv" in text
    for t in tables.CAPTIONS:
        assert f"Table {t}:" in text
    assert "| 200 | 1445 |" in text and "| 1000 | 6423 |" in text  # LM-O and T-LESS BOP'19 targets
    assert "| cannot run: lmo absent; dinov2_vitb14 weights absent |" in text or "| cannot run: lmo absent |" in text
    assert "| to run, " not in text and "for every row not yet done" in text
    assert not (tmp_path / "results" / "runs").exists()  # nothing computed, nothing written


def test_dry_run_cli_with_datasets_env(bop_root, tmp_path, monkeypatch, capsys):
    """GEO6D_DATASETS pointing at data: that dataset is planned from its own targets."""
    from geo6dpose.cli import main

    monkeypatch.setenv("GEO6D_DATASETS", str(bop_root))
    assert main(["tables", "--dry-run", "--subset", "full", "--tables", "6", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "datasets missing: tless" in out and "lmo," not in out.split("datasets missing:")[1].split("\n")[0]
    assert "Table 6:" in out and "| lmo |" in out
