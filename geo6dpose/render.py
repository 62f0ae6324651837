"""Headless rendering of meshes at BOP poses: RGB, depth, instance masks and camera-frame XYZ.

Built on pyrender's offscreen renderer (EGL; Mesa llvmpipe on CPU-only machines). Everything is in
the BOP/OpenCV camera frame (x right, y down, z forward, mm); the conversion to OpenGL's camera
(y up, z backward) is done here, once.

Pixel convention -- BOP's, the default (``convention="bop_toolkit"``): bop_toolkit's renderers
hand ``K`` to OpenGL unchanged and OpenGL samples pixel ``i`` at window coordinate ``i + 0.5``, so
pixel ``u`` is covered iff ``K``-coordinate ``u + 0.5`` lies inside the surface's projection. BOP's
masks, ``scene_gt_info`` boxes and VSD renders follow it: LM-O's published ``bbox_visib`` are
reproduced exactly this way and not the other (``tests/test_real_lmo_render.py``). ``xyz`` is
back-projected from the same rays, so depth, masks and points agree with each other.

``convention="opencv"`` instead samples pixel ``u`` at the integer ``K``-coordinate ``u`` (OpenCV's
``projectPoints`` rounding): the principal point is shifted by 0.5 px before building the OpenGL
projection. Both are tested in ``tests/test_render.py``.

Passes:

* colour (skipped with ``depth_only``): pyrender's shading (Lambertian-like PBR material, metallic
  0, roughness 1, gamma 2.2 output), an ambient term plus one directional light shining along the
  optical axis from the camera, evaluated by geo6dpose's specialised copy of its formulas
  (``shaders/mesh.frag``, same pixels, ~3x faster on llvmpipe; see :class:`_GLRenderer`). With
  ``supersample = s`` it is drawn at ``s x`` resolution with ``K`` scaled the way
  :meth:`CameraIntrinsics.scaled` does (``u' = (u + 0.5) s - 0.5``), so the ``s x s`` block of
  sub-pixels of pixel ``u`` is centred on ``u``; blocks are averaged (area downsampling).
* geometry: always at the output resolution with multisampling off (pyrender's segmentation mode),
  so depth, instance and XYZ are exact point samples at pixel centres -- never blends of two
  surfaces, never shifted by a multisample pattern -- and mutually consistent. Each mesh is drawn
  in a unique flat colour that decodes to its index; the depth buffer gives the nearest surface,
  i.e. mutual occlusion.

The shims for pyrender 0.1.45 live below, in one place: ``np.infty`` (removed in numpy 2) and
an EGL ``delete`` that terminated the display shared by all renderers of the process.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import ConfigError
from geo6dpose.geometry import depth_to_points
from geo6dpose.mesh import Mesh

# pyrender picks its OpenGL platform at import time; EGL renders without a display.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import pyrender  # noqa: E402
import pyrender.renderer  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.shader_program import ShaderProgramCache  # noqa: E402

#: Directional light intensity that, with ``ambient=0.3``, renders a white surface facing the
#: camera at full white: pyrender's diffuse term is ``I (1 - F) c_diff / pi`` with
#: ``c_diff = 0.96 albedo`` and Fresnel ``F ~ 0.04`` at normal incidence.
DEFAULT_LIGHT_INTENSITY = 0.7 * np.pi / (0.96 * 0.96)
#: Colour of meshes with neither vertex colours nor texture (bop_toolkit's grey).
DEFAULT_GREY = 0.5
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: OpenCV camera <-> OpenGL camera
_MESH_CACHE_SIZE = 64
#: K-coordinate of the centre of pixel 0 under each pixel convention.
PIXEL_CONVENTIONS = {"opencv": 0.0, "bop_toolkit": 0.5}


def _patch_pyrender_for_numpy2() -> None:
    """Replace ``pyrender.Mesh.bounds`` (it uses ``np.infty``, gone in numpy 2) by an equivalent."""
    if hasattr(np, "infty"):
        return

    def bounds(self):
        if self._bounds is None:
            b = np.stack([p.bounds for p in self.primitives])  # (P x 2 x 3)
            self._bounds = np.stack([b[:, 0].min(0), b[:, 1].max(0)])
        return self._bounds

    pyrender.Mesh.bounds = property(bounds, doc="(2,3) float : axis-aligned bounds of the mesh.")


def _patch_pyrender_single_sample() -> None:
    """Render without pyrender's hard-wired 4x MSAA.

    pyrender always draws into a 4-sample framebuffer and resolves it on read-back. Resolving
    blends instance colours and depths along silhouettes (the geometry pass must be exact point
    samples) and costs 4x the rasterisation on llvmpipe; anti-aliasing of the colour pass is done
    by our own supersampling instead. Zero samples makes the "multisample" buffer an ordinary one.
    """
    import pyrender.renderer as pr
    from OpenGL import GL

    pr.glRenderbufferStorageMultisample = (
        lambda target, samples, fmt, w, h: GL.glRenderbufferStorageMultisample(target, 0, fmt, w, h))


def _patch_pyrender_egl_delete() -> None:
    """Closing one EGL renderer must not break the others.

    pyrender's ``EGLPlatform.delete_context`` calls ``eglTerminate`` on the default display, which
    every context of the process shares, so any other open renderer fails at its next
    ``eglMakeCurrent``. Destroy only the context; the display stays initialised.
    """
    if os.environ.get("PYOPENGL_PLATFORM") != "egl":
        return
    from pyrender.platforms.egl import EGLPlatform

    def delete_context(self):
        from OpenGL.EGL import eglDestroyContext

        if self._egl_display is not None and self._egl_context is not None:
            eglDestroyContext(self._egl_display, self._egl_context)
        self._egl_context = None
        self._egl_display = None

    EGLPlatform.delete_context = delete_context


_patch_pyrender_for_numpy2()
_patch_pyrender_egl_delete()
_patch_pyrender_single_sample()

#: geo6dpose's colour shader: pyrender's shading for the lights and materials drawn here.
COLOUR_SHADER = Path(__file__).with_name("shaders") / "mesh.frag"
_FRAMEBUFFER_FIELDS = ("_main_fb", "_main_cb", "_main_db", "_main_fb_ms", "_main_cb_ms", "_main_db_ms")
_FRAMEBUFFER_SIZES = 4  # framebuffers kept per renderer (onboarding uses two sizes)


class _ShaderCache(ShaderProgramCache):
    """pyrender's shader cache, with :data:`COLOUR_SHADER` in place of pyrender's ``mesh.frag``."""

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        if fragment_shader == "mesh.frag":
            fragment_shader = str(COLOUR_SHADER)  # an absolute path survives os.path.join
        return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)


class _GLRenderer(pyrender.renderer.Renderer):
    """pyrender's renderer with what makes hundreds of renders of one object cheap on llvmpipe.

    Same pixels as pyrender's (``tests/test_render.py`` compares them), from:

    * :data:`COLOUR_SHADER`: pyrender's shader evaluates its point- and spot-light loops and
      every material branch per fragment; the specialised one is ~3x faster on llvmpipe.
    * One framebuffer per image size (the last :data:`_FRAMEBUFFER_SIZES`): a template alternates
      a 420 px geometry pass and an 840 px supersampled colour pass, and pyrender deletes and
      re-creates its framebuffer at every change of size.
    * ``colour_only``: the colour pass reads back only RGB; pyrender also reads and linearises
      the depth buffer, which the geometry pass already gave.
    """

    def __init__(self, width: int, height: int):
        super().__init__(width, height)
        self._program_cache = _ShaderCache()
        self._framebuffers: OrderedDict[tuple, tuple] = OrderedDict()
        self.colour_only = False

    def _configure_main_framebuffer(self):
        dims = (self.viewport_width, self.viewport_height)
        if self._main_fb is not None and self._main_fb_dims != dims:
            self._framebuffers[self._main_fb_dims] = tuple(getattr(self, f) for f in _FRAMEBUFFER_FIELDS)
            cached = self._framebuffers.pop(dims, None)
            for f, v in zip(_FRAMEBUFFER_FIELDS, cached or (None,) * len(_FRAMEBUFFER_FIELDS)):
                setattr(self, f, v)
            self._main_fb_dims = dims if cached else (None, None)
            while len(self._framebuffers) >= _FRAMEBUFFER_SIZES:
                self._delete_cached(self._framebuffers.popitem(last=False)[1])
        super()._configure_main_framebuffer()

    def _delete_cached(self, fields: tuple) -> None:
        current = tuple(getattr(self, f) for f in _FRAMEBUFFER_FIELDS), self._main_fb_dims
        for f, v in zip(_FRAMEBUFFER_FIELDS, fields):
            setattr(self, f, v)
        self._delete_main_framebuffer()
        for f, v in zip(_FRAMEBUFFER_FIELDS, current[0]):
            setattr(self, f, v)
        self._main_fb_dims = current[1]

    def _read_main_framebuffer(self, scene, flags):
        if not self.colour_only or flags & (pyrender.RenderFlags.SEG | pyrender.RenderFlags.DEPTH_ONLY):
            return super()._read_main_framebuffer(scene, flags)
        # the "multisample" buffer has 0 samples (_patch_pyrender_single_sample): read it directly
        width, height = self._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
        buf = GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
        return np.flip(np.frombuffer(buf, np.uint8).reshape(height, width, 3), axis=0), None

    def delete(self):
        for fields in self._framebuffers.values():
            self._delete_cached(fields)
        self._framebuffers.clear()
        super().delete()


@dataclass
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: (HxWx3) uint8 (all zeros when rendered with ``depth_only``).
        depth: (HxW) float32 z in mm, 0 on background.
        instance: (HxW) int16 index into the rendered ``meshes`` of the visible surface, -1 on
            background.
        xyz: (HxWx3) float32 camera-frame points (mm), 0 on background.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    xyz: np.ndarray

    def mask(self, i: int) -> np.ndarray:
        """(HxW) bool visible mask of mesh ``i`` (occluded parts excluded)."""
        return self.instance == i


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Gamma-2.2 linearisation that pyrender's ``pow(c, 1/2.2)`` output inverts exactly."""
    return np.power(c, 2.2)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(Nx3)`` of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 0, vn / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))


