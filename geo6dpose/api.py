"""The Python API for your own object: a mesh in, poses out.

    from geo6dpose import Geo6DPose
    est = Geo6DPose.from_mesh("obj.ply", units="mm", backbone="dinov2_vitb14")
    pose = est.estimate(rgb, depth, K, mask)          # pose.T_cam_from_obj: (4x4) mm

``from_mesh`` renders the templates and builds the template database (paper Sec. 3.3);
``estimate`` runs the estimator (Sec. 3.4-3.5) on one RGB-D image and one or several masks of the
object (all masks share one backbone pass). ``save`` / ``load`` keep the onboarded object in a
folder (what ``geo6dpose onboard-mesh`` writes and ``geo6dpose pose`` reads):

    DB/object.json        mesh source, units, diameter, onboarding key, versions
    DB/model.ply (+ .png) the mesh in mm (WAE model points, overlays)
    DB/obj_000001/        the template database (:class:`geo6dpose.onboarding.database.TemplateDatabase`)

Units: millimetres throughout, OpenCV camera frame (x right, y down, z forward);
``ObjectPose.T_cam_from_obj_m`` gives the same transform in metres.

:func:`onboard_mesh` and :func:`pose_from_files` are ``geo6dpose onboard-mesh`` and
``geo6dpose pose`` as functions: files in, a database folder or a pose JSON out.

Imports: torch, the renderer (pyrender / OpenGL) and the modules built on them are imported
inside the methods that use them, so ``from geo6dpose import Geo6DPose`` stays a light import
(no torch: ~0.4 s; the first onboarding or estimate pays for them, ~5 s); the rest is imported here.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig, from_dict
from geo6dpose.errors import ConfigError, DataError
from geo6dpose.inference.inputs import InputError, normalize_rgb
from geo6dpose.io import atomic_folder, file_digest, read_json, write_json, write_png
from geo6dpose.mesh import Mesh, load_ply, mesh_diameter
from geo6dpose.own_object import (Camera, check_depth, check_K, check_masks, input_error, load_mesh, overlay_image,
                                  parse_K, read_camera_json, read_depth_file, read_mask_file, read_rgb_file)
from geo6dpose.provenance import provenance

#: The object id an own-object database uses internally (one object per database).
OBJ_ID = 1
FORMAT = "geo6dpose-own-object/1"
#: Template focal length (px) when none is given: typical of 640x480 RGB-D sensors (LM-O: 572,
#: RealSense D435 at 640x480: ~615). It sets the templates' perspective under the paper's
#: distance rule z = f d / d_px; with ``working_distance_mm`` the distance is given instead.
DEFAULT_TEMPLATE_FOCAL_PX = 600.0


@dataclass(frozen=True)
class ObjectPose:
    """The pose of one masked instance of the object.

    Attributes:
        T_cam_from_obj: (4x4) float64, object frame -> camera frame, translation in mm.
        score: confidence in (0, 1] (``1 / (1 + WAE / (0.05 d))``); fallbacks get < 0.001.
        fallback: None, or why the geometric pipeline could not produce the pose (then the pose
            is the best template's rotation placed at the mask's depth: treat it as a guess).
        template_index: the template the pose came from (-1 if none).
        n_scene_points: scene patches with depth used for matching (N_s).
        n_correspondences, n_inliers: of the selected hypothesis.
        wae_mm: its Weighted Alignment Error (mm), None when undefined.
        timings_s: seconds of the whole ``estimate`` call, per stage and ``total`` (shared by the
            masks of one call: they share one backbone pass).
        refinement: the ICP refiner's summary when ``InferenceConfig.refine == "icp"``, else None.
    """

    T_cam_from_obj: np.ndarray
    score: float
    fallback: str | None
    template_index: int
    n_scene_points: int
    n_correspondences: int
    n_inliers: int
    wae_mm: float | None
    timings_s: dict = field(default_factory=dict)
    refinement: dict | None = None

    @property
    def T_cam_from_obj_m(self) -> np.ndarray:
        """(4x4) the same transform with the translation in metres."""
        T = np.array(self.T_cam_from_obj, np.float64)
        T[:3, 3] /= 1000.0
        return T

    @property
    def R(self) -> np.ndarray:
        """(3x3) rotation, object -> camera."""
        return np.asarray(self.T_cam_from_obj)[:3, :3]

    @property
    def t_mm(self) -> np.ndarray:
        """(3,) translation, mm."""
        return np.asarray(self.T_cam_from_obj)[:3, 3]

    def to_dict(self) -> dict:
        """JSON-ready record (both units)."""
        return {"T_cam_from_obj_mm": np.asarray(self.T_cam_from_obj).tolist(),
                "T_cam_from_obj_m": self.T_cam_from_obj_m.tolist(),
                "score": float(self.score), "fallback": self.fallback, "template_index": int(self.template_index),
                "n_scene_points": int(self.n_scene_points), "n_correspondences": int(self.n_correspondences),
                "n_inliers": int(self.n_inliers), "wae_mm": self.wae_mm, "refinement": self.refinement}


def onboarding_config(backbone: BackboneConfig, alpha_deg: float = 25.0, delta_deg: float = 60.0,
                      working_distance_mm: float | None = None,
                      base: OnboardingConfig | None = None) -> OnboardingConfig:
    """The :class:`OnboardingConfig` of an own object.

    ``working_distance_mm`` (the typical camera-object distance of your images) renders the
    templates at that distance with the focal scaled so the object keeps its template size
    (``OnboardingConfig.scene_distance_mm``); None keeps the paper's rule z = f d / d_px.
    """
    cfg = replace(base or OnboardingConfig(), backbone=backbone, alpha_deg=float(alpha_deg), delta_deg=float(delta_deg))
    if not (0 < cfg.alpha_deg <= 180 and 0 < cfg.delta_deg <= 360):
        raise ConfigError(f"alpha must be in (0, 180] and delta in (0, 360] degrees, got {alpha_deg}, {delta_deg}")
    if working_distance_mm is not None:
        wd = float(working_distance_mm)
        if not (np.isfinite(wd) and wd > 0):
            raise ConfigError(f"working distance must be a positive number of mm, got {working_distance_mm!r}")
        if not hasattr(cfg, "scene_distance_mm"):
            raise ConfigError("working distance: this version renders templates at the paper's distance only "
                              "(OnboardingConfig has no scene_distance_mm); leave it out")
        extra = {"template_distance": "scene"} if hasattr(cfg, "template_distance") else {}
        cfg = replace(cfg, scene_distance_mm=wd, **extra)
    return cfg


def appearance(mesh: Mesh) -> str:
    """How the mesh is coloured: ``texture``, ``vertex colours`` or ``none (rendered grey)``."""
    if mesh.texture is not None and mesh.uv is not None:
        return "texture"
    return "vertex colours" if mesh.vertex_colors is not None else "none (rendered grey)"


def check_device(device: str) -> str:
    """``device`` when torch can use it here, else a one-line ConfigError (not torch's traceback)."""
    import torch  # see the module docstring

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device {device!r}: not a torch device (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda" and (not torch.cuda.is_available() or (dev.index or 0) >= torch.cuda.device_count()):
        raise ConfigError(f"device {device!r}: no such CUDA device here ({torch.cuda.device_count()} visible); "
                          f"use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r}: only cpu and cuda are supported")
    return str(device)


def _template_camera(focal_px: float, size: int) -> CameraIntrinsics:
    c = (size - 1) / 2.0
    return CameraIntrinsics(np.array([[focal_px, 0, c], [0, focal_px, c], [0, 0, 1.0]]), size, size)


def _template_clip(cfg: OnboardingConfig, diameter: float, focal_px: float) -> tuple[float, float]:
    """(znear, zfar) of the template renderer that fit the object at its template distance."""
    z = getattr(cfg, "scene_distance_mm", None) or focal_px * diameter / cfg.object_px
    return min(10.0, 0.05 * diameter), max(10000.0, 2.0 * (z + diameter))


class Geo6DPose:
    """Pose estimator of one object of your own (mesh in mm, any pinhole RGB-D camera).

    Build it with :meth:`from_mesh` (onboarding: minutes with DINOv2 on a CPU, seconds on a GPU)
    or :meth:`load` (a folder :meth:`save` or ``geo6dpose onboard-mesh`` wrote).

    Attributes:
        database: the :class:`~geo6dpose.onboarding.database.TemplateDatabase`.
        mesh: the model, vertices in mm.  diameter_mm: its diameter.
        backbone: the loaded feature extractor.  info: what ``object.json`` records.
    """

    def __init__(self, database, mesh: Mesh, diameter_mm: float, backbone, *,
                 inference: InferenceConfig | None = None, info: dict | None = None):
        self.database, self.mesh, self.diameter_mm, self.backbone = database, mesh, float(diameter_mm), backbone
        self.info = dict(info or {})
        device = str(getattr(backbone, "device", "cpu"))
        self.inference = replace(inference or InferenceConfig(), device=device)
        self._estimator = None

    # -------------------------------------------------------------------------- building

    @classmethod
    def from_mesh(cls, mesh: str | Path | Mesh, units: str = "mm", backbone: str = "dinov2_vitb14", *,
                  weights: str | None = None, layer: int = 9, final_norm: bool = False, random_weights: bool = False,
                  alpha_deg: float = 25.0, delta_deg: float = 60.0, working_distance_mm: float | None = None,
                  template_focal_px: float = DEFAULT_TEMPLATE_FOCAL_PX, device: str = "cpu",
                  inference: InferenceConfig | None = None, onboarding: OnboardingConfig | None = None,
                  progress: bool = True) -> "Geo6DPose":
        """Onboard a mesh: render its templates, describe them, fit the PCA.

        Args:
            mesh: a mesh file (PLY, OBJ, GLB, ... see :func:`geo6dpose.own_object.load_mesh`) or a
                :class:`~geo6dpose.mesh.Mesh` already in mm.
            units: what one unit of the mesh file is, ``"mm"`` or ``"m"`` (required for files:
                never guessed; an implausible diameter for it is an error).
            backbone: ``dinov2_vitb14`` (the paper's), another registry name, or ``classical``
                (weight-free, not DINOv2: for trying the pipeline without weights).
            weights: official ``*_pretrain.pth``, HF folder or hub id (default location otherwise).
            layer, final_norm, random_weights: as :class:`geo6dpose.config.BackboneConfig`.
            alpha_deg, delta_deg: template view spacing and in-plane step (paper: 25 and 60,
                N_V = 396 templates; 40 and 90 give 100, for a quick try).
            working_distance_mm: typical camera-object distance of your images (see
                :func:`onboarding_config`); None = the paper's template distance.
            template_focal_px: template focal length (px), see :data:`DEFAULT_TEMPLATE_FOCAL_PX`.
            device: ``cpu`` or ``cuda[:i]`` for the backbone and matching.
            inference: estimator options (:class:`geo6dpose.config.InferenceConfig`).
            onboarding: base onboarding options (alpha/delta/backbone/working distance override it).
        """
        if isinstance(mesh, Mesh):
            m, d, source, digest, units = mesh, mesh_diameter(mesh.vertices), mesh.name or "<Mesh>", "in-memory", "mm"
        else:
            m, d = load_mesh(mesh, units)
            source, digest = str(Path(mesh).resolve()), file_digest(mesh)
        bcfg = BackboneConfig(name=backbone, layer=layer, final_norm=final_norm, weights=weights,
                              random_init=random_weights)
        cfg = onboarding_config(bcfg, alpha_deg, delta_deg, working_distance_mm, onboarding)
        return cls._onboard(m, d, source, digest, units, cfg, template_focal_px, device=device, inference=inference,
                            progress=progress)

    @classmethod
    def _onboard(cls, m: Mesh, d: float, source: str, digest: str, units: str, cfg: OnboardingConfig,
                 template_focal_px: float, *, device: str = "cpu", inference: InferenceConfig | None = None,
                 progress: bool = True, log=None) -> "Geo6DPose":
        """:meth:`from_mesh` after the mesh is loaded (mm) and the config resolved; ``log`` (e.g.
        ``print``) is told the backbone and the template count before the work starts."""
        from geo6dpose.features.backbones import load_backbone  # torch and OpenGL: see the module docstring
        from geo6dpose.onboarding.onboard import TemplateSource, database_key, onboard_object
        from geo6dpose.onboarding.views import view_rotations
        from geo6dpose.render import Renderer

        check_device(device)
        f = float(template_focal_px)
        if not (np.isfinite(f) and f > 0):
            raise ConfigError(f"template focal must be a positive number of pixels, got {template_focal_px!r}")
        bb = load_backbone(cfg.backbone, device=device)
        S = bb.input_size
        znear, zfar = _template_clip(cfg, d, f)
        if log is not None:
            z = getattr(cfg, "scene_distance_mm", None)
            where = f"at {z:g} mm" if z else f"at z = f d / d_px = {f * d / cfg.object_px:.0f} mm (f = {f:g} px)"
            log(f"backbone: {bb.name} [{bb.weights_label}] on {device}; rendering and describing "
                f"{len(view_rotations(cfg.alpha_deg, cfg.delta_deg))} templates {where}")
        with Renderer(S, S, znear=znear, zfar=zfar) as ren:
            db = onboard_object(m, OBJ_ID, d, _template_camera(f, S), cfg, bb, ren, progress=progress)
        key = database_key(cfg, f, TemplateSource(mesh_digest=digest, units=units))
        info = {"format": FORMAT, "key": key, "mesh": source, "mesh_digest": digest,
                "units": units, "diameter_mm": d, "template_focal_px": f,
                "working_distance_mm": getattr(cfg, "scene_distance_mm", None),
                "n_vertices": int(len(m.vertices)), "n_faces": int(len(m.faces)), "appearance": appearance(m)}
        db.meta["own_object"] = info
        return cls(db, m, d, bb, inference=inference, info=info)

    def save(self, folder: str | Path) -> Path:
        """Write the onboarded object to ``folder`` atomically (an existing one is replaced only
        once the new one is complete). Returns ``folder``."""
        from geo6dpose.datagen.objects import write_ply  # imports torch (geometry): see the module docstring

        folder = Path(folder)
        if folder.is_dir() and not (folder / "object.json").is_file() and any(folder.iterdir()):
            raise DataError(folder, "exists and is not a geo6dpose object database: not overwritten")
        with atomic_folder(folder) as tmp:
            self.database.save(tmp / f"obj_{OBJ_ID:06d}")
            write_ply(tmp / "model.ply", self.mesh)
            write_json(tmp / "object.json", {**self.info, "backbone": self.backbone.name,
                                             "backbone_weights": self.backbone.weights_label,
                                             "num_templates": self.database.num_templates, **provenance()})
        return folder

    @classmethod
    def load(cls, folder: str | Path, device: str = "cpu", inference: InferenceConfig | None = None,
             backbone=None) -> "Geo6DPose":
        """An object :meth:`save` (or ``geo6dpose onboard-mesh``) wrote; the backbone is rebuilt
        from the database's config on ``device`` unless ``backbone`` (a loaded one) is given."""
        from geo6dpose.features.backbones import load_backbone  # torch: see the module docstring
        from geo6dpose.onboarding.database import TemplateDatabase

        folder = Path(folder)
        check_device(device)
        if not (folder / "object.json").is_file():
            what = "not found" if not folder.exists() else "is not an object database (no object.json)"
            raise DataError(folder, f"{what}; create it with "
                                    f"`geo6dpose onboard-mesh --mesh ... --units ... --out {folder}`")
        info = read_json(folder / "object.json")
        if not isinstance(info, dict) or info.get("format") != FORMAT:
            found = info.get("format") if isinstance(info, dict) else None
            raise DataError(folder / "object.json", f"not a {FORMAT} file (format {found!r})")
        db = TemplateDatabase.load(folder / f"obj_{OBJ_ID:06d}")
        mesh = load_ply(folder / "model.ply")
        if backbone is None:
            backbone = load_backbone(from_dict(BackboneConfig, db.meta["config"]["backbone"]), device=device)
        return cls(db, mesh, float(info["diameter_mm"]), backbone, inference=inference, info=info)

    # -------------------------------------------------------------------------- inference

    @property
    def estimator(self):
        """The underlying :class:`geo6dpose.inference.estimator.Geo6DPoseEstimator` (built once)."""
        if self._estimator is None:
            from geo6dpose.inference.estimator import Geo6DPoseEstimator, ObjectModel  # torch: module docstring
            from geo6dpose.inference.refine import surface_samples
            from geo6dpose.onboarding.templates import model_centre

            cfg = self.inference
            v = self.mesh.vertices
            pts = v if len(v) <= cfg.wae_model_points else \
                v[np.sort(np.random.default_rng(cfg.seed).choice(len(v), cfg.wae_model_points, replace=False))]
            surf, normals = (surface_samples(v, self.mesh.faces, cfg.refine_surface_points, cfg.seed)
                             if cfg.refine != "none" else (None, None))
            obj = ObjectModel(self.diameter_mm, np.asarray(pts, np.float32), model_centre(self.mesh), surf, normals)
            self._estimator = Geo6DPoseEstimator({OBJ_ID: self.database}, {OBJ_ID: obj}, self.backbone, cfg,
                                                 float(self.database.meta["config"]["object_px"]))
        return self._estimator

    def estimate(self, rgb, depth, K, mask, *, depth_scale: float = 1.0, sources: dict | None = None):
        """Pose of the object in each mask of one RGB-D image.

        Args:
            rgb: (HxWx3) uint8 RGB (grayscale, RGBA, uint16 and floats in [0, 1] are accepted).
            depth: (HxW) depth, ``depth * depth_scale`` in mm (0 = no measurement), or None
                (then every pose is a fallback: the pipeline needs depth).
            K: (3x3) intrinsics of this image (principal point inside it), or its 9 values.
            mask: (HxW) bool/0-255 mask of one instance, or a list of them (one backbone pass
                for all).
            depth_scale: mm per depth unit (1 for mm, 1000 for metres, 0.1 for BOP's 0.1 mm).
            sources: names for the error messages, e.g. the files the inputs came from:
                ``{"rgb": Path, "depth": Path, "K": "--K", "masks": [Path, ...], "depth_scale": "--depth-scale"}``.

        Returns:
            an :class:`ObjectPose` for a single mask, a list of them (same order) for a list.

        Raises:
            InputError / DataError: one line naming the input: empty or wrong-size mask, depth of
            the wrong size or an implausible scale, K inconsistent with the image.
        """
        from geo6dpose.inference.estimator import InstanceInput  # torch: see the module docstring

        src = dict(sources or {})
        single = not isinstance(mask, (list, tuple))
        masks = [mask] if single else list(mask)
        if not masks:
            raise ConfigError("estimate: no mask given")
        mask_src = src.get("masks") or (["mask"] if single else [f"masks[{i}]" for i in range(len(masks))])
        try:
            rgb = normalize_rgb(rgb)
        except InputError as e:
            raise input_error(src.get("rgb", "rgb"), str(e).split(": ", 1)[-1]) from None
        shape = rgb.shape[:2]
        K = check_K(K, shape, src.get("K", "K"), src.get("K_size"))
        masks = check_masks(masks, shape, mask_src)
        if depth is not None:
            depth = check_depth(depth, shape, depth_scale, masks, src.get("depth", "depth"),
                                src.get("depth_scale", "depth_scale"))
        res = self.estimator.estimate_image(rgb, depth, K, [InstanceInput(OBJ_ID, m) for m in masks])
        timings = {"total": float(res.time_s), **{k: float(v) for k, v in res.stage_s.items()}}
        poses = [ObjectPose(np.asarray(p.T_cam_from_obj, np.float64), float(p.score), p.fallback, p.template_index,
                            p.n_scene_points, p.n_correspondences, p.n_inliers,
                            float(p.wae) if np.isfinite(p.wae) else None, timings,
                            p.refinement.summary() if p.refinement is not None else None)
                 for p in res.poses]
        return poses[0] if single else poses

    def overlay(self, rgb: np.ndarray, K: np.ndarray, poses, masks=None) -> np.ndarray:
        """``rgb (HxWx3 uint8)`` with the model's outline at each pose (an :class:`ObjectPose`,
        a list of them, or 4x4 arrays), fallbacks in orange, the masks (if given) in white."""
        poses = [poses] if isinstance(poses, ObjectPose) or np.ndim(poses) == 2 else list(poses)
        T = [p.T_cam_from_obj if isinstance(p, ObjectPose) else np.asarray(p) for p in poses]
        fb = [getattr(p, "fallback", None) for p in poses]
        if masks is not None and not isinstance(masks, (list, tuple)):
            masks = [masks]
        return overlay_image(np.asarray(rgb), self.mesh, T, np.asarray(K, np.float64).reshape(3, 3),
                             [np.asarray(m, bool) for m in masks] if masks is not None else None, fb)

    def __repr__(self) -> str:
        return (f"Geo6DPose({self.info.get('mesh', self.mesh.name)!s}, d={self.diameter_mm:.1f} mm, "
                f"{self.database.num_templates} templates, {self.backbone.name}, device={self.inference.device})")


# ------------------------------------------------------------------------------ the two commands as functions


def onboard_mesh(mesh: str | Path, units: str, out: str | Path, backbone: BackboneConfig, *,
                 alpha_deg: float = 25.0, delta_deg: float = 60.0, working_distance_mm: float | None = None,
                 template_focal_px: float = DEFAULT_TEMPLATE_FOCAL_PX, device: str = "cpu", log=print) -> Path:
    """``geo6dpose onboard-mesh``: a mesh file -> the object database folder ``out``.

    Re-running with the same mesh file, units and settings reuses the folder (nothing recomputed:
    ``object.json``'s key is compared first). The mesh is checked (units, diameter) before the
    backbone loads. Arguments as :meth:`Geo6DPose.from_mesh`; ``log`` gets the progress lines.

    Raises:
        DataError: ``out`` exists and is not an object database, or the mesh file is at fault.
        ConfigError: bad units, angles, working distance, focal or device.
    """
    from geo6dpose.onboarding.onboard import TemplateSource, database_key  # torch: see the module docstring

    out, path = Path(out), Path(mesh)
    if out.exists() and not (out / "object.json").is_file() and (out.is_file() or any(out.iterdir())):
        raise DataError(out, "exists and is not an object database: choose another --out")
    m, d = load_mesh(path, units)  # unit errors before the backbone loads
    cfg = onboarding_config(backbone, alpha_deg, delta_deg, working_distance_mm)
    digest = file_digest(path)
    key = database_key(cfg, float(template_focal_px), TemplateSource(mesh_digest=digest, units=units))
    log(f"mesh: {path} ({len(m.vertices)} vertices, {len(m.faces)} faces, {appearance(m)}), "
        f"units {units}, diameter {d:.1f} mm")
    if (out / "object.json").is_file() and read_json(out / "object.json").get("key") == key:
        log(f"{out}: already onboarded from this mesh file with these settings; reusing it")
        return out
    est = Geo6DPose._onboard(m, d, str(path.resolve()), digest, units, cfg, template_focal_px, device=device,
                             log=log)
    est.save(out)
    db, t = est.database, est.database.meta["timings_s"]
    log(f"wrote {out}: {db.num_templates} templates, {db.counts().mean():.0f} patches/template, "
        f"{db.storage_bytes() / 2**20:.1f} MiB, {t['total']:.1f} s (render {t['render']:.1f} s, "
        f"features {t['features']:.1f} s)")
    return out


def _fmt_T(T: np.ndarray, indent: str = "    ") -> str:
    """``T (4x4)`` as three lines ``R | t`` (t in mm)."""
    return "\n".join(indent + " ".join(f"{v:9.4f}" for v in row[:3]) + f" {row[3]:10.2f}" for row in np.asarray(T))


def pose_from_files(templates: str | Path, rgb: str | Path, depth: str | Path, masks: list[str | Path],
                    out: str | Path, *, K: str | None = None, camera: str | Path | None = None,
                    depth_scale: float | None = None, overlay: str | Path | None = None, refine: str = "none",
                    device: str = "cpu", log=print) -> dict:
    """``geo6dpose pose``: database + RGB-D image + camera + masks -> ``out`` (JSON) and an overlay PNG.

    Args:
        templates: the object database folder (:func:`onboard_mesh`).
        rgb, depth: the colour image and the depth image (16-bit PNG or float ``.npy``) files.
        masks: one mask image file per instance.
        K: intrinsics ``"fx,fy,cx,cy"`` in pixels, or ``camera``: a camera JSON
            (:func:`geo6dpose.own_object.read_camera_json`); exactly one of them.
        depth_scale: mm per depth unit; None = the camera JSON's ``depth_scale``, else 1.
        overlay: PNG to draw the estimated outlines into (None = none).
        refine: ``none`` or ``icp`` (:class:`geo6dpose.config.InferenceConfig`).

    Returns:
        the record written to ``out``: per mask, ``T_cam_from_obj`` in mm and in m, the score, the
        fallback reason (null when the geometric pipeline succeeded) and the estimator's
        statistics; the load and estimation times (s), the inputs used and provenance. Both
        outputs are written atomically. The inputs are checked before the database and the
        backbone load; errors name the file (or the argument) at fault.
    """
    if (K is None) == (camera is None):
        raise ConfigError("pose: give the intrinsics as K (fx,fy,cx,cy) or as a camera JSON, not both")
    t0 = time.perf_counter()
    image = read_rgb_file(rgb)
    raw_depth = read_depth_file(depth)
    mask_paths = [Path(p) for p in masks]
    mask_images = [read_mask_file(p) for p in mask_paths]
    cam = Camera(parse_K(K)) if K is not None else read_camera_json(camera)
    k_source = "--K" if K is not None else Path(camera)
    if depth_scale is not None:
        scale, scale_flag = float(depth_scale), "--depth-scale"
    elif cam.depth_scale is not None:
        scale, scale_flag = cam.depth_scale, f"depth_scale ({camera})"
    else:
        scale, scale_flag = 1.0, "--depth-scale (default 1)"
    sources = {"rgb": Path(rgb), "depth": Path(depth), "K": k_source, "K_size": cam.size, "masks": mask_paths,
               "depth_scale": scale_flag}
    # the checks estimate() makes, here before the database and the backbone load
    shape = image.shape[:2]
    check_K(cam.K, shape, k_source, cam.size)
    checked = check_masks(mask_images, shape, mask_paths)
    check_depth(raw_depth, shape, scale, checked, Path(depth), scale_flag)
    est = Geo6DPose.load(templates, device=device, inference=InferenceConfig(refine=refine))
    t_load = time.perf_counter() - t0
    poses = est.estimate(image, raw_depth, cam.K, mask_images, depth_scale=scale, sources=sources)
    t_est = time.perf_counter() - t0 - t_load
    stages = poses[0].timings_s
    record = {
        "templates": str(templates), "rgb": str(rgb), "depth": str(depth), "depth_scale_mm_per_unit": scale,
        "K": cam.K.tolist(), "K_source": str(k_source),
        "object": {k: est.info.get(k) for k in ("mesh", "units", "diameter_mm")},
        "backbone": est.backbone.name, "backbone_weights": est.backbone.weights_label, "device": device,
        "poses": [{"mask": str(m), **p.to_dict()} for m, p in zip(mask_paths, poses)],
        "timing_s": {"load": t_load, "estimate": t_est, "stages": {k: v for k, v in stages.items() if k != "total"}},
    }
    drawn = write_png(overlay, est.overlay(image, cam.K, poses, checked)) if overlay else None
    record["timing_s"]["total"] = time.perf_counter() - t0
    record.update(provenance())
    write_json(out, record)
    for m, p in zip(mask_paths, poses):
        head = (f"FALLBACK ({p.fallback}): the pose is a guess" if p.fallback else
                f"{p.n_inliers} inliers of {p.n_correspondences} matches, WAE {p.wae_mm:.2f} mm")
        log(f"{m}: score {p.score:.3f}, {head}\n  T_cam_from_obj (R | t mm):\n{_fmt_T(p.T_cam_from_obj)}")
    busy = ", ".join(f"{k} {v:.2f}" for k, v in stages.items() if k != "total" and v > 0.005)
    log(f"wrote {out}" + (f" and {drawn}" if drawn else "") + f" in {record['timing_s']['total']:.1f} s "
        f"(inputs, database and backbone {t_load:.1f} s; estimate {t_est:.2f} s: {busy})")
    return record
