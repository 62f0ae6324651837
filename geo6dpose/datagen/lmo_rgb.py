"""LM-O "real RGB, rendered depth": a BOP folder from the 100 real LM-O test RGB images.

``../shared/data/lmo_rgb/rgb/`` holds 100 real BOP'19 LM-O test images (scene 2, unchanged bytes)
without depth. This module turns them into a valid BOP ``lmo`` dataset folder whose depth is
*rendered from the GT poses*, so the estimator (RGB-D) and the evaluator (VSD needs depth) run on
real appearance. It is **not** LM-O's RGB-D: its numbers are not the paper's, and every label
that uses it says *real RGB, rendered depth*.

What the depth holds (the sensor model, :class:`RenderedDepthModel`):

* only the GT-annotated objects of the image (all of them, occluding each other); clutter and
  table are not modelled, so they read as missing depth (0) -- a real occluder that is not
  annotated shows its colour but not its depth, and the rendered visible masks then include the
  object's pixels behind it;
* axial Gaussian noise ``sigma(z) = 1.2 + 1.9 (z / 1 m - 0.4)^2`` mm (Nguyen et al. 2012, the
  Kinect model :class:`geo6dpose.datagen.synthetic.DepthNoise` uses), measurements dropped at depth edges
  (flying pixels) and a Poisson number of elliptic holes;
* rounded to whole mm and stored as 16-bit PNG with ``depth_scale`` 1.0, as LM-O's own.

Image 3, whose real Kinect depth ships in ``bop/lmo``, keeps that real depth.

Every image's noise comes from ``numpy.random.default_rng([seed, im_id])``, and PNGs are written
with fixed settings, so a re-run is byte-identical. GT, cameras and targets are those of
``bop/lmo/test/000002`` restricted to the images present (717 of the 1445 BOP'19 targets for the
100 images).
"""
from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from geo6dpose.bop.dataset import BopDataset
from geo6dpose.errors import DataError
from geo6dpose.geometry import make_transform
from geo6dpose.io import atomic_folder, read_json, write_json, write_png
from geo6dpose.datagen.synthetic import DepthNoise, add_depth_noise

SCENE = 2
LABEL = "LM-O real RGB, rendered depth"  # the one label every use of this data carries
SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
MODEL_DIRS = ("models", "models_eval")
BUILD_VERSION = 1  # bump when the output bytes change for the same inputs
PNG_COMPRESSION = 3  # zlib level of the depth PNGs, fixed: re-runs are byte-identical


@dataclass(frozen=True)
class RenderedDepthModel:
    """How the depth of the real RGB images is made (see the module docstring).

    Attributes:
        noise: the sensor noise applied to the clean render.
        seed: base seed; image ``i`` uses ``default_rng([seed, i])``.
        keep_real_depth: keep real depth where ``bop/lmo`` has it (image 3).
    """

    noise: DepthNoise = field(default_factory=DepthNoise)
    seed: int = 0
    keep_real_depth: bool = True


def source_paths(shared_root: str | Path) -> tuple[Path, Path]:
    """``(bop/lmo folder, lmo_rgb/rgb folder)`` under the shared data root; DataError if absent."""
    root = Path(shared_root)
    lmo, rgb = root / "bop" / "lmo", root / "lmo_rgb" / "rgb"
    for p in (lmo / "test" / f"{SCENE:06d}" / "scene_gt.json", lmo / "models" / "models_info.json", rgb):
        if not p.exists():
            raise DataError(p, "not found (the real LM-O data: ../shared/data, see its README)")
    return lmo, rgb


def available_images(shared_root: str | Path) -> list[int]:
    """Image ids of the real RGB images present, sorted."""
    _, rgb = source_paths(shared_root)
    return sorted(int(p.stem) for p in rgb.glob("*.png"))


def _dump(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))


def rendered_depth(renderer, meshes: dict, gts: list[dict], K: np.ndarray, width: int, height: int,
                   model: RenderedDepthModel, im_id: int) -> np.ndarray:
    """(HxW) float32 noisy depth (mm, 0 = none) of the annotated objects ``gts`` (scene_gt entries)."""
    T = [make_transform(np.asarray(g["cam_R_m2c"], float).reshape(3, 3), np.asarray(g["cam_t_m2c"], float))
         for g in gts]
    clean = renderer.render([meshes[int(g["obj_id"])] for g in gts], np.stack(T), K, width=width, height=height,
                            depth_only=True).depth
    return add_depth_noise(np.random.default_rng([model.seed, im_id]), clean, model.noise)


