"""The grid's Ray executor: the task graph of :mod:`geo6dpose.experiments.tasks`, run in parallel.

By default a local Ray instance is started (``num_cpus`` = the machine's cores, bound to
127.0.0.1, no dashboard) and shut down at the end: nothing to set up, the same files as the
serial path. With ``--ray-address`` or ``RAY_ADDRESS`` (e.g. ``auto`` on a cluster node, or
``HEAD_IP:6379``) the same graph goes to an existing cluster; every node must see the repository's
``results/``, the template cache and the datasets at the same paths (a shared file system, see
``docs/cluster.md``). A cluster with Ray's token authentication is joined with the token found
where Ray reads it (:func:`start_ray`); a refusal is one line.

Resources: tasks that run a backbone (onboarding, estimation) ask for one GPU when the run's
device is CUDA and one CPU otherwise; merge and evaluation ask for one CPU. Each states its
memory (:data:`geo6dpose.experiments.tasks.TASK_MEMORY`). A worker that dies is retried by Ray
(``max_retries``); a grid that is stopped resumes from the finished outputs when started again.

``--dry-run`` prints the plan instead: the tasks per table, the images and instances per run,
the estimated time per table from ``bench/results.json``, and the rows that cannot run and why.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from geo6dpose.bop.dataset import dataset_spec
from geo6dpose.features.backbones import BACKBONES, CLASSICAL
from geo6dpose.errors import ConfigError, Geo6DError
from geo6dpose.experiments import tasks
from geo6dpose.experiments.specs import RunRecord
from geo6dpose.io import read_json

LOCAL_HOST = "127.0.0.1"
MAX_RETRIES = 2  # a worker that dies (OOM, pre-empted node) is retried; outputs are idempotent
#: The local instance's deadlines: the dashboard agent's start (15 s by default) and a worker's
#: registration (60 s) were exceeded on this 2-core machine under load (raylet crash, then
#: "timed out during startup").
LOCAL_SYSTEM_CONFIG = {"agent_register_timeout_ms": 120_000, "worker_register_timeout_seconds": 300}
LOCAL_START_WAIT_S = 60.0
LOCAL_START_ATTEMPTS = 2
#: An existing cluster: how long the driver waits for the head's GCS port to accept connections
#: (a head that is still starting, as right after ``ray start --head`` in a batch script).
CLUSTER_WAIT_S = 20.0
AUTH_MODE_ENV = "RAY_AUTH_MODE"
#: Where Ray (2.60) reads the token once ``RAY_AUTH_MODE=token``, in its order of precedence.
TOKEN_HELP = ("set RAY_AUTH_TOKEN to the head's token (`ray get-auth-token` on the head node), or "
              "RAY_AUTH_TOKEN_PATH to a file holding it, or put it in ~/.ray/auth_token")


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

    A running connection (``ray.is_initialized()``) is reused as it is. An existing cluster with
    token authentication (Ray 2.60's default once a token exists) is joined with the token found in
    ``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token`` (``RAY_AUTH_MODE=token``
    is set when it is unset); a refusal, a missing token or a head that does not answer is a
    :class:`GridError` of one line (:func:`_prepare_connection`).
    """
    import ray

    if ray.is_initialized():
        return 0.0
    address = address or os.environ.get("RAY_ADDRESS") or None
    t0 = time.perf_counter()
    if address:
        from ray.exceptions import AuthenticationError

        auth = _prepare_connection(address)  # GridError (one line) when the cluster refuses this driver
        try:
            ray.init(address=address, log_to_driver=False)
        except (ConnectionError, AuthenticationError) as e:
            raise GridError(f"could not connect to the Ray cluster at {address}: {_first_line(e)}") from None
        what = f"connected to the Ray cluster at {address} with {auth}"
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


def _prepare_connection(address: str) -> str:
    """Before ``ray.init(address=...)``: the authentication Ray expects, and the cluster's answer.

    Ray 2.60 sends its token only under ``RAY_AUTH_MODE=token``, which it sets by itself for a new
    local instance (creating ``~/.ray/auth_token``) and for ``ray start --head`` when a token
    exists, but never for a driver given an address. Here, when ``RAY_AUTH_MODE`` is unset and a
    token is where Ray reads it (:func:`_auth_token_source`), token mode is turned on. Then the
    head's GCS is asked once (:func:`_probe_gcs`): a refused token or a missing one is a
    :class:`GridError` of one line naming what to set, instead of Ray's 20 connection attempts
    (20-60 s of warnings) ending in a traceback. Returns how this driver authenticates, for the log.
    """
    mode = (os.environ.get(AUTH_MODE_ENV) or "").lower() or None
    source = _auth_token_source()
    if mode is None and source is not None:
        _enable_token_auth()
        mode = "token"
    if mode == "token" and source is None:  # Ray's C++ GCS client would abort the process on this
        raise GridError(f"{AUTH_MODE_ENV}=token but no Ray authentication token was found: {TOKEN_HELP}")
    gcs = _reachable_gcs(address)
    if gcs is not None:
        _probe_gcs(gcs, address, mode, source)
    return f"token authentication (token from {source})" if mode == "token" else "no authentication"


def _auth_token_source() -> str | None:
    """Where Ray would read its token: ``RAY_AUTH_TOKEN``, else the file ``$RAY_AUTH_TOKEN_PATH``,
    else ``~/.ray/auth_token`` (Ray's order); None when there is none. Never the token itself."""
    if os.environ.get("RAY_AUTH_TOKEN", "").strip():
        return "RAY_AUTH_TOKEN"
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    if path:  # Ray treats an unreadable or empty file here as fatal, not as "no token"
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise GridError(f"RAY_AUTH_TOKEN_PATH={path}: cannot read the Ray token file ({e.strerror})") from None
        if not text.strip():
            raise GridError(f"RAY_AUTH_TOKEN_PATH={path}: the Ray token file is empty")
        return f"RAY_AUTH_TOKEN_PATH={path}"
    default = Path.home() / ".ray" / "auth_token"
    try:
        return str(default) if default.read_text().strip() else None
    except OSError:
        return None


