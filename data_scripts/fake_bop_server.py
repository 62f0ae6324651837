"""A test-scale copy of every remote file the user's path downloads, served on 127.0.0.1.

For the rehearsal (``tests/test_rehearsal.py``) of ``make data DATASETS="lmo tless tudl icbin itodd
hb ycbv"`` and ``make weights``: the archives carry **the real BOP names and layouts**, written
here from BOP's published download instructions and file listings independently of
``data_scripts/registry.py`` (so a registry mistake makes the rehearsal fail):

* ``<name>_base.zip`` holding ``<name>/{camera.json, dataset_info.md, test_targets_bop19.json}``;
* ``<name>_models.zip`` holding ``models/`` and ``models_eval/`` (T-LESS: ``models_cad/``,
  ``models_eval/`` and ``models_reconst/``, no ``models/``);
* ``<name>_test_bop19.zip`` holding ``test/`` (T-LESS and HB: ``<name>_test_primesense_bop19.zip``
  holding ``test_primesense/``);
* the CNOS-FastSAM default detections under their published names
  (``cnos-fastsam_<name>-test_<uuid>.json``, BOP'23 ``bop_extra`` repository);
* ``dinov2_vitb14_pretrain.pth``: a DINOv2 ViT-B/14 state dict in the official format with random
  weights (:class:`geo6dpose.features.vit.DinoViT`, whose keys the official code's match:
  ``tests/test_dinov2_parity.py``).

Content: small synthetic scenes of the project's procedural objects (:mod:`geo6dpose.datagen.synthetic`),
1-2 images per dataset, with each dataset's quirks: ITODD grey-scale ``gray/*.tif`` images and
``.tif`` depth, 1280x960; T-LESS 720x540; HB and ITODD test splits without GT (as BOP ships
them); YCB-V two scenes with different intrinsics; IC-BIN and ITODD several instances per object;
a target whose object CNOS missed, and a detection of an object absent from the image.

Files are laid out under ``<root>/<host>/<url path>``; with ``GEO6D_URL_BASE=http://127.0.0.1:PORT``
the registry asks for ``<base>/<host>/<path>`` (``registry.rebase``), so host and path are both
checked. ``<root>/manifest.json`` lists every file's size and sha256 by file name: the test-only
``GEO6D_TEST_HASHES`` points the registry at it, because the published sizes/hashes belong to the
real archives (``registry._test_overrides``).

    python -m data_scripts.fake_bop_server --out DIR [--serve]
"""
from __future__ import annotations

import argparse
import hashlib
import http.server
import json
import shutil
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# ---- the published names (independent of registry.py) -----------------------------------------

HF_HOST = "huggingface.co"
HF_DATASETS = "/datasets/bop-benchmark"
CNOS_DIR = "/datasets/bop-benchmark/bop_extra/resolve/main/default_detections/classic_bop23_model_based_unseen/cnos-fastsam"
DINOV2_HOST = "dl.fbaipublicfiles.com"
CNOS_UUIDS = {  # BOP'23 default detections for task 4 (as listed by MegaPose/GigaPose/FoundPose users)
    "lmo": "3cb298ea-e2eb-4713-ae9e-5a7134c5da0f",
    "tless": "8ca61cb0-4472-4f11-bce7-1362a12d396f",
    "tudl": "c48a2a95-1b41-4a51-9920-a667cb3d7149",
    "icbin": "f21a9faf-7ef2-4325-885f-f4b6460f4432",
    "itodd": "df32d45b-301c-4fc9-8769-797904dd9325",
    "hb": "db836947-020a-45bd-8ec5-c95560b68011",
    "ycbv": "f4f2127c-6f59-447c-95b3-28e1e591f1a1",
}
CORE = tuple(CNOS_UUIDS)


@dataclass(frozen=True)
class FakeDataset:
    """How one BOP core dataset is shipped, and what its test-scale content holds.

    Attributes:
        name: BOP short name.
        test_dir: test split folder (``test`` or ``test_primesense``).
        model_dirs: folders of the models archive (the first is rendered from).
        image_dir, image_ext, depth_ext: per-scene image folder and file types.
        size: (width, height) of the test images.
        gt: the test split ships GT (HB and ITODD: no).
        obj_ids: the procedural objects used (ids 1..5).
        objects_per_scene: instances per scene (more than objects: several per object).
        focals: one scene per entry, fx = fy = focal * width (YCB-V: two cameras).
        images: images per scene.
    """

    name: str
    test_dir: str = "test"
    model_dirs: tuple[str, ...] = ("models", "models_eval")
    image_dir: str = "rgb"
    image_ext: str = ".png"
    depth_ext: str = ".png"
    size: tuple[int, int] = (640, 480)
    gt: bool = True
    obj_ids: tuple[int, ...] = (1, 2, 3, 4)
    objects_per_scene: tuple[int, int] = (3, 3)
    focals: tuple[float, ...] = (0.894,)
    images: int = 1

    @property
    def test_archive(self) -> str:
        return f"{self.name}_{self.test_dir}_bop19.zip"


