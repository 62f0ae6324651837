"""``make tables`` on Ray: the task graph of :mod:`geo6dpose.experiments.tasks`, run in parallel.

By default a local Ray instance is started (``num_cpus`` = the machine's cores, bound to
127.0.0.1, no dashboard) and shut down at the end: nothing to set up, the same files as the
serial path. With ``--ray-address`` or ``RAY_ADDRESS`` (e.g. ``auto`` on a cluster node, or
``HEAD_IP:6379``) the same graph goes to an existing cluster; every node must see the repository's
``results/``, the template cache and the datasets at the same paths (a shared file system, see
``docs/cluster.md``).

Resources: tasks that run a backbone (onboarding, estimation) ask for one GPU when the run's
device is CUDA and one CPU otherwise; merge and evaluation ask for one CPU. Each states its
memory (:data:`geo6dpose.experiments.tasks.TASK_MEMORY`). A worker that dies is retried by Ray
(``max_retries``); a grid that is stopped resumes from the finished outputs when started again.

``--dry-run`` prints the plan instead: the tasks per table, the images and instances per run,
the estimated time per table from ``bench/results.json``, and the rows that cannot run and why.
"""
from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

from geo6dpose.errors import ConfigError, Geo6DError
from geo6dpose.experiments import grid, paper, tasks
from geo6dpose.experiments import tables as table_render
from geo6dpose.experiments.grid import RunRecord
from geo6dpose.io import read_json

LOCAL_HOST = "127.0.0.1"
MAX_RETRIES = 2  # a worker that dies (OOM, pre-empted node) is retried; outputs are idempotent
#: The local instance's deadlines: the dashboard agent's start (15 s by default) and a worker's
#: registration (60 s) were exceeded on this 2-core machine under load (raylet crash, then
#: "timed out during startup").
LOCAL_SYSTEM_CONFIG = {"agent_register_timeout_ms": 120_000, "worker_register_timeout_seconds": 300}
LOCAL_START_WAIT_S = 60.0
LOCAL_START_ATTEMPTS = 2


class GridError(Geo6DError):
    """Some tasks of the grid failed (the others' outputs are kept; a rerun resumes)."""


@dataclass
class GridResult:
    """What a grid execution did: the records per table and the task counts."""

    records: dict[str, list[RunRecord]]
    tasks_total: int  # tasks of the grid, finished ones included
    tasks_cached: int  # found done (never submitted)
    tasks_run: Counter = field(default_factory=Counter)  # kind -> tasks executed now
    failed: dict[str, str] = field(default_factory=dict)  # task id -> one-line reason (root causes)
    startup_s: float = 0.0  # Ray start-up (0 when it was already running)
    wall_s: float = 0.0


# ---- Ray -------------------------------------------------------------------------------------

def start_ray(address: str | None = None, num_cpus: int | None = None, log=print) -> float:
    """Connect to ``address`` (or ``$RAY_ADDRESS``) or start a local instance; returns the seconds it took.

    A running connection (``ray.is_initialized()``) is reused as it is.
    """
    import ray

    if ray.is_initialized():
        return 0.0
    address = address or os.environ.get("RAY_ADDRESS") or None
    t0 = time.perf_counter()
    if address:
        ray.init(address=address, log_to_driver=False)
        what = f"connected to the Ray cluster at {address}"
    else:
        # Ray replaces 127.0.0.1 by the machine's address unless multi-node support is off (as on
        # macOS/Windows): then every Ray process listens on the loopback only. Its child processes
        # read the variable, this one the constant (already imported).
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
        from ray._private import services

        get_node = services.get_node
        services.get_node = _patient(get_node, LOCAL_START_WAIT_S)
        try:  # on a loaded 2-core machine Ray's agents take longer than its default deadlines
            for attempt in range(1, LOCAL_START_ATTEMPTS + 1):
                try:
                    ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                             _node_ip_address=LOCAL_HOST, log_to_driver=False, _system_config=LOCAL_SYSTEM_CONFIG)
                    break
                except Exception as e:  # noqa: BLE001 - Ray raises a bare Exception on this timeout
                    ray.shutdown()
                    _stop_ray_children()
                    if "timed out during startup" not in str(e):
                        raise
                    if attempt == LOCAL_START_ATTEMPTS:
                        raise GridError(f"the local Ray instance did not start ({LOCAL_START_ATTEMPTS} tries, "
                                        f"{time.perf_counter() - t0:.0f} s; is the machine overloaded?): "
                                        f"run make tables SERIAL=1") from None
                    log(f"Ray: local start-up failed after {time.perf_counter() - t0:.0f} s (its raylet gives "
                        f"the dashboard agent 15 s to start); retrying")
        finally:
            services.get_node = get_node
        what = f"started a local Ray instance on {LOCAL_HOST}"
    dt = time.perf_counter() - t0
    res = ray.cluster_resources()
    log(f"Ray: {what} in {dt:.1f} s ({res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs, "
        f"{res.get('memory', 0) / 2**30:.1f} GiB task memory)")
    return dt