def _to_pyrender(mesh: Mesh) -> pyrender.Mesh:
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.uint32)
    n = vertex_normals(v.astype(np.float64), f.astype(np.int64)).astype(np.float32)
    kw: dict = {}
    base = (1.0, 1.0, 1.0, 1.0)
    if mesh.uv is not None and mesh.texture is not None:
        # pyrender flips the image on upload, so uv keep the usual v-up (OpenGL/PLY) convention.
        kw["texcoord_0"] = np.asarray(mesh.uv, dtype=np.float32)
        texture = pyrender.Texture(source=np.ascontiguousarray(mesh.texture[..., :3]),
                                   source_channels="RGB")
    else:
        texture = None
        if mesh.vertex_colors is not None:
            rgb = srgb_to_linear(np.asarray(mesh.vertex_colors[:, :3], dtype=np.float32) / 255.0)
            kw["color_0"] = np.concatenate([rgb, np.ones((len(v), 1), np.float32)], 1)
        else:
            g = float(srgb_to_linear(np.float64(DEFAULT_GREY)))
            base = (g, g, g, 1.0)
    material = pyrender.MetallicRoughnessMaterial(
        metallicFactor=0.0, roughnessFactor=1.0, baseColorFactor=base,
        baseColorTexture=texture, doubleSided=True)
    prim = pyrender.Primitive(positions=v, normals=n, indices=f, material=material, **kw)
    return pyrender.Mesh([prim], name=mesh.name or None)


