"""Where things live: the BOP datasets, their CNOS detections, the shared caches.

Datasets: ``$GEO6D_DATASETS`` or ``<repo>/data/bop`` (where ``make data`` puts them); the CNOS
detections of dataset ``name`` at ``<root>/detections/cnos-fastsam/cnos-fastsam_<name>-test.json``.
Weights: ``$GEO6D_WEIGHTS`` or ``~/.cache/geo6dpose/weights``. Caches: ``$GEO6D_CACHE`` or ``<repo>/.cache`` (git-ignored). Caches are keyed by config hashes, so
sharing them never mixes results of different configs.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATASETS_ROOT = REPO / "data" / "bop"


def datasets_root(root: str | Path | None = None) -> Path:
    """``root`` if given, else ``$GEO6D_DATASETS``, else ``<repo>/data/bop``."""
    if root is not None:
        return Path(root).expanduser()
    env = os.environ.get("GEO6D_DATASETS")
    return Path(env).expanduser() if env else DEFAULT_DATASETS_ROOT


def detections_relpath(name: str) -> str:
    """Where ``make data`` stores the CNOS-FastSAM detections of dataset ``name``, relative to the datasets root."""
    return f"detections/cnos-fastsam/cnos-fastsam_{name}-test.json"


def detections_path(root: str | Path, name: str) -> Path:
    """The CNOS detections file of dataset ``name`` under datasets root ``root``."""
    return Path(root) / detections_relpath(name)


def weights_dir() -> Path:
    """Backbone weights: ``$GEO6D_WEIGHTS`` (when set and non-empty), else ``~/.cache/geo6dpose/weights``."""
    return Path(os.environ.get("GEO6D_WEIGHTS") or Path.home() / ".cache" / "geo6dpose" / "weights").expanduser()


def cache_dir() -> Path:
    return Path(os.environ.get("GEO6D_CACHE", REPO / ".cache"))


def templates_cache() -> Path:
    return cache_dir() / "templates"


def shared_data_root() -> Path:
    """``../shared/data`` next to the repo, or ``$GEO6D_SHARED_DATA``."""
    return Path(os.environ.get("GEO6D_SHARED_DATA", REPO.parent / "shared" / "data"))
