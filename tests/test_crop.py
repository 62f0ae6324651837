import warnings

import numpy as np
import pytest

from geo6dpose.config import BackboneConfig
from geo6dpose.features.backbones import CROP_PATCH_PX
from geo6dpose.features.patches import patch_centres
from geo6dpose.geometry import project
from geo6dpose.inference.crop import (BOX_FRACTION, MIN_FOCAL_FRACTION, PATCH_DEPTH_SAMPLES, PATCH_DEPTH_SPAN,
                                      CropCamera, _image_pixels, crop_camera, mask_box, rotation_onto,
                                      scene_cloud, scene_patch_points, valid_depth, warp)

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])


def _disk_mask(cx, cy, r, H=480, W=640):
    v, u = np.mgrid[:H, :W]
    return (u - cx) ** 2 + (v - cy) ** 2 < r**2


@pytest.mark.parametrize("cx,cy", [(320, 240), (40, 30), (630, 470)])
def test_crop_homography_is_the_virtual_camera(cx, cy, rng):
    mask = _disk_mask(cx, cy, 25)
    depth = np.full(mask.shape, 800.0, np.float32)
    crop = crop_camera(K, mask, depth, diameter=100.0, object_px=336.0, size=420)
    X = rng.uniform([-200, -200, 500], [200, 200, 1200], (50, 3))
    uv_img = project(K, X)
    uv_crop = project(crop.K_crop, X @ crop.R_crop_from_cam.T)
    h = np.c_[uv_img, np.ones(50)] @ crop.H_crop_from_image.T
    assert np.allclose(h[:, :2] / h[:, 2:], uv_crop, atol=1e-6)
    assert np.allclose(crop.crop_to_image(uv_crop), uv_img, atol=1e-6)
    # the mask box centre (clipped by the image border) lands on the crop centre
    u0, v0, u1, v1 = mask_box(mask)
    c = np.array([[(u0 + u1) / 2, (v0 + v1) / 2, 1.0]]) @ crop.H_crop_from_image.T
    assert np.allclose(c[0, :2] / c[0, 2], [209.5, 209.5], atol=1.0)


def test_crop_scale_matches_template_scale():
    # a 100 mm object at 800 mm appears object_px = 336 px across in the crop
    mask = _disk_mask(320, 240, 30)
    depth = np.full(mask.shape, 800.0, np.float32)
    crop = crop_camera(K, mask, depth, diameter=100.0, object_px=336.0, size=420)
    assert crop.K_crop[0, 0] * 100.0 / crop.range_mm == pytest.approx(336.0, rel=1e-6)


def test_rotation_onto():
    for b in ([0, 0, 1.0], [0.3, -0.2, 1.0], [0, 0, -1.0]):
        R = rotation_onto(np.array([0, 0, 1.0]), np.array(b))
        assert np.allclose(R @ [0, 0, 1.0], np.array(b) / np.linalg.norm(b))
        assert np.isclose(np.linalg.det(R), 1)


def test_empty_mask_and_missing_depth():
    assert crop_camera(K, np.zeros((480, 640), bool), None, 100, 336, 420) is None
    mask = _disk_mask(320, 240, 30)
    crop = crop_camera(K, mask, None, 100.0, 336.0, 420)  # box fallback
    assert crop.range_mm is None and crop.K_crop[0, 0] > 0
    valid, _ = scene_patch_points(crop, np.array([[209.5, 209.5]]), mask, None, K)
    assert not valid.any()
    w = warp(mask, crop, nearest=True)
    assert w.dtype == bool and w[200:220, 200:220].all()


def test_scene_points_backproject_real_depth():
    mask = _disk_mask(320, 240, 60)
    depth = np.full(mask.shape, 700.0, np.float32)
    depth[240:, :] = 0  # holes are never used
    crop = crop_camera(K, mask, depth, 100.0, 336.0, 420)
    uv = np.array([[209.5, 100.0], [209.5, 400.0]])
    valid, xyz = scene_patch_points(crop, uv, mask, depth, K)
    assert valid.tolist() == [True, False]
    assert xyz[0, 2] == pytest.approx(700.0)


# ---- oracles -------------------------------------------------------------------------------------
# Every reference below is written from the pinhole model, not from crop.py: a crop pixel's ray in
# the crop frame is K_crop^-1 [u, v, 1]; in the real camera frame it is R_cam_from_crop of that;
# the real image pixel on that ray is K applied to it, divided by its z.