DATASETS: dict[str, FakeDataset] = {d.name: d for d in (
    FakeDataset("lmo", images=2),
    FakeDataset("tless", test_dir="test_primesense", model_dirs=("models_cad", "models_eval", "models_reconst"),
                size=(720, 540)),
    FakeDataset("tudl", obj_ids=(1, 2, 3)),
    FakeDataset("icbin", obj_ids=(1, 2, 3), objects_per_scene=(5, 5)),
    FakeDataset("itodd", image_dir="gray", image_ext=".tif", depth_ext=".tif", size=(1280, 960), gt=False,
                objects_per_scene=(5, 5)),
    FakeDataset("hb", test_dir="test_primesense", gt=False),
    FakeDataset("ycbv", focals=(0.894, 1.2)),
)}


def url_paths(name: str) -> dict[str, str]:
    """``{file name: "<host><path>"}`` of a dataset's three archives and its detections."""
    d = DATASETS[name]
    files = {f: f"{HF_HOST}{HF_DATASETS}/{name}/resolve/main/{f}"
             for f in (f"{name}_base.zip", f"{name}_models.zip", d.test_archive)}
    det = f"cnos-fastsam_{name}-test_{CNOS_UUIDS[name]}.json"
    files[det] = f"{HF_HOST}{CNOS_DIR}/{det}"
    return files


def weights_path(backbone: str = "dinov2_vitb14") -> str:
    return f"{DINOV2_HOST}/dinov2/{backbone}/{backbone}_pretrain.pth"


# ---- content -----------------------------------------------------------------------------------

def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(1 << 20), b""):
            h.update(b)
    return h.hexdigest()


def _zip_tree(archive: Path, base: Path, members: list[Path]) -> None:
    """``archive`` holding ``members`` (files or folders) with names relative to ``base``."""
    archive.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for m in members:
            for p in sorted([m] if m.is_file() else m.rglob("*")):
                zf.write(p, p.relative_to(base).as_posix())


def _render(d: FakeDataset, work: Path, seed: int) -> Path:
    """Synthetic scenes of ``d`` (one render pass per camera), merged into ``work/<name>``."""
    from geo6dpose.io import read_json, write_json
    from geo6dpose.datagen.synthetic import SceneConfig, detections_filename, generate_dataset
    from geo6dpose.datagen.objects import procedural_objects, write_models

    models_src = work / "_objects"
    if not models_src.is_dir():
        write_models(models_src, procedural_objects(0))
    subset = work / f"_objects_{d.name}"
    subset.mkdir(parents=True, exist_ok=True)
    for oid in d.obj_ids:
        for f in models_src.glob(f"obj_{oid:06d}.*"):  # the PLY and its texture
            shutil.copy(f, subset / f.name)
    out = work / d.name
    targets, dets = [], []
    for s, focal in enumerate(d.focals, start=1):
        cfg = SceneConfig(n_scenes=1, images_per_scene=d.images, width=d.size[0], height=d.size[1],
                          seed=seed + 101 * s, objects_per_scene=d.objects_per_scene, focal_fraction=focal)
        part = generate_dataset(work / f"_part{s}", d.name, models_dirs=[subset], cfg=cfg)
        if s == 1:
            shutil.copytree(part / "models", out / "models", dirs_exist_ok=True)
        (out / "test").mkdir(parents=True, exist_ok=True)
        shutil.move(str(part / "test" / "000001"), str(out / "test" / f"{s:06d}"))
        targets += [dict(t, scene_id=s) for t in read_json(part / "test_targets_bop19.json")]
        dets += [dict(e, scene_id=s) for e in read_json(part / "detections" / detections_filename(d.name))]
        shutil.rmtree(part.parent)
    write_json(out / "test_targets_bop19.json", targets)
    write_json(out / "detections.json", _quirky_detections(dets, targets, d))
    return out


def _quirky_detections(dets: list[dict], targets: list[dict], d: FakeDataset) -> list[dict]:
    """CNOS detections with two quirks the full run meets: a target whose object CNOS missed (the
    last target's detections removed) and a confident detection of an object absent from the
    first image (a copy of one of its detections relabelled)."""
    missed = targets[-1]
    key = lambda e: (e["scene_id"], e["image_id"], e["category_id"])
    out = [e for e in dets if key(e) != (missed["scene_id"], missed["im_id"], missed["obj_id"])]
    first = targets[0]
    present = {t["obj_id"] for t in targets if (t["scene_id"], t["im_id"]) == (first["scene_id"], first["im_id"])}
    absent = [o for o in d.obj_ids if o not in present]
    src = next((e for e in out if (e["scene_id"], e["image_id"]) == (first["scene_id"], first["im_id"])), None)
    if absent and src is not None:
        out.append(dict(src, category_id=absent[0], score=0.7))
    return out