def _as_poses(T_cam_from_obj, n_meshes: int) -> np.ndarray:
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    if T.shape == (4, 4) and n_meshes == 1:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != n_meshes:
        raise ConfigError(f"render: expected {n_meshes} poses of shape 4x4 (one per mesh), "
                          f"got an array of shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ConfigError("render: T_cam_from_obj contains NaN or inf")
    return T


def _index_colors(n: int) -> np.ndarray:
    """(nx3) distinct uint8 colours; colour of mesh i encodes i + 1 (0 = background)."""
    code = np.arange(1, n + 1)
    return np.stack([code & 255, (code >> 8) & 255, (code >> 16) & 255], 1).astype(np.uint8)


def _decode_index(seg: np.ndarray) -> np.ndarray:
    s = seg.astype(np.int32)
    return (s[..., 0] | (s[..., 1] << 8) | (s[..., 2] << 16)) - 1


class Renderer:
    """A reusable offscreen renderer (creating the OpenGL context is the slow part).

    Args:
        width, height: default image size; :meth:`render` may ask for another (resized on demand).
        znear, zfar: clipping planes in mm (surfaces outside [znear, zfar] are not drawn).
        convention: ``"opencv"`` (pixel centres at integer ``K``-coordinates) or ``"bop_toolkit"``
            (centres at ``K``-coordinates + 0.5, as BOP's own renders); see the module docstring.
        stock_pyrender: draw with pyrender's own renderer and shader instead of
            :class:`_GLRenderer` (same pixels, slower): the reference that the tests and
            ``make bench`` compare against.
    """

    def __init__(self, width: int, height: int, *, znear: float = 10.0, zfar: float = 10000.0,
                 convention: str = "bop_toolkit", stock_pyrender: bool = False):
        if width <= 0 or height <= 0:
            raise ConfigError(f"Renderer: invalid image size {width}x{height}")
        if not 0 < znear < zfar:
            raise ConfigError(f"Renderer: need 0 < znear < zfar, got znear={znear}, zfar={zfar}")
        if convention not in PIXEL_CONVENTIONS:
            raise ConfigError(f"Renderer: unknown convention {convention!r} "
                              f"(choose from {sorted(PIXEL_CONVENTIONS)})")
        self.convention = convention
        self.width, self.height = int(width), int(height)
        self.znear, self.zfar = float(znear), float(zfar)
        self._gl = pyrender.OffscreenRenderer(self.width, self.height)
        if not stock_pyrender:
            self._gl._renderer = _GLRenderer(self.width, self.height)  # its context is current
        self._meshes: OrderedDict[int, tuple[Mesh, pyrender.Mesh]] = OrderedDict()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def release_context(self) -> None:
        """Detach the OpenGL context from the calling thread.

        A context is current in at most one thread; :meth:`render` makes it current in the
        calling thread, so after this another thread may render with this renderer (one thread
        at a time; e.g. a render-ahead thread during onboarding).
        """
        if self._gl is None:
            return
        platform = self._gl._platform
        if os.environ.get("PYOPENGL_PLATFORM") == "egl":  # pyrender's EGL make_uncurrent is a no-op
            from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

            eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
        else:
            platform.make_uncurrent()

    def close(self) -> None:
        """Release the OpenGL context (the renderer cannot be used afterwards)."""
        if self._gl is not None:
            self._gl.delete()
            self._gl = None
            self._meshes.clear()

    def _pyrender_mesh(self, mesh: Mesh) -> pyrender.Mesh:
        # Keyed by identity (a Mesh holds arrays, so it is not hashable); the cached entry keeps
        # the Mesh alive, so its id cannot be reused while cached. GPU buffers stay uploaded
        # between renders of the same meshes (e.g. hundreds of templates of one object).
        key = id(mesh)
        hit = self._meshes.get(key)
        if hit is not None and hit[0] is mesh:
            self._meshes.move_to_end(key)
            return hit[1]
        pm = _to_pyrender(mesh)
        self._meshes[key] = (mesh, pm)
        if len(self._meshes) > _MESH_CACHE_SIZE:
            self._meshes.popitem(last=False)
        return pm

    def _camera_node(self, K: np.ndarray) -> pyrender.Node:
        # +0.5: OpenGL window coordinate i + 0.5 (where pixel i is sampled) is K-coordinate i.
        cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5,
                                        cy=K[1, 2] + 0.5, znear=self.znear, zfar=self.zfar)
        # The scene's world frame is the OpenCV camera frame; the node pose maps GL camera -> it.
        return pyrender.Node(camera=cam, matrix=_GL_FROM_CV)

    def _draw(self, scene: pyrender.Scene, width: int, height: int, flags, seg=None):
        self._gl.viewport_width, self._gl.viewport_height = width, height
        return self._gl.render(scene, flags=flags, seg_node_map=seg)

    def render(self, meshes: Sequence[Mesh], T_cam_from_obj, K, *, width: int | None = None,
               height: int | None = None, ambient: float = 0.3,
               light_intensity: float = DEFAULT_LIGHT_INTENSITY, supersample: int = 1,
               bg_color: Sequence[int] = (0, 0, 0), depth_only: bool = False) -> RenderResult:
        """Render ``meshes`` at poses ``T_cam_from_obj`` with intrinsics ``K``.

        Args:
            meshes: M meshes (object frame, mm). The same Mesh object may appear several times.
            T_cam_from_obj: (Mx4x4) array or list of M (4x4) poses (a single 4x4 when M = 1).
            K: (3x3) intrinsics of the output image.
            width, height: output size (default: the renderer's).
            ambient: ambient light (linear units; 1 with ``light_intensity=0`` renders albedo).
            light_intensity: directional light along the optical axis.
            supersample: integer factor s >= 1 of the colour pass (see module docstring).
            bg_color: background RGB, 0-255.
            depth_only: skip the colour pass (``rgb`` is then all zeros).
        """
        if self._gl is None:
            raise ConfigError("Renderer.render: the renderer was closed")
        meshes = list(meshes)
        T = _as_poses(T_cam_from_obj, len(meshes))
        W = self.width if width is None else int(width)
        H = self.height if height is None else int(height)
        K = CameraIntrinsics(K, W, H).K.copy()  # validates K and the size
        # bop_toolkit's sampling = OpenCV sampling of a camera whose principal point is 0.5 px less.
        K[:2, 2] -= PIXEL_CONVENTIONS[self.convention]
        cam = CameraIntrinsics(K, W, H)
        if int(supersample) != supersample or supersample < 1:
            raise ConfigError(f"render: supersample must be an integer >= 1, got {supersample}")
        s = int(supersample)
        bg = np.asarray(bg_color, dtype=np.float64).reshape(3) / 255.0

        pms = [self._pyrender_mesh(m) for m in meshes]
        scene = pyrender.Scene(bg_color=np.append(bg, 1.0), ambient_light=np.full(3, ambient))
        nodes = [scene.add(pm, pose=T_i) for pm, T_i in zip(pms, T)]

        # Geometry pass at output resolution: exact centre samples (see module docstring).
        scene.add_node(self._camera_node(cam.K))
        seg_map = dict(zip(nodes, _index_colors(len(nodes))))
        seg, depth = self._draw(scene, W, H, pyrender.RenderFlags.SEG
                                | pyrender.RenderFlags.SKIP_CULL_FACES, seg_map)
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        instance = np.where(depth > 0, _decode_index(seg), -1).astype(np.int16)

        if depth_only:
            rgb = np.zeros((H, W, 3), np.uint8)
        else:
            scene.remove_node(scene.main_camera_node)
            cam_s = cam.scaled(s) if s > 1 else cam
            cam_node = self._camera_node(cam_s.K)
            scene.add_node(cam_node)
            if light_intensity > 0:
                light = pyrender.DirectionalLight(color=np.ones(3), intensity=light_intensity)
                scene.add(light, pose=_GL_FROM_CV)  # at the camera, shining along +z (OpenCV)
            gl = self._gl._renderer
            gl.colour_only = True  # _GLRenderer then reads back RGB only; pyrender's own ignores it
            try:
                rgb, _ = self._draw(scene, W * s, H * s, pyrender.RenderFlags.SKIP_CULL_FACES)
            finally:
                gl.colour_only = False
            if s > 1:
                # INTER_AREA at an integer factor is the exact s x s block mean (rounded)
                rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
            rgb = np.ascontiguousarray(rgb)
        xyz = depth_to_points(depth, cam.K.astype(np.float32)).astype(np.float32)
        return RenderResult(rgb=rgb, depth=depth, instance=instance, xyz=xyz)


_SHARED: Renderer | None = None


def shared_renderer(width: int, height: int) -> Renderer:
    """A process-wide :class:`Renderer` (created once, resized per call)."""
    global _SHARED
    if _SHARED is None:
        _SHARED = Renderer(width, height)
    return _SHARED


def render_depth(mesh: Mesh, T_cam_from_obj, K, width: int, height: int) -> np.ndarray:
    """(HxW) float32 depth (mm, 0 = background) of one mesh, using the shared renderer."""
    r = shared_renderer(width, height)
    return r.render([mesh], T_cam_from_obj, K, width=width, height=height, depth_only=True).depth