def _stop_ray_children() -> None:
    """End the Ray processes this process started (a failed ``ray.init`` leaves them running)."""
    import psutil

    for child in psutil.Process().children(recursive=True):
        try:
            if any("ray" in part for part in child.cmdline()[:2]):
                child.kill()
        except psutil.Error:
            pass


def _patient(get_node, wait_s: float):
    """``get_node`` retried for ``wait_s``: ray.init gives the local raylet a fixed 30 s to register,
    which it exceeded here under load (it registers once its agents are up)."""
    def f(*args, **kwargs):
        t0 = time.monotonic()
        while True:
            try:
                return get_node(*args, **kwargs)
            except RuntimeError:
                if time.monotonic() - t0 > wait_s:
                    raise
                time.sleep(0.2)
    return f


def task_options(task: tasks.Task, max_retries: int = MAX_RETRIES) -> dict:
    """Ray options of one task: a GPU for backbone tasks of CUDA runs, else a CPU; its memory."""
    gpu = task.kind in ("onboard", "estimate") and task.device.startswith("cuda")
    opts = {"num_cpus": 1, "memory": tasks.TASK_MEMORY[task.kind], "max_retries": max_retries,
            "name": task.id}
    if gpu:
        opts["num_gpus"] = 1
    return opts


def _reason(e: BaseException) -> str:
    """One line for a task's failure (the cause of a RayTaskError, the first line of a crash)."""
    cause = getattr(e, "cause", None) or e
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[0] if text else ''}"[:300]


def run_grid(plan: tasks.GridPlan, *, address: str | None = None, max_retries: int = MAX_RETRIES,
             progress: bool = True, log=print) -> GridResult:
    """Run ``plan``'s unfinished tasks on Ray; one progress bar for the grid. Returns what was done.

    A local instance started here is shut down at the end; a running one is left as it is.
    """
    import ray
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    todo = tasks.build_tasks(plan)
    total = count_tasks(plan)
    if not todo:  # everything is cached: no Ray needed
        return GridResult(tasks.collect_records(plan), total, total, wall_s=time.perf_counter() - t0)
    started_here = not ray.is_initialized()
    startup = start_ray(address, log=log)
    try:
        if any(task_options(t).get("num_gpus") for t in todo) and not ray.cluster_resources().get("GPU"):
            raise ConfigError("the grid has CUDA runs but the Ray cluster has no GPU")
        remote = {k: ray.remote(f) for k, f in (("onboard", tasks.onboard_task), ("estimate", tasks.estimate_task),
                                                ("merge", tasks.merge_task), ("evaluate", tasks.evaluate_task))}
        refs, pending = {}, {}
        for t in todo:
            args = [refs[a.id] if isinstance(a, tasks.Dep) else a for a in t.args]
            refs[t.id] = remote[t.kind].options(**task_options(t, max_retries)).remote(*args)
            pending[refs[t.id]] = t
        result = GridResult({}, total, total - len(todo), startup_s=startup)
        errors: dict[str, str] = {}
        with tqdm(total=total, initial=total - len(todo), desc="grid", unit="task", disable=not progress) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    t = pending.pop(ref)
                    try:
                        ray.get(ref)
                        result.tasks_run[t.kind] += 1
                    except Exception as e:  # noqa: BLE001 - recorded, the other tasks go on
                        errors[t.id] = _reason(e)
                        if not any(d in errors for d in t.deps):  # a root cause, not a consequence
                            result.failed[t.id] = errors[t.id]
                            log(f"task {t.id} failed: {errors[t.id]}")
                    bar.update(1)
    finally:
        if started_here:
            ray.shutdown()
    result.records = tasks.collect_records(plan)
    for t, runs in plan.tables.items():
        for p, rec in zip(runs, result.records[t]):
            if p.job is not None and rec.status.startswith("failed"):  # the cause reaches the evaluate task
                rec.status = f"failed: {errors.get(f'evaluate:{p.job.key}', 'see the task logs')}"
    result.wall_s = time.perf_counter() - t0
    return result


