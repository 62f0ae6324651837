"""Synthetic BOP datasets: procedural textured objects and rendered RGB-D scenes with ground truth.

The objects come from :mod:`geo6dpose.datagen.objects` (procedural meshes, or any folder of PLY
models).

:func:`generate_dataset` writes a BOP-format test split: ``models/`` (``obj_XXXXXX.ply`` +
``models_info.json``), ``test/{scene:06d}/`` with ``rgb/``, ``depth/`` (uint16, ``depth_scale``),
``mask/``, ``mask_visib/``, ``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json``;
``test_targets_bop19.json``; a CNOS-format detection file made from the GT visible masks with
optional noise; and the resolved config. A scene is one arrangement of objects resting on a
textured table, seen by ``images_per_scene`` cameras looking down at random elevations.

Ground-truth info follows bop_toolkit's ``calc_gt_info`` (``bop19`` visibility, delta 15 mm,
object rendered on a 3x larger canvas to count truncated pixels) with one deliberate choice:
visibility is tested against the *noise-free* rendered scene depth (as for BOP's PBR images),
while ``px_count_valid`` counts pixels with a valid *written* (noisy) depth measurement.

Everything is deterministic in the seed: every scene and image draws from its own
``numpy.random.default_rng([seed, scene_id, im_id])``, and the same seed gives byte-identical files.
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geo6dpose.errors import ConfigError
from geo6dpose.geometry import look_at_rotation, make_transform, project, transform_points
from geo6dpose.io import write_json, write_png
from geo6dpose.datagen.objects import load_models_dir, merge_models, procedural_objects, procedural_texture, write_models
from geo6dpose.mesh import Mesh
from geo6dpose.onboarding.templates import GENERATOR_SETTINGS_FILE

# ------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class DepthNoise:
    """Structured-light sensor noise.

    Attributes:
        sigma_base_mm, sigma_quad_mm: axial Gaussian noise ``sigma(z) = base + quad (z/1m - 0.4)^2``
            mm (Nguyen et al. 2012, Kinect: 1.2 and 1.9).
        edge_jump_mm, edge_dropout: pixels whose 3x3 neighbourhood spans more than ``edge_jump_mm``
            lose their measurement with probability ``edge_dropout`` (flying pixels at depth edges).
        holes_per_image, hole_radius_px: Poisson number of elliptic holes and their radii range.
    """

    sigma_base_mm: float = 1.2
    sigma_quad_mm: float = 1.9
    edge_jump_mm: float = 20.0
    edge_dropout: float = 0.5
    holes_per_image: float = 3.0
    hole_radius_px: tuple[float, float] = (3.0, 12.0)


@dataclass(frozen=True)
class DetectionNoise:
    """How the CNOS-format detections differ from the GT visible masks.

    Attributes:
        mask_px: each mask is eroded or dilated by a random 0..mask_px pixels.
        score_mean, score_std: detection scores ~ N(mean, std) clipped to [0.05, 1].
        false_positives_per_image: Poisson mean of spurious detections (random blob, random object,
            score ~ U(0.05, 0.6)).
        min_visib_px: GT instances with fewer visible pixels are missed.
    """

    mask_px: int = 2
    score_mean: float = 0.85
    score_std: float = 0.08
    false_positives_per_image: float = 0.5
    min_visib_px: int = 100


@dataclass(frozen=True)
class SceneConfig:
    """Scene generator settings (lengths in mm, angles in degrees).

    Attributes:
        n_scenes, images_per_scene, width, height, seed: dataset size and seed.
        objects_per_scene: inclusive range of object instances per scene.
        focal_fraction: fx = fy = focal_fraction * width (LM-O: 572 / 640).
        distance_diameters: camera distance to the look-at point, in median model diameters.
        elevation_deg: camera angle above the table.
        placement_radius_diameters: objects are placed within this radius (in median model
            diameters) of the table centre.
        table_size_diameters: side of the square table, in median model diameters.
        depth_scale: written depth = round(depth_mm / depth_scale) as uint16.
        depth_noise, detection_noise: None = exact depth / exact GT masks with score 1.
        rgb_noise_std: Gaussian pixel noise of the colour image (0-255 units).
        supersample: anti-aliasing factor of the colour render.
        visib_delta_mm: BOP visibility tolerance.
        min_visib_fract: BOP'19 targets are instances visible at least this much.
    """

    n_scenes: int = 2
    images_per_scene: int = 3
    width: int = 640
    height: int = 480
    seed: int = 0
    objects_per_scene: tuple[int, int] = (5, 7)
    focal_fraction: float = 0.894
    distance_diameters: tuple[float, float] = (4.0, 6.5)
    elevation_deg: tuple[float, float] = (25.0, 75.0)
    placement_radius_diameters: float = 1.0
    table_size_diameters: float = 14.0
    depth_scale: float = 0.1
    depth_noise: DepthNoise | None = field(default_factory=DepthNoise)
    detection_noise: DetectionNoise | None = field(default_factory=DetectionNoise)
    rgb_noise_std: float = 2.0
    supersample: int = 2
    visib_delta_mm: float = 15.0
    min_visib_fract: float = 0.1

    def __post_init__(self):
        if self.n_scenes < 1 or self.images_per_scene < 1:
            raise ConfigError("SceneConfig: n_scenes and images_per_scene must be >= 1")
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"SceneConfig: image size {self.width}x{self.height} is too small")
        lo, hi = self.objects_per_scene
        if not 1 <= lo <= hi:
            raise ConfigError(f"SceneConfig: objects_per_scene must be 1 <= lo <= hi, got {lo, hi}")
        if self.depth_scale <= 0:
            raise ConfigError("SceneConfig: depth_scale must be positive")

    def camera_K(self) -> np.ndarray:
        f = self.focal_fraction * self.width
        # A principal point off the image centre, as real calibrations have it.
        return np.array([[f, 0.0, 0.508 * self.width], [0.0, f, 0.504 * self.height], [0, 0, 1]])


#: Written by :func:`generate_dataset` at the dataset root: the :class:`SceneConfig` it used (as a
#: dict, plus ``models`` and ``camera_distance_range_mm``). Generator settings, not ground truth:
#: onboarding reads the range (:func:`geo6dpose.onboarding.templates.scene_distance`).
CONFIG_FILE = GENERATOR_SETTINGS_FILE


def length_scale_mm(diameters) -> float:
    """The generator's length unit (mm): the median model diameter. The ``*_diameters`` settings
    of :class:`SceneConfig` (camera distance, placement radius, table size) are multiples of it."""
    return float(np.median([float(d) for d in diameters]))


def camera_distance_range(cfg: SceneConfig, scale_mm: float) -> tuple[float, float]:
    """(lo, hi) mm each camera's distance to its look-at point is drawn from, uniformly, for
    objects of median diameter ``scale_mm``: a parameter of the generator, known before any scene
    is rendered (the objects stand within about one diameter of the look-at point), the synthetic
    counterpart of bop_toolkit's ``depth_range``."""
    lo, hi = cfg.distance_diameters
    return float(lo) * scale_mm, float(hi) * scale_mm


