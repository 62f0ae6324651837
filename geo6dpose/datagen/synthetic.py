"""Synthetic BOP datasets: procedural textured objects and rendered RGB-D scenes with ground truth.

Two sources of objects:

* :func:`procedural_objects` -- boxes, cylinders and a torus with distinct procedural textures
  (uv atlas), built here, so the whole pipeline runs with no downloaded data;
* :func:`load_models_dir` -- any folder of PLY models (a BOP ``models/`` folder, or the textured
  HOPE model).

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

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.geometry import look_at_rotation, make_transform, project, transform_points
from geo6dpose.io import atomic_write_bytes, read_json, write_json, write_png
from geo6dpose.mesh import Mesh, load_ply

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


# ------------------------------------------------------------------------------ procedural objects


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A (size x size x 3) uint8 texture: smooth colour field, blobs, bars and stripes."""
    import cv2

    base = rng.uniform(30, 225, (4, 4, 3)).astype(np.float32)
    img = cv2.resize(base, (size, size), interpolation=cv2.INTER_CUBIC)
    for _ in range(int(rng.integers(6, 12))):
        color = tuple(float(c) for c in rng.uniform(0, 255, 3))
        kind = rng.integers(3)
        c = tuple(int(x) for x in rng.integers(0, size, 2))
        if kind == 0:
            cv2.circle(img, c, int(rng.integers(size // 20, size // 6)), color, -1, cv2.LINE_AA)
        elif kind == 1:
            d = tuple(int(x) for x in rng.integers(size // 16, size // 4, 2))
            cv2.rectangle(img, c, (c[0] + d[0], c[1] + d[1]), color, -1)
        else:
            e = tuple(int(x) for x in rng.integers(0, size, 2))
            cv2.line(img, c, e, color, int(rng.integers(2, size // 24)), cv2.LINE_AA)
    period = int(rng.integers(size // 16, size // 6))
    stripes = ((np.arange(size) // period) % 2).astype(np.float32)
    shade = 0.8 + 0.2 * stripes
    img *= shade[:, None, None] if rng.random() < 0.5 else shade[None, :, None]
    return np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)


def make_box(size_xyz, texture: np.ndarray, name: str = "box") -> Mesh:
    """Box centred at the origin; each face its own 4 vertices and a tile of a 3x2 uv atlas."""
    s = np.asarray(size_xyz, dtype=np.float64) / 2
    verts, uvs, faces = [], [], []
    for k, (axis, sign) in enumerate([(a, sg) for a in range(3) for sg in (1, -1)]):
        n = np.zeros(3)
        n[axis] = sign
        e1 = np.roll(np.eye(3)[axis], 1) * sign  # in-face axes with e1 x e2 = n
        e2 = np.cross(n, e1)
        c = n * s
        corners = [c + a * e1 * s + b * e2 * s for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        col, row = k % 3, k // 3
        tile = [((col + a) / 3, (row + b) / 2) for a, b in ((0.02, 0.02), (0.98, 0.02), (0.98, 0.98), (0.02, 0.98))]
        base = len(verts)
        verts += corners
        uvs += tile
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return Mesh(np.array(verts), np.array(faces, dtype=np.int64), uv=np.array(uvs),
                texture=texture, name=name)


def _disc(centre_z: float, radius: float, segments: int, up: bool, uv_centre, uv_radius, base: int):
    ang = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(segments, centre_z)], 1)
    v = np.concatenate([[[0.0, 0.0, centre_z]], ring])
    uv = np.concatenate([[uv_centre], np.asarray(uv_centre) + uv_radius * np.stack([np.cos(ang), np.sin(ang)], 1)])
    i = np.arange(segments)
    a, b = base + 1 + i, base + 1 + (i + 1) % segments
    f = np.stack([np.full(segments, base), a, b] if up else [np.full(segments, base), b, a], 1)
    return v, uv, f


def make_cylinder(radius: float, height: float, texture: np.ndarray, segments: int = 64,
                  name: str = "cylinder") -> Mesh:
    """Cylinder along z centred at the origin: side in the top half of the texture, caps below."""
    if segments % 2:
        raise ConfigError("make_cylinder: segments must be even (exact diameter)")
    ang = 2 * np.pi * np.arange(segments + 1) / segments  # seam duplicated for the uv wrap
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], 1)
    h = height / 2
    side = np.concatenate([np.c_[ring, np.full(segments + 1, -h)], np.c_[ring, np.full(segments + 1, h)]])
    u = ang / (2 * np.pi)
    side_uv = np.concatenate([np.c_[u, np.full(segments + 1, 0.5)], np.c_[u, np.ones(segments + 1)]])
    i = np.arange(segments)
    lo, hi = i, i + segments + 1
    side_f = np.concatenate([np.stack([lo, lo + 1, hi + 1], 1), np.stack([lo, hi + 1, hi], 1)])
    n_side = len(side)
    top_v, top_uv, top_f = _disc(h, radius, segments, True, (0.25, 0.25), 0.24, n_side)
    bot_v, bot_uv, bot_f = _disc(-h, radius, segments, False, (0.75, 0.25), 0.24, n_side + len(top_v))
    return Mesh(np.concatenate([side, top_v, bot_v]), np.concatenate([side_f, top_f, bot_f]).astype(np.int64),
                uv=np.concatenate([side_uv, top_uv, bot_uv]), texture=texture, name=name)


def make_torus(major: float, minor: float, texture: np.ndarray, n_major: int = 64, n_minor: int = 24,
               name: str = "torus") -> Mesh:
    """Torus around z centred at the origin, uv = (angle around z, angle around the tube) / 2 pi."""
    a = 2 * np.pi * np.arange(n_major + 1) / n_major
    b = 2 * np.pi * np.arange(n_minor + 1) / n_minor
    A, B = np.meshgrid(a, b, indexing="ij")
    r = major + minor * np.cos(B)
    v = np.stack([r * np.cos(A), r * np.sin(A), minor * np.sin(B)], -1).reshape(-1, 3)
    uv = np.stack([A / (2 * np.pi), B / (2 * np.pi)], -1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    p = i * (n_minor + 1) + j
    q = p + n_minor + 1
    f = np.concatenate([np.stack([p, q, q + 1], -1).reshape(-1, 3), np.stack([p, q + 1, p + 1], -1).reshape(-1, 3)])
    return Mesh(v, f.astype(np.int64), uv=uv, texture=texture, name=name)


def procedural_objects(seed: int = 0) -> dict[int, Mesh]:
    """Five textured objects (obj ids 1..5), each with its own texture drawn from ``seed``."""
    rng = np.random.default_rng([seed, 7])
    tex = [procedural_texture(rng) for _ in range(5)]
    return {
        1: make_box((90.0, 60.0, 35.0), tex[0], "obj_000001"),
        2: make_box((45.0, 45.0, 110.0), tex[1], "obj_000002"),
        3: make_cylinder(32.0, 95.0, tex[2], name="obj_000003"),
        4: make_cylinder(48.0, 28.0, tex[3], name="obj_000004"),
        5: make_torus(42.0, 14.0, tex[4], name="obj_000005"),
    }


# ------------------------------------------------------------------------------ models on disk


def model_info(mesh: Mesh) -> dict:
    """BOP ``models_info.json`` entry: exact diameter (max vertex distance) and bounding box."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    info = {"diameter": mesh.diameter}
    info.update({f"min_{a}": float(lo[k]) for k, a in enumerate("xyz")})
    info.update({f"size_{a}": float(hi[k] - lo[k]) for k, a in enumerate("xyz")})
    return info


def write_ply(path: str | Path, mesh: Mesh) -> None:
    """Binary PLY as BOP ships models: xyz, normals, then rgb colours or uv + ``TextureFile``.

    A texture is written next to the PLY as ``<stem>.png``.
    """
    from geo6dpose.render import vertex_normals

    path = Path(path)
    v = np.asarray(mesh.vertices, np.float64)
    n = vertex_normals(v, np.asarray(mesh.faces, np.int64))
    cols = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    data = [v[:, 0], v[:, 1], v[:, 2], n[:, 0], n[:, 1], n[:, 2]]
    header = ["ply", "format binary_little_endian 1.0"]
    textured = mesh.uv is not None and mesh.texture is not None
    if textured:
        header.append(f"comment TextureFile {path.stem}.png")
        cols += [("texture_u", "f4"), ("texture_v", "f4")]
        data += [mesh.uv[:, 0], mesh.uv[:, 1]]
    elif mesh.vertex_colors is not None:
        cols += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        data += [mesh.vertex_colors[:, k] for k in range(3)]
    header.append(f"element vertex {len(v)}")
    ply_type = {"f4": "float", "u1": "uchar"}
    header += [f"property {ply_type[t]} {name}" for name, t in cols]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.zeros(len(v), dtype=[(name, "<" + t) for name, t in cols])
    for (name, _), d in zip(cols, data):
        vert[name] = d
    face = np.zeros(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", 3)])
    face["n"] = 3
    face["idx"] = mesh.faces
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode() + vert.tobytes() + face.tobytes())
    if textured:
        write_png(path.with_suffix(".png"), np.ascontiguousarray(mesh.texture[..., :3]))


def write_models(models_dir: str | Path, meshes: dict[int, Mesh],
                 infos: dict[int, dict] | None = None) -> dict[int, dict]:
    """``models_dir/obj_XXXXXX.ply`` for every mesh and ``models_info.json``; returns its entries.

    ``infos`` entries (e.g. BOP's symmetries) override the computed diameter and bbox fields.
    """
    models_dir = Path(models_dir)
    out = {}
    for obj_id in sorted(meshes):
        write_ply(models_dir / f"obj_{obj_id:06d}.ply", meshes[obj_id])
        out[obj_id] = {**model_info(meshes[obj_id]), **((infos or {}).get(obj_id, {}))}
    write_json(models_dir / "models_info.json", {str(k): v for k, v in out.items()})
    return out


def load_models_dir(path: str | Path) -> tuple[dict[int, Mesh], dict[int, dict]]:
    """PLY models of a folder, keyed by the trailing number of their names (``obj_000005`` -> 5,
    ``hope_000002`` -> 2), and the folder's ``models_info.json`` entries if it has one."""
    path = Path(path)
    if not path.is_dir():
        raise DataError(path, "models folder not found")
    plys = sorted(path.glob("*.ply"))
    if not plys:
        raise DataError(path, "no .ply models in the folder")
    meshes: dict[int, Mesh] = {}
    for p in plys:
        m = re.search(r"(\d+)$", p.stem)
        if m is None:
            raise DataError(p, "model name must end with the object id (e.g. obj_000005.ply)")
        obj_id = int(m.group(1))
        if obj_id in meshes:
            raise DataError(p, f"object id {obj_id} appears twice")
        meshes[obj_id] = load_ply(p)
    infos = {}
    if (path / "models_info.json").is_file():
        infos = {int(k): v for k, v in read_json(path / "models_info.json").items()}
    return meshes, infos


def merge_models(sources: list[tuple[dict[int, Mesh], dict[int, dict]]]) -> tuple[dict[int, Mesh], dict[int, dict]]:
    """Union of several model folders; an object id present twice is an error."""
    meshes: dict[int, Mesh] = {}
    infos: dict[int, dict] = {}
    for m, i in sources:
        dup = sorted(set(m) & set(meshes))
        if dup:
            raise ConfigError(f"object ids {dup} appear in more than one models folder")
        meshes.update(m)
        infos.update({k: v for k, v in i.items() if k in m})
    return meshes, infos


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
    dist = scale_mm * rng.uniform(*cfg.distance_diameters)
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


def _config_dict(cfg: SceneConfig, models: list[str]) -> dict:
    d = dataclasses.asdict(cfg)
    d["models"] = models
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
    scale = float(np.median([float(i["diameter"]) for i in infos.values()]))  # lengths scale with it
    write_json(root / "synthetic_config.json",
               _config_dict(cfg, [str(d) for d in models_dirs] if models_dirs else ["procedural"]))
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