def count_tasks(plan: tasks.GridPlan) -> int:
    """Tasks of the whole grid, finished ones included (the bar's total)."""
    jobs = plan.jobs()
    return len(plan.onboard) + sum(j.n_chunks + 2 for j in jobs)


# ---- make tables ------------------------------------------------------------------------------

def grid_groups(tables: str, subset: str, results: Path, all_datasets: bool = False, device: str = "cpu"
                ) -> tuple[dict[str, list[tuple]], dict[str, str]]:
    """``{table: [(spec, source or None)]}`` as the serial path builds them, and the missing datasets.

    ``all_datasets`` (the dry run of the full subset): plan every paper dataset, present or not.
    ``device``: where the backbone tasks run (part of each run's key: GPU results are cached apart).
    """
    groups, missing = {}, {}
    for t in table_render.table_ids(tables):
        if t not in table_render.CAPTIONS:
            raise ConfigError(f"unknown table {t!r}; tables are {', '.join(table_render.CAPTIONS)}")
        names = list(paper.DATASETS) if all_datasets and subset == "full" else None
        specs, srcs = grid.grid_specs(t, subset, results, names)
        if device != "cpu":
            specs = [replace(s, inference=replace(s.inference, device=device)) for s in specs]
        groups[t] = [(s, srcs.get(s.dataset)) for s in specs]
        missing.update({d: f"{d} absent" for d in names or () if d not in srcs})
    return groups, missing


def tables_command_ray(out: Path, tables: str = "all", subset: str = "tiny", ray_address: str | None = None,
                       chunk_images: int = tasks.CHUNK_IMAGES, device: str = "cpu", log=print
                       ) -> dict[str, list[RunRecord]]:
    """``make tables``: the grid on Ray (local by default), then results/tables/table{N}.{md,tex}.

    Locally every task uses this process's torch thread count, as the serial path does, so both
    give the same bytes; on a cluster each task uses the CPUs Ray gives it.
    """
    import torch

    out = Path(out)
    groups, _ = grid_groups(tables, subset, out, device=device)
    local = not (ray_address or os.environ.get("RAY_ADDRESS"))
    plan = tasks.plan_grid(groups, subset, out, chunk_images=chunk_images,
                           threads=torch.get_num_threads() if local else None)
    res = run_grid(plan, address=ray_address, log=log)
    for t, recs in res.records.items():
        table_render.write_table(t, recs, out, subset)
    ran = ", ".join(f"{n} {k}" for k, n in sorted(res.tasks_run.items())) or "none"
    runs = [r for recs in res.records.values() for r in recs]
    log(f"grid: {len(runs)} runs ({sum(r.status == 'done' for r in runs)} done, "
        f"{sum(r.status.startswith('not run') for r in runs)} cannot run here); {res.tasks_total} tasks to finish "
        f"them, {res.tasks_cached} found done, run now: {ran}; {res.wall_s:.1f} s wall of which Ray start-up "
        f"{res.startup_s:.1f} s")
    log(f"tables written to {out / 'tables'}")
    if res.failed:
        first = next(iter(res.failed.items()))
        raise GridError(f"{len(res.failed)} task(s) failed (first: {first[0]}: {first[1]}); logs in "
                        f"{out / 'runs'}/<run>/logs; rerun to resume")
    return res.records