# ------------------------------------------------------------------------------ scene sampling


def table_mesh(rng: np.random.Generator, size_mm: float) -> Mesh:
    """Square textured table top in the world plane z = 0, normal +z."""
    import cv2

    tex = procedural_texture(rng, 256)
    grain = cv2.resize(rng.uniform(0.75, 1.0, (1, 32)).astype(np.float32), (512, 512), interpolation=cv2.INTER_LINEAR)
    tex = (cv2.resize(tex, (512, 512)).astype(np.float32) * 0.5 + 90) * grain[..., None]
    s = size_mm / 2
    v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), uv=uv, texture=np.clip(tex, 0, 255).astype(np.uint8), name="table")


def _rest_rotations() -> np.ndarray:
    """(6x3x3) rotations putting each object axis (+-x, +-y, +-z) pointing down (world -z)."""
    out = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            d = np.zeros(3)
            d[axis] = sign
            # Rotation taking d to -z: rows are the images of the object axes.
            R = look_at_rotation(-d)  # R @ (-d) = +z  => R @ d = -z
            out.append(R)
    return np.stack(out)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _footprint(points_xy: np.ndarray) -> np.ndarray:
    """Convex hull (Kx2) of an object's vertices seen from above."""
    from scipy.spatial import ConvexHull

    return points_xy[ConvexHull(points_xy).vertices]