S = BackboneConfig().image_size  # the 420 px crop the estimator uses
P = CROP_PATCH_PX


def _image_pixels_of_rays(crop, uv_crop):
    """Real image pixels ``(Nx2)`` on the rays of crop pixels ``uv_crop (Nx2)`` (pinhole model)."""
    rays_crop = np.c_[uv_crop, np.ones(len(uv_crop))] @ np.linalg.inv(crop.K_crop).T
    rays_cam = rays_crop @ crop.R_crop_from_cam  # row-vector form of R_cam_from_crop @ ray
    h = rays_cam @ K.T
    return h[:, :2] / h[:, 2:]


def _rect_mask(u0, v0, u1, v1, H=480, W=640):
    m = np.zeros((H, W), bool)
    m[v0:v1 + 1, u0:u1 + 1] = True
    return m


def _range_sphere_depth(R0, H=480, W=640):
    """Depth (HxW) of the sphere of radius R0 around the camera centre: every pixel's range is R0."""
    v, u = np.mgrid[:H, :W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return R0 / np.linalg.norm(rays, axis=-1)


def _tilted_plane_depth(H=480, W=640):
    """Depth of the plane n . X = d (a tilted table) and the plane itself."""
    n, d = np.array([0.2, -0.3, 1.0]), 700.0
    v, u = np.mgrid[:H, :W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return d / (rays @ n), n, d


# ---- valid_depth, mask_box -----------------------------------------------------------------------


def test_valid_depth_is_finite_and_positive():
    d = np.array([[0.0, -1.0, np.nan, np.inf], [-np.inf, 0.5, 1e-30, 800.0]], np.float32)
    ok = valid_depth(d)
    assert ok.dtype == bool
    assert ok.tolist() == [[False, False, False, False], [False, True, True, True]]
    assert valid_depth(None) is None


def test_mask_box_on_hand_made_masks():
    m = np.zeros((20, 30), bool)
    m[3:8, 10:16] = True  # rows 3..7, cols 10..15
    m[12, 4] = True  # a stray pixel widens the box down and to the left
    assert mask_box(m) == (4.0, 3.0, 15.0, 12.0)
    m = np.zeros((20, 30), bool)
    m[3:8, 10:16] = True
    assert mask_box(m) == (10.0, 3.0, 15.0, 7.0)
    one = np.zeros((20, 30), bool)
    one[5, 7] = True
    assert mask_box(one) == (7.0, 5.0, 7.0, 5.0)
    assert mask_box(np.zeros((20, 30), bool)) is None


# ---- rotation_onto -------------------------------------------------------------------------------


def _assert_rotation(R):
    assert np.isfinite(R).all()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)


def test_rotation_onto_is_the_minimal_rotation(rng):
    """Against scipy: the rotation about a x b by the angle between a and b (also for non-unit
    inputs and angles past 90 degrees)."""
    from scipy.spatial.transform import Rotation

    cases = [(rng.normal(size=3) * rng.uniform(0.1, 5), rng.normal(size=3) * rng.uniform(0.1, 5)) for _ in range(20)]
    cases += [(np.array([0, 0, 3.0]), np.array([np.sin(2.6), 0, np.cos(2.6)])),  # 149 degrees
              (np.array([1.0, 2, 2]), np.array([-1.0, -2, -1.9]))]  # almost opposite
    for a, b in cases:
        R = rotation_onto(a, b)
        ua, ub = a / np.linalg.norm(a), b / np.linalg.norm(b)
        axis = np.cross(ua, ub)
        angle = np.arctan2(np.linalg.norm(axis), ua @ ub)
        ref = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        np.testing.assert_allclose(R, ref, atol=1e-9)
        _assert_rotation(R)


@pytest.mark.parametrize("a", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, -2.0, 0], [1.0, 1, 0],
                               [1.0, 0, 1], [0, 1.0, 1], [0.6, 0.8, 0], [1.8, 0, 2.4], [0.3, -0.5, 0.8]])
