"""Build the tiny subset that CI and the book use from a full BOP download.

    python -m data_scripts.make_tiny --src ROOT --out DIR [--datasets lmo ...] [--images N]

Rule, per dataset (the same for all seven; LM-O with ``N = 1`` gives exactly the CI layout of
``shared/data/bop/lmo``):

* every model folder BOP ships copied byte for byte (:data:`MODEL_DIRS` present in the source:
  ``models/`` or T-LESS's ``models_cad/``, and ``models_eval/``, which the evaluator uses);
* ``test_targets_bop19.json``, every target kept;
* per test scene holding targets: ``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json``
  restricted to the BOP'19 target images (so MSSD/MSPD can be scored on all of them);
* RGB (or grey, ITODD) and depth of the first ``N`` target images in (scene, image) order only
  (LM-O: scene 2, image 3, which shows all 8 objects).

The JSON files are written as ``json.dumps(obj, indent=2)`` in the source's key order. Each
dataset folder is built beside the output and renamed into place.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from geo6dpose.errors import DataError, Geo6DError
from geo6dpose.io import atomic_folder, read_json, require

from data_scripts import registry

SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
#: Model folders of BOP's ``<name>_models.zip`` (T-LESS: ``models_cad`` and ``models_reconst``).
MODEL_DIRS = ("models", "models_cad", "models_reconst", "models_eval")


def _dump(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))


def target_images(targets: list[dict], path: Path) -> list[tuple[int, int]]:
    """Distinct (scene_id, im_id) of the targets, sorted."""
    return sorted({(int(require(t, "scene_id", path)), int(require(t, "im_id", path))) for t in targets})


def make_tiny_dataset(src_root: Path, out_root: Path, name: str, n_images: int = 1) -> Path:
    """Write the tiny subset of dataset ``name`` from ``src_root/name`` to ``out_root/name``."""
    ds = registry.dataset(name)
    src = src_root / name
    targets_path = src / "test_targets_bop19.json"
    targets = read_json(targets_path)
    if not isinstance(targets, list) or not targets:
        raise DataError(targets_path, "expected a non-empty list of targets")
    images = target_images(targets, targets_path)
    model_dirs = [src / m for m in MODEL_DIRS if (src / m / "models_info.json").is_file()]
    if not any(m.name != "models_eval" for m in model_dirs):
        raise DataError(src / "models" / "models_info.json", "file not found (is this a full BOP download?)")

    final = out_root / name
    with atomic_folder(final) as tmp:
        for models in model_dirs:
            shutil.copytree(models, tmp / models.name)
        _dump(tmp / "test_targets_bop19.json", targets)
        for scene in sorted({s for s, _ in images}):
            keep = {str(i) for s, i in images if s == scene}
            scene_src = src / ds.test_split / f"{scene:06d}"
            for fname in SCENE_FILES:
                data = read_json(scene_src / fname)
                missing = keep - data.keys()
                if missing:
                    raise DataError(scene_src / fname, f"no entry for target image(s) {sorted(missing, key=int)[:5]}")
                _dump(tmp / ds.test_split / f"{scene:06d}" / fname, {k: v for k, v in data.items() if k in keep})
        for scene, im in images[:n_images]:
            scene_src = src / ds.test_split / f"{scene:06d}"
            for folder in ds.image_dirs:
                found = sorted((scene_src / folder).glob(f"{im:06d}.*"))
                if not found:
                    raise DataError(scene_src / folder, f"no image {im:06d}.* for target image {scene}/{im}")
                dst = tmp / ds.test_split / f"{scene:06d}" / folder
                dst.mkdir(parents=True, exist_ok=True)
                for f in found:
                    shutil.copyfile(f, dst / f.name)
    return final


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_scripts.make_tiny", description=__doc__.split("\n\n")[0])
    p.add_argument("--src", type=Path, required=True, help="datasets root of a full download")
    p.add_argument("--out", type=Path, required=True, help="output root (gets <dataset>/ folders)")
    p.add_argument("--datasets", nargs="+", default=["lmo"], metavar="NAME")
    p.add_argument("--images", type=int, default=1, help="target images with RGB-D pixels (default 1)")
    args = p.parse_args(argv)
    try:
        if args.images < 0:
            raise DataError(None, f"--images must be >= 0, got {args.images}")
        for name in args.datasets:
            print(f"tiny {name}: {make_tiny_dataset(args.src, args.out, name, args.images)}")
    except Geo6DError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