def convex_polygons_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test of two convex polygons (Kx2), grown by ``margin`` along each axis."""
    for poly in (a, b):
        edges = np.roll(poly, -1, 0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], 1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        pa, pb = a @ normals.T, b @ normals.T  # (K x E) projections
        if np.any((pa.max(0) + margin < pb.min(0)) | (pb.max(0) + margin < pa.min(0))):
            return False
    return True


def sample_arrangement(rng: np.random.Generator, meshes: dict[int, Mesh], cfg: SceneConfig,
                       scale_mm: float) -> list[tuple[int, np.ndarray]]:
    """Objects resting on the table (z = 0), footprints (convex hulls from above) 3 mm apart.

    Returns:
        [(obj_id, T_world_from_obj (4x4))]; objects that do not fit are left out.
    """
    ids = sorted(meshes)
    n = int(rng.integers(cfg.objects_per_scene[0], cfg.objects_per_scene[1] + 1))
    chosen = list(rng.choice(ids, size=n, replace=n > len(ids)))
    rests = _rest_rotations()
    placed: list[tuple[int, np.ndarray]] = []
    footprints: list[np.ndarray] = []
    for obj_id in chosen:
        v = meshes[int(obj_id)].vertices
        for _ in range(100):
            R = _rot_z(rng.uniform(0, 2 * np.pi)) @ rests[rng.integers(len(rests))]
            vr = v @ R.T
            hull = _footprint(vr[:, :2])
            centre_xy = 0.5 * (hull.min(0) + hull.max(0))
            r = cfg.placement_radius_diameters * scale_mm * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            shift = np.array([r * np.cos(phi), r * np.sin(phi)]) - centre_xy
            fp = hull + shift
            if not any(convex_polygons_overlap(fp, other, margin=3.0) for other in footprints):
                placed.append((int(obj_id), make_transform(R, np.array([*shift, -vr[:, 2].min()]))))
                footprints.append(fp)
                break
    return placed


def sample_camera(rng: np.random.Generator, cfg: SceneConfig, scale_mm: float) -> np.ndarray:
    """``T_cam_from_world (4x4)`` of a camera looking down at the table centre region."""
    target = scale_mm * np.array([*rng.uniform(-0.35, 0.35, 2), rng.uniform(0.1, 0.45)])
    el = np.deg2rad(rng.uniform(*cfg.elevation_deg))
    az = rng.uniform(0, 2 * np.pi)
    dist = scale_mm * rng.uniform(*cfg.distance_diameters)  # within camera_distance_range(cfg, scale_mm)
    eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    roll = _rot_z(np.deg2rad(rng.uniform(-10, 10)))  # about the optical axis
    R = roll @ look_at_rotation(target - eye)
    return make_transform(R, -R @ eye)


# ------------------------------------------------------------------------------ sensor and GT


def add_depth_noise(rng: np.random.Generator, depth: np.ndarray, noise: DepthNoise) -> np.ndarray:
    """(HxW) float32 noisy depth (0 = no measurement) from a clean rendered depth (mm)."""
    import cv2

    valid = depth > 0
    z_m = depth / 1000.0
    sigma = noise.sigma_base_mm + noise.sigma_quad_mm * (z_m - 0.4) ** 2
    out = np.where(valid, depth + rng.standard_normal(depth.shape) * sigma, 0.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    d = depth.astype(np.float32)
    span = cv2.dilate(d, kernel) - cv2.erode(np.where(valid, d, np.float32(np.inf)).astype(np.float32), kernel)
    edge = valid & (span > noise.edge_jump_mm)
    out[edge & (rng.uniform(size=depth.shape) < noise.edge_dropout)] = 0
    holes = np.zeros(depth.shape, np.uint8)
    H, W = depth.shape
    for _ in range(int(rng.poisson(noise.holes_per_image))):
        c = (int(rng.integers(W)), int(rng.integers(H)))
        axes = tuple(int(a) for a in rng.uniform(*noise.hole_radius_px, 2))
        cv2.ellipse(holes, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    out[holes > 0] = 0
    return out


def _bbox_xywh(mask: np.ndarray, offset=(0, 0)) -> list[int]:
    """bop_toolkit ``calc_2d_bbox``: (x, y, w, h) with w = max - min, not clipped."""
    ys, xs = np.nonzero(mask)
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max()) - offset[0] - x0, int(ys.max()) - offset[1] - y0]


@dataclass
class InstanceGT:
    """Rendered ground truth of one object instance in one image.

    Attributes:
        info: the ``scene_gt_info.json`` entry.
        mask: (HxW) bool full silhouette inside the image; mask_visib: (HxW) bool visible part.
    """

    info: dict
    mask: np.ndarray
    mask_visib: np.ndarray


def instance_gt(renderer, mesh: Mesh, T_cam_from_obj: np.ndarray, K: np.ndarray, depth_scene: np.ndarray,
                depth_measured: np.ndarray, delta: float) -> InstanceGT:
    """BOP ``calc_gt_info`` for one instance (see the module docstring for the depths used).

    Args:
        renderer: a :class:`geo6dpose.render.Renderer`.
        depth_scene: (HxW) noise-free depth of the whole scene (visibility test).
        depth_measured: (HxW) written depth (``px_count_valid``).
    """
    from geo6dpose.bop.metrics import depth_to_distance, visib_mask_gt

    H, W = depth_scene.shape
    depth_gt = renderer.render([mesh], T_cam_from_obj, K, width=W, height=H, depth_only=True).depth
    uv = project(K, transform_points(T_cam_from_obj, mesh.vertices))
    inside = np.all((uv >= -0.5) & (uv < np.array([W, H]) - 0.5))
    if inside:  # the silhouette lies in the convex hull of the projected vertices
        mask_all, offset = depth_gt > 0, (0, 0)
    else:  # BOP's 3x canvas counts the truncated pixels too
        K3 = K.copy()
        K3[0, 2] += W
        K3[1, 2] += H
        big = renderer.render([mesh], T_cam_from_obj, K3, width=3 * W, height=3 * H, depth_only=True).depth
        mask_all, offset = big > 0, (W, H)
    visib = visib_mask_gt(depth_to_distance(depth_scene, K), depth_to_distance(depth_gt, K), delta)
    mask = depth_gt > 0
    px_all, px_visib = int(mask_all.sum()), int(visib.sum())
    info = {
        "bbox_obj": _bbox_xywh(mask_all, offset) if px_visib > 0 else [-1, -1, -1, -1],
        "bbox_visib": _bbox_xywh(visib) if px_visib > 0 else [-1, -1, -1, -1],
        "px_count_all": px_all,
        "px_count_valid": int((depth_measured[mask] > 0).sum()),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }
    return InstanceGT(info, mask, visib)


def noisy_detections(rng: np.random.Generator, scene_id: int, im_id: int, gts: list[tuple[int, InstanceGT]],
                     obj_ids: list[int], noise: DetectionNoise | None):
    """CNOS-style detections (:class:`geo6dpose.bop.detections.Detection`) from GT visible masks."""
    import cv2

    from geo6dpose.bop.detections import Detection

    out = []
    H, W = gts[0][1].mask.shape if gts else (0, 0)
    for obj_id, g in gts:
        m = g.mask_visib
        if noise is None:
            score = 1.0
        else:
            if m.sum() < noise.min_visib_px:
                continue
            k = int(rng.integers(-noise.mask_px, noise.mask_px + 1))
            if k:
                kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(k) + 1, 2 * abs(k) + 1))
                op = cv2.dilate if k > 0 else cv2.erode
                m = op(m.astype(np.uint8), kernel).astype(bool)
            score = float(np.clip(rng.normal(noise.score_mean, noise.score_std), 0.05, 1.0))
        if m.any():
            out.append(Detection(scene_id, im_id, obj_id, score, np.asarray(_mask_box(m), float), m, 0.0))
    if noise is not None and H:
        for _ in range(int(rng.poisson(noise.false_positives_per_image))):
            blob = np.zeros((H, W), np.uint8)
            c = (int(rng.integers(W)), int(rng.integers(H)))
            axes = tuple(int(a) for a in rng.uniform(10, 50, 2))
            cv2.ellipse(blob, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            m = blob > 0
            out.append(Detection(scene_id, im_id, int(rng.choice(obj_ids)), float(rng.uniform(0.05, 0.6)),
                                 np.asarray(_mask_box(m), float), m, 0.0))
    return out


def _mask_box(mask: np.ndarray) -> list[int]:
    """COCO box (x, y, w, h) of a mask, w = max - min + 1."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