# ---- the dry run -----------------------------------------------------------------------------

#: Feature width of each backbone (the matching cost scales with it when PCA is off).
FEATURE_DIM = {"dinov2_vits14": 384, "dinov2_vitb14": 768, "dinov3_vits16": 384, "dinov3_vitb16": 768}


@dataclass(frozen=True)
class BenchTimes:
    """Per-instance and per-template times of the last ``make bench`` (``bench/results.json``)."""

    label: str
    instance_fixed_s: dict[str, float]  # backbone family -> s per instance without matching
    instance_matching_s: dict[str, float]  # s per instance of matching at ``templates`` and D = 256
    template_s: dict[str, float]  # s per template of onboarding
    templates: int

    @classmethod
    def load(cls, path: str | Path) -> "BenchTimes":
        b = read_json(path)
        im, onb = b["image"], b["onboarding"]
        fixed, match = {}, {}
        for fam, k in (("classical", "classical/float32"), ("vit", "dinov2_vitb14/fp32")):
            n = im[k]["instances"]
            match[fam] = im[k]["matching"]["seconds"] / n
            fixed[fam] = im[k]["total"]["seconds"] / n - match[fam]
        c, v = onb["classical"], onb["dinov2_vitb14"]
        per_tpl = {"classical": c["total"] / c["templates"],
                   "vit": (v["render"] + v["pca"]) / v["templates"]
                   + v["features_per_template"]["float32"]["seconds"]}  # the tables onboard in float32
        hw = b.get("provenance", {}).get("hardware", {})
        label = (f"bench/results.json of {b.get('created', '?')} ({b.get('device', '?')}, {hw.get('cpu', '?')}, "
                 f"{hw.get('torch_threads', '?')} threads)")
        return cls(label, fixed, match, per_tpl, int(im["templates_per_object"]))

    def family(self, backbone: str) -> str:
        return "classical" if backbone == grid.CLASSICAL else "vit"

    def run_s(self, spec, n_instances: int) -> float:
        """Estimation time of a run: per instance, the fixed stages plus matching scaled by N_V and D."""
        from geo6dpose.onboarding.views import num_views

        f = self.family(spec.backbone)
        d = spec.onboarding.pca_dim or FEATURE_DIM.get(spec.backbone, 256)
        nv = num_views(spec.onboarding.alpha_deg, spec.onboarding.delta_deg)
        return n_instances * (self.instance_fixed_s[f] + self.instance_matching_s[f] * nv / self.templates * d / 256)

    def onboard_s(self, spec, n_objects: int) -> float:
        from geo6dpose.onboarding.views import num_views

        nv = num_views(spec.onboarding.alpha_deg, spec.onboarding.delta_deg)
        return n_objects * nv * self.template_s[self.family(spec.backbone)]


