"""The experiment grid as a task graph: what to compute, in which pieces, and what is already done.

A table's :class:`~geo6dpose.experiments.specs.RunSpec` list becomes, per run that can be done
here and is not finished yet:

* **onboard** -- one task per (dataset, onboarding config, object): renders and describes the
  templates into ``.cache/templates/<key>/obj_XXXXXX``. Runs that share templates (Table 6's rows,
  a row with and without ICP) depend on the same task, so each database has one writer.
* **estimate** -- one task per (run, chunk of images): the run's estimator on those images, a chunk
  CSV + side file in ``results/runs/<key>/chunks/``. RANSAC and the WAE sampling are seeded per
  instance and the backbone batches per image, so a chunk's rows are the serial run's rows.
* **merge** -- the chunks, in image order, into the run's one BOP CSV (the serial run's bytes but
  for the measured ``time`` column) and its side file.
* **evaluate** -- BOP'19 scores and ``run.json``, written last: its presence means the run is done.
* **render** -- each table's Markdown/LaTeX, once its runs are done (on the driver).

The outputs are the cache: a task whose output exists is never submitted again, so an interrupted
grid resumes where it stopped. Every output has exactly one task that writes it, through an
atomic rename (:mod:`geo6dpose.io`), so a killed worker leaves the old file or none, never half of
one. The task functions are plain functions (the serial executor in the tests and Ray's workers
call the same code); :mod:`geo6dpose.experiments.ray_grid` runs them on Ray.
"""
from __future__ import annotations

import os
import socket
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import torch

from geo6dpose import pipeline
from geo6dpose.bop.results import ResultTable, read_results_csv, result_filename, write_results_csv
from geo6dpose.config import OnboardingConfig
from geo6dpose.datagen.sources import DataSource
from geo6dpose.experiments import specs
from geo6dpose.experiments.specs import RunRecord, RunSpec
from geo6dpose.io import file_digest, read_json, write_json
from geo6dpose.onboarding.onboard import database_dir, onboarding_key, resolve_template_distance
from geo6dpose.paths import templates_cache
from geo6dpose.runtime import retain_freed_memory

#: Images per estimation task: ~1 min of one GPU at the paper's 0.92 s/image, small enough to
#: spread LM-O's 200 images over 4 workers, large enough that loading the estimator is amortised.
CHUNK_IMAGES = 50
#: Memory one task of each kind may take (Ray's ``memory`` resource): the ViT-B onboarding peak
#: is 3.0 GiB in ``make bench``; an estimator holds the run's template databases (~54 MiB per
#: object at 396 templates) next to one backbone; evaluation renders the models for VSD.
TASK_MEMORY = {"onboard": 4 << 30, "estimate": 3 << 30, "merge": 512 << 20, "evaluate": 2 << 30}


# ---- the graph -------------------------------------------------------------------------------

@dataclass(frozen=True)
class OnboardJob:
    """One object's template database under one onboarding config (one writer of its folder)."""

    src: DataSource
    onboarding: OnboardingConfig
    obj_id: int
    templates: Path  # template cache root
    key: str  # onboarding key (``onboarding.onboard.onboarding_key``)
    device: str
    log_dir: Path
    threads: int | None = None  # torch threads (None: the worker's; Ray gives it its num_cpus)

    @property
    def ident(self) -> tuple:
        return (self.src.name, str(self.src.root), self.key, self.obj_id)

    @property
    def name(self) -> str:
        return f"onboard {self.src.name} obj {self.obj_id} [{self.onboarding.backbone.name} {self.key[:8]}]"

    @property
    def folder(self) -> Path:
        return database_dir(self.templates, self.key, self.obj_id)


