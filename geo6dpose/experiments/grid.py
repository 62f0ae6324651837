"""The experiment grid behind the paper's tables: what to run, a plan, an executor, the tables.

One direction, one way: :mod:`~geo6dpose.experiments.specs` says what each table runs
(:class:`RunSpec`), :mod:`geo6dpose.datagen.sources` where the data comes from,
:func:`~geo6dpose.experiments.tasks.plan_grid` turns both into a plan and
:func:`~geo6dpose.experiments.tasks.build_tasks` into a graph of plain task functions (onboard,
estimate, merge, evaluate: the stages of :mod:`geo6dpose.pipeline`), which an executor runs: the
serial one (:func:`~geo6dpose.experiments.tasks.run_serially`: ``SERIAL=1``, the notebooks) or
Ray (:func:`~geo6dpose.experiments.ray_grid.run_grid`: ``make tables``). The run cache
(``results/runs/<key>/run.json``) is their common output; :mod:`~geo6dpose.report.tables`
renders the records.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from geo6dpose.datagen.sources import LMO_RGB, SYNTHETIC, DataSource, data_sources  # noqa: F401 - public names
from geo6dpose.errors import ConfigError
from geo6dpose.report import paper, tables
from geo6dpose.experiments import ray_grid, specs, tasks
from geo6dpose.experiments.specs import (  # noqa: F401 - the grid's public names, used by the book
    CLASSICAL, ICP_ROW, NO_GT_SCORE, TABLE2_PROTOCOLS, TEST_SCALE_ENV, TINY_ABLATION_OBJECTS, RunRecord, RunSpec,
    _cfg, at_test_scale, cached_record, dataset_run, fmt_number, skip_reason, table_specs, weights_available,
    with_refiner, with_weight_free_standins)
from geo6dpose.paths import REPO

EXECUTORS = ("serial", "ray")


def grid_specs(table: str, subset: str, results: Path, datasets: list[str] | None = None
               ) -> tuple[list[RunSpec], dict[str, DataSource]]:
    """The specs of ``table`` (weight-free stand-ins included) and the data sources present.

    ``datasets``: the datasets to plan for (default: those present; the dry-run plan passes all).
    """
    srcs = data_sources(subset, results)
    names = list(srcs) if datasets is None else datasets
    return at_test_scale(with_weight_free_standins(table_specs(table, names, subset), specs.weights_available)), srcs


def grid_groups(table_ids: list[str], subset: str, results: Path, all_datasets: bool = False, device: str = "cpu"
                ) -> tuple[dict[str, list[tuple]], dict[str, str]]:
    """``{table: [(spec, source or None)]}`` and the missing datasets.

    ``all_datasets`` (the dry run of the full subset): plan every paper dataset, present or not.
    ``device``: where the backbone tasks run (part of each run's key: GPU results are cached apart).
    """
    groups, missing = {}, {}
    for t in table_ids:
        names = list(paper.DATASETS) if all_datasets and subset == "full" else None
        specs, srcs = grid_specs(t, subset, results, names)
        if device != "cpu":
            specs = [replace(s, inference=replace(s.inference, device=device)) for s in specs]
        groups[t] = [(s, srcs.get(s.dataset)) for s in specs]
        missing.update({d: f"{d} absent" for d in names or () if d not in srcs})
    return groups, missing


def run(spec: RunSpec, src: DataSource, subset: str, results: Path, log=print) -> RunRecord:
    """One spec through the serial executor (or its cached record)."""
    plan = tasks.plan_grid({spec.table: [(spec, src)]}, subset, results)
    (planned,) = plan.tables[spec.table]
    if planned.record is not None:
        return planned.record
    (rec,) = tasks.run_serially(plan)[spec.table]
    if rec.status == "done":
        ar = fmt_number(rec.ar) if rec.scores else NO_GT_SCORE
        log(f"  [{spec.table}] {spec.row} on {src.name}: AR {ar}  {fmt_number(rec.time_per_image, 3)} s/img")
    return rec


def run_table(table: str, subset: str | None = None, results: str | Path = "results", log=print) -> list[RunRecord]:
    """Every run of ``table`` through the serial executor, in spec order (what the book calls)."""
    subset = subset or os.environ.get("GEO6D_SUBSET", "tiny")
    results = Path(results)
    specs, srcs = grid_specs(table, subset, results)
    return [run(s, srcs[s.dataset], subset, results, log) for s in specs]


def make_tables(out: Path, table_ids: str = "all", subset: str = "tiny", executor: str = "ray",
                ray_address: str | None = None, chunk_images: int = tasks.CHUNK_IMAGES, device: str = "cpu",
                log=print) -> dict[str, list[RunRecord]]:
    """``make tables``: the grid of ``table_ids`` (``"all"`` or ``"2,6"``) through ``executor``
    (``ray``: a local instance, or the cluster at ``ray_address`` / ``$RAY_ADDRESS``; ``serial``:
    this process), then ``out/tables/table{N}.{md,tex}``.

    Locally every task uses this process's torch thread count, so both executors give the same
    bytes; on a cluster each task uses the CPUs Ray gives it.
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if executor == "serial" and device != "cpu":
        raise ConfigError("--device applies to the Ray path; --serial runs on the CPU")
    if chunk_images < 1:
        raise ConfigError(f"--chunk-images must be >= 1, got {chunk_images}")
    out = Path(out)
    ids = tables.table_ids(table_ids)
    t0 = time.perf_counter()
    failed = {}
    if executor == "serial":  # what the book does: each table's runs through the serial executor
        records = {}
        for t in ids:
            log(f"Table {t} ({subset} subset)")
            records[t] = run_table(t, subset, out, log)
        log(f"grid: {sum(len(r) for r in records.values())} runs, serial, {time.perf_counter() - t0:.1f} s")
    else:
        groups, _ = grid_groups(ids, subset, out, device=device)
        local = not (ray_address or os.environ.get("RAY_ADDRESS"))
        plan = tasks.plan_grid(groups, subset, out, chunk_images=chunk_images,
                               threads=torch.get_num_threads() if local else None)
        res = ray_grid.run_grid(plan, address=ray_address, log=log)
        records, failed = res.records, res.failed
        log(ray_grid.summary(res))
    for t, recs in records.items():
        tables.write_table(t, recs, out, subset)
    log(f"tables written to {out / 'tables'}")
    if failed:
        first = next(iter(failed.items()))
        raise ray_grid.GridError(f"{len(failed)} task(s) failed (first: {first[0]}: {first[1]}); logs in "
                                 f"{out / 'runs'}/<run>/logs; rerun to resume")
    return records


def dry_run(out: Path, table_ids: str = "all", subset: str = "tiny", chunk_images: int = tasks.CHUNK_IMAGES,
            bench_path: Path | None = None, device: str = "cpu", log=print) -> str:
    """``make tables DRY_RUN=1``: print the plan (tasks, sizes, estimated times), compute nothing."""
    out = Path(out)
    groups, missing = grid_groups(tables.table_ids(table_ids), subset, out, all_datasets=True, device=device)
    plan = tasks.plan_grid(groups, subset, out, chunk_images=chunk_images, missing=missing)
    bench_path = Path(bench_path or REPO / "bench" / "results.json")
    text = ray_grid.dry_run_text(plan, ray_grid.BenchTimes.load(bench_path) if bench_path.is_file() else None)
    log(text)
    return text
