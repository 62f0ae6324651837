"""Read any dataset in the BOP format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

Layout, relative to ``datasets_root/name``::

    models/obj_{obj_id:06d}.ply, models/models_info.json      (T-LESS: models_cad/; models_eval/
                                                               likewise, if present)
    {split}[_{split_type}]/{scene_id:06d}/scene_camera.json    cam_K (row-major 3x3), depth_scale
                                         /scene_gt.json        cam_R_m2c (row-major), cam_t_m2c (mm)
                                         /scene_gt_info.json   bbox_visib, visib_fract, ...
                                         /rgb|gray/{im_id:06d}.png|jpg|tif
                                         /depth/{im_id:06d}.png|tif   uint16, mm = raw * depth_scale
                                         /mask_visib/{im_id:06d}_{gt_index:06d}.png
    test_targets_bop19.json

Model folders are resolved per dataset as bop_toolkit's ``dataset_params.get_model_params`` does
(``models`` + ``_<model_type>``; T-LESS defaults to ``models_cad``) by :func:`models_dir`, the one
function behind onboarding, rendering, ``models_info`` and evaluation (bop_toolkit's error scripts
use ``model_type="eval"``: ``models_eval`` for the errors and their ``models_info``, when present).

Everything is read lazily and once: per-scene JSON files are parsed on first use and cached.
Nothing but :meth:`BopDataset.gt` requires ground truth (HB and ITODD test splits have none).
A dataset folder missing a part (models folder, ``test_targets_bop19.json``, the test split) raises
a one-line :class:`DataError` naming the file and the command that fetches it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import ConfigError, DataError
from geo6dpose.io import read_image, read_json, require
from geo6dpose.mesh import Mesh, load_ply

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class DatasetSpec:
    """What differs between BOP datasets (values as bop_toolkit's ``dataset_params``).

    Attributes:
        modality: ``rgb`` or ``gray`` (the image folder name).
        image_ext: extension tried first for images (others in ``IMAGE_EXTS`` are accepted too).
        depth_ext: extension tried first for depth maps.
        models: folder of the models used for onboarding and rendering (bop_toolkit's default
            model type: ``models``, T-LESS ``models_cad``).
        eval_models: folder of the evaluation models; falls back to ``models`` when absent.
        vsd_delta: VSD misalignment tolerance delta (mm).
        image_size: (width, height) of the test images, or None when unknown.
        split_type: suffix of the test split folder (T-LESS/HB ``test_primesense``), or None.
        title: the dataset's name as papers print it (``LM-O``).
        bop19_targets: (images, instances, objects) of its BOP'19 test targets (Hodan et al., BOP
            challenge 2019/2020), for plans made while the dataset is absent; None when unknown.
    """

    modality: str = "rgb"
    image_ext: str = ".png"
    depth_ext: str = ".png"
    models: str = "models"
    eval_models: str = "models_eval"
    vsd_delta: float = 15.0
    image_size: tuple[int, int] | None = None
    split_type: str | None = None
    title: str = ""
    bop19_targets: tuple[int, int, int] | None = None


#: The seven BOP core datasets, in the paper's column order.
DATASET_SPECS: dict[str, DatasetSpec] = {
    "lmo": DatasetSpec(image_size=(640, 480), title="LM-O", bop19_targets=(200, 1445, 8)),
    "tless": DatasetSpec(image_size=(720, 540), split_type="primesense", models="models_cad", title="T-LESS",
                         bop19_targets=(1000, 6423, 30)),
    "tudl": DatasetSpec(image_size=(640, 480), title="TUD-L", bop19_targets=(600, 600, 3)),
    "icbin": DatasetSpec(image_size=(640, 480), title="IC-BIN", bop19_targets=(150, 2176, 2)),
    "itodd": DatasetSpec(modality="gray", image_ext=".tif", depth_ext=".tif", vsd_delta=5.0,
                         image_size=(1280, 960), title="ITODD", bop19_targets=(721, 3041, 28)),
    "hb": DatasetSpec(image_size=(640, 480), split_type="primesense", title="HB", bop19_targets=(300, 1630, 33)),
    "ycbv": DatasetSpec(image_size=(640, 480), title="YCB-V", bop19_targets=(900, 4123, 21)),
}


def dataset_spec(name: str) -> DatasetSpec:
    """The spec of a BOP core dataset; any other name (synthetic sets) gets the default spec."""
    return DATASET_SPECS.get(name, DatasetSpec())


MODEL_PURPOSES = ("onboarding", "eval")


def models_dir(dataset_path: str | Path, name: str, purpose: str = "onboarding") -> Path:
    """The model folder of dataset ``name`` (at ``dataset_path``) for ``purpose``.

    bop_toolkit (``dataset_params.get_model_params``): the folder is ``models`` + ``_<type>``, the
    type defaulting to ``cad`` for T-LESS and to none (``models``) elsewhere; its error scripts
    pass ``model_type="eval"``. So ``onboarding`` (templates, rendering, GT masks) gives
    ``models`` (T-LESS ``models_cad``), and ``eval`` (errors, ``models_info``) gives
    ``models_eval`` when the dataset has it, else the onboarding folder. A T-LESS folder without
    ``models_cad/`` but with ``models/`` (a hand-made copy; BOP's archive has no ``models/``) reads
    ``models/``.
    """
    if purpose not in MODEL_PURPOSES:
        raise ConfigError(f"model folder purpose {purpose!r}: choose from {list(MODEL_PURPOSES)}")
    spec = dataset_spec(name)
    base = Path(dataset_path) / spec.models
    if not base.is_dir() and (Path(dataset_path) / "models").is_dir():
        base = Path(dataset_path) / "models"  # hand-made copies of T-LESS with a plain models/
    if purpose == "eval":
        p = Path(dataset_path) / spec.eval_models
        return p if p.is_dir() else base
    return base


def fetch_hint(name: str) -> str:
    """What to run to get (the missing part of) dataset ``name``."""
    if name in DATASET_SPECS:
        return f"fetch it with: make data DATASETS={name}"
    return "not a BOP core dataset: regenerate or re-copy the folder"


@dataclass(frozen=True)
class ModelInfo:
    """One entry of ``models_info.json``.

    Attributes:
        obj_id: object id.
        diameter: largest vertex distance (mm).
        symmetries_discrete: (Sx4x4) float64 object-frame symmetry transforms (mm), S may be 0.
        symmetries_continuous: ((axis (3,), offset (3,)), ...) rotation axes through ``offset``.
        bbox_min: (3,) model bounding box corner (mm).
        bbox_size: (3,) model bounding box size (mm).
    """

    obj_id: int
    diameter: float
    symmetries_discrete: np.ndarray
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...]
    bbox_min: np.ndarray
    bbox_size: np.ndarray


@dataclass(frozen=True)
class GTInstance:
    """One ground-truth instance of ``scene_gt.json`` (+ ``scene_gt_info.json`` when present).

    Attributes:
        obj_id: object id.
        T_cam_from_obj: (4x4) float64 pose, mm.
        gt_index: position in the image's ``scene_gt`` list (names the mask files).
        visib_fract: visible fraction of the object, None without ``scene_gt_info``.
        bbox_visib: (x, y, w, h) of the visible part, None without ``scene_gt_info``.
        bbox_obj: (x, y, w, h) amodal box (projection of the whole object, may extend past the
            image), None without ``scene_gt_info``.
    """

    obj_id: int
    T_cam_from_obj: np.ndarray
    gt_index: int
    visib_fract: float | None
    bbox_visib: tuple[int, int, int, int] | None
    bbox_obj: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class Target:
    """One entry of ``test_targets_bop19.json``: ``inst_count`` instances of ``obj_id`` to find."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _int_keys(d: dict, path: Path) -> dict[int, object]:
    if not isinstance(d, dict):
        raise DataError(path, "expected a JSON object keyed by id")
    try:
        return {int(k): v for k, v in d.items()}
    except ValueError as e:
        raise DataError(path, f"non-integer key: {e}") from None


def _list_of_objects(value, path: Path, where: str) -> list[dict]:
    """A JSON list of objects (one per instance), or a DataError naming the entry."""
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise DataError(path, f"{where}: expected a list of objects (one per instance), got {value!r:.60}")
    return value


def _floats(value, n: int, path: Path, where: str) -> np.ndarray:
    """``value`` as a float64 array of ``n`` finite numbers, or a DataError naming the field."""
    try:
        a = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.size != n or not np.all(np.isfinite(a)):
        raise DataError(path, f"{where}: expected {n} finite numbers, got {value!r:.80}")
    return a


def _list_field(entry: dict, key: str, path: Path, where: str) -> list:
    """``entry[key]`` (default ``[]``) that must be a JSON list."""
    value = entry.get(key, [])
    if not isinstance(value, list):
        raise DataError(path, f"{where}: '{key}' must be a list, got {value!r:.60}")
    return value


def _parse_model_info(obj_id: int, entry: dict, path: Path) -> ModelInfo:
    where = f"object {obj_id}"
    if not isinstance(entry, dict):
        raise DataError(path, f"{where}: expected a JSON object with 'diameter', 'min_x', ..., got {entry!r:.60}")
    diameter = float(_floats(require(entry, "diameter", path, where), 1, path, f"{where} diameter")[0])
    if diameter <= 0:  # every BOP threshold is a fraction of it: 0 would accept nothing, silently
        raise DataError(path, f"{where}: 'diameter' must be positive, got {diameter}")
    bbox_min = np.array([float(_floats(require(entry, f"min_{a}", path, where), 1, path,
                                       f"{where} min_{a}")[0]) for a in "xyz"])
    bbox_size = np.array([float(_floats(require(entry, f"size_{a}", path, where), 1, path,
                                        f"{where} size_{a}")[0]) for a in "xyz"])
    disc = _list_field(entry, "symmetries_discrete", path, where)
    sym_d = np.stack([_floats(s, 16, path, f"{where} symmetries_discrete[{i}]").reshape(4, 4)
                      for i, s in enumerate(disc)]) if disc else np.zeros((0, 4, 4))
    sym_c = tuple(
        (_floats(require(s, "axis", path, f"{where} symmetries_continuous[{i}]"), 3, path,
                 f"{where} symmetries_continuous[{i}].axis"),
         _floats(require(s, "offset", path, f"{where} symmetries_continuous[{i}]"), 3, path,
                 f"{where} symmetries_continuous[{i}].offset"))
        for i, s in enumerate(_list_field(entry, "symmetries_continuous", path, where)))
    return ModelInfo(obj_id, diameter, sym_d, sym_c, bbox_min, bbox_size)


def _read_image(path: Path) -> np.ndarray:
    """Decoded as stored (cv2 ``IMREAD_UNCHANGED``); truncated or broken files raise DataError."""
    return read_image(path)


class BopDataset:
    """One split of a BOP dataset at ``datasets_root/name``.

    Args:
        datasets_root: folder holding the dataset folder (``bop_root`` in the tests).
        name: dataset name (``lmo``, ``tless``, ... or any other name with the default spec).
        split: ``test``, ``val``, ``train_pbr``, ...; the spec's ``split_type`` suffix is used when
            ``{split}_{split_type}`` exists (T-LESS ``test_primesense``).
    """

    def __init__(self, datasets_root: str | Path, name: str, split: str = "test"):
        self.path = Path(datasets_root) / name
        self.name = name
        self.split = split
        self.spec = dataset_spec(name)
        if not self.path.is_dir():
            known = ", ".join(sorted(DATASET_SPECS))
            raise ConfigError(f"dataset '{name}' not found at {self.path} (BOP datasets: {known}); "
                              f"{fetch_hint(name)}")
        typed = self.path / f"{split}_{self.spec.split_type}" if self.spec.split_type else None
        self.split_path = typed if typed is not None and typed.is_dir() else self.path / split
        if not self.split_path.is_dir():
            shown = typed if typed is not None and split == "test" else self.split_path
            raise DataError(shown, f"split '{split}' of dataset '{name}' not found (folder missing); "
                                   f"{fetch_hint(name)}")
        self._json: dict[Path, object] = {}
        self._models: dict[int, Mesh] = {}
        self._eval_points: dict[int, np.ndarray] = {}
        self._models_info: dict[int, ModelInfo] | None = None

    def __repr__(self) -> str:
        return f"BopDataset({str(self.path)!r}, split={self.split!r})"

    # ---- objects -----------------------------------------------------------------------------

    @property
    def models_path(self) -> Path:
        """Models for onboarding and rendering (:func:`models_dir`: T-LESS ``models_cad``)."""
        return models_dir(self.path, self.name, "onboarding")

    @property
    def eval_models_path(self) -> Path:
        """``models_eval`` when the dataset has it, else :attr:`models_path` (bop_toolkit's choice)."""
        return models_dir(self.path, self.name, "eval")

    def _require_part(self, path: Path, what: str) -> None:
        """A one-line DataError naming the missing file/folder and how to fetch it."""
        if not path.exists():
            raise DataError(path, f"{what} of dataset '{self.name}' not found; {fetch_hint(self.name)}")

    @property
    def models_info(self) -> dict[int, ModelInfo]:
        if self._models_info is None:
            if not self.eval_models_path.is_dir():
                self._require_part(self.models_path, "models folder")
            path = self.eval_models_path / "models_info.json"
            self._require_part(path, "models_info.json (field 'diameter' and the symmetries)")
            raw = _int_keys(read_json(path), path)
            self._models_info = {k: _parse_model_info(k, v, path) for k, v in sorted(raw.items())}
        return self._models_info

    @property
    def obj_ids(self) -> list[int]:
        return list(self.models_info)

    def _check_obj(self, obj_id: int) -> int:
        if int(obj_id) not in self.models_info:
            raise ConfigError(f"unknown object id {obj_id} in dataset '{self.name}' "
                              f"(known: {self.obj_ids})")
        return int(obj_id)

    def model(self, obj_id: int) -> Mesh:
        """The CAD model (mm) of ``obj_id`` from :attr:`models_path` (cached)."""
        obj_id = self._check_obj(obj_id)
        if obj_id not in self._models:
            path = self.models_path / f"obj_{obj_id:06d}.ply"
            self._require_part(path, f"model of object {obj_id}")
            self._models[obj_id] = load_ply(path)
        return self._models[obj_id]

    def model_eval_points(self, obj_id: int) -> np.ndarray:
        """Vertices (Nx3, mm) of the evaluation model (``models_eval`` when present)."""
        obj_id = self._check_obj(obj_id)
        if obj_id not in self._eval_points:
            if self.eval_models_path == self.models_path:
                self._eval_points[obj_id] = self.model(obj_id).vertices
            else:
                mesh = load_ply(self.eval_models_path / f"obj_{obj_id:06d}.ply")
                self._eval_points[obj_id] = mesh.vertices
        return self._eval_points[obj_id]

    # ---- scenes and images -------------------------------------------------------------------

    @property
    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_path.iterdir() if p.is_dir() and p.name.isdigit())

    def _scene_path(self, scene_id: int) -> Path:
        p = self.split_path / f"{int(scene_id):06d}"
        if not p.is_dir():
            raise DataError(p, f"scene {scene_id} not found in {self.name}/{self.split_path.name}")
        return p

    def _scene_json(self, scene_id: int, file: str, required: bool = True) -> dict[int, object] | None:
        """Parsed ``{scene}/{file}`` keyed by image id (cached; None if absent and not required)."""
        path = self._scene_path(scene_id) / file
        if path not in self._json:
            if not path.is_file() and not required:
                self._json[path] = None
            else:
                self._json[path] = _int_keys(read_json(path), path)
        return self._json[path]

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self._scene_json(scene_id, "scene_camera.json"))

    def _camera_entry(self, scene_id: int, im_id: int) -> tuple[dict, Path]:
        cams = self._scene_json(scene_id, "scene_camera.json")
        path = self._scene_path(scene_id) / "scene_camera.json"
        if int(im_id) not in cams:
            raise DataError(path, f"image {im_id} not found in scene {scene_id}")
        return cams[int(im_id)], path

    def _find_image(self, scene_id: int, im_id: int, folders: tuple[str, ...],
                    first_ext: str) -> Path | None:
        exts = (first_ext,) + tuple(e for e in IMAGE_EXTS if e != first_ext)
        scene = self._scene_path(scene_id)
        for folder in folders:
            for ext in exts:
                p = scene / folder / f"{int(im_id):06d}{ext}"
                if p.is_file():
                    return p
        return None

    def image_path(self, scene_id: int, im_id: int) -> Path | None:
        """The rgb/gray file of an image (whatever extension exists), None if absent."""
        other = "gray" if self.spec.modality == "rgb" else "rgb"
        return self._find_image(scene_id, im_id, (self.spec.modality, other), self.spec.image_ext)

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        """The depth file of an image (whatever extension exists), None if absent."""
        return self._find_image(scene_id, im_id, ("depth",), self.spec.depth_ext)

    def _image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        """(width, height) from the image file header, else from the spec."""
        path = self.image_path(scene_id, im_id)
        if path is not None:
            from PIL import Image

            try:
                with Image.open(path) as im:
                    return im.size
            except OSError as e:
                raise DataError(path, f"cannot read image header: {e}") from None
        if self.spec.image_size is None:
            raise DataError(self._scene_path(scene_id),
                            f"image size of image {im_id} unknown: no image file and no size in "
                            f"the spec of dataset '{self.name}'")
        return self.spec.image_size

    def camera(self, scene_id: int, im_id: int) -> CameraIntrinsics:
        entry, path = self._camera_entry(scene_id, im_id)
        K = _floats(require(entry, "cam_K", path, f"image {im_id}"), 9, path,
                    f"image {im_id} cam_K").reshape(3, 3)
        w, h = self._image_size(scene_id, im_id)
        try:
            return CameraIntrinsics(K, int(w), int(h))
        except DataError as e:
            raise DataError(path, f"image {im_id}: {e.detail}") from None

    def depth_scale(self, scene_id: int, im_id: int) -> float:
        """Factor from raw depth values to mm."""
        entry, path = self._camera_entry(scene_id, im_id)
        s = float(_floats(require(entry, "depth_scale", path, f"image {im_id}"), 1, path,
                          f"image {im_id} depth_scale")[0])
        if s <= 0:
            raise DataError(path, f"image {im_id} depth_scale must be positive, got {s}")
        return s

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """(HxWx3) uint8 RGB; gray images (ITODD) are repeated to 3 channels."""
        self._camera_entry(scene_id, im_id)
        path = self.image_path(scene_id, im_id)
        if path is None:
            raise DataError(self._scene_path(scene_id) / self.spec.modality,
                            f"no image file for image {im_id} ({'/'.join(IMAGE_EXTS)})")
        im = _read_image(path)
        if im.dtype == np.uint16:  # 16-bit sensors: keep the full range in 8 bits
            im = (im.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
        if im.dtype != np.uint8:
            raise DataError(path, f"unsupported image dtype {im.dtype} (expected 8 or 16 bit)")
        if im.ndim == 2:
            return np.repeat(im[:, :, None], 3, axis=2)
        if im.ndim == 3 and im.shape[2] == 1:
            return np.repeat(im, 3, axis=2)
        if im.ndim == 3 and im.shape[2] in (3, 4):
            return np.ascontiguousarray(im[:, :, 2::-1])  # cv2 gives BGR(A)
        raise DataError(path, f"unsupported image shape {im.shape}")

    def depth(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """(HxW) float32 depth in mm (raw * depth_scale; 0 = no measurement), None if no file."""
        self._camera_entry(scene_id, im_id)
        path = self.depth_path(scene_id, im_id)
        if path is None:
            return None
        raw = _read_image(path)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DataError(path, f"depth must be a single-channel uint16 image, got {raw.dtype} "
                                  f"with shape {raw.shape}")
        w, h = self._image_size(scene_id, im_id)
        if raw.shape != (h, w):
            raise DataError(path, f"depth size {raw.shape[1]}x{raw.shape[0]} differs from the "
                                  f"image size {w}x{h}")
        return raw.astype(np.float32) * np.float32(self.depth_scale(scene_id, im_id))

    def _mask(self, folder: str, scene_id: int, im_id: int, gt_index: int) -> np.ndarray | None:
        p = self._scene_path(scene_id) / folder / f"{int(im_id):06d}_{int(gt_index):06d}.png"
        if not p.is_file():
            return None
        m = _read_image(p)
        if m.ndim != 2:
            raise DataError(p, f"mask must be single-channel, got shape {m.shape}")
        return m > 0

    def mask_visib(self, scene_id: int, im_id: int, gt_index: int) -> np.ndarray | None:
        """(HxW) bool visible mask of GT instance ``gt_index``, None if the file is absent."""
        return self._mask("mask_visib", scene_id, im_id, gt_index)

    def mask(self, scene_id: int, im_id: int, gt_index: int) -> np.ndarray | None:
        """(HxW) bool full (amodal) mask of GT instance ``gt_index``, None if absent."""
        return self._mask("mask", scene_id, im_id, gt_index)

    # ---- ground truth ------------------------------------------------------------------------

    @property
    def has_gt(self) -> bool:
        """True when every scene of the split has ``scene_gt.json``."""
        scenes = self.scene_ids
        return bool(scenes) and all((self._scene_path(s) / "scene_gt.json").is_file() for s in scenes)

    def gt_info(self, scene_id: int, im_id: int) -> list[dict] | None:
        """Entries of ``scene_gt_info.json`` for the image (order of scene_gt), None if absent."""
        info = self._scene_json(scene_id, "scene_gt_info.json", required=False)
        if info is None:
            return None
        path = self._scene_path(scene_id) / "scene_gt_info.json"
        if int(im_id) not in info:
            raise DataError(path, f"image {im_id} not found")
        return _list_of_objects(info[int(im_id)], path, f"image {im_id}")

    def gt(self, scene_id: int, im_id: int) -> list[GTInstance]:
        """Ground-truth instances of an image; DataError when the split has no GT."""
        path = self._scene_path(scene_id) / "scene_gt.json"
        if not path.is_file():
            raise DataError(path, f"no ground truth in {self.name}/{self.split_path.name} "
                                  f"(file not found)")
        entries = self._scene_json(scene_id, "scene_gt.json")
        if int(im_id) not in entries:
            raise DataError(path, f"image {im_id} not found")
        instances = _list_of_objects(entries[int(im_id)], path, f"image {im_id}")
        infos = self.gt_info(scene_id, im_id)
        info_path = self._scene_path(scene_id) / "scene_gt_info.json"
        if infos is not None and len(infos) != len(instances):
            raise DataError(info_path, f"image {im_id}: {len(infos)} entries but scene_gt has {len(instances)}")
        out = []
        for i, e in enumerate(instances):
            where = f"image {im_id} instance {i}"
            R = _floats(require(e, "cam_R_m2c", path, where), 9, path, f"{where} cam_R_m2c")
            t = _floats(require(e, "cam_t_m2c", path, where), 3, path, f"{where} cam_t_m2c")
            T = np.eye(4)
            T[:3, :3] = R.reshape(3, 3)
            T[:3, 3] = t
            visib = bbox = bbox_obj = None
            if infos is not None:
                visib = infos[i].get("visib_fract")
                visib = None if visib is None else float(_floats(visib, 1, info_path, f"{where} visib_fract")[0])
                b = infos[i].get("bbox_visib")
                bbox = None if b is None else tuple(int(x) for x in _floats(b, 4, info_path, f"{where} bbox_visib"))
                b = infos[i].get("bbox_obj")
                bbox_obj = None if b is None else tuple(int(x) for x in _floats(b, 4, info_path, f"{where} bbox_obj"))
            obj_id = require(e, "obj_id", path, where)
            if not isinstance(obj_id, int) or isinstance(obj_id, bool):
                raise DataError(path, f"{where}: obj_id must be an integer, got {obj_id!r:.40}")
            out.append(GTInstance(obj_id, T, i, visib, bbox, bbox_obj))
        return out

    # ---- targets -----------------------------------------------------------------------------

    def targets(self, path: str | Path | None = None) -> list[Target]:
        """BOP'19 targets (default ``datasets_root/name/test_targets_bop19.json``)."""
        if path is None:
            path = self.path / "test_targets_bop19.json"
            self._require_part(path, "target list (fields scene_id, im_id, obj_id, inst_count)")
        path = Path(path)
        raw = read_json(path)
        if not isinstance(raw, list):
            raise DataError(path, "expected a JSON list of targets")
        out = []
        for i, e in enumerate(raw):
            vals = [require(e, k, path, f"target {i}") for k in ("scene_id", "im_id", "obj_id", "inst_count")]
            if not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
                raise DataError(path, f"target {i}: ids and inst_count must be integers, got {e}")
            out.append(Target(*vals))
        return out