def _bop_layout(d: FakeDataset, src: Path, stage: Path) -> None:
    """Rewrite the synthetic set as BOP ships dataset ``d`` under ``stage/<name>``."""
    import cv2

    from geo6dpose.io import read_json, write_json

    ds = stage / d.name
    ds.mkdir(parents=True)
    for folder in d.model_dirs:
        shutil.copytree(src / "models", ds / folder)
    test = ds / d.test_dir
    shutil.copytree(src / "test", test)
    for scene in sorted(p for p in test.iterdir() if p.is_dir()):
        if d.image_dir != "rgb" or d.image_ext != ".png":
            (scene / d.image_dir).mkdir(exist_ok=True)
            for png in sorted((scene / "rgb").glob("*.png")):
                im = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
                if d.image_dir == "gray":
                    im = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
                cv2.imwrite(str(scene / d.image_dir / (png.stem + d.image_ext)), im)
            shutil.rmtree(scene / "rgb")
        if d.depth_ext != ".png":
            for png in sorted((scene / "depth").glob("*.png")):
                cv2.imwrite(str(png.with_suffix(d.depth_ext)), cv2.imread(str(png), cv2.IMREAD_UNCHANGED))
                png.unlink()
        if not d.gt:  # HB / ITODD test: BOP publishes no GT
            for f in ("scene_gt.json", "scene_gt_info.json"):
                (scene / f).unlink()
            for f in ("mask", "mask_visib"):
                shutil.rmtree(scene / f)
    targets = read_json(src / "test_targets_bop19.json")
    write_json(ds / "test_targets_bop19.json", targets)
    first = read_json(test / "000001" / "scene_camera.json")["0"]
    K = np.asarray(first["cam_K"]).reshape(3, 3)
    write_json(ds / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": first["depth_scale"],
                                    "fx": K[0, 0], "fy": K[1, 1], "height": d.size[1], "width": d.size[0]})
    (ds / "dataset_info.md").write_text(f"# {d.name} (test-scale synthetic copy for the rehearsal)\n")


def _checkpoint(path: Path, backbone: str, seed: int) -> None:
    import torch

    from geo6dpose.features.backbones import BACKBONES
    from geo6dpose.features.vit import DinoViT

    net = DinoViT(BACKBONES[backbone].vit_arch())
    net.init_random(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(net.state_dict(), path)


@dataclass
class BuildReport:
    root: Path
    files: dict[str, dict] = field(default_factory=dict)  # file name -> {path, size, sha256}


def build(out: str | Path, datasets=CORE, backbones=("dinov2_vitb14",), seed: int = 0) -> BuildReport:
    """Write every archive, detection file and checkpoint under ``out/<host>/<path>`` and
    ``out/manifest.json``; returns what was written."""
    out = Path(out)
    work = out / "_work"
    rep = BuildReport(out)
    placed: dict[str, Path] = {}
    for name in datasets:
        d = DATASETS[name]
        src = _render(d, work, seed)
        stage = work / f"_stage_{name}"
        _bop_layout(d, src, stage)
        paths = url_paths(name)
        ds = stage / name
        base = [ds / f for f in ("camera.json", "dataset_info.md", "test_targets_bop19.json")]
        arch = {f"{name}_base.zip": (stage, base),  # holds <name>/...
                f"{name}_models.zip": (ds, [ds / m for m in d.model_dirs]),  # holds models*/
                d.test_archive: (ds, [ds / d.test_dir])}  # holds test*/
        for fname, (rel, members) in arch.items():
            target = out / paths[fname]
            _zip_tree(target, rel, members)
            placed[fname] = target
        det_name = next(f for f in paths if f.endswith(".json"))
        target = out / paths[det_name]
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / "detections.json", target)
        placed[det_name] = target
    for bb in backbones:
        target = out / weights_path(bb)
        _checkpoint(target, bb, seed)
        placed[target.name] = target
    shutil.rmtree(work)
    for fname, p in placed.items():
        rep.files[fname] = {"path": str(p.relative_to(out)), "size": p.stat().st_size, "sha256": _sha256(p)}
    (out / "manifest.json").write_text(json.dumps(rep.files, indent=1, sort_keys=True))
    return rep


# ---- serving -----------------------------------------------------------------------------------

class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # the test's output stays readable
        pass


class FakeServer:
    """``root`` served on ``http://127.0.0.1:<port>`` from a daemon thread (context manager)."""

    def __init__(self, root: str | Path):
        handler = lambda *a, **kw: _Quiet(*a, directory=str(root), **kw)
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> "FakeServer":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_scripts.fake_bop_server", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--datasets", nargs="*", default=list(CORE))
    p.add_argument("--serve", action="store_true", help="serve --out on 127.0.0.1 until interrupted")
    a = p.parse_args(argv)
    if not (a.out / "manifest.json").is_file():
        build(a.out, a.datasets)
    if a.serve:
        with FakeServer(a.out) as s:
            print(f"serving {a.out} at {s.url}\n  export GEO6D_URL_BASE={s.url} "
                  f"GEO6D_TEST_HASHES={a.out / 'manifest.json'}", flush=True)
            s.thread.join()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