def test_rotation_onto_opposite_vectors_is_a_half_turn(a):
    """a -> -a: a proper rotation by 180 degrees about some axis perpendicular to a, whatever a's
    direction (along a coordinate axis or not) or length."""
    a = np.array(a)
    R = rotation_onto(a, -a)
    _assert_rotation(R)
    ua = a / np.linalg.norm(a)
    np.testing.assert_allclose(R @ ua, -ua, atol=1e-12)
    assert np.trace(R) == pytest.approx(-1.0, abs=1e-12)  # angle pi
    np.testing.assert_allclose(R, R.T, atol=1e-12)  # a half turn is symmetric


# ---- crop_camera ---------------------------------------------------------------------------------


@pytest.mark.parametrize("box", [(300, 220, 349, 259), (0, 0, 79, 39), (560, 400, 639, 479), (20, 300, 59, 459)])
def test_crop_camera_looks_along_the_mask_box_centre(box, rng):
    """The virtual camera shares the real centre, its optical axis is the ray through the mask box
    centre (which lands on the crop's centre pixel), its K is a square-pixel pinhole centred on the
    SxS crop, and every crop pixel's ray is the real camera's ray through the pixel it maps to."""
    from scipy.spatial.transform import Rotation

    u0, v0, u1, v1 = box
    depth = _range_sphere_depth(800.0)
    crop = crop_camera(K, _rect_mask(*box), depth, diameter=100.0, object_px=336.0, size=S)
    assert crop.size == S
    c = (S - 1) / 2
    f = crop.K_crop[0, 0]
    np.testing.assert_allclose(crop.K_crop, [[f, 0, c], [0, f, c], [0, 0, 1]], rtol=0, atol=1e-12)
    _assert_rotation(crop.R_crop_from_cam)
    ray = np.linalg.inv(K) @ [(u0 + u1) / 2, (v0 + v1) / 2, 1.0]
    ray /= np.linalg.norm(ray)
    np.testing.assert_allclose(crop.R_crop_from_cam @ ray, [0, 0, 1], atol=1e-12)
    # minimal: the rotation from the real optical axis onto the ray, about their common normal
    axis = np.cross([0, 0, 1.0], ray)
    if np.linalg.norm(axis) > 0:
        ref = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.arccos(ray[2])).as_matrix()
        np.testing.assert_allclose(crop.R_crop_from_cam.T, ref, atol=1e-12)
    # the homography is K_crop R K^-1, normalised so that H[2, 2] = 1
    M = crop.K_crop @ crop.R_crop_from_cam @ np.linalg.inv(K)
    np.testing.assert_allclose(crop.H_crop_from_image, M / M[2, 2], rtol=1e-12, atol=1e-12)
    assert crop.H_crop_from_image[2, 2] == 1.0
    h = crop.H_crop_from_image @ [(u0 + u1) / 2, (v0 + v1) / 2, 1.0]
    np.testing.assert_allclose(h[:2] / h[2], [c, c], atol=1e-9)
    uv_crop = rng.uniform(-50, S + 50, (200, 2))
    np.testing.assert_allclose(crop.crop_to_image(uv_crop), _image_pixels_of_rays(crop, uv_crop), atol=1e-7)


def test_crop_range_is_the_median_masked_range():
    """rho: median range of the in-mask valid depth (holes, NaN and the background excluded)
    plus surface_to_centre_mm (default 0), and f_crop = object_px rho / diameter."""
    depth = _range_sphere_depth(2500.0)  # the background: valid depth, far away
    mask = _rect_mask(200, 150, 299, 229)
    depth[mask] = _range_sphere_depth(750.0)[mask]
    hole = mask & (np.arange(640)[None, :] % 5 < 2)  # 40 % of the mask: range 0 if counted
    depth[hole] = 0.0
    depth[150, 200:260] = np.nan
    depth[151, 200:260] = -30.0
    for extra in (None, 0.0, 50.0):
        kw = {} if extra is None else {"surface_to_centre_mm": extra}
        crop = crop_camera(K, mask, depth.astype(np.float32), diameter=120.0, object_px=336.0, size=S, **kw)
        rho = 750.0 + (extra or 0.0)
        assert crop.range_mm == pytest.approx(rho, rel=1e-6)
        assert crop.K_crop[0, 0] == pytest.approx(336.0 * crop.range_mm / 120.0, rel=1e-12)


