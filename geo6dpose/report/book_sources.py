"""Where the book's sources are, what its table of contents lists, and the tool that builds it.

Shared by the build (:mod:`geo6dpose.report.book_build`) and the offline checks
(:mod:`geo6dpose.report.book_offline`).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import yaml

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.paths import REPO

BOOK = REPO / "book"
NOTEBOOKS = REPO / "notebooks"
BOOK_FILES = ("_config.yml", "_toc.yml", "references.bib", "intro.md", "bibliography.md")


def toc_files(toc: Path) -> list[str]:
    """The ``file:`` entries (and ``root``) of a Jupyter Book ``_toc.yml``, without suffix."""
    try:
        data = yaml.safe_load(toc.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise DataError(toc, f"unreadable table of contents: {e}") from None

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("file", "root") and isinstance(v, str):
                    yield v
                else:
                    yield from walk(v)
        elif isinstance(node, list):
            for v in node:
                yield from walk(v)

    return list(walk(data))


def jupyter_book_executable() -> str:
    exe = Path(sys.executable).with_name("jupyter-book")
    found = str(exe) if exe.is_file() else shutil.which("jupyter-book")
    if not found:
        raise ConfigError("jupyter-book not found: install the project's environment (make setup)")
    return found
