"""Render a small synthetic BOP dataset (thin CLI over :func:`geo6dpose.datagen.synthetic.generate_dataset`).

    python -m data_scripts.make_synthetic --out data/bop --name synth
    python -m data_scripts.make_synthetic --out data/bop --name lmosynth \\
        --models ../shared/data/bop/lmo/models ../shared/data/models_textured/hope_obj2

Without ``--models`` the objects are the project's procedural textured ones. Errors a user can
fix print one line and exit 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from geo6dpose.errors import Geo6DError
from geo6dpose.datagen.synthetic import SceneConfig, detections_filename, generate_dataset


def build_parser() -> argparse.ArgumentParser:
    d = SceneConfig()
    p = argparse.ArgumentParser(prog="make_synthetic", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="datasets root; the dataset goes to OUT/NAME")
    p.add_argument("--name", required=True, help="dataset name (letters, digits, '-')")
    p.add_argument("--models", nargs="+", default=None, metavar="DIR",
                   help="folders of PLY models (BOP models/ or e.g. the HOPE model); default: procedural")
    p.add_argument("--scenes", type=int, default=d.n_scenes)
    p.add_argument("--images-per-scene", type=int, default=d.images_per_scene)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--no-depth-noise", action="store_true", help="write the exact rendered depth")
    p.add_argument("--no-detection-noise", action="store_true",
                   help="detections = exact GT visible masks with score 1")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = dataclasses.replace(
            SceneConfig(), n_scenes=args.scenes, images_per_scene=args.images_per_scene, seed=args.seed,
            width=args.width, height=args.height,
            depth_noise=None if args.no_depth_noise else SceneConfig().depth_noise,
            detection_noise=None if args.no_detection_noise else SceneConfig().detection_noise)
        t0 = time.perf_counter()
        root = generate_dataset(args.out, args.name, args.models, cfg)
    except Geo6DError as e:
        print(f"make_synthetic: error: {e}", file=sys.stderr)
        return 2
    n = cfg.n_scenes * cfg.images_per_scene
    print(f"wrote {n} images to {root} in {time.perf_counter() - t0:.1f} s "
          f"(detections: {root / 'detections' / detections_filename(args.name)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