@dataclass(frozen=True)
class RunJob:
    """A run of the grid resolved against its data: which images, objects and outputs."""

    spec: RunSpec
    src: DataSource
    subset: str
    key: str
    out: Path  # results/runs/<key>
    images: tuple[tuple[int, int], ...]  # (scene_id, im_id), sorted: the serial run's order
    n_instances: int
    obj_ids: tuple[int, ...]  # objects onboarded for the run (those of its targets)
    chunk_images: int = CHUNK_IMAGES
    threads: int | None = None  # torch threads of its tasks (see OnboardJob.threads)

    @property
    def name(self) -> str:
        return f"[{self.spec.table}] {self.spec.row} on {self.src.name}"

    @property
    def device(self) -> str:
        return self.spec.inference.device

    @property
    def csv(self) -> Path:
        return self.out / result_filename("geo6d" + self.key, self.src.name, "test")

    @property
    def n_chunks(self) -> int:
        return max(1, -(-len(self.images) // self.chunk_images))

    def chunk(self, i: int) -> tuple[tuple[int, int], ...]:
        return self.images[i * self.chunk_images:(i + 1) * self.chunk_images]

    def chunk_csv(self, i: int) -> Path:
        return self.out / "chunks" / f"c{self.chunk_images}_{i:04d}.csv"


@dataclass
class PlannedRun:
    """One spec of a table: its record when finished or impossible, else the job to do."""

    spec: RunSpec
    record: RunRecord | None = None  # cached ("done") or "not run: <reason>"
    job: RunJob | None = None
    onboard: list[OnboardJob] = field(default_factory=list)
    size: tuple[int, int, int] | None = None  # (images, instances, objects) when its data is present
    obj_ids: tuple[int, ...] = ()  # the objects it needs (data present)


@dataclass
class GridPlan:
    """Every table's planned runs plus the de-duplicated onboarding jobs."""

    subset: str
    results: Path
    tables: dict[str, list[PlannedRun]]
    onboard: dict[tuple, OnboardJob]  # ident -> job, each (dataset, config, object) once
    deps: dict[str, list[tuple]] = field(default_factory=dict)  # run key -> the onboard idents it needs
    missing: dict[str, str] = field(default_factory=dict)  # dataset -> why it is absent

    def jobs(self) -> list[RunJob]:
        """The runs to do, each once (a run listed by two tables is one job)."""
        return list({p.job.key: p.job for runs in self.tables.values() for p in runs if p.job is not None}.values())


def plan_grid(groups: dict[str, list[tuple[RunSpec, DataSource | None]]], subset: str, results: str | Path,
              templates: str | Path | None = None, chunk_images: int = CHUNK_IMAGES,
              missing: dict[str, str] | None = None, threads: int | None = None) -> GridPlan:
    """Resolve ``{table: [(spec, data source or None when absent)]}`` into a :class:`GridPlan`.

    ``threads``: torch threads of every task. The serial path's count gives its bytes: CPU
    reductions (the PCA fit of onboarding) round differently with another thread count.
    Reads only JSON (targets, camera, model-file digests): no mask, image or model is decoded.
    """
    results = Path(results).resolve()
    templates = Path(templates or templates_cache()).resolve()
    missing = dict(missing or {})
    onboard: dict[tuple, OnboardJob] = {}
    deps: dict[str, list[tuple]] = {}
    tables: dict[str, list[PlannedRun]] = {}
    runs_by_key: dict[str, RunJob] = {}
    for t, table_runs in groups.items():
        planned = []
        for spec, src in table_runs:
            key = spec.key(subset)
            out = results / "runs" / key
            if src is None:
                why = [missing.get(spec.dataset, f"{spec.dataset} not found")]
                if not specs.weights_available(spec.backbone):
                    why.append(f"{spec.backbone} weights absent")
                planned.append(PlannedRun(spec, RunRecord(spec, "not run: " + "; ".join(why))))
                continue
            if (rec := specs.cached_record(spec, out)) is not None:
                planned.append(PlannedRun(spec, rec))
                continue
            if (reason := specs.skip_reason(spec, src, subset)) is not None:  # before any file is read
                planned.append(PlannedRun(spec, RunRecord(spec, reason)))
                continue
            job = runs_by_key.get(key) or _run_job(spec, src, subset, key, out, chunk_images, threads)
            size = (len(job.images), job.n_instances, len(job.obj_ids))
            if key not in runs_by_key:  # the same run listed twice is one job
                runs_by_key[key] = job
                deps[key] = [onboard.setdefault(j.ident, j).ident
                             for j in _onboard_jobs(job, templates, results, threads)]
            planned.append(PlannedRun(spec, job=job, onboard=[onboard[i] for i in deps[key]], size=size,
                                      obj_ids=job.obj_ids))
        tables[t] = planned
    return GridPlan(subset, results, tables, onboard, deps, missing)


def _run_job(spec: RunSpec, src: DataSource, subset: str, key: str, out: Path, chunk_images: int,
             threads: int | None) -> RunJob:
    ds = src.dataset()
    targets = pipeline.select_targets(ds, specs.dataset_run(spec, src))
    images = tuple(sorted({(t.scene_id, t.im_id) for t in targets}))
    known = set(ds.obj_ids)
    # cnos-conf keeps every confident detection, of any object of the dataset
    objs = known if spec.protocol == "cnos-conf" else {t.obj_id for t in targets} & known
    if spec.objects is not None:
        objs &= set(spec.objects)
    return RunJob(spec, src, subset, key, out, images, sum(t.inst_count for t in targets), tuple(sorted(objs)),
                  chunk_images, threads)


def _onboard_jobs(job: RunJob, templates: Path, results: Path, threads: int | None) -> list[OnboardJob]:
    ds = job.src.dataset()
    # onboard_dataset's key: the config as it resolves it, the first test image's camera
    # (onboard_task checks that the folder it gets is this one)
    s0 = ds.scene_ids[0]
    cfg = resolve_template_distance(job.spec.onboarding, ds)
    key = onboarding_key(cfg, ds.camera(s0, ds.image_ids(s0)[0]), ds.name)
    return [OnboardJob(job.src, job.spec.onboarding, o, templates, key, job.device, results / "logs" / "onboarding",
                       threads) for o in job.obj_ids]


# ---- what is done ----------------------------------------------------------------------------

def onboard_done(j: OnboardJob) -> bool:
    """The database exists and was built from the current model file (onboard_dataset's rule)."""
    meta = j.folder / "meta.json"
    if not meta.is_file():
        return False
    model = Path(j.src.dataset().models_path) / f"obj_{j.obj_id:06d}.ply"
    return read_json(meta).get("model_digest") == file_digest(model)


def chunk_done(job: RunJob, i: int) -> bool:
    # the side file is written after the CSV: both present = the chunk is complete
    return Path(str(job.chunk_csv(i)) + ".info.json").is_file() and job.chunk_csv(i).is_file()


def merge_done(job: RunJob) -> bool:
    return Path(str(job.csv) + ".info.json").is_file() and job.csv.is_file()


def evaluate_done(job: RunJob) -> bool:
    return (job.out / "run.json").is_file()


# ---- the tasks -------------------------------------------------------------------------------

class _TaskLog:
    """Appends one task's lines (with time, host and pid) to its own log file: one writer per file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        with open(self.path, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {socket.gethostname()} pid {os.getpid()}: {msg}\n")

    def wall(self) -> float:
        return time.perf_counter() - self.t0


def _task_start(log: _TaskLog, what: str, threads: int | None = None) -> None:
    retain_freed_memory()  # what the command line does for the serial path (~10 % faster CPU forwards)
    if threads:
        torch.set_num_threads(threads)
    log(f"start {what} ({torch.get_num_threads()} torch threads)")


def onboard_task(j: OnboardJob) -> dict:
    """Build one object's template database (or find it done). Returns its folder and timings."""
    log = _TaskLog(j.log_dir / f"{j.src.name}_{j.key}_obj{j.obj_id:06d}.log")
    _task_start(log, j.name, j.threads)
    cached = onboard_done(j)
    folder = pipeline.onboard(j.src.dataset(), [j.obj_id], j.onboarding, templates=j.templates, device=j.device,
                              log=log)[j.obj_id]
    if Path(folder) != j.folder:  # the planned key must be the one onboard_dataset uses
        raise RuntimeError(f"{j.name}: onboarded into {folder}, planned {j.folder}")
    log(f"done in {log.wall():.1f} s")
    return {"obj_id": j.obj_id, "folder": str(folder), "cached": cached, "wall_s": log.wall()}


def estimate_task(job: RunJob, i: int, *onboarded: dict) -> dict:
    """Estimate chunk ``i`` of ``job`` into its chunk CSV + side file (or find it done)."""
    log = _TaskLog(job.out / "logs" / f"estimate_{job.chunk_csv(i).stem}.log")
    _task_start(log, f"{job.name}: chunk {i + 1}/{job.n_chunks} ({len(job.chunk(i))} images)", job.threads)
    csv = job.chunk_csv(i)
    if chunk_done(job, i):
        log("already done")
        return {"chunk": i, "csv": str(csv), "cached": True, "wall_s": 0.0}
    ds = job.src.dataset()
    run = specs.dataset_run(job.spec, job.src, images=job.chunk(i))
    priors = pipeline.build_priors(ds, run, pipeline.select_targets(ds, run))
    obj_ids = pipeline.prior_objects(priors, ds)
    extra = {"protocol": job.spec.protocol, "data": job.src.label}
    if not obj_ids:  # no instance in these images: an empty chunk
        write_results_csv(csv, [])
        write_json(Path(str(csv) + ".info.json"), {"n_images": 0, "n_estimates": 0, "images": [], **extra})
    else:
        templates = {o["obj_id"]: Path(o["folder"]) for o in onboarded}
        est = pipeline.make_estimator(ds, {o: templates[o] for o in obj_ids}, job.spec.inference, obj_ids)
        pipeline.estimate(ds, est, priors, csv, extra_info=extra, log=log)
    log(f"done in {log.wall():.1f} s")
    return {"chunk": i, "csv": str(csv), "cached": False, "wall_s": log.wall(), "host": socket.gethostname()}


def merge_task(job: RunJob, *chunks: dict) -> dict:
    """The chunk CSVs, in image order, into the run's one CSV; their side files into one."""
    log = _TaskLog(job.out / "logs" / "merge.log")
    _task_start(log, f"{job.name}: merge {job.n_chunks} chunk(s)")
    if not merge_done(job):
        tables = [read_results_csv(job.chunk_csv(i)) for i in range(job.n_chunks)]
        infos = [read_json(str(job.chunk_csv(i)) + ".info.json") for i in range(job.n_chunks)]
        write_results_csv(job.csv, ResultTable.from_estimates([e for t in tables for e in t.rows()]))
        write_json(Path(str(job.csv) + ".info.json"), merge_infos(infos, job.csv.name, chunks))
    log(f"done in {log.wall():.1f} s")
    return {"csv": str(job.csv), "wall_s": log.wall(),
            "estimate_wall_s": sum(c.get("wall_s", 0.0) for c in chunks)}


def merge_infos(infos: list[dict], csv_name: str, chunks: tuple[dict, ...] = ()) -> dict:
    """One side file from the chunks' (``runner.estimate_dataset``'s format, totals recomputed)."""
    full = [i for i in infos if i.get("n_images")]
    if not full:
        return {"result_csv": csv_name, "n_images": 0, "n_estimates": 0, "mean_time_per_image_s": None,
                "backbone_weights": None, "images": [], "chunks": len(infos)}
    images = [im for i in full for im in i["images"]]
    n = len(images)
    stages = Counter()
    for im in images:
        stages.update(im["stages_s"])
    out = dict(full[0])  # config, provenance, protocol: the same in every chunk
    out.update({
        "result_csv": csv_name, "n_images": n, "n_estimates": sum(i["n_estimates"] for i in full),
        "mean_time_per_image_s": sum(im["time_s"] for im in images) / n,
        "mean_stage_s": {s: stages[s] / n for s in full[0]["mean_stage_s"]},
        "fallbacks": dict(sum((Counter(i["fallbacks"]) for i in full), Counter())),
        "n_fallbacks": sum(i["n_fallbacks"] for i in full),
        "n_depth_pixels_set_to_0": sum(i["n_depth_pixels_set_to_0"] for i in full),
        "refine_outcomes": dict(sum((Counter(i["refine_outcomes"]) for i in full), Counter())),
        "chunks": [{"n_images": i.get("n_images", 0), "host": c.get("host"), "wall_s": c.get("wall_s")}
                   for i, c in zip(infos, list(chunks) + [{}] * (len(infos) - len(chunks)))],
    })
    out.pop("images")
    out["images"] = images  # last, as in the serial side file
    return out


def evaluate_task(job: RunJob, merged: dict) -> dict:
    """BOP'19 scores of the run's CSV, then ``run.json`` (last: the run is done)."""
    log = _TaskLog(job.out / "logs" / "evaluate.log")
    _task_start(log, f"{job.name}: evaluate", job.threads)
    if not evaluate_done(job):
        ds = job.src.dataset()
        targets = pipeline.select_targets(ds, specs.dataset_run(job.spec, job.src))
        targets_path = pipeline.write_targets(targets, job.out / "targets.json")
        scores = pipeline.evaluate(ds, job.csv, targets_path, job.out)
        info = read_json(str(job.csv) + ".info.json")
        wall = merged.get("estimate_wall_s", 0.0) + merged.get("wall_s", 0.0) + log.wall()
        rec = specs.finish_run(job.spec, job.src, job.out, scores, info, len(targets), wall,
                               executor="task graph", chunks=job.n_chunks, chunk_images=job.chunk_images)
        log(f"AR {specs.fmt_number(rec.ar)}  {specs.fmt_number(rec.time_per_image, 3)} s/img")
    log(f"done in {log.wall():.1f} s")
    return {"run": job.key, "wall_s": log.wall()}


@dataclass(frozen=True)
class Dep:
    """An argument that is the result of task ``id``."""

    id: str


@dataclass(frozen=True)
class Task:
    """One node of the graph: ``fn(*args)`` once every :class:`Dep` in ``args`` is resolved."""

    id: str
    kind: str  # onboard | estimate | merge | evaluate
    fn: object
    args: tuple
    device: str = "cpu"
    run: str | None = None  # run key (None for onboarding)
    table: str | None = None  # first table that needs it

    @property
    def deps(self) -> list[str]:
        return [a.id for a in self.args if isinstance(a, Dep)]


def build_tasks(plan: GridPlan) -> list[Task]:
    """The tasks still to do, dependencies first. Done work enters as constant arguments."""
    tables_of = {}
    for t, runs in plan.tables.items():
        for p in runs:
            if p.job is not None:
                tables_of.setdefault(p.job.key, t)
    tasks: list[Task] = []
    board: dict[tuple, object] = {}
    for job in plan.jobs():
        t = tables_of[job.key]
        if merge_done(job):
            merged = {}
        else:
            for ident in plan.deps[job.key]:
                if ident in board:
                    continue
                j = plan.onboard[ident]
                if onboard_done(j):
                    board[ident] = {"obj_id": j.obj_id, "folder": str(j.folder), "cached": True}
                else:
                    tid = f"onboard:{j.src.name}:{j.key}:{j.obj_id}"
                    tasks.append(Task(tid, "onboard", onboard_task, (j,), j.device, None, t))
                    board[ident] = Dep(tid)
            deps = tuple(board[i] for i in plan.deps[job.key])
            chunks = []
            for i in range(job.n_chunks):
                if chunk_done(job, i):
                    chunks.append({"chunk": i, "csv": str(job.chunk_csv(i)), "cached": True, "wall_s": 0.0})
                else:
                    tid = f"estimate:{job.key}:{i}"
                    tasks.append(Task(tid, "estimate", estimate_task, (job, i, *deps), job.device, job.key, t))
                    chunks.append(Dep(tid))
            tasks.append(Task(f"merge:{job.key}", "merge", merge_task, (job, *chunks), "cpu", job.key, t))
            merged = Dep(f"merge:{job.key}")
        tasks.append(Task(f"evaluate:{job.key}", "evaluate", evaluate_task, (job, merged), "cpu", job.key, t))
    return tasks


def run_serially(plan: GridPlan, log=None) -> dict[str, list[RunRecord]]:
    """The serial executor: ``plan``'s tasks in this process, in dependency order (what
    :func:`geo6dpose.experiments.ray_grid.run_grid` does in parallel). ``log``: a line per task."""
    results: dict[str, object] = {}
    for task in build_tasks(plan):
        if log:
            log(f"  {task.id.split(':')[0]} {_task_name(task)}")
        results[task.id] = task.fn(*[results[a.id] if isinstance(a, Dep) else a for a in task.args])
    return collect_records(plan)


def _task_name(task: Task) -> str:
    job = task.args[0]
    return job.name + (f" chunk {task.args[1] + 1}/{job.n_chunks}" if task.kind == "estimate" else "")


def collect_records(plan: GridPlan) -> dict[str, list[RunRecord]]:
    """Each table's records in spec order, reading finished runs from their ``run.json``."""
    out = {}
    for t, runs in plan.tables.items():
        out[t] = [p.record if p.record is not None else
                  (specs.cached_record(p.spec, p.job.out) or RunRecord(p.spec, "failed: see the logs in "
                                                                       f"{p.job.out / 'logs'}"))
                  for p in runs]
    return out
