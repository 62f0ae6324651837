"""Object models: a small typed record that the renderer, onboarding and metrics all share."""
from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geo6dpose.errors import DataError


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in the object frame, millimetres.

    Attributes:
        vertices: (Nx3) float64, mm.
        faces: (Fx3) int64.
        vertex_colors: (Nx3) uint8 RGB or None.
        uv: (Nx2) float texture coordinates or None.
        texture: (HxWx3) uint8 texture image or None (used with ``uv``).
        name: for messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    name: str = ""

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices (mm) -- what BOP's models_info calls diameter."""
        return mesh_diameter(self.vertices)


def mesh_diameter(vertices: np.ndarray, chunk: int = 2048) -> float:
    """Largest distance between two vertices ``(Nx3)`` (BOP's diameter), memory-bounded.

    The maximum is attained on the convex hull; the pairwise distances of the hull vertices are
    taken in chunks of ``chunk`` rows, so a CAD model with a large hull does not need an N^2 array.
    """
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import cdist

    v = np.asarray(vertices, np.float64)
    try:
        hull = v[ConvexHull(v).vertices]
    except Exception:  # flat or degenerate meshes (qhull refuses them): all vertices
        hull = v
    return float(max(cdist(hull[i:i + chunk], hull).max() for i in range(0, len(hull), chunk)))


def load_ply(path: str | Path) -> Mesh:
    """Read a PLY model (BOP models: mm, per-vertex colour or uv + texture file next to it)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "model file not found")
    try:
        with _quiet_trimesh():
            tm = trimesh.load(path, process=False, force="mesh")
        vis = tm.visual
        vertices, faces = np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64)
    except Exception as e:  # trimesh raises many types, with multi-line messages, on corrupt files
        raise DataError(path, f"cannot read mesh ({type(e).__name__}: {_one_line(e)})") from None
    if len(vertices) == 0 or len(faces) == 0:
        raise DataError(path, "mesh has no vertices or no faces")
    if not np.isfinite(vertices).all():
        raise DataError(path, f"{int((~np.isfinite(vertices).any(1)).sum())} vertices are NaN or infinite")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise DataError(path, f"faces must be triangles indexing the {len(vertices)} vertices "
                              f"(got shape {faces.shape}, indices {faces.min()}..{faces.max()})")
    colors = uv = tex = None
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
        # A PLY names its texture in a header comment ("comment TextureFile x.png", as BOP writes
        # it). The image is read here, not taken from trimesh: trimesh logs a failed image load
        # and substitutes a 2x2 default, which would render as a flat colour without a word.
        is_ply = path.suffix.lower() == ".ply"
        name = _ply_texture_file(path) if is_ply else None
        png = path.parent / name if name else path.with_suffix(".png")
        img = getattr(getattr(vis, "material", None), "image", None)
        if not is_ply and img is not None:  # e.g. an OBJ's material: trimesh's reader
            try:
                tex = np.asarray(img.convert("RGB"))
            except Exception as e:  # PIL decodes lazily: a broken texture fails here
                raise DataError(path, f"cannot read its texture image ({_one_line(e)})") from None
        elif name or png.is_file():
            import cv2

            from geo6dpose.io import read_image

            tex = cv2.cvtColor(read_image(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        if tex is not None:
            uv = np.asarray(vis.uv, dtype=np.float64)
        if uv is not None and (len(uv) != len(vertices) or not np.isfinite(uv).all()):
            raise DataError(path, f"texture coordinates: {len(uv)} for {len(vertices)} vertices, or not finite")
    elif getattr(vis, "kind", None) == "vertex":
        colors = np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8)
    return Mesh(vertices, faces, colors, uv, tex, path.stem)


def _ply_texture_file(path: Path) -> str | None:
    """The file named by a ``comment TextureFile`` line of a PLY header, or None."""
    with open(path, "rb") as f:
        header = f.read(1 << 16).split(b"end_header", 1)[0]
    for line in header.decode("latin-1").splitlines():
        words = line.split()
        if len(words) >= 3 and words[0] == "comment" and words[1] == "TextureFile":
            return " ".join(words[2:])
    return None


@contextmanager
def _quiet_trimesh():
    """Silence trimesh's logged tracebacks while loading: its failures are reported as DataError."""
    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _one_line(e: Exception, limit: int = 200) -> str:
    text = " ".join(str(e).split()) or "no details"
    return text if len(text) <= limit else text[:limit - 3] + "..."