def _hms(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def dry_run_text(plan: tasks.GridPlan, bench: BenchTimes | None) -> str:
    """The plan as text: per table its runs (images, instances, N_V, tasks, estimated time, status)."""
    from geo6dpose.config import config_hash, to_dict
    from geo6dpose.onboarding.views import num_views

    todo = tasks.build_tasks(plan)
    kinds = Counter((t.table, t.kind) for t in todo)
    lines = [f"Plan of the grid, GEO6D_SUBSET={plan.subset}: results in {plan.results}"]
    if plan.missing:
        from geo6dpose.paths import datasets_root

        lines.append(f"datasets missing: {', '.join(plan.missing)} (not under {datasets_root()}) -- make data "
                     f"DATASETS=\"{' '.join(plan.missing)}\" or export GEO6D_DATASETS=/path/to/bop; their rows "
                     f"use the BOP'19 target counts")
    lines.append("times: " + (f"from {bench.label}; one worker; onboarding counted once per (dataset, config, "
                              f"object) and a run listed by two tables once; evaluation and ICP not included; "
                              f"all DINO rows at ViT-B's time"
                              if bench else "no bench/results.json (run make bench for estimates)"))
    onboarded: set = set()  # (dataset, onboarding config hash, object) already counted
    counted: set = set()  # run keys already counted (Table 6's WAE row is Table 1's LM-O run)
    grand = grand_all = 0.0
    for t, runs in plan.tables.items():
        n_todo = sum(kinds[(t, k)] for k in ("onboard", "estimate", "merge", "evaluate"))
        done = sum(p.record is not None and p.record.status == "done" for p in runs)
        lines += ["", f"Table {t}: {len(runs)} runs -- {sum(p.job is not None for p in runs)} to run, {done} done, "
                      f"{len(runs) - done - sum(p.job is not None for p in runs)} cannot run; tasks to run: {n_todo} "
                      f"(onboard {kinds[(t, 'onboard')]}, estimate {kinds[(t, 'estimate')]}, merge "
                      f"{kinds[(t, 'merge')]}, evaluate {kinds[(t, 'evaluate')]}) + 1 render",
                  "  | row | dataset | protocol | images | instances | N_V | est. time | status |",
                  "  |---|---|---|---|---|---|---|---|"]
        total = total_all = 0.0
        for p in runs:
            s = p.spec
            nv = num_views(s.onboarding.alpha_deg, s.onboarding.delta_deg)
            size = p.size or (tasks.BOP19_TARGETS.get(s.dataset) if p.record is None or p.record.status != "done"
                              else None)
            if p.job is not None:
                status = f"to run, {p.job.n_chunks} chunk(s)"
            else:
                status = "done (cached)" if p.record.status == "done" else p.record.status.replace("not run", "cannot run")
            est = None
            if bench and size is not None and status != "done (cached)":
                objs = ([o.obj_id for o in p.onboard if not tasks.onboard_done(o)] if p.job is not None
                        else list(p.obj_ids or range(size[2])))
                h = config_hash(to_dict(s.onboarding))
                new = [o for o in objs if (s.dataset, h, o) not in onboarded]
                onboarded.update((s.dataset, h, o) for o in new)
                est = bench.run_s(s, size[1]) + bench.onboard_s(s, len(new))
                if s.key(plan.subset) not in counted:
                    counted.add(s.key(plan.subset))
                    total_all += est
                    total += est if p.job is not None else 0.0
            lines.append(f"  | {s.row} | {s.dataset} | {s.protocol} | {size[0] if size else '-'} | "
                         f"{size[1] if size else '-'} | {nv} | {_hms(est) if est is not None else '-'} | {status} |")
        if bench:
            lines.append(f"  estimated: {_hms(total)} for the runs that can be done here; {_hms(total_all)} for "
                         f"every row not yet done, given its data and weights")
        grand += total
        grand_all += total_all
    lines += ["", f"grid: {len(todo)} tasks to run, {count_tasks(plan) - len(todo)} already done"
              + (f"; estimated {_hms(grand)} here on one worker, {_hms(grand_all)} for every row not yet done "
                 f"(the tasks spread over the workers: divide by their number)" if bench else "")]
    return "\n".join(lines) + "\n"


def dry_run_command(out: Path, tables: str = "all", subset: str = "tiny", chunk_images: int = tasks.CHUNK_IMAGES,
                    bench_path: Path | None = None, device: str = "cpu", log=print) -> str:
    """``make tables DRY_RUN=1``: print the plan, compute nothing."""
    out = Path(out)
    groups, missing = grid_groups(tables, subset, out, all_datasets=True, device=device)
    plan = tasks.plan_grid(groups, subset, out, chunk_images=chunk_images, missing=missing)
    bench_path = Path(bench_path or grid.REPO / "bench" / "results.json")
    text = dry_run_text(plan, BenchTimes.load(bench_path) if bench_path.is_file() else None)
    log(text)
    return text