@pytest.mark.parametrize("box", [(100, 200, 179, 239), (400, 50, 429, 149)])  # 80x40 wide, 30x100 tall
def test_crop_box_fallback_focal(box):
    """Without valid depth the box's longer side (pixels, inclusive) maps to BOX_FRACTION d_px:
    f_crop = f_img BOX_FRACTION object_px / max(w, h), f_img = (fx + fy) / 2."""
    u0, v0, u1, v1 = box
    expected = 0.5 * (K[0, 0] + K[1, 1]) * BOX_FRACTION * 336.0 / max(u1 - u0 + 1, v1 - v0 + 1)
    for depth in (None, np.zeros((480, 640), np.float32), np.full((480, 640), np.nan, np.float32)):
        crop = crop_camera(K, _rect_mask(*box), depth, diameter=100.0, object_px=336.0, size=S)
        assert crop.range_mm is None
        assert crop.K_crop[0, 0] == pytest.approx(expected, rel=1e-12)
        assert crop.K_crop[1, 1] == crop.K_crop[0, 0]


def test_crop_focal_floor():
    """A near-zero range would give f ~ 0: the focal is held at MIN_FOCAL_FRACTION * S."""
    mask = _rect_mask(300, 220, 339, 259)
    crop = crop_camera(K, mask, np.full((480, 640), 1e-3, np.float32), diameter=100.0, object_px=336.0, size=S)
    assert crop.K_crop[0, 0] == pytest.approx(MIN_FOCAL_FRACTION * S, rel=1e-12)
    assert np.isfinite(crop.H_crop_from_image).all()


# ---- _image_pixels, scene_patch_points -----------------------------------------------------------


def _scaled_crop(size=64):
    """A hand-made crop camera: crop pixel = 2 image pixel + (1, 2), so image pixel = (crop - (1, 2)) / 2."""
    Kc = np.array([[2 * K[0, 0], 0, 2 * K[0, 2] + 1], [0, 2 * K[1, 1], 2 * K[1, 2] + 2], [0, 0, 1.0]])
    H = np.array([[2.0, 0, 1], [0, 2, 2], [0, 0, 1]])
    return CropCamera(Kc, np.eye(3), H, size, None)


def test_image_pixels_bounds_and_clipping():
    """Nearest real pixel (np.rint) of each crop pixel; inside iff 0 <= u < W and 0 <= v < H; the
    returned pixel is clipped into the image."""
    H, W = 20, 30
    img = np.array([[-1, 5], [0, 5], [W - 1, 5], [W, 5], [5, -1], [5, 0], [5, H - 1], [5, H], [-0.4, 0.4],
                    [W - 0.6, H - 0.6], [W - 0.4, 3], [3, H - 0.4], [-3, -7], [W + 4, H + 9], [12.2, 7.7]])
    crop = _scaled_crop()
    uv_crop = 2 * img + [1, 2]
    np.testing.assert_allclose(crop.crop_to_image(uv_crop), img, atol=1e-12)
    uv, inside = _image_pixels(crop, uv_crop, (H, W))
    assert inside.tolist() == [False, True, True, False, False, True, True, False, True,
                               True, False, False, False, False, True]
    assert uv.tolist() == [[0, 5], [0, 5], [W - 1, 5], [W - 1, 5], [5, 0], [5, 0], [5, H - 1], [5, H - 1], [0, 0],
                           [W - 1, H - 1], [W - 1, 3], [3, H - 1], [0, 0], [W - 1, H - 1], [12, 8]]


def test_scene_patch_points_centre_pixel_on_a_tilted_plane():
    """patch_depth="centre" (patch_size=None): each in-mask patch centre's nearest real pixel,
    back-projected with its own depth, is a point of the plane on that pixel's ray."""
    depth, n, d = _tilted_plane_depth()
    mask = _rect_mask(380, 260, 639, 479)  # clipped by the image corner
    crop = crop_camera(K, mask, depth.astype(np.float32), diameter=300.0, object_px=336.0, size=S)
    uv_crop = patch_centres(S // P, P)
    valid, xyz = scene_patch_points(crop, uv_crop, mask, depth.astype(np.float32), K)
    assert valid.dtype == bool and xyz.dtype == np.float32 and xyz.shape == (len(uv_crop), 3)
    pix = np.rint(_image_pixels_of_rays(crop, uv_crop))
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < 640) & (pix[:, 1] >= 0) & (pix[:, 1] < 480)
    expect = inside.copy()
    expect[inside] = mask[pix[inside, 1].astype(int), pix[inside, 0].astype(int)]
    assert valid.tolist() == expect.tolist()
    assert 100 < valid.sum() < len(valid)  # the crop shows both the object and off-mask / off-image
    X = xyz[valid].astype(np.float64)
    np.testing.assert_allclose(X @ n, d, rtol=1e-5)  # on the plane
    h = X @ K.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], pix[valid], atol=1e-3)  # on the pixel's ray
    assert not xyz[~valid].any()