# ------------------------------------------------------------------------------ dataset writer


def _config_dict(cfg: SceneConfig, models: list[str], scale_mm: float) -> dict:
    d = dataclasses.asdict(cfg)
    d["models"] = models
    d["camera_distance_range_mm"] = [round(v, 3) for v in camera_distance_range(cfg, scale_mm)]
    return d


def detections_filename(name: str, split: str = "test") -> str:
    """``cnos-synthetic_{name}-{split}.json``: CNOS naming, parsable like BOP result files."""
    return f"cnos-synthetic_{name}-{split}.json"


def generate_dataset(out_root: str | Path, name: str, models_dirs: list[str | Path] | None = None,
                     cfg: SceneConfig | None = None) -> Path:
    """Render a BOP-format test split to ``out_root/name`` (see the module docstring).

    Args:
        out_root: datasets root (``BopDataset(out_root, name)`` reads the result).
        name: dataset name.
        models_dirs: folders of PLY models; None = :func:`procedural_objects` (seeded by ``cfg.seed``).
        cfg: generator settings.

    Returns:
        The dataset folder.
    """
    from geo6dpose.bop.detections import save_cnos_detections
    from geo6dpose.render import DEFAULT_LIGHT_INTENSITY, Renderer

    cfg = cfg or SceneConfig()
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9\-]*", name):
        raise ConfigError(f"dataset name {name!r}: use letters, digits and '-' (BOP file names split on '_')")
    root = Path(out_root) / name
    if models_dirs:
        meshes, infos = merge_models([load_models_dir(d) for d in models_dirs])
    else:
        meshes, infos = procedural_objects(cfg.seed), {}
    infos = write_models(root / "models", meshes, infos)
    scale = length_scale_mm(i["diameter"] for i in infos.values())  # lengths scale with it
    write_json(root / CONFIG_FILE,
               _config_dict(cfg, [str(d) for d in models_dirs] if models_dirs else ["procedural"], scale))
    K = cfg.camera_K()
    W, H = cfg.width, cfg.height
    targets, detections = [], []
    with Renderer(W, H) as ren:
        for scene_id in range(1, cfg.n_scenes + 1):
            rng = np.random.default_rng([cfg.seed, scene_id])
            table = table_mesh(rng, cfg.table_size_diameters * scale)
            arrangement = sample_arrangement(rng, meshes, cfg, scale)
            scene_dir = root / "test" / f"{scene_id:06d}"
            scene_camera, scene_gt, scene_gt_info = {}, {}, {}
            for im_id in range(cfg.images_per_scene):
                irng = np.random.default_rng([cfg.seed, scene_id, im_id])
                T_cam_from_world = sample_camera(irng, cfg, scale)
                poses = [T_cam_from_world @ T for _, T in arrangement]
                objs = [meshes[o] for o, _ in arrangement]
                res = ren.render(objs + [table], np.stack(poses + [T_cam_from_world]), K,
                                 ambient=float(irng.uniform(0.25, 0.45)),
                                 light_intensity=DEFAULT_LIGHT_INTENSITY * float(irng.uniform(0.8, 1.1)),
                                 supersample=cfg.supersample,
                                 bg_color=tuple(int(c) for c in irng.integers(40, 160, 3)))
                depth = res.depth if cfg.depth_noise is None else add_depth_noise(irng, res.depth, cfg.depth_noise)
                raw = np.clip(np.rint(depth / cfg.depth_scale), 0, 65535).astype(np.uint16)
                measured = raw.astype(np.float32) * np.float32(cfg.depth_scale)
                rgb = res.rgb.astype(np.float32) + irng.normal(0, cfg.rgb_noise_std, res.rgb.shape)
                write_png(scene_dir / "rgb" / f"{im_id:06d}.png", np.clip(np.rint(rgb), 0, 255).astype(np.uint8))
                write_png(scene_dir / "depth" / f"{im_id:06d}.png", raw)
                gts = []
                for gt_idx, ((obj_id, _), mesh, T) in enumerate(zip(arrangement, objs, poses)):
                    g = instance_gt(ren, mesh, T, K, res.depth, measured, cfg.visib_delta_mm)
                    write_png(scene_dir / "mask" / f"{im_id:06d}_{gt_idx:06d}.png", g.mask.astype(np.uint8) * 255)
                    write_png(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png",
                              g.mask_visib.astype(np.uint8) * 255)
                    gts.append((obj_id, g))
                scene_camera[str(im_id)] = {
                    "cam_K": K.reshape(-1).tolist(), "depth_scale": cfg.depth_scale,
                    "cam_R_w2c": T_cam_from_world[:3, :3].reshape(-1).tolist(),
                    "cam_t_w2c": T_cam_from_world[:3, 3].tolist()}
                scene_gt[str(im_id)] = [{"cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
                                         "cam_t_m2c": T[:3, 3].tolist(), "obj_id": o}
                                        for (o, _), T in zip(arrangement, poses)]
                scene_gt_info[str(im_id)] = [g.info for _, g in gts]
                counts: dict[int, int] = {}
                for obj_id, g in gts:
                    if g.info["visib_fract"] >= cfg.min_visib_fract:
                        counts[obj_id] = counts.get(obj_id, 0) + 1
                targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id}
                            for o, c in sorted(counts.items())]
                detections += noisy_detections(irng, scene_id, im_id, gts, sorted(meshes), cfg.detection_noise)
            write_json(scene_dir / "scene_camera.json", scene_camera)
            write_json(scene_dir / "scene_gt.json", scene_gt)
            write_json(scene_dir / "scene_gt_info.json", scene_gt_info)
    write_json(root / "test_targets_bop19.json", targets)
    save_cnos_detections(root / "detections" / detections_filename(name), detections)
    return root