def build_key(images: list[int], model: RenderedDepthModel) -> str:
    """Hash of what determines the output bytes (version, images, depth model)."""
    blob = json.dumps({"version": BUILD_VERSION, "images": images, "model": asdict(model)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def build_lmo_rgb(shared_root: str | Path, out_root: str | Path, images: list[int] | None = None,
                  model: RenderedDepthModel = RenderedDepthModel(), progress: bool = True) -> Path:
    """Write the BOP folder ``out_root/lmo`` (see module docstring) and return it.

    Args:
        images: image ids to include (default: every real RGB image present). Each must exist.
    Returns:
        the dataset folder. An existing folder built from the same inputs (``provenance.json``
        key) is kept as it is; otherwise it is rebuilt beside and renamed into place.
    """
    from geo6dpose.render import Renderer  # pyrender / OpenGL: heavy, needed by builds only

    lmo, rgb_dir = source_paths(shared_root)
    have = available_images(shared_root)
    images = have if images is None else sorted(int(i) for i in images)
    missing = sorted(set(images) - set(have))
    if missing:
        raise DataError(rgb_dir, f"no real RGB image for id(s) {missing[:5]}")
    out_root = Path(out_root)
    final = out_root / "lmo"
    key = build_key(images, model)
    prov = final / "provenance.json"
    if prov.is_file() and read_json(prov).get("key") == key:
        return final
    src = BopDataset(lmo.parent, "lmo", "test")
    meshes = {oid: src.model(oid) for oid in src.obj_ids}
    keep = {str(i) for i in images}
    with atomic_folder(final) as tmp:
        for m in MODEL_DIRS:
            if (lmo / m).is_dir():
                shutil.copytree(lmo / m, tmp / m)
        targets = [t for t in read_json(lmo / "test_targets_bop19.json")
                   if t["scene_id"] == SCENE and str(t["im_id"]) in keep]
        _dump(tmp / "test_targets_bop19.json", targets)
        scene_src, scene_out = lmo / "test" / f"{SCENE:06d}", tmp / "test" / f"{SCENE:06d}"
        scene = {f: read_json(scene_src / f) for f in SCENE_FILES}
        for f, data in scene.items():
            _dump(scene_out / f, {k: v for k, v in data.items() if k in keep})
        (scene_out / "rgb").mkdir(parents=True)
        (scene_out / "depth").mkdir()
        real_depth = []
        renderer = None
        try:
            for im in tqdm(images, desc="lmo real RGB + rendered depth", unit="img", disable=not progress):
                name = f"{im:06d}.png"
                shutil.copyfile(rgb_dir / name, scene_out / "rgb" / name)
                if model.keep_real_depth and (scene_src / "depth" / name).is_file():
                    shutil.copyfile(scene_src / "depth" / name, scene_out / "depth" / name)
                    real_depth.append(im)
                    continue
                cam = scene["scene_camera.json"][str(im)]
                K = np.asarray(cam["cam_K"], float).reshape(3, 3)
                h, w = cv2.imread(str(rgb_dir / name), cv2.IMREAD_UNCHANGED).shape[:2]
                if renderer is None:
                    renderer = Renderer(w, h)
                depth = rendered_depth(renderer, meshes, scene["scene_gt.json"][str(im)], K, w, h, model, im)
                raw = np.clip(np.rint(depth / float(cam.get("depth_scale", 1.0))), 0, 65535).astype(np.uint16)
                write_png(scene_out / "depth" / name, raw, compression=PNG_COMPRESSION)
        finally:
            if renderer is not None:
                renderer.close()
        write_json(tmp / "provenance.json", {
            "label": LABEL, "key": key, "version": BUILD_VERSION, "images": images,
            "images_with_real_depth": real_depth, "n_targets": len(targets),
            "depth_model": asdict(model),
            "note": "real LM-O test RGB (unchanged bytes); depth rendered from the GT poses of the annotated "
                    "objects only, with sensor noise; not LM-O's RGB-D, not comparable to the paper's numbers",
        })
    return final


def is_rendered_depth(dataset_path: str | Path, im_id: int) -> bool:
    """True when image ``im_id`` of a folder built here has rendered (not real) depth."""
    prov = read_json(Path(dataset_path) / "provenance.json")
    return im_id in prov["images"] and im_id not in prov["images_with_real_depth"]