def _median_reference(crop, uv_crop, mask, depth, patch):
    """The documented patch depth, one patch at a time: median of the valid in-mask depths at the
    nearest real pixels of a 4x4 grid of cell centres spanning the patch; the patch centre's own
    pixel must be inside the image and in the mask."""
    Hh, Ww = mask.shape
    q = [(i + 0.5) / PATCH_DEPTH_SAMPLES - 0.5 for i in range(PATCH_DEPTH_SAMPLES)]
    valid, xyz = np.zeros(len(uv_crop), bool), np.zeros((len(uv_crop), 3))

    def pixel(u, v):
        p = np.rint(_image_pixels_of_rays(crop, np.array([[u, v]]))[0]).astype(int)
        return p if 0 <= p[0] < Ww and 0 <= p[1] < Hh else None

    for k, (u, v) in enumerate(uv_crop):
        c = pixel(u, v)
        if c is None or not mask[c[1], c[0]]:
            continue
        zs = []
        for dy in q:
            for dx in q:
                s = pixel(u + PATCH_DEPTH_SPAN * patch * dx, v + PATCH_DEPTH_SPAN * patch * dy)
                if s is not None and mask[s[1], s[0]] and np.isfinite(depth[s[1], s[0]]) and depth[s[1], s[0]] > 0:
                    zs.append(depth[s[1], s[0]])
        if zs:
            z = float(np.median(zs))
            valid[k] = True
            xyz[k] = [(c[0] - K[0, 2]) / K[0, 0] * z, (c[1] - K[1, 2]) / K[1, 1] * z, z]
    return valid, xyz


