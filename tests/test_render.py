"""Renderer against independent oracles: pixel-centre rule, analytic ray casting, per-mesh
depth minimum (occlusion), Lambert's law, texture lookup."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geo6dpose.errors import ConfigError, Geo6DError
from geo6dpose.geometry import depth_to_points, invert_transform, transform_points
from geo6dpose.mesh import Mesh, load_ply
from geo6dpose.render import Renderer, render_depth

W, H = 160, 120
K = np.array([[150.0, 0.0, 79.3], [0.0, 155.0, 60.6], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def renderer():
    with Renderer(W, H, convention="opencv") as r:
        yield r


def pose(R=np.eye(3), t=(0.0, 0.0, 500.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def polygon_mesh(xy: np.ndarray, color=(255, 255, 255)) -> Mesh:
    """A convex polygon (Nx2, mm) in the object plane z = 0, normal towards -z (the camera)."""
    v = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
    f = np.array([[0, i + 1, i] for i in range(1, len(xy) - 1)])
    return Mesh(v, f, np.tile(np.array(color, np.uint8), (len(v), 1)))


def sphere(radius: float, color=(200, 120, 40)) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces),
                np.tile(np.array(color, np.uint8), (len(s.vertices), 1)))


def pixel_grid(w=W, h=H) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([u, v], -1).astype(np.float64)


# ---------------------------------------------------------------------------- pixel convention

@pytest.mark.parametrize("supersample", [1, 3])
def test_pixel_centre_rule_on_a_triangle(renderer, supersample):
    """Pixel (u, v) is covered iff its centre -- integer K-coordinates -- is inside the projection."""
    z = 700.0
    tri_px = np.array([[20.3, 10.7], [140.6, 35.2], [55.8, 108.4]])  # projected corners (px)
    xy = (tri_px - K[:2, 2]) / np.diag(K)[:2] * z
    res = renderer.render([polygon_mesh(xy)], pose(t=(0, 0, z)), K, supersample=supersample)
    p = pixel_grid()

    def side(a, b):  # > 0 inside for this (clockwise in image) winding
        return (b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0])

    s = [side(tri_px[i], tri_px[(i + 1) % 3]) for i in range(3)]
    s = [si if (s[0] > 0).sum() >= (s[0] < 0).sum() else -si for si in s]
    lengths = [np.linalg.norm(tri_px[(i + 1) % 3] - tri_px[i]) for i in range(3)]
    inside = np.all([si > 0 for si in s], 0)
    near_edge = np.any([np.abs(si) / li < 1e-3 for si, li in zip(s, lengths)], 0)
    got = res.mask(0)
    assert inside.sum() > 3000
    assert not np.any((got != inside) & ~near_edge)


def test_pixel_centre_rule_on_axis_aligned_edges(renderer):
    """Edges at u = 40.3 and v = 30.3: first covered column/row is 41/31 (the half-pixel-shifted
    rule of bop_toolkit, centres at u + 0.5, covers column 40 and row 30)."""
    z = 1000.0
    u0, v0, u1, v1 = 40.3, 30.3, 120.7, 90.7
    x0, x1 = (np.array([u0, u1]) - K[0, 2]) / K[0, 0] * z
    y0, y1 = (np.array([v0, v1]) - K[1, 2]) / K[1, 1] * z
    m = polygon_mesh(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    mask = renderer.render([m], pose(t=(0, 0, z)), K).mask(0)
    cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
    assert (cols[0], cols[-1], rows[0], rows[-1]) == (41, 120, 31, 90)
    assert mask[31:91, 41:121].all()
    # bop_toolkit's renderers sample pixel i at K-coordinate i + 0.5.
    with Renderer(W, H, convention="bop_toolkit") as bt:
        res = bt.render([m], pose(t=(0, 0, z)), K)
    mask = res.mask(0)
    cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
    assert (cols[0], cols[-1], rows[0], rows[-1]) == (40, 120, 30, 90)
    fg = res.depth > 0  # xyz follow the shifted rays: x = (u + 0.5 - cx) z / fx
    u = np.nonzero(fg)[1]
    np.testing.assert_allclose(res.xyz[fg][:, 0], (u + 0.5 - K[0, 2]) / K[0, 0] * z, atol=1e-2)
    with pytest.raises(ConfigError, match="convention"):
        Renderer(W, H, convention="opengl")


def test_supersample_keeps_geometry_and_blends_edges(renderer):
    z = 1000.0
    u0 = 40.25  # pixel 40 spans [39.5, 40.5): 25 % of it is covered
    x0 = (u0 - K[0, 2]) / K[0, 0] * z
    m = polygon_mesh(np.array([[x0, -2000], [2000, -2000], [2000, 2000], [x0, 2000]]))
    r1 = renderer.render([m], pose(t=(0, 0, z)), K, ambient=1.0, light_intensity=0.0)
    r4 = renderer.render([m], pose(t=(0, 0, z)), K, ambient=1.0, light_intensity=0.0,
                         supersample=4)
    np.testing.assert_array_equal(r1.depth, r4.depth)
    np.testing.assert_array_equal(r1.instance, r4.instance)
    assert (r4.rgb[:, 41:] == 255).all() and (r4.rgb[:, :39] == 0).all()
    edge = r4.rgb[:, 40].astype(float) / 255.0  # 4 x 4 sub-pixels, each with 4x MSAA
    assert np.all(np.abs(edge - 0.25) < 0.1)


# ---------------------------------------------------------------------------- depth and xyz

def ray_cast_sphere(centre: np.ndarray, radius: float, K: np.ndarray, w: int, h: int):
    """Analytic depth (HxW, 0 = miss) of a sphere seen through pixel centres."""
    d = np.concatenate([(pixel_grid(w, h) - K[:2, 2]) / np.diag(K)[:2], np.ones((h, w, 1))], -1)
    a = (d * d).sum(-1)
    b = -2 * (d @ centre)
    c = centre @ centre - radius ** 2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where(disc > 0, t, 0.0)  # d_z = 1, so the ray parameter is the depth


def test_sphere_depth_matches_ray_casting():
    w, h = 320, 240
    K2 = np.array([[300.0, 0, 161.2], [0, 300.0, 118.9], [0, 0, 1]])
    centre, radius = np.array([15.0, -10.0, 600.0]), 60.0
    with Renderer(w, h, convention="opencv") as r:
        res = r.render([sphere(radius)], pose(t=centre), K2)
    ref = ray_cast_sphere(centre, radius, K2, w, h)
    both = (res.depth > 0) & (ref > 0)
    err = np.abs(res.depth[both] - ref[both])
    assert err.mean() < 0.05 and np.percentile(err, 99) < 0.5
    # Masks differ only on the silhouette (the icosphere is inscribed in the sphere).
    assert ((res.depth > 0) ^ (ref > 0)).sum() < 0.03 * (ref > 0).sum()


def test_xyz_is_backprojected_depth_on_the_surface(renderer):
    centre, radius = np.array([-20.0, 5.0, 450.0]), 50.0
    res = renderer.render([sphere(radius)], pose(t=centre), K)
    np.testing.assert_allclose(res.xyz, depth_to_points(res.depth, K), atol=1e-3)
    fg = res.depth > 0
    assert (res.xyz[~fg] == 0).all()
    r = np.linalg.norm(res.xyz[fg] - centre, axis=-1)
    assert np.abs(r - radius).max() < 0.3
    assert res.rgb.dtype == np.uint8 and res.depth.dtype == np.float32
    assert res.instance.dtype == np.int16 and res.xyz.dtype == np.float32


def test_mutual_occlusion_is_the_per_pixel_depth_minimum(renderer):
    """Three interpenetrating objects: each pixel shows the nearest one (oracle: render alone)."""
    meshes = [sphere(60.0), sphere(45.0, (20, 200, 20)), polygon_mesh(
        np.array([[-200.0, -150], [200, -150], [200, 150], [-200, 150]]), (90, 90, 255))]
    poses = [pose(t=(-25, 0, 520)), pose(t=(30, 10, 480)),
             pose(Rotation.from_euler("x", 30, degrees=True).as_matrix(), (0, 0, 560))]
    res = renderer.render(meshes, np.stack(poses), K)
    alone = np.stack([renderer.render([m], T, K, depth_only=True).depth for m, T in zip(meshes, poses)])
    alone = np.where(alone > 0, alone, np.inf)
    nearest = np.where(np.isfinite(alone.min(0)), alone.argmin(0), -1)
    np.testing.assert_array_equal(res.instance, nearest)
    np.testing.assert_allclose(res.depth, np.where(nearest >= 0, alone.min(0), 0), atol=1e-3)
    assert all(res.mask(i).sum() > 200 for i in range(3))
    # The same mesh object twice is two instances.
    twice = renderer.render([meshes[0], meshes[0]], [poses[0], poses[1]], K)
    assert twice.mask(0).sum() > 0 and twice.mask(1).sum() > 0


# ---------------------------------------------------------------------------- colour

def test_vertex_colours_are_albedo_and_shading_follows_lambert(renderer):
    quad = np.array([[-300.0, -300], [300, -300], [300, 300], [-300, 300]])
    color = (255, 128, 30)
    flat = renderer.render([polygon_mesh(quad, color)], pose(), K, ambient=1.0, light_intensity=0)
    np.testing.assert_allclose(flat.rgb[H // 2, W // 2], color, atol=1)
    white = polygon_mesh(quad)
    front = renderer.render([white], pose(), K)
    assert (front.rgb[H // 2, W // 2] >= 250).all()  # ambient 0.3 + light 0.7 = 1 facing the camera
    for angle in (40.0, 60.0, 75.0):
        R = Rotation.from_euler("y", angle, degrees=True).as_matrix()
        res = renderer.render([white], pose(R), K)
        expected = 255 * (0.3 + 0.7 * np.cos(np.deg2rad(angle))) ** (1 / 2.2)  # gamma-2.2 output
        assert abs(float(res.rgb[H // 2, W // 2, 0]) - expected) < 6
    small = polygon_mesh(quad / 10)
    dark = renderer.render([small], pose(), K, ambient=0.0, light_intensity=0.0, bg_color=(0, 0, 255))
    assert (dark.rgb[H // 2, W // 2] == 0).all() and tuple(dark.rgb[0, 0]) == (0, 0, 255)


def test_uv_texture_orientation(renderer):
    """Texture image row 0 (top) maps to uv v = 1, as in PLY/OpenGL; colours come out unchanged."""
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32, :32] = (255, 0, 0)      # top-left
    tex[:32, 32:] = (0, 255, 0)      # top-right
    tex[32:, :32] = (0, 0, 255)      # bottom-left
    tex[32:, 32:] = (255, 255, 255)  # bottom-right
    s = 100.0  # camera y points down: object y = -s is the top of the image
    v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]])
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    m = Mesh(v, np.array([[0, 2, 1], [0, 3, 2]]), uv=uv, texture=tex)
    res = renderer.render([m], pose(), K, ambient=1.0, light_intensity=0.0)
    u0, v0 = K[0, 2], K[1, 2]
    d = 0.5 * s / 500 * K[0, 0]
    for (du, dv), c in {(-1, -1): tex[0, 0], (1, -1): tex[0, -1], (-1, 1): tex[-1, 0],
                        (1, 1): tex[-1, -1]}.items():
        got = res.rgb[int(round(v0 + dv * d)), int(round(u0 + du * d))]
        np.testing.assert_allclose(got, c, atol=2)


def test_textured_hope_model(shared_data):
    """Rendered albedo vs the texture looked up at the uv of the nearest vertex of each pixel's
    3D point; the v-flipped lookup must be much worse."""
    m = load_ply(shared_data / "models_textured" / "hope_obj2" / "hope_000002.ply")
    assert m.uv is not None and m.texture is not None
    w, h = 320, 320
    K3 = np.array([[400.0, 0, 159.5], [0, 400.0, 159.5], [0, 0, 1]])
    T = pose(Rotation.from_euler("xyz", [100, 20, 30], degrees=True).as_matrix(), (0, 0, 400))
    with Renderer(w, h, convention="opencv") as r:
        res = r.render([m], T, K3, ambient=1.0, light_intensity=0.0, supersample=2)
    fg = res.depth > 0
    assert fg.sum() > 5000
    pts = transform_points(invert_transform(T), res.xyz[fg].astype(np.float64))
    _, idx = cKDTree(m.vertices).query(pts)
    uv = m.uv[idx]
    th, tw = m.texture.shape[:2]

    def lookup(v_img):
        rows = np.clip((v_img * th).astype(int), 0, th - 1)
        cols = np.clip((uv[:, 0] * tw).astype(int), 0, tw - 1)
        return m.texture[rows, cols].astype(float)

    got = res.rgb[fg].astype(float)
    err = np.median(np.abs(got - lookup(1.0 - uv[:, 1])))
    err_flipped = np.median(np.abs(got - lookup(uv[:, 1])))
    assert err < 12 and err_flipped > 2 * err
    assert got.std(0).mean() > 20  # a real texture, not a flat colour


# ---------------------------------------------------------------------------- API

def test_api_sizes_lists_depth_only_and_errors(renderer):
    m = sphere(40.0)
    T = pose()
    full = renderer.render([m], [T], K)
    d_only = renderer.render([m], T[None], K, depth_only=True)
    np.testing.assert_array_equal(full.depth, d_only.depth)
    assert (d_only.rgb == 0).all() and d_only.rgb.shape == (H, W, 3)
    with Renderer(W, H) as default:  # render_depth uses the default (BOP) convention
        np.testing.assert_array_equal(render_depth(m, T, K, W, H), default.render([m], T[None], K).depth)
    big = renderer.render([m], T, K * [[2], [2], [1]], width=2 * W, height=2 * H)
    assert big.depth.shape == (2 * H, 2 * W) and big.rgb.shape == (2 * H, 2 * W, 3)
    assert renderer.render([m], T, K).depth.shape == (H, W)
    empty = renderer.render([], np.zeros((0, 4, 4)), K)
    assert (empty.instance == -1).all() and (empty.depth == 0).all()
    behind = renderer.render([m], pose(t=(0, 0, 20000.0)), K)  # beyond zfar
    assert (behind.depth == 0).all()
    with pytest.raises(ConfigError, match="2 poses"):
        renderer.render([m, m], [T], K)
    with pytest.raises(ConfigError, match="supersample"):
        renderer.render([m], T, K, supersample=0)
    with pytest.raises(Geo6DError):
        renderer.render([m], T, np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="NaN"):
        renderer.render([m], T * np.nan, K)


def test_numpy2_shim_makes_pyrender_bounds_work():
    import pyrender

    pts = np.array([[0.0, 1, 2], [3, -4, 5], [-6, 7, 8]])
    mesh = pyrender.Mesh([pyrender.Primitive(positions=pts, indices=np.array([[0, 1, 2]]))])
    np.testing.assert_allclose(mesh.bounds, [pts.min(0), pts.max(0)])
    scene = pyrender.Scene()
    scene.add(mesh, pose=pose(t=(10, 0, 0)))
    np.testing.assert_allclose(scene.bounds, [pts.min(0) + [10, 0, 0], pts.max(0) + [10, 0, 0]])
    assert not hasattr(np, "infty")  # the shim patches pyrender, not numpy


def test_renderer_moves_between_threads_after_release():
    """``release_context`` lets another thread render (the onboarding render-ahead thread), and
    the first thread renders again afterwards; each thread gets the same image."""
    import threading

    ball = sphere(60.0)
    with Renderer(W, H, convention="opencv") as r:
        here = r.render([ball], pose(), K, supersample=2)
        r.release_context()
        out, errors = {}, []

        def other():
            try:
                out["rgb"] = r.render([ball], pose(), K, supersample=2).rgb
            except Exception as e:  # reported below: pytest does not see thread exceptions
                errors.append(e)
            finally:
                r.release_context()

        t = threading.Thread(target=other)
        t.start()
        t.join()
        assert not errors, errors
        assert np.array_equal(out["rgb"], here.rgb) and here.mask(0).sum() > 1000
        assert np.array_equal(r.render([ball], pose(), K, supersample=2).rgb, here.rgb)


# ---------------------------------------------------------------------------- against stock pyrender

def _scenes(shared_data):
    """(name, meshes, poses, K, width, height, render kwargs): vertex colours, texture, grey,
    two meshes occluding each other, ambient only, coloured background, 1x and 3x."""
    lmo = load_ply(shared_data / "bop" / "lmo" / "models" / "obj_000005.ply")
    hope = load_ply(shared_data / "models_textured" / "hope_obj2" / "hope_000002.ply")
    ball = sphere(60.0)
    grey = Mesh(ball.vertices, ball.faces)
    R = Rotation.from_euler("xyz", [100, 20, 30], degrees=True).as_matrix()
    K4 = np.array([[560.0, 0, 209.5], [0, 560.0, 209.5], [0, 0, 1]])
    return [
        ("vertex colours 2x", [lmo], [pose(R, (0, 0, 600))], K4, 420, 420, {"supersample": 2}),
        ("texture 2x", [hope], [pose(R, (0, 0, 500))], K4, 420, 420, {"supersample": 2}),
        ("grey, two meshes, 1x", [grey, ball], [pose(t=(20, 0, 500)), pose(t=(-40, 10, 560))], K, W, H, {}),
        ("ambient only, background 3x", [lmo], [pose(R.T, (10, -5, 700))], K, W, H,
         {"supersample": 3, "ambient": 1.0, "light_intensity": 0.0, "bg_color": (30, 60, 90)}),
    ]


def test_colour_shader_gives_pyrenders_pixels(shared_data):
    """geo6dpose's colour shader, framebuffer cache and colour-only read-back change no pixel of
    any output against pyrender's own renderer."""
    scenes = _scenes(shared_data)
    with Renderer(W, H) as ours, Renderer(W, H, stock_pyrender=True) as stock:
        for name, meshes, T, K_, w, h, kw in scenes:
            a = ours.render(meshes, T, K_, width=w, height=h, **kw)
            b = stock.render(meshes, T, K_, width=w, height=h, **kw)
            assert (a.depth > 0).sum() > 500, name
            assert not isinstance(stock._gl._renderer, type(ours._gl._renderer))
            for field in ("rgb", "depth", "instance", "xyz"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name}: {field}")


def test_framebuffer_cache_across_many_sizes():
    """Renders cycling through more sizes than the framebuffer cache keeps equal fresh renders."""
    ball = sphere(60.0)
    sizes = [(W, H), (2 * W, 2 * H), (W + 8, H), (W, H + 16), (3 * W, 3 * H), (W, H)]
    with Renderer(W, H) as r:
        first = {}
        for rep in range(2):
            for w, h in sizes:
                Kx = K.copy()
                Kx[:2] *= [[w / W], [h / H]]
                res = r.render([ball], pose(), Kx, width=w, height=h, supersample=2)
                if rep == 0:
                    with Renderer(w, h) as fresh:
                        first[(w, h)] = fresh.render([ball], pose(), Kx, supersample=2)
                ref = first[(w, h)]
                np.testing.assert_array_equal(res.rgb, ref.rgb)
                np.testing.assert_array_equal(res.depth, ref.depth)
        assert len(r._gl._renderer._framebuffers) < 4