def _enable_token_auth() -> None:
    """``RAY_AUTH_MODE=token`` for this process and those it starts. Ray reads the variable into
    its config once, on first use: reload it, as Ray does when it turns token mode on itself."""
    from ray._raylet import Config

    os.environ[AUTH_MODE_ENV] = "token"
    Config.initialize("")


def _reachable_gcs(address: str) -> str | None:
    """The ``host:port`` of the cluster's GCS that ``ray.init(address)`` will dial, once it accepts
    connections (waiting up to :data:`CLUSTER_WAIT_S`); None where Ray resolves the address itself
    (``ray://``, ``auto`` without a cluster).

    Ray dials a loopback address at the machine's own address unless multi-node support is off. A
    head bound to the loopback only (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, as the local instance
    and the tests start it) answers on 127.0.0.1 alone: then this driver stays on the loopback too.
    """
    from ray._common.network_utils import build_address, is_localhost, parse_address
    from ray._private import ray_constants, services

    if address.startswith("ray://"):
        return None
    try:
        raw = services.get_ray_address_from_environment(address, None) if address == "auto" else address
    except ConnectionError as e:  # "auto" and several local instances
        raise GridError(f"--ray-address {address}: {_first_line(e)}") from None
    parsed = parse_address(raw) if raw else None
    if parsed is None:
        return None  # ray.init says what is wrong with it
    host, port = parsed
    dialed = services.canonicalize_bootstrap_address(raw)
    candidates = [dialed]
    loopback = build_address(LOCAL_HOST, port)
    if is_localhost(host) and dialed != loopback:
        candidates.append(loopback)
    deadline = time.monotonic() + CLUSTER_WAIT_S
    while True:
        for c in candidates:
            if _accepts(c):
                if c == loopback and c != dialed:
                    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # as the local instance does
                    ray_constants.ENABLE_RAY_CLUSTER = False
                return c
        if time.monotonic() > deadline:
            raise GridError(f"no Ray cluster answers at {address} ({' or '.join(candidates)}, tried for "
                            f"{CLUSTER_WAIT_S:.0f} s): is its head running, started with this port "
                            f"(ray start --head --port=...)?")
        time.sleep(0.5)


def _accepts(host_port: str) -> bool:
    """Does ``host:port`` accept a TCP connection within a second?"""
    from ray._common.network_utils import parse_address

    host, port = parse_address(host_port)
    try:
        socket.create_connection((host, int(port)), timeout=1.0).close()
        return True
    except OSError:
        return False


def _probe_gcs(gcs: str, address: str, mode: str | None, source: str | None) -> None:
    """Ask the GCS at ``gcs`` for its cluster id with this process's credentials: GridError when it
    refuses them. Any other failure is left to ``ray.init``, which retries and reports it."""
    from ray._raylet import GcsClient

    try:
        with _stderr_silenced():  # Ray's C++ client also logs the refusal to fd 2
            GcsClient(address=gcs)
    except Exception as e:  # noqa: BLE001 - ray.exceptions.AuthenticationError, or an RPC error naming it
        text = f"{type(e).__name__}: {e}"
        if "AuthenticationError" not in text and "InvalidAuthToken" not in text and "Unauthenticated" not in text:
            return
        if mode == "token":
            raise GridError(f"the Ray cluster at {address} refused this driver's authentication token (from "
                            f"{source}): it is not the head's; {TOKEN_HELP}") from None
        why = f" ({AUTH_MODE_ENV}={mode} here: unset it)" if mode else " and this driver has no token"
        raise GridError(f"the Ray cluster at {address} requires token authentication{why}: {TOKEN_HELP}") from None


@contextmanager
def _stderr_silenced():
    """File descriptor 2 to /dev/null for the block (C++ logging writes there, not to sys.stderr)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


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


def summary(res: GridResult) -> str:
    """One line of what a grid execution did (runs, tasks found done and run, wall and start-up)."""
    ran = ", ".join(f"{n} {k}" for k, n in sorted(res.tasks_run.items())) or "none"
    runs = [r for recs in res.records.values() for r in recs]
    return (f"grid: {len(runs)} runs ({sum(r.status == 'done' for r in runs)} done, "
            f"{sum(r.status.startswith('not run') for r in runs)} cannot run here); {res.tasks_total} tasks to "
            f"finish them, {res.tasks_cached} found done, run now: {ran}; {res.wall_s:.1f} s wall of which Ray "
            f"start-up {res.startup_s:.1f} s")


def count_tasks(plan: tasks.GridPlan) -> int:
    """Tasks of the whole grid, finished ones included (the bar's total)."""
    jobs = plan.jobs()
    return len(plan.onboard) + sum(j.n_chunks + 2 for j in jobs)


# ---- the dry run -----------------------------------------------------------------------------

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
        return "classical" if backbone == CLASSICAL else "vit"

    def run_s(self, spec, n_instances: int) -> float:
        """Estimation time of a run: per instance, the fixed stages plus matching scaled by N_V and D."""
        from geo6dpose.onboarding.views import num_views

        f = self.family(spec.backbone)
        # the matching cost scales with the feature width when PCA is off
        d = spec.onboarding.pca_dim or BACKBONES[spec.backbone].embed_dim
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
            size = p.size or (dataset_spec(s.dataset).bop19_targets if p.record is None or p.record.status != "done"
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