def test_scene_patch_points_median_over_the_patch_grid(rng):
    """patch_depth="median": against the per-patch reference, on random depth with holes and a
    ragged mask clipped by the image corner (crop scale ~ image scale, so the 4x4 grid spans
    distinct real pixels)."""
    v, u = np.mgrid[:480, :640]
    mask = ((u - 560) ** 2 + (v - 400) ** 2 < 150 ** 2) & (rng.random((480, 640)) > 0.15)
    depth = rng.uniform(500, 900, (480, 640)).astype(np.float32)
    depth[rng.random((480, 640)) < 0.15] = 0
    depth[rng.random((480, 640)) < 0.02] = np.nan
    depth[rng.random((480, 640)) < 0.02] = -5
    # a 450 mm object at a range of ~770 mm: f_crop ~ f_img, 14 crop px ~ 14 image px
    crop = crop_camera(K, mask, depth, diameter=450.0, object_px=336.0, size=S)
    assert 0.8 < crop.K_crop[0, 0] / K[0, 0] < 1.25
    uv_crop = patch_centres(S // P, P)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # all-NaN patches must not warn
        valid, xyz = scene_patch_points(crop, uv_crop, mask, depth, K, patch_size=P)
    ref_valid, ref_xyz = _median_reference(crop, uv_crop, mask, depth, P)
    assert valid.tolist() == ref_valid.tolist()
    assert 100 < valid.sum() < len(valid) - 100
    np.testing.assert_allclose(xyz, ref_xyz, rtol=1e-6, atol=1e-6)
    assert xyz.dtype == np.float32


def test_patch_depth_median_survives_a_bad_centre_pixel():
    """Module docstring: a missing or bleeding depth pixel at the patch centre neither drops the
    patch ("median") nor moves its point onto the background; "centre" reads that pixel only. A
    patch whose centre falls off the mask is dropped even when its grid reaches into the mask."""
    mask = _rect_mask(150, 100, 489, 379)
    depth = np.full((480, 640), 2000.0, np.float32)  # background
    depth[mask] = 700.0
    crop = crop_camera(K, mask, depth, diameter=500.0, object_px=336.0, size=S)  # crop ~ 490 image px wide
    uv_crop = patch_centres(S // P, P)
    pix = np.rint(_image_pixels_of_rays(crop, uv_crop)).astype(int)
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < 640) & (pix[:, 1] >= 0) & (pix[:, 1] < 480)
    on = inside & mask[np.clip(pix[:, 1], 0, 479), np.clip(pix[:, 0], 0, 639)]
    assert 50 < on.sum() < len(on) - 50
    bad = depth.copy()
    sel = np.nonzero(on)[0]
    holes, bleed = sel[::2], sel[1::2]
    bad[pix[holes, 1], pix[holes, 0]] = 0.0
    bad[pix[bleed, 1], pix[bleed, 0]] = 2000.0
    for patch_size in (P, None):
        valid, xyz = scene_patch_points(crop, uv_crop, mask, bad, K, patch_size=patch_size)
        if patch_size is None:
            assert valid.tolist() == (on & ~np.isin(np.arange(len(on)), holes)).tolist()
            assert np.allclose(xyz[bleed, 2], 2000.0)
        else:
            assert valid.tolist() == on.tolist()
            assert np.allclose(xyz[valid, 2], 700.0)
    # patch centres just off the mask's right edge: their grids reach into the mask, still dropped
    edge = np.nonzero(inside & ~on & (pix[:, 0] > 489) & (pix[:, 0] <= 495) & (pix[:, 1] > 110) & (pix[:, 1] < 370))[0]
    assert len(edge) > 5
    left = np.rint(_image_pixels_of_rays(crop, uv_crop[edge] - [0.375 * P, 0])).astype(int)  # the grid's left column
    assert mask[left[:, 1], left[:, 0]].all()
    valid, _ = scene_patch_points(crop, uv_crop[edge], mask, depth, K, patch_size=P)
    assert not valid.any()


def test_scene_patch_points_without_depth():
    mask = _rect_mask(300, 220, 339, 259)
    crop = crop_camera(K, mask, None, 100.0, 336.0, S)
    valid, xyz = scene_patch_points(crop, patch_centres(S // P, P), mask, None, K, patch_size=P)
    assert valid.dtype == bool and not valid.any() and valid.shape == (900,)
    assert xyz.dtype == np.float32 and xyz.shape == (900, 3) and not xyz.any()
    # valid is used as a boolean index by the estimator
    assert len(np.arange(900)[valid]) == 0


# ---- scene_cloud ---------------------------------------------------------------------------------


def test_scene_cloud_lifts_the_masked_valid_depth():
    depth, n, d = _tilted_plane_depth()
    depth = depth.astype(np.float32)
    mask = _rect_mask(100, 80, 119, 94)  # 20 x 15 = 300 pixels
    depth[85, 100:110] = 0.0
    depth[86, 100:105] = np.nan  # 15 holes: 285 points
    cloud = scene_cloud(mask, depth, K, max_points=4000)
    assert cloud.dtype == np.float32 and cloud.shape == (285, 3)
    vs, us = np.nonzero(mask & (depth > 0) & np.isfinite(depth))  # row-major order
    np.testing.assert_allclose(cloud[:, 2], depth[vs, us])
    h = cloud.astype(np.float64) @ K.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], np.c_[us, vs], atol=1e-3)  # on each pixel's ray
    np.testing.assert_allclose(cloud.astype(np.float64) @ n, d, rtol=1e-5)  # on the plane
    # only the mask: the valid background around it is not lifted
    assert len(scene_cloud(_rect_mask(0, 0, 0, 0), depth, K, 4000)) == 1
    empty = scene_cloud(mask, None, K, 4000)
    assert empty.shape == (0, 3) and empty.dtype == np.float32


def test_scene_cloud_seeded_subsample_without_replacement():
    depth, _, _ = _tilted_plane_depth()
    depth = depth.astype(np.float32)
    mask = _rect_mask(100, 80, 119, 94)  # 300 pixels
    full = scene_cloud(mask, depth, K, max_points=4000)
    assert np.array_equal(scene_cloud(mask, depth, K, max_points=300), full)  # exactly max_points: all
    sub = scene_cloud(mask, depth, K, max_points=200)
    assert sub.shape == (200, 3) and sub.dtype == np.float32
    # distinct points of the full cloud, in its (row-major) order
    idx = [int(np.nonzero((full == p).all(1))[0][0]) for p in sub]
    assert len(set(idx)) == 200 and idx == sorted(idx)
    assert np.array_equal(sub, scene_cloud(mask, depth, K, max_points=200, seed=0))  # default seed 0
    assert np.array_equal(scene_cloud(mask, depth, K, 200, seed=3), scene_cloud(mask, depth, K, 200, seed=3))
    assert not np.array_equal(sub, scene_cloud(mask, depth, K, 200, seed=1))


# ---- warp ----------------------------------------------------------------------------------------


def _half_crop(size=10):
    """Crop pixel x samples image pixel (x + 0.25) / 2 (fractions .125/.625: exact in cv2's 1/32
    sub-pixel grid and never a rounding tie)."""
    H = np.array([[2.0, 0, -0.25], [0, 2, -0.25], [0, 0, 1]])
    return CropCamera(np.eye(3), np.eye(3), H, size, None)


def _bilinear_zero_padded(img, x, y):
    """Bilinear lookup at (x, y) with zeros outside the image (cv2 BORDER_CONSTANT, value 0)."""
    b = 8  # wider than any lookup of these tests reaches past the image
    pad = np.zeros((img.shape[0] + 2 * b, img.shape[1] + 2 * b) + img.shape[2:], np.float64)
    pad[b:-b, b:-b] = img
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    ax, ay = x - x0, y - y0

    def g(xx, yy):
        return pad[yy + b, xx + b]

    return ((1 - ax) * (1 - ay) * g(x0, y0) + ax * (1 - ay) * g(x0 + 1, y0)
            + (1 - ax) * ay * g(x0, y0 + 1) + ax * ay * g(x0 + 1, y0 + 1))


def _nearest_zero_padded(img, x, y):
    u, v = int(np.rint(x)), int(np.rint(y))
    return img[v, u] if 0 <= u < img.shape[1] and 0 <= v < img.shape[0] else 0 * img[0, 0]


def test_warp_is_a_per_pixel_lookup():
    """warp against a direct lookup at H^-1 of each crop pixel: bilinear by default, nearest on
    request, zeros outside the image, output SxS(xC) in the input's dtype."""
    crop = _half_crop(10)
    v, u = np.mgrid[:4, :3]
    ramp = (10.0 * u + 100.0 * v + 0.3 * u * v + 7.0).astype(np.float32)  # bilinear-exact
    rgb = np.stack([u * 40 + 3, v * 50 + 9, (u + v) * 20 + 1], -1).astype(np.uint8)
    coords = [((x + 0.25) / 2, (y + 0.25) / 2) for y in range(10) for x in range(10)]
    for img in (ramp, rgb):
        lin, near = warp(img, crop), warp(img, crop, nearest=True)
        assert lin.shape == near.shape == (10, 10) + img.shape[2:]
        assert lin.dtype == near.dtype == img.dtype
        ref_lin = np.array([_bilinear_zero_padded(img, x, y) for x, y in coords]).reshape(lin.shape)
        ref_near = np.array([_nearest_zero_padded(img, x, y) for x, y in coords]).reshape(near.shape)
        np.testing.assert_allclose(lin, ref_lin, atol=1e-3 if img.dtype == np.float32 else 1)
        assert np.array_equal(near, ref_near)
        assert not lin[8:].any() and not lin[:, 6:].any()  # beyond the image: zeros, not 1
    assert not np.array_equal(warp(ramp, crop), warp(ramp, crop, nearest=True))


def test_warp_of_a_mask():
    """Bool in, bool out: nearest copies the label; bilinear thresholds the interpolated coverage
    at one half (uint8 rounding), so the mask does not grow by a pixel at its border."""
    crop = _half_crop(10)
    m = np.zeros((4, 3), bool)
    m[:, 1] = True  # one column: coverage along x is 0, .375, .625, ... never exactly one half
    coords = [((x + 0.25) / 2, (y + 0.25) / 2) for y in range(10) for x in range(10)]
    near, lin = warp(m, crop, nearest=True), warp(m, crop)
    assert near.dtype == lin.dtype == bool and near.shape == lin.shape == (10, 10)
    assert near.tolist() == np.array([_nearest_zero_padded(m, x, y) for x, y in coords]).reshape(10, 10).tolist()
    cover = np.array([_bilinear_zero_padded(m.astype(float), x, y) for x, y in coords]).reshape(10, 10)
    assert lin.tolist() == (cover > 0.5).tolist()
    assert (cover[lin == 0] > 0).any()  # partial coverage exists and is not counted
