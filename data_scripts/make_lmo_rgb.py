"""Build LM-O *real RGB, rendered depth* from the 100 real LM-O test images in ../shared/data.

    python -m data_scripts.make_lmo_rgb [--src ../shared/data] [--out data/lmo_rgb] [--images 3,5,...] [--seed 0]

Writes ``<out>/lmo`` (a BOP dataset folder: real RGB, depth rendered from the GT poses with a
Kinect noise model, real depth kept for image 3). See :mod:`geo6dpose.datagen.lmo_rgb` for what the depth
holds and why its numbers are not LM-O's. Re-runs are byte-identical; an up-to-date folder is kept.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from geo6dpose.errors import Geo6DError
from geo6dpose.datagen.lmo_rgb import LABEL, RenderedDepthModel, build_lmo_rgb
from geo6dpose.paths import shared_data_root


def _ids(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_scripts.make_lmo_rgb", description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, default=None, help="shared data root (default ../shared/data or $GEO6D_SHARED_DATA)")
    p.add_argument("--out", type=Path, default=Path("data/lmo_rgb"))
    p.add_argument("--images", type=_ids, default=None, help="comma-separated image ids (default: all present)")
    p.add_argument("--seed", type=int, default=0, help="depth-noise seed")
    a = p.parse_args(argv)
    try:
        out = build_lmo_rgb(a.src or shared_data_root(), a.out, a.images, replace(RenderedDepthModel(), seed=a.seed))
    except Geo6DError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{LABEL}: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
