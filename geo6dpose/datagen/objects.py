"""The objects of the synthetic scenes: procedural textured meshes and BOP model folders.

* :func:`procedural_objects` -- boxes, cylinders and a torus with distinct procedural textures
  (uv atlas), built here, so the whole pipeline runs with no downloaded data;
* :func:`load_models_dir` -- any folder of PLY models (a BOP ``models/`` folder, or the textured
  HOPE model); :func:`write_models` writes one (``obj_XXXXXX.ply`` + ``models_info.json``).
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from geo6dpose.errors import ConfigError, DataError
from geo6dpose.io import atomic_write_bytes, read_json, write_json, write_png
from geo6dpose.mesh import Mesh, load_ply


# ------------------------------------------------------------------------------ procedural objects


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A (size x size x 3) uint8 texture: smooth colour field, blobs, bars and stripes."""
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
    from geo6dpose.render import vertex_normals  # pyrender and OpenGL: only where a PLY is written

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
