"""The grid on an existing Ray cluster with Ray 2.60's token authentication, all on 127.0.0.1.

A separate ``ray start --head`` process (its own temp dir, a free port, loopback only) whose home
holds a token, as a user's does after any local ``make tables``: Ray 2.60 then starts the head with
token authentication. Then, through the command line, as a user would:

* ``geo6dpose tables --ray-address 127.0.0.1:PORT`` with the token in ``~/.ray/auth_token`` and no
  ``RAY_AUTH_MODE``: Table 6 (tiny subset, test scale) has the serial run's bytes in every file
  but the measured time (the table's time column, the CSVs' ``time``, the score of time);
* a wrong token, and no token at all: one line naming what to set, exit status 2, no traceback,
  no retries, long before Ray's own retry window (20 s) would have ended;
* docs/cluster.md's Slurm script as written there, with stand-in ``scontrol`` / ``srun`` /
  ``hostname`` that run its steps here: a one-node "allocation" (this machine), the token made and
  exported by the script, the head's ``ray start`` and ``make tables`` (``TABLES=6`` from the
  environment, to keep the test short), whose Table 6 is the serial one but for the time. (Its worker line cannot run here: Ray refuses a second
  node while multi-node support is off, which is what keeps every Ray process on the loopback; the
  test checks that the worker steps get the token through the environment the script exports.)

Every Ray process is stopped at the end through the session of the process that started it (the
head's own ``ray start``, or the batch script), never by ``ray stop``, which would end other
people's Ray processes; then none may be left that names the test's unique Ray temp dir.
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest

pytest.importorskip("ray")

from test_grid_ray import _scores_but_time, _without_time  # noqa: E402 - the grid's comparison helpers
from test_tables_command import _table_lines  # noqa: E402

from geo6dpose.io import read_json  # noqa: E402

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
RAY = REPO / ".venv" / "bin" / "ray"
PY = sys.executable
TEST_SCALE = "alpha_deg=120,delta_deg=360"  # 2 templates per object: the whole Table 6 in seconds
TIME_COLUMN = "t s/img (ours)"
RAY_RETRY_WINDOW_S = 20.0  # what a refused driver cost before: Ray's 20 connection attempts, 1 s apart
DATA = ("lmo_rgb", "synthetic")  # the tiny subset's inputs, built once (by the serial run) and shared


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(home: Path, ray_tmp: Path, tmp: Path, **extra: str) -> dict:
    """This process's environment without any Ray or geo6dpose setting, for a user at ``home`` --
    except where the real data is (``GEO6D_SHARED_DATA``, as conftest reads it): a clone that does
    not sit beside ``shared/`` would otherwise find no dataset and run an empty grid."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("RAY_", "GEO6D_")) or k == "GEO6D_SHARED_DATA"}
    env.update(HOME=str(home), RAY_TMPDIR=str(ray_tmp), GEO6D_TEST_SCALE=TEST_SCALE,
               GEO6D_WEIGHTS=str(tmp / "no-weights"), GEO6D_SUBSET="tiny", PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def _tables(out: Path, env: dict, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "geo6dpose", "tables", "--tables", "6", "--out", str(out), *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


def _share_data(src: Path, dst: Path) -> None:
    """``dst`` reads the inputs the serial run built (read only: their builders skip what exists)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in DATA:
        (dst / name).symlink_to(src / name, target_is_directory=True)


def _session(sid: int) -> list:
    """The live processes (zombies aside) of session ``sid``: a process started with
    ``start_new_session`` and all it started. (``ray start --block`` makes itself a process-group
    leader, so its Ray processes leave the group of a script that runs it, not its session.)"""
    out = []
    for p in psutil.process_iter(["status"]):
        try:
            if p.info["status"] != psutil.STATUS_ZOMBIE and os.getsid(p.pid) == sid:
                out.append(p)
        except (psutil.Error, OSError):
            pass
    return out


def _stop_session(proc: subprocess.Popen, grace_s: float = 20.0) -> None:
    """End ``proc`` (started with ``start_new_session``) and every process of its session: SIGTERM
    to its process-group leaders (``proc`` itself and each ``ray start --block``, which then stops
    its own Ray processes), SIGKILL to what is left after ``grace_s``."""
    for p in _session(proc.pid):
        try:
            if os.getpgid(p.pid) == p.pid:
                p.terminate()
        except (psutil.Error, OSError):
            pass
    for sig, wait_s in ((None, grace_s), (signal.SIGKILL, 10.0)):
        if sig is not None:
            for p in _session(proc.pid):
                try:
                    p.send_signal(sig)
                except psutil.Error:
                    pass
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and (proc.poll() is None or _session(proc.pid)):
            time.sleep(0.5)
    proc.wait(timeout=30)


def _stop_strays(marker: str) -> list[str]:
    """SIGKILL any live process whose command line names ``marker`` (this test's unique Ray temp
    dir: only processes this test started); returns what was found."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if p.info["status"] != psutil.STATUS_ZOMBIE and marker in " ".join(p.info["cmdline"] or ()):
                found.append(f"{p.pid} {' '.join(p.info['cmdline'])[:120]}")
                p.kill()
        except psutil.Error:
            pass
    return found


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            pytest.fail(f"ray start exited ({proc.returncode}):\n{path.read_text(errors='replace')[-3000:]}")
        time.sleep(0.5)
    pytest.fail(f"no {text!r} after {timeout:.0f} s:\n{path.read_text(errors='replace')[-3000:]}")


def _ray_tmp() -> Path:
    # short: Ray's socket paths (AF_UNIX, 107 bytes at most) live under it, tmp_path is too deep
    return Path(tempfile.mkdtemp(prefix="g6r", dir="/tmp"))


@pytest.fixture(scope="module")
def serial(shared_data, tmp_path_factory):
    """Table 6 of the tiny subset at test scale through ``geo6dpose tables --serial``: its results folder."""
    if not (shared_data / "lmo_rgb" / "rgb").is_dir():
        pytest.skip(f"Table 6's tiny subset needs {shared_data / 'lmo_rgb'} (make lmo-rgb)")
    base = tmp_path_factory.mktemp("serial")
    env = _env(base / "home", base / "ray", base, GEO6D_CACHE=str(base / "cache"))
    r = _tables(base / "results", env, "--serial")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return base / "results"


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """``ray start --head --block`` on 127.0.0.1 with its own home (holding a token), temp dir and port."""
    base = tmp_path_factory.mktemp("head")
    home, ray_tmp = base / "home", _ray_tmp()
    env = _env(home, ray_tmp, base, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")
    made = subprocess.run([str(RAY), "get-auth-token", "--generate"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert made.returncode == 0 and (home / ".ray" / "auth_token").is_file(), made.stderr
    port, log = _free_port(), base / "head.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([str(RAY), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                                 "--num-cpus=2", "--include-dashboard=false", f"--temp-dir={ray_tmp}", "--block"],
                                env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for(log, "Ray runtime started", proc)
        text = log.read_text()
        assert "Token authentication is enabled for this Ray cluster" in text  # as a user's head starts
        assert "Local node IP: 127.0.0.1" in text
        yield {"port": port, "home": home, "base": base, "ray_tmp": ray_tmp}
    finally:
        _stop_session(proc)  # the head, by its own process id, then what is left of its session
        strays = _stop_strays(str(ray_tmp))
        shutil.rmtree(ray_tmp, ignore_errors=True)
        assert not strays, strays


def _without_time_column(md: str) -> str:
    """The table in Markdown with the measured-time column removed (every other byte kept)."""
    drop = _table_lines(md)[0].index(TIME_COLUMN)
    out = []
    for ln in md.splitlines():
        if ln.startswith("|"):
            cells = ln.strip("|").split("|")
            ln = "|" + "|".join(c for i, c in enumerate(cells) if i != drop) + "|"
        out.append(ln)
    return "\n".join(out)


def _assert_same_grid_but_time(results: Path, serial: Path, only_table6: bool = True) -> None:
    """Table 6 and each of its runs' CSV and scores are the serial run's, but for the measured time
    (``only_table6``: and ``results`` has no other run)."""
    ours, ref = (results / "tables" / "table6.md").read_text(), (serial / "tables" / "table6.md").read_text()
    assert _without_time_column(ours) == _without_time_column(ref)
    runs = sorted(p.parent.name for p in (serial / "runs").glob("*/run.json"))
    theirs = sorted(p.parent.name for p in (results / "runs").glob("*/run.json"))
    assert runs and (theirs == runs if only_table6 else set(runs) <= set(theirs))
    for key in runs:
        (csv,) = (serial / "runs" / key).glob("geo6d*.csv")
        mine = results / "runs" / key / csv.name
        assert _without_time(mine) == _without_time(csv) and len(_without_time(csv)) > 1, key
        assert _scores_but_time(read_json(mine.parent / "scores_bop19.json")) == \
            _scores_but_time(read_json(csv.parent / "scores_bop19.json")), key


# first in the module: the cluster of the `head` fixture then starts after it, not beside it
def _sbatch_script() -> str:
    """The Slurm batch script of docs/cluster.md (the fenced bash block with the #SBATCH lines)."""
    blocks = re.findall(r"```bash\n(.*?)```", (REPO / "docs" / "cluster.md").read_text(), re.S)
    (script,) = [b for b in blocks if "#SBATCH" in b]
    return script


STANDINS = {
    # a one-node allocation: this machine
    "scontrol": '[ "$1 $2" = "show hostnames" ] || exit 1\necho localhost\n',
    # srun OPTIONS -w NODE CMD...: run CMD here
    "srun": 'while [ $# -gt 0 ]; do\n  case "$1" in\n    -w|--nodelist) shift 2 ;;\n    -*) shift ;;\n'
            '    *) break ;;\n  esac\ndone\nexec "$@"\n',
    "hostname": 'if [ "$1" = "--ip-address" ] || [ "$1" = "-i" ]; then echo 127.0.0.1; else exec /bin/hostname "$@"; fi\n',
}


def test_ray_cluster_slurm_script_of_the_docs(serial, tmp_path):
    script = _sbatch_script()
    steps = ("get-auth-token --generate", "export RAY_AUTH_MODE=token RAY_AUTH_TOKEN", '"$RAY" start --head',
             '"$RAY" start --address=', "make tables RAY_ADDRESS=")
    at = [script.find(line) for line in steps]
    assert -1 not in at and at == sorted(at), dict(zip(steps, at))  # the token is exported before any step
    (tmp_path / "tables.sbatch").write_text(script)
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for name, body in STANDINS.items():
        (bin_ / name).write_text("#!/bin/sh\n" + body)
        (bin_ / name).chmod(0o755)
    # the submit directory: the repository as the script sees it, its results/ kept in tmp_path
    # (make tables writes ./results); the inputs shared with the serial run
    submit = tmp_path / "repo"
    submit.mkdir()
    for name in ("Makefile", ".venv", "geo6dpose"):
        (submit / name).symlink_to(REPO / name)
    _share_data(serial, submit / "results")
    home, ray_tmp, port = tmp_path / "home", _ray_tmp(), _free_port()
    env = _env(home, ray_tmp, tmp_path, PATH=f"{bin_}:{os.environ['PATH']}", SLURM_SUBMIT_DIR=str(submit),
               SLURM_JOB_NODELIST="localhost", SLURM_CPUS_PER_TASK="2", SLURM_GPUS_PER_TASK="0",
               GEO6D_CACHE=str(tmp_path / "cache"), DEVICE="cpu", RAY_PORT=str(port), RAY_START_WAIT_S="15",
               TABLES="6",  # make reads it from the environment: the script's `make tables` runs Table 6 only
               RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")  # every Ray process on the loopback
    log = tmp_path / "slurm.out"
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(["bash", str(tmp_path / "tables.sbatch")], cwd=submit, env=env, stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        rc = proc.wait(timeout=600)
        wall = time.perf_counter() - t0
    finally:
        _stop_session(proc)  # the script is done; the head it started (in its session) still runs
        strays = _stop_strays(str(ray_tmp))
        shutil.rmtree(ray_tmp, ignore_errors=True)
    out = log.read_text(errors="replace")
    assert rc == 0, out[-5000:]
    assert not strays, strays
    token = (home / ".ray" / "auth_token").read_text().strip()
    assert token and token not in out
    assert out.count("Ray runtime started") == 1, out[-5000:]
    assert "Token authentication is disabled" not in out  # the head ran with RAY_AUTH_MODE=token
    assert "InvalidAuthToken" not in out and "Traceback" not in out
    # the driver (make tables) found the token the script exported
    assert (f"Ray: connected to the Ray cluster at 127.0.0.1:{port} with token authentication (token from "
            f"RAY_AUTH_TOKEN) in ") in out and "(2 CPUs, 0 GPUs" in out, out[-5000:]
    _assert_same_grid_but_time(submit / "results", serial)
    print(f"\n[ray cluster] docs/cluster.md's Slurm script (1 node, Table 6, waits 2 x 15 s): {wall:.1f} s")


def test_ray_cluster_grid_with_token_matches_serial(head, serial, tmp_path):
    """The issue's command: no RAY_AUTH_MODE, the token in ~/.ray/auth_token, nothing else set."""
    results = tmp_path / "results"
    _share_data(serial, results)
    env = _env(head["home"], head["ray_tmp"], tmp_path, GEO6D_CACHE=str(tmp_path / "cache"))
    t0 = time.perf_counter()
    r = _tables(results, env, "--ray-address", f"127.0.0.1:{head['port']}")
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    token_file = head["home"] / ".ray" / "auth_token"
    assert (f"Ray: connected to the Ray cluster at 127.0.0.1:{head['port']} with token authentication (token "
            f"from {token_file})") in r.stdout
    assert "run now: 2 estimate, 2 evaluate, 2 merge, 1 onboard" in r.stdout  # all on the cluster
    assert "InvalidAuthToken" not in r.stdout + r.stderr
    assert token_file.read_text().strip() not in r.stdout + r.stderr  # the token is never logged
    _assert_same_grid_but_time(results, serial)
    print(f"\n[ray cluster] Table 6 via --ray-address: {wall:.1f} s")


@pytest.mark.parametrize("token", ["wrong", "missing"])
def test_ray_cluster_refused_token_is_one_line(head, serial, tmp_path, token):
    results = tmp_path / "results"
    _share_data(serial, results)  # a grid with tasks to run, whose data is there: it fails at connecting
    if token == "wrong":
        env = _env(head["home"], head["ray_tmp"], tmp_path, RAY_AUTH_TOKEN="0123456789abcdef" * 4)
        expect = ("the Ray cluster at 127.0.0.1:{port} refused this driver's authentication token (from "
                  "RAY_AUTH_TOKEN): it is not the head's; set RAY_AUTH_TOKEN to the head's token")
    else:
        env = _env(tmp_path / "empty-home", head["ray_tmp"], tmp_path)
        expect = ("the Ray cluster at 127.0.0.1:{port} requires token authentication and this driver has no "
                  "token: set RAY_AUTH_TOKEN to the head's token")
    env["GEO6D_CACHE"] = str(tmp_path / "cache")
    t0 = time.perf_counter()
    r = _tables(results, env, "--ray-address", f"127.0.0.1:{head['port']}", timeout=120)
    elapsed = time.perf_counter() - t0
    assert r.returncode == 2, r.stdout[-3000:] + r.stderr[-3000:]
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("geo6dpose tables: error: " + expect.format(port=head["port"])), err
    assert "RAY_AUTH_TOKEN_PATH" in err[0] and "~/.ray/auth_token" in err[0]
    assert "Traceback" not in r.stdout + r.stderr and "InvalidAuthToken" not in r.stdout + r.stderr
    assert not (results / "runs").exists() or not any((results / "runs").glob("*/run.json"))
    # the whole command (Python, torch and the grid's plan included) ends before Ray's retries would
    assert elapsed < RAY_RETRY_WINDOW_S, elapsed
    print(f"\n[ray cluster] {token} token: one line after {elapsed:.1f} s")
