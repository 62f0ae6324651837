"""Named data sources: where each dataset the tools run on comes from, built on first use.

One table of what this project runs on, read by the grid (``tiny`` / ``full`` subsets), the demo,
the fidelity variants, the sweep and the benchmark:

* :func:`lmo_image_source` -- the one real LM-O RGB-D test image of ``../shared/data``
  (:data:`LMO_IMAGE`), GT for 8 objects.
* :func:`lmo_rgb_source` -- LM-O's 100 real test RGB images with depth rendered from the GT poses
  (:mod:`geo6dpose.datagen.lmo_rgb`), all of them or the tiny grid's selection
  (:data:`TINY_LMO_RGB_SELECTION`).
* :func:`synthetic_source` -- the grid's synthetic scenes of procedural objects with simulated
  CNOS-format detections (:data:`SYNTHETIC_SCENES`).
* :func:`bop_sources` -- the BOP core datasets under ``$GEO6D_DATASETS`` with the official CNOS
  detections (``make data``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geo6dpose.bop.dataset import DATASET_SPECS, BopDataset, models_dir
from geo6dpose.errors import ConfigError
from geo6dpose.io import read_json, write_json
from geo6dpose.datagen.lmo_rgb import LABEL as LMO_RGB_LABEL
from geo6dpose.datagen.lmo_rgb import available_images, build_lmo_rgb
from geo6dpose.paths import datasets_root, detections_path, shared_data_root
from geo6dpose.datagen.synthetic import SceneConfig, detections_filename, generate_dataset

#: The real LM-O RGB-D test image of ``../shared/data``: (scene_id, im_id).
LMO_IMAGE = (2, 3)
SYNTHETIC = "synth"  # the grid's synthetic dataset name
SYNTHETIC_SCENES = {"n_scenes": 2, "images_per_scene": 2, "seed": 0}  # the tiny grid's synthetic set
LMO_RGB = "lmo-rgb"  # the tiny grid's key of LM-O real RGB, rendered depth
# Its fixed selection: every 5th of the 100 real images in id order, from the 2nd (image 3, with
# real depth, is the "lmo" row of its own), 15 images: 112 BOP'19 targets, 14 of the duck (the
# ablations' object). Sized for CI: each all-object run estimates 112 instances.
TINY_LMO_RGB_SELECTION = {"start": 1, "step": 5, "count": 15}
SUBSETS = ("tiny", "full")


@dataclass(frozen=True)
class DataSource:
    """Where a dataset comes from and what it supports.

    Attributes:
        name: the BOP dataset folder name (``lmo``, ``synth``, ...).  root: the datasets root holding it.
        label: what the data is, as every caption and log line names it.
        targets_path: a BOP'19 targets file restricting the images (None: the dataset's own).
        detections_path: CNOS-format detections (None: none exist here).
        detections_label: what the detections are, or why there are none.
    """

    name: str
    root: Path
    label: str
    targets_path: Path | None
    detections_path: Path | None
    detections_label: str

    def dataset(self) -> BopDataset:
        return BopDataset(self.root, self.name, "test")


def _write_if_changed(path: Path, targets: list) -> Path:
    if not path.is_file() or read_json(path) != targets:
        write_json(path, targets)
    return path


def lmo_image_dataset() -> BopDataset | None:
    """The LM-O dataset folder of ``../shared/data`` holding image :data:`LMO_IMAGE`, or None."""
    root = shared_data_root() / "bop"
    scene_id, im_id = LMO_IMAGE
    if not (root / "lmo" / "test" / f"{scene_id:06d}" / "rgb" / f"{im_id:06d}.png").is_file():
        return None
    return BopDataset(root, "lmo", "test")


def lmo_image_source(results: Path) -> DataSource | None:
    """LM-O test image :data:`LMO_IMAGE` (real RGB-D), or None when ``../shared/data`` is absent."""
    if lmo_image_dataset() is None:
        return None
    root = shared_data_root() / "bop"
    scene_id, im_id = LMO_IMAGE
    tg = [t for t in read_json(root / "lmo" / "test_targets_bop19.json") if (t["scene_id"], t["im_id"]) == LMO_IMAGE]
    tpath = _write_if_changed(Path(results) / "tiny_lmo_targets.json", tg)
    return DataSource("lmo", root, f"LM-O test image {scene_id}/{im_id} (real RGB-D, tiny subset)", tpath, None,
                      "no CNOS detections for the tiny subset")


def lmo_rgb_source(results: Path, selection: dict | None = TINY_LMO_RGB_SELECTION) -> DataSource | None:
    """LM-O *real RGB, rendered depth* (built on first use): ``selection`` (start/step/count into
    the 100 images in id order; None: all of them). None when ``../shared/data`` has no LM-O RGB."""
    if not (shared_data_root() / "lmo_rgb" / "rgb").is_dir():
        return None
    root = build_lmo_rgb(shared_data_root(), Path(results) / "lmo_rgb", progress=False).parent
    if selection is None:
        return DataSource("lmo", root, f"{LMO_RGB_LABEL} ({len(available_images(shared_data_root()))} images)", None,
                          None, "no CNOS detections for real RGB with rendered depth")
    ids = available_images(shared_data_root())[selection["start"]::selection["step"]][: selection["count"]]
    return _restricted(root, ids, Path(results) / "tiny_lmo_rgb_targets.json",
                       f"{LMO_RGB_LABEL}: {len(ids)} images, tiny selection (not LM-O's RGB-D)",
                       "no CNOS detections for real RGB with rendered depth")


def _restricted(root: Path, ids: list[int], targets_file: Path, label: str, detections_label: str) -> DataSource:
    """LM-O under ``root`` restricted to images ``ids`` of scene 2 by a targets file written to ``targets_file``."""
    tg = [t for t in read_json(root / "lmo" / "test_targets_bop19.json")
          if t["scene_id"] == LMO_IMAGE[0] and t["im_id"] in set(ids)]
    return DataSource("lmo", root, label, _write_if_changed(targets_file, tg), None, detections_label)


def nearest_frames(im_id: int, available: list[int]) -> list[int]:
    """``[im_id]`` when it is available, else its nearest available ids below and above (one or two).

    LM-O's scene 2 is one static scene filmed from a moving camera, so the nearest frames show the
    same objects in the same places -- but the BOP'19 ids are sampled frames, and the camera can move
    tens of degrees between neighbouring ids (measure it, e.g. ``report.lessons.camera_motion``)."""
    if im_id in available:
        return [im_id]
    below, above = [i for i in available if i < im_id], [i for i in available if i > im_id]
    return ([max(below)] if below else []) + ([min(above)] if above else [])


def named_lmo_images_source(results: Path, subset: str, im_ids: list[int]) -> tuple[DataSource, dict[int, list[int]]] | None:
    """The LM-O images ``im_ids`` of scene 2 (the paper's named ones), or their nearest frames.

    ``full`` subset: the downloaded LM-O (real RGB-D) when it holds them. ``tiny``: the real RGB of
    ``../shared/data/lmo_rgb`` with rendered depth, each id replaced by :func:`nearest_frames` when
    its RGB is not among the 100. Returns the source (restricted to the frames shown) and
    ``{named id: [frame ids shown for it]}``; None when no LM-O RGB is present."""
    results = Path(results)
    if subset == "full":
        src = bop_sources().get("lmo")
        if src is None:
            return None
        scene = src.root / "lmo" / "test" / f"{LMO_IMAGE[0]:06d}" / "rgb"
        have = sorted(int(p.stem) for p in scene.glob("*.png"))
        targets_file, label = results / "named_lmo_targets.json", src.label
    else:
        src = lmo_rgb_source(results, None)
        if src is None:
            return None
        have = available_images(shared_data_root())
        targets_file, label = results / "named_lmo_rgb_targets.json", f"{LMO_RGB_LABEL} (not LM-O's RGB-D)"
    shown = {i: nearest_frames(i, have) for i in im_ids}
    ids = sorted({f for fs in shown.values() for f in fs})
    return _restricted(src.root, ids, targets_file, f"{label}: {len(ids)} images, the paper's named ones or the "
                       f"frames nearest them", src.detections_label), shown


def synthetic_set(root: Path) -> Path:
    """The grid's synthetic scenes as the BOP folder ``root/synth`` (rendered on first use): ``root``."""
    root = Path(root)
    if not (root / SYNTHETIC / "test").is_dir():
        generate_dataset(root, SYNTHETIC, cfg=SceneConfig(**SYNTHETIC_SCENES))
    return root


def synthetic_source(results: Path) -> DataSource:
    """The grid's synthetic scenes in ``results/synthetic`` (rendered on first use)."""
    root = synthetic_set(Path(results) / "synthetic")
    det = root / SYNTHETIC / "detections" / detections_filename(SYNTHETIC)
    return DataSource(SYNTHETIC, root, "synthetic procedural scenes (rendered here)", None, det,
                      "simulated CNOS-format detections (noisy GT masks + false positives)")


def bop_sources(root: Path | None = None) -> dict[str, DataSource]:
    """The BOP core datasets present under ``root`` (default ``$GEO6D_DATASETS``), with the CNOS
    detections where ``make data`` fetched them."""
    root = datasets_root(root)
    out = {}
    for d, spec in DATASET_SPECS.items():
        if models_dir(root / d, d).is_dir():  # T-LESS ships models_cad/, no models/
            det = detections_path(root, d)
            out[d] = DataSource(d, root, f"{spec.title} BOP'19 test", None, det if Path(det).is_file() else None,
                                "CNOS-FastSAM default detections")
    return out


def data_sources(subset: str, results: Path) -> dict[str, DataSource]:
    """The grid's datasets of ``subset`` that are present, by grid key (tiny: ``lmo`` = LM-O
    image 3, :data:`LMO_RGB` = the real-RGB selection, :data:`SYNTHETIC`; full: the BOP datasets)."""
    results = Path(results)
    if subset == "tiny":
        found = {"lmo": lmo_image_source(results), LMO_RGB: lmo_rgb_source(results),
                 SYNTHETIC: synthetic_source(results)}
        return {k: v for k, v in found.items() if v is not None}
    if subset == "full":
        return bop_sources()
    raise ConfigError(f"GEO6D_SUBSET must be one of {SUBSETS}, got {subset!r}")
