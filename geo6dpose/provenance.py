"""What produced an output: package versions, hardware, git revision. Saved next to every result."""
from __future__ import annotations

import functools
import hashlib
import os
import platform
import subprocess
from importlib import metadata


@functools.lru_cache(maxsize=1)
def versions() -> dict:
    """Versions of the packages whose behaviour the numbers depend on."""
    out = {"python": platform.python_version()}
    for name in ("geo6dpose", "torch", "numpy", "scipy", "numba", "pyrender", "trimesh",
                 "opencv-python-headless", "transformers"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@functools.lru_cache(maxsize=1)
def hardware() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "gpu": gpu}


def hardware_label(cores: bool = False) -> str:
    """``"Intel(R) Xeon(R) ..., NVIDIA H100"`` (``cores``: ``"... (2 cores, no GPU)"``): the
    hardware a caption or a printed line names."""
    hw = hardware()
    if cores:
        return f"{hw['cpu']} ({hw['cpu_count']} cores{', ' + hw['gpu'] if hw['gpu'] else ', no GPU'})"
    return f"{hw['cpu']}{', ' + hw['gpu'] if hw['gpu'] else ''}"


@functools.lru_cache(maxsize=1)
def git_revision() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(__file__), timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# The folders of the package that present, schedule or diagnose results (the command line, the
# tables, labels, paper numbers and book tooling, the benchmarks and diagnostics): editing a file
# there cannot change a run's numbers. Every other module and shader is part of the fingerprint,
# so a new module that computes results is covered without being listed.
PRESENTATION_FOLDERS = frozenset({"cli", "report", "diagnostics"})


def fingerprinted(rel: str) -> bool:
    """Whether the package file ``rel`` (``"inference/wae.py"``) enters :func:`code_fingerprint`."""
    return rel.endswith((".py", ".vert", ".frag")) and rel.split("/", 1)[0] not in PRESENTATION_FOLDERS


@functools.lru_cache(maxsize=4)
def code_fingerprint(root: str | None = None) -> str:
    """12 hex digits of the library source that computes results (every file of the package at
    ``root``, default this one, that :func:`fingerprinted` admits). Part of every run-cache key,
    so a result cached by other code is recomputed instead of being shown as this code's."""
    root = root or os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in sorted(filenames):
            rel = os.path.relpath(os.path.join(dirpath, name), root).replace(os.sep, "/")
            if fingerprinted(rel):
                with open(os.path.join(dirpath, name), "rb") as f:
                    h.update(rel.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()[:12]


def provenance() -> dict:
    return {"versions": versions(), "hardware": hardware(), "git": git_revision(), "code": code_fingerprint()}
