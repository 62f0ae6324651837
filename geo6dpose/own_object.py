"""Your own object: mesh loading with stated units, image/mask/camera readers, input checks, overlay.

The pieces behind :class:`geo6dpose.api.Geo6DPose` and the ``onboard-mesh`` / ``pose`` commands
(:func:`geo6dpose.api.onboard_mesh`, :func:`geo6dpose.api.pose_from_files`), which import this module.
Everything here is in millimetres and the OpenCV camera frame (x right, y down, z forward).

Input checks are stricter than the estimator core's (:mod:`geo6dpose.inference.inputs`): a user
with one image and one camera is better served by an error than by a silent fallback, so an
empty mask, a depth map whose values cannot be millimetres of this object, or a principal point
outside the image stop with a one-line error naming the file (or argument) at fault.

Imports: torch (the backbone's image reader, the example scene) and the renderer (pyrender /
OpenGL, the overlay) are imported inside the functions that use them, so the readers and checks
stay a light import (``geo6dpose.api`` imports them for ``from geo6dpose import Geo6DPose``).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.inference.inputs import InputError, validate_K
from geo6dpose.io import read_image, read_json
from geo6dpose.io import write_png  # noqa: F401 (re-exported: notebook 14 imports it from here)
from geo6dpose.mesh import Mesh, _quiet_trimesh, load_ply, mesh_diameter
from geo6dpose.viz import draw_contours, pose_overlay

#: Millimetres per mesh unit.
UNITS = {"mm": 1.0, "m": 1000.0}
#: Diameters (mm) outside this range are taken as a wrong ``units``: no object this estimator
#: can see in an RGB-D image is smaller than 5 mm or larger than 5 m.
PLAUSIBLE_DIAMETER_MM = (5.0, 5000.0)
#: Median depth (mm) inside the masks outside this range is taken as a wrong depth scale: RGB-D
#: sensors measure from ~0.1 m to ~10 m (20 m leaves room for long-range ones).
PLAUSIBLE_DEPTH_MM = (20.0, 20000.0)


def input_error(source, message: str) -> DataError:
    """A one-line error naming ``source``: a file (``Path``) or an argument name (``str``)."""
    if isinstance(source, Path):
        return DataError(source, message)
    return InputError(str(source), message)


# ------------------------------------------------------------------------------ mesh


def load_mesh(path: str | Path, units: str) -> tuple[Mesh, float]:
    """A mesh file in the stated ``units``, converted to mm, and its diameter (mm).

    Args:
        path: any triangle mesh trimesh reads (PLY, OBJ + MTL, GLB/glTF, STL, OFF), textured,
            vertex-coloured or plain (rendered grey).
        units: ``"mm"`` or ``"m"``: what one mesh unit is. Mesh files do not say (glTF's
            metres are a convention CAD exports often ignore), so it is never guessed.

    Returns:
        (mesh with (Nx3) vertices in mm, diameter in mm).

    Raises:
        ConfigError: unknown ``units``.  DataError (naming the file): unreadable mesh, or a
            diameter implausible for ``units`` (the message suggests the other unit).
    """
    if units not in UNITS:
        raise ConfigError(f"units must be one of {', '.join(UNITS)} (what one mesh unit is; never guessed), "
                          f"got {units!r}")
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "mesh file not found")
    mesh = load_ply(path)  # trimesh reads every format; the name is historical
    if mesh.texture is None and path.suffix.lower() in (".glb", ".gltf"):
        mesh = _with_pbr_texture(path, mesh)
    mesh = replace(mesh, vertices=mesh.vertices * UNITS[units])
    d = mesh_diameter(mesh.vertices)
    lo, hi = PLAUSIBLE_DIAMETER_MM
    if not lo <= d <= hi:
        other = "m" if units == "mm" else "mm"
        shown = f"{d:.4g} mm" if units == "mm" else f"{d / 1000:.4g} m"
        raise DataError(path, f"diameter {shown} is implausible for --units {units} (objects are 5 mm .. 5 m); "
                              f"is the mesh in {'metres' if other == 'm' else 'millimetres'}? pass --units {other}")
    return mesh, d


def _with_pbr_texture(path: Path, mesh: Mesh) -> Mesh:
    """``mesh`` with the base-colour texture of a glTF's PBR material, which
    :func:`geo6dpose.mesh.load_ply` misses (it reads ``material.image``, empty for PBR materials)."""
    import trimesh  # ~0.3 s, and only glTF files need it here (as in geo6dpose.mesh)

    with _quiet_trimesh():
        tm = trimesh.load(path, process=False, force="mesh")
    vis = tm.visual
    img = getattr(getattr(vis, "material", None), "baseColorTexture", None)
    uv = getattr(vis, "uv", None)
    if getattr(vis, "kind", None) != "texture" or img is None or uv is None or len(uv) != len(mesh.vertices):
        return mesh
    try:
        tex = np.asarray(img.convert("RGB"))
    except Exception as e:  # PIL decodes lazily: a broken texture fails here
        raise DataError(path, f"cannot read its texture image ({' '.join(str(e).split())[:200]})") from None
    return replace(mesh, uv=np.asarray(uv, np.float64), texture=tex)


# ------------------------------------------------------------------------------ image files


def read_rgb_file(path: str | Path) -> np.ndarray:
    """An RGB image file as ``(HxWx3) uint8`` (DataError naming the file if unreadable)."""
    from geo6dpose.features.backbones import read_rgb  # torch: see the module docstring

    return read_rgb(path)


def read_depth_file(path: str | Path) -> np.ndarray:
    """A depth image (16-bit PNG, or a float ``.npy`` / 32-bit TIFF/EXR) as ``(HxW)`` float64 raw values.

    Multiply by the depth scale to get millimetres. A colour image (3 channels, 8 bit) is refused:
    it is almost always the RGB file passed twice.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise DataError(path, "file not found")
        try:
            d = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise DataError(path, f"not a readable .npy depth map ({first})") from None
    else:
        d = read_image(path, cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise DataError(path, f"depth must be a single-channel image, got shape {d.shape} "
                              f"(is this the colour image?)")
    if d.dtype == np.uint8:
        raise DataError(path, "8-bit depth image: depth needs 16 bit (PNG) or float (.npy); "
                              "8 bits cannot hold millimetres")
    if d.dtype.kind not in "uif":
        raise DataError(path, f"unsupported depth dtype {d.dtype}")
    return d.astype(np.float64)


def read_mask_file(path: str | Path) -> np.ndarray:
    """A mask image as ``(HxW) bool`` (non-zero = object; a colour mask: any non-zero channel)."""
    path = Path(path)
    m = read_image(path, cv2.IMREAD_UNCHANGED)
    if m.ndim == 3:
        m = m[..., :3].any(axis=2) if m.shape[2] >= 3 else m[..., 0]
    return np.asarray(m) != 0


# ------------------------------------------------------------------------------ camera


@dataclass(frozen=True)
class Camera:
    """Intrinsics read from ``--K`` or a camera JSON.

    Attributes:
        K: (3x3) float64.  depth_scale: mm per depth unit if the file gives one, else None.
        size: (width, height) if the file gives it, else None.  source: where it came from.
    """

    K: np.ndarray
    depth_scale: float | None = None
    size: tuple[int, int] | None = None
    source: str = "--K"


def parse_K(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` -> ``K (3x3)``; ConfigError on anything else."""
    try:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        vals = []
    if len(vals) != 4 or not all(np.isfinite(vals)):
        raise ConfigError(f"--K: expected four numbers fx,fy,cx,cy (pixels), got {text!r}")
    fx, fy, cx, cy = vals
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_camera_json(path: str | Path) -> Camera:
    """Intrinsics from a JSON file, in any of the usual layouts.

    Accepted: ``{"fx", "fy", "cx", "cy"[, "width", "height", "depth_scale"]}`` (BOP's
    dataset ``camera.json``), ``{"cam_K": [9 values][, "depth_scale"]}`` (BOP's per-image entry),
    ``{"K": 3x3 or 9 values}``, or a BOP ``scene_camera.json`` with exactly one image.
    """
    path = Path(path)
    d = read_json(path)
    if isinstance(d, dict) and len(d) == 1 and isinstance(next(iter(d.values())), dict) \
            and next(iter(d)).isdigit():
        d = next(iter(d.values()))  # a one-image scene_camera.json
    if not isinstance(d, dict):
        raise DataError(path, "expected a JSON object with fx, fy, cx, cy (or cam_K, or K)")
    try:
        if all(k in d for k in ("fx", "fy", "cx", "cy")):
            K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], np.float64)
        elif "cam_K" in d or "K" in d:
            K = np.asarray(d.get("cam_K", d.get("K")), np.float64).reshape(3, 3)
        else:
            raise DataError(path, f"no intrinsics: expected fx, fy, cx, cy (or cam_K, or K); keys: {sorted(d)}")
    except (TypeError, ValueError):
        raise DataError(path, "intrinsics must be numbers (fx, fy, cx, cy; cam_K or K: 9 values)") from None
    size = (int(d["width"]), int(d["height"])) if "width" in d and "height" in d else None
    scale = float(d["depth_scale"]) if "depth_scale" in d else None
    return Camera(K, scale, size, str(path))


# ------------------------------------------------------------------------------ input checks


def check_K(K: np.ndarray, shape: tuple[int, int], source="K", size: tuple[int, int] | None = None) -> np.ndarray:
    """``K (3x3)`` float64, consistent with an image of ``shape (H, W)``; error naming ``source``.

    Besides the core's checks (finite, fx, fy > 0, last row 0 0 1) the principal point must lie in
    the image: outside it, K belongs to another image size or its numbers are out of order.
    """
    try:
        K = validate_K(K)
    except InputError as e:
        raise input_error(source, str(e).split(": ", 1)[-1]) from None
    H, W = shape
    if size is not None and tuple(size) != (W, H):
        raise input_error(source, f"is for a {size[0]}x{size[1]} image, the image is {W}x{H}")
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx < W and 0 <= cy < H):
        raise input_error(source, f"principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {W}x{H} image; "
                                  f"expected fx,fy,cx,cy in pixels of this image")
    return K


def check_masks(masks: list[np.ndarray], shape: tuple[int, int], sources: list) -> list[np.ndarray]:
    """Masks as ``(HxW) bool``, each non-empty and of the image's size (errors name the mask)."""
    out = []
    H, W = shape
    for m, src in zip(masks, sources):
        a = np.asarray(m)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.shape != (H, W):
            got = f"{a.shape[1]}x{a.shape[0]}" if a.ndim == 2 else f"shape {a.shape}"
            raise input_error(src, f"mask is {got}, the image is {W}x{H}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise input_error(src, "non-finite values (NaN/inf) in a float mask")
        a = a.astype(bool)
        if not a.any():
            raise input_error(src, "empty mask (no non-zero pixel): nothing to estimate")
        out.append(a)
    return out


def check_depth(depth, shape: tuple[int, int], depth_scale: float, masks: list[np.ndarray], source="depth",
                scale_flag: str = "depth_scale") -> np.ndarray:
    """``depth * depth_scale`` as ``(HxW) float32`` mm, checked for size and a plausible scale.

    The scale test looks at the median valid depth inside the masks: outside
    :data:`PLAUSIBLE_DEPTH_MM` (20 mm .. 20 m) it cannot be millimetres of a visible object
    (metres passed with scale 1 give ~1 "mm"); the error suggests the scale that would fit.
    """
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ConfigError(f"{scale_flag} must be a positive number (mm per depth unit), got {depth_scale!r}")
    a = np.asarray(depth)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    H, W = shape
    if a.shape != (H, W):
        got = f"{a.shape[1]}x{a.shape[0]}" if a.ndim == 2 else f"shape {a.shape}"
        raise input_error(source, f"depth is {got}, the image is {W}x{H}")
    if a.dtype == bool or a.dtype.kind not in "uif":
        raise input_error(source, f"unsupported depth dtype {a.dtype} (expected integer or float values)")
    mm = a.astype(np.float64) * depth_scale
    valid = np.isfinite(mm) & (mm > 0)
    if not valid.any():
        raise input_error(source, "no valid depth pixel (all zero, negative or NaN)")
    inside = valid & np.logical_or.reduce(masks) if masks else valid
    sel = mm[inside] if inside.any() else mm[valid]
    med = float(np.median(sel))
    lo, hi = PLAUSIBLE_DEPTH_MM
    if not lo <= med <= hi:
        raw = med / depth_scale
        better = _round_scale(1000.0 / raw)  # the power of ten nearest to a 1 m median
        hint = ("is the depth in metres? " if med < lo and raw < 20 else "") + \
               f"{scale_flag} is mm per depth unit ({better:g} would give a median of {raw * better:.0f} mm)"
        raise input_error(source, f"median depth inside the mask{'s' if len(masks) > 1 else ''} is {med:.4g} mm "
                                  f"with {scale_flag} {depth_scale:g}, implausible for an RGB-D sensor "
                                  f"({lo:g} mm .. {hi / 1000:g} m); {hint}")
    return np.where(valid, mm, 0.0).astype(np.float32)


def _round_scale(s: float) -> float:
    """The nearest power of ten (depth scales are 1000, 1, 0.1, ...)."""
    return float(10.0 ** np.round(np.log10(s)))


# ------------------------------------------------------------------------------ pictures


def overlay_image(rgb: np.ndarray, mesh: Mesh, poses: list[np.ndarray], K: np.ndarray,
                  masks: list[np.ndarray] | None = None, fallbacks: list | None = None) -> np.ndarray:
    """The model's silhouette at each pose (``T_cam_from_obj (4x4)`` mm) outlined on ``rgb (HxWx3 uint8)``.

    The input masks, when given, are drawn thin in white first; estimates that are fallbacks are
    outlined in orange, the others in green.
    """
    from geo6dpose.render import Renderer  # OpenGL: see the module docstring

    H, W = rgb.shape[:2]
    img = rgb
    if masks:
        img = draw_contours(img, masks, [(255, 255, 255)] * len(masks), thickness=1)
    colors = [(255, 60, 60) if (fallbacks and fallbacks[i]) else (255, 230, 0) for i in range(len(poses))]
    d = mesh_diameter(mesh.vertices) if poses else 1.0
    z = max((float(T[2, 3]) for T in poses), default=1000.0)
    with Renderer(W, H, znear=min(10.0, 0.05 * d), zfar=max(10000.0, 2 * z + 10 * d)) as r:
        return pose_overlay(img, [mesh] * len(poses), list(poses), K, r, colors=colors)


# ------------------------------------------------------------------------------ an example scene


@dataclass(frozen=True)
class ExampleView:
    """A synthetic RGB-D view of one object with its ground truth.

    Attributes:
        rgb: (HxWx3) uint8.  depth: (HxW) float32 mm, sensor noise and holes, 0 = missing.
        mask: (HxW) bool visible mask.  K: (3x3).  T_cam_from_obj: (4x4) ground truth, mm.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_from_obj: np.ndarray


def render_example(mesh: Mesh, *, distance_mm: float = 500.0, elevation_deg: float = 50.0,
                   azimuth_deg: float = 30.0, width: int = 640, height: int = 480, focal_px: float = 600.0,
                   seed: int = 0) -> ExampleView:
    """The object resting on a textured table, seen from ``distance_mm`` by a 640x480 RGB-D camera.

    Colour with pixel noise, depth with structured-light noise (:class:`geo6dpose.datagen.synthetic.DepthNoise`),
    the visible mask (BOP's visibility test against the noise-free depth). Deterministic in ``seed``.
    """
    # torch (metrics, geometry) and OpenGL: see the module docstring
    from geo6dpose.bop.metrics import depth_to_distance, visib_mask_gt
    from geo6dpose.geometry import look_at_rotation, make_transform
    from geo6dpose.render import Renderer
    from geo6dpose.datagen.synthetic import DepthNoise, add_depth_noise, table_mesh

    rng = np.random.default_rng(seed)
    v = mesh.vertices
    d = mesh_diameter(v)
    # object lying on its largest face (lowest vertex on the table z = 0), turned about the vertical
    ang = rng.uniform(0, 2 * np.pi)
    Rz = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1.0]])
    ext = v.max(0) - v.min(0)
    thin = int(np.argmin(ext))
    R_rest = np.eye(3)[[(thin + 1) % 3, (thin + 2) % 3, thin]]  # thinnest axis -> world z
    if np.linalg.det(R_rest) < 0:
        R_rest[0] *= -1
    R_world_from_obj = Rz @ R_rest
    centre = 0.5 * (v.min(0) + v.max(0))
    vr = (v - centre) @ R_world_from_obj.T
    t_world = np.array([0.0, 0.0, -vr[:, 2].min()]) - R_world_from_obj @ centre  # resting on z = 0
    T_world_from_obj = make_transform(R_world_from_obj, t_world)
    el, az = np.deg2rad(elevation_deg), np.deg2rad(azimuth_deg)
    target = np.array([0.0, 0.0, 0.5 * ext[thin]])
    eye = target + distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    R = look_at_rotation(target - eye)
    T_cam_from_world = make_transform(R, -R @ eye)
    T = T_cam_from_world @ T_world_from_obj
    K = np.array([[focal_px, 0, 0.51 * width], [0, focal_px, 0.49 * height], [0, 0, 1.0]])
    table = table_mesh(rng, 8 * d)
    with Renderer(width, height, znear=min(10.0, 0.05 * d), zfar=max(10000.0, 4 * distance_mm)) as r:
        res = r.render([mesh, table], np.stack([T, T_cam_from_world]), K, supersample=2, bg_color=(90, 90, 90))
        alone = r.render([mesh], T[None], K, depth_only=True).depth
    depth = add_depth_noise(rng, res.depth, DepthNoise())
    rgb = np.clip(np.rint(res.rgb + rng.normal(0, 2.0, res.rgb.shape)), 0, 255).astype(np.uint8)
    mask = visib_mask_gt(depth_to_distance(res.depth, K), depth_to_distance(alone, K), 15.0)
    return ExampleView(rgb, depth, mask, K, T)


def camera_json(K: np.ndarray, width: int, height: int, depth_scale: float = 1.0) -> dict:
    """The camera JSON :func:`read_camera_json` reads (BOP's ``camera.json`` layout)."""
    return {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "width": int(width), "height": int(height), "depth_scale": float(depth_scale)}
