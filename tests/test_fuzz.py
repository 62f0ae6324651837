"""Fuzzed and adversarial inputs to the estimator and the in-memory evaluator (issue 9, part 2).

Contract under test: every call either returns a PoseResult per instance with a finite rigid
4x4 ``T_cam_from_obj`` (det R = +1) and ``fallback`` naming why the geometric path could not
run, or raises a :class:`geo6dpose.errors.Geo6DError` whose message is one line naming the input
(``"depth: ..."``). No call hangs: each is bounded by ``HANG_S`` (a hang guard, not a timing test).
The evaluator turns any estimate into finite or infinite errors (VSD in [0, 1]) and never fails.

The estimator is the weight-free classical backbone on one procedural object with 33 templates
(alpha 60, delta 120), so the whole module runs in well under a minute on 2 cores.
"""
from __future__ import annotations

import os
import time

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geo6dpose.bop import metrics as M
from geo6dpose.bop import scoring as S
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import BackboneConfig, InferenceConfig, OnboardingConfig
from geo6dpose.errors import ConfigError, DataError, Geo6DError
from geo6dpose.features.backbones import load_backbone
from geo6dpose.geometry import make_transform
from geo6dpose.inference import inputs as I
from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput, ObjectModel, PoseResult
from geo6dpose.onboarding.onboard import onboard_object
from geo6dpose.onboarding.templates import model_centre
from geo6dpose.render import Renderer
from geo6dpose.datagen.objects import procedural_objects

K0 = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
W, H = 640, 480
OBJ = 1
HANG_S = 30.0  # per estimate_image call; a normal one takes ~0.1-0.5 s here
# Examples per random test: bounded for CI; GEO6D_FUZZ_EXAMPLES=500 for a longer local hunt.
N_EXAMPLES = int(os.environ.get("GEO6D_FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _render(mesh, T, K=K0, w=W, h=H):
    with Renderer(w, h, zfar=1e5) as r:
        res = r.render([mesh], T[None], K)
    return res.rgb, res.depth, res.mask(0)


@pytest.fixture(scope="module")
def scene():
    mesh = procedural_objects(0)[OBJ]
    cfg = OnboardingConfig(backbone=BackboneConfig(name="classical", layer=1), alpha_deg=60.0, delta_deg=120.0,
                           pca_dim=None, supersample=1)
    backbone = load_backbone(cfg.backbone)
    with Renderer(backbone.input_size, backbone.input_size) as r:
        db = onboard_object(mesh, OBJ, mesh.diameter, CameraIntrinsics(K0, W, H), cfg, backbone, r, progress=False)
    objects = {OBJ: ObjectModel(mesh.diameter, mesh.vertices.astype(np.float32), model_centre(mesh))}
    est = Geo6DPoseEstimator({OBJ: db}, objects, backbone, InferenceConfig(ransac_iterations=200), cfg.object_px)
    R = Rotation.from_euler("xyz", [30, -20, 60], degrees=True).as_matrix()
    T = make_transform(R, np.array([-30.0, 10.0, 600.0]))
    rgb, depth, mask = _render(mesh, T)
    close = _render(mesh, make_transform(R, np.array([0.0, 0.0, 120.0])))  # ~550 px: larger than the image
    far = _render(mesh, make_transform(R, np.array([0.0, 0.0, 30000.0])))  # ~2 px across
    return dict(est=est, mesh=mesh, T=T, rgb=rgb, depth=depth, mask=mask, close=close, far=far)


# ---- the contract ------------------------------------------------------------------------------


def assert_rigid_pose(p: PoseResult) -> None:
    T = p.T_cam_from_obj
    assert T.shape == (4, 4) and np.all(np.isfinite(T)), T
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
    assert np.array_equal(T[3], [0, 0, 0, 1])
    assert np.isfinite(p.score) and p.score >= 0
    assert p.fallback is None or (isinstance(p.fallback, str) and p.fallback.strip()), p.fallback
    if p.fallback is None:  # the geometric path: a selected hypothesis with its support
        assert p.n_inliers >= 6 and np.isfinite(p.wae)


def outcome(est, rgb, depth, K, instances):
    """The estimator's result or the Geo6DError it raised, after checking the contract on either."""
    t0 = time.perf_counter()
    try:
        res = est.estimate_image(rgb, depth, K, instances)
    except Geo6DError as e:
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)
        return e
    finally:
        assert time.perf_counter() - t0 < HANG_S, "estimate_image hung"
    assert len(res.poses) == len(instances)
    for p, inst in zip(res.poses, instances):
        assert p.obj_id == int(inst.obj_id)
        assert_rigid_pose(p)
    return res


# ---- explicit adversarial cases ----------------------------------------------------------------


def _mask(shape, *boxes):
    m = np.zeros(shape, bool)
    for y0, y1, x0, x1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


def _resized(s, h, w):
    """The scene resampled to h x w with K scaled accordingly (nearest for depth and mask)."""
    K = K0.copy()
    K[0] *= w / W
    K[1] *= h / H
    rgb = cv2.resize(s["rgb"], (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(s["depth"], (w, h), interpolation=cv2.INTER_NEAREST)
    mask = cv2.resize(s["mask"].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    if not mask.any():
        mask[h // 2, w // 2] = True
    return rgb, depth, K, mask


def _K(**kw):
    K = K0.copy()
    for k, v in kw.items():
        K[{"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2), "skew": (0, 1)}[k]] = v
    return K


def _cases(s):
    """name -> (rgb, depth, K, [masks]) built from the scene, and what must happen."""
    rgb, d, m = s["rgb"], s["depth"], s["mask"]
    shape = m.shape
    ys, xs = np.nonzero(m)
    one = _mask(shape, (ys[len(ys) // 2], ys[len(ys) // 2] + 1, xs[len(xs) // 2], xs[len(xs) // 2] + 1))
    whole = np.ones(shape, bool)
    noisy = (d + np.random.default_rng(0).normal(0, 300, d.shape)).astype(np.float32)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    c = {
        # masks
        "mask empty": ((rgb, d, K0, [np.zeros(shape, bool)]), "fallback"),
        "mask one pixel": ((rgb, d, K0, [one]), "fallback"),
        "mask corner pixel": ((rgb, d, K0, [_mask(shape, (0, 1, 0, 1))]), "fallback"),
        "mask whole image": ((rgb, d, K0, [whole]), "pose"),
        "mask left border": ((rgb, d, K0, [_mask(shape, (0, H, 0, 2))]), "fallback"),
        "mask bottom border": ((rgb, d, K0, [_mask(shape, (H - 2, H, 0, W))]), "fallback"),
        "mask disconnected": ((rgb, d, K0, [_mask(shape, (10, 40, 10, 40), (400, 470, 560, 630))]), "fallback"),
        # the crop is centred on the mask's box (half-way to the blob) at the object's scale: the
        # object leaves the crop ("no foreground patch"); a known limitation, not a crash
        "mask object + far blob": ((rgb, d, K0, [m | _mask(shape, (0, 20, 600, 640))]), "fallback"),
        "mask uint8 255": ((rgb, d, K0, [m.astype(np.uint8) * 255]), "same"),
        "mask HxWx1": ((rgb, d, K0, [m[..., None]]), "same"),
        "mask wrong shape": ((rgb, d, K0, [m[:-1]]), "error:instances[0].mask:"),
        "mask NaN": ((rgb, d, K0, [np.full(shape, np.nan)]), "error:instances[0].mask:"),
        "mask strings": ((rgb, d, K0, [np.full(shape, "x")]), "error:instances[0].mask:"),
        # depth
        "depth all zero": ((rgb, np.zeros_like(d), K0, [m]), "fallback"),
        "depth all NaN": ((rgb, np.full_like(d, np.nan), K0, [m]), "fallback"),
        "depth all +inf": ((rgb, np.full_like(d, np.inf), K0, [m]), "fallback"),
        "depth all -inf": ((rgb, np.full_like(d, -np.inf), K0, [m]), "fallback"),
        "depth negated": ((rgb, -d, K0, [m]), "fallback"),
        "depth huge (x1e4)": ((rgb, d * 1e4, K0, [m]), "fallback"),
        "depth float32 max": ((rgb, np.full_like(d, np.finfo(np.float32).max), K0, [whole]), "fallback"),
        "depth int64 2^62": ((rgb, np.full(shape, 2 ** 62, np.int64), K0, [m]), "fallback"),
        "depth 1e-30 in mask": ((rgb, np.where(m, 1e-30, 0.0), K0, [m]), "fallback"),
        # 3x the object's size: the patch-depth median (16 samples) leaves ~90 mm of noise; whether
        # 6 inliers line up by chance depends on that rule, so only the contract is checked
        "depth noise sigma 300": ((rgb, noisy, K0, [m]), "either"),
        "depth none": ((rgb, None, K0, [m]), "fallback"),
        "depth NaN outside mask": ((rgb, np.where(m, d, np.nan), K0, [m]), "same"),
        "depth float64": ((rgb, d.astype(np.float64), K0, [m]), "same"),
        "depth uint16": ((rgb, np.rint(d).astype(np.uint16), K0, [m]), "pose"),
        "depth HxWx1": ((rgb, d[..., None], K0, [m]), "same"),
        "depth wrong shape": ((rgb, d[:, :-1], K0, [m]), "error:depth:"),
        "depth bool": ((rgb, d > 0, K0, [m]), "error:depth:"),
        # intrinsics
        "K principal point far left": ((rgb, d, _K(cx=-500.0), [m]), "pose"),
        # cx off by 4675 px shears the back-projected points by ~8 z: no rigid fit
        "K principal point outside right": ((rgb, d, _K(cx=5000.0), [m]), "fallback"),
        "K fy = 3 fx": ((rgb, d, _K(fy=3 * 572.4), [m]), "pose"),
        "K fx = fy / 3": ((rgb, d, _K(fx=573.6 / 3), [m]), "pose"),
        "K skew": ((rgb, d, _K(skew=100.0), [m]), "pose"),
        "K focal 1e-3": ((rgb, d, _K(fx=1e-3, fy=1e-3), [whole]), "fallback"),  # points 1e5x too wide
        "K focal 1e7": ((rgb, d, _K(fx=1e7, fy=1e7), [whole]), "fallback"),  # crop inside one pixel
        "K flat 9": ((rgb, d, K0.ravel(), [m]), "same"),
        "K NaN": ((rgb, d, K0 * np.nan, [m]), "error:K:"),
        "K fx 0": ((rgb, d, _K(fx=0.0), [m]), "error:K:"),
        "K fy negative": ((rgb, d, _K(fy=-573.6), [m]), "error:K:"),
        "K 2x2": ((rgb, d, K0[:2, :2], [m]), "error:K:"),
        "K last row": ((rgb, d, K0 + np.array([[0, 0, 0], [0, 0, 0], [0, 1.0, 0]]), [m]), "error:K:"),
        # colour
        "rgb grayscale HxW": ((gray, d, K0, [m]), "pose"),
        "rgb grayscale HxWx1": ((gray[..., None], d, K0, [m]), "pose"),
        "rgb RGBA": ((np.dstack([rgb, np.full(shape, 255, np.uint8)]), d, K0, [m]), "same"),
        "rgb uint16": ((rgb.astype(np.uint16) * 257, d, K0, [m]), "same"),
        "rgb float in [0, 1]": ((rgb / 255.0, d, K0, [m]), "same"),
        "rgb int64": ((rgb.astype(np.int64), d, K0, [m]), "same"),
        # no appearance to match: no hypothesis gathers 6 inliers
        "rgb black": ((np.zeros_like(rgb), d, K0, [m]), "fallback"),
        "rgb noise": ((np.random.default_rng(1).integers(0, 256, rgb.shape, dtype=np.uint8), d, K0, [m]),
                      "fallback"),
        "rgb float 0..255": ((rgb.astype(np.float32), d, K0, [m]), "error:rgb:"),
        "rgb NaN": ((np.full(rgb.shape, np.nan), d, K0, [m]), "error:rgb:"),
        "rgb two channels": ((rgb[..., :2], d, K0, [m]), "error:rgb:"),
        "rgb bool": ((rgb > 0, d, K0, [m]), "error:rgb:"),
        "rgb batch of one": ((rgb[None], d, K0, [m]), "error:rgb:"),
        "rgb int out of range": ((rgb.astype(np.int64) * 4, d, K0, [m]), "error:rgb:"),
        # object scale
        "object larger than the image": ((s["close"][0], s["close"][1], K0, [s["close"][2]]), "pose"),
        "object 2 px far away": ((s["far"][0], s["far"][1], K0, [s["far"][2]]), "fallback"),
        # several instances, one image
        "mixed instances": ((rgb, d, K0, [m, np.zeros(shape, bool), whole, one]),
                            ["pose", "fallback", "pose", "fallback"]),  # per instance
        "no instances": ((rgb, d, K0, []), []),
    }
    for h, w in [(1, 1), (1, 640), (480, 1), (17, 23), (2000, 60), (60, 2000), (960, 1280)]:
        r2, d2, k2, m2 = _resized(s, h, w)
        # under 10 px nothing can be matched; 17 x 23 is at the edge (the patch-depth rule decides)
        c[f"image {h}x{w}"] = ((r2, d2, k2, [m2]),
                               "fallback" if min(h, w) < 10 else "either" if min(h, w) < 30 else "pose")
    return c


CASES = ["mask empty", "mask one pixel", "mask corner pixel", "mask whole image", "mask left border",
         "mask bottom border", "mask disconnected", "mask object + far blob", "mask uint8 255", "mask HxWx1",
         "mask wrong shape", "mask NaN", "mask strings",
         "depth all zero", "depth all NaN", "depth all +inf", "depth all -inf", "depth negated", "depth huge (x1e4)",
         "depth float32 max", "depth int64 2^62", "depth 1e-30 in mask", "depth noise sigma 300", "depth none",
         "depth NaN outside mask", "depth float64", "depth uint16", "depth HxWx1", "depth wrong shape", "depth bool",
         "K principal point far left", "K principal point outside right", "K fy = 3 fx", "K fx = fy / 3", "K skew",
         "K focal 1e-3", "K focal 1e7", "K flat 9", "K NaN", "K fx 0", "K fy negative", "K 2x2", "K last row",
         "rgb grayscale HxW", "rgb grayscale HxWx1", "rgb RGBA", "rgb uint16", "rgb float in [0, 1]", "rgb int64",
         "rgb black", "rgb noise", "rgb float 0..255", "rgb NaN", "rgb two channels", "rgb bool", "rgb batch of one",
         "rgb int out of range", "object larger than the image", "object 2 px far away", "mixed instances",
         "no instances", "image 1x1", "image 1x640", "image 480x1", "image 17x23", "image 2000x60", "image 60x2000",
         "image 960x1280"]


@pytest.fixture(scope="module")
def nominal(scene):
    res = scene["est"].estimate_image(scene["rgb"], scene["depth"], K0, [InstanceInput(OBJ, scene["mask"])])
    return res.poses[0]


def test_nominal_case_takes_the_geometric_path(scene, nominal):
    """The fuzz cases below start from an input the pipeline solves, so 'fallback' means the input."""
    assert nominal.fallback is None and nominal.n_inliers >= 20
    assert np.linalg.norm(nominal.T_cam_from_obj[:3, 3] - scene["T"][:3, 3]) < 0.1 * scene["mesh"].diameter


def test_case_list_is_complete(scene):
    assert sorted(CASES) == sorted(_cases(scene))


@pytest.mark.parametrize("case", CASES)
def test_adversarial_input(scene, nominal, case):
    (rgb, depth, K, masks), expect = _cases(scene)[case]
    snapshot = [a.copy() if isinstance(a, np.ndarray) else a for a in (rgb, depth, K)]
    out = outcome(scene["est"], rgb, depth, K, [InstanceInput(OBJ, mk) for mk in masks])
    for a, b in zip((rgb, depth, K), snapshot):  # inputs are never modified
        assert (a is None and b is None) or np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(expect, str) and expect.startswith("error:"):
        assert isinstance(out, Geo6DError), f"{case}: expected an error, got poses"
        assert str(out).startswith(expect[len("error:"):]), str(out)
        return
    assert not isinstance(out, Exception), f"{case}: {out}"
    poses = out.poses
    if isinstance(expect, list):  # one expectation per instance
        assert [("fallback" if p.fallback else "pose") for p in poses] == expect, [p.fallback for p in poses]
    elif expect == "fallback":
        assert all(p.fallback for p in poses), [p.fallback for p in poses]
    elif expect == "pose":  # usable input: every instance takes the geometric path
        assert all(p.fallback is None for p in poses), [p.fallback for p in poses]
    elif expect == "either":  # an edge case: the contract (checked by outcome) is all that is fixed
        pass
    elif expect == "same":  # an equivalent encoding of the nominal input: the very same estimate
        assert poses[0].fallback is None
        np.testing.assert_allclose(poses[0].T_cam_from_obj, nominal.T_cam_from_obj, atol=1e-9)
    else:
        raise AssertionError(f"{case}: unknown expectation {expect!r}")


def test_unknown_object_is_a_config_error_naming_the_instance(scene):
    with pytest.raises(ConfigError, match=r"^instances\[1\]\.obj_id: object 7 is not onboarded"):
        scene["est"].estimate_image(scene["rgb"], scene["depth"], K0,
                                    [InstanceInput(OBJ, scene["mask"]), InstanceInput(7, scene["mask"])])
    with pytest.raises(DataError, match=r"^instances\[0\]\.det_score"):
        scene["est"].estimate_image(scene["rgb"], scene["depth"], K0, [InstanceInput(OBJ, scene["mask"], np.nan)])


def test_image_result_counts_the_depth_pixels_set_to_0(scene):
    """What input cleaning did is reported with the poses (and, by the runner, in the side file)."""
    d = scene["depth"].astype(np.float64)  # a copy
    flat = d.reshape(-1)
    flat[:7], flat[7:12], flat[12:15] = np.nan, -3.0, 2e5  # 2e5 mm = 200 m > 100 m
    flat[15:17] = np.inf
    res = scene["est"].estimate_image(scene["rgb"], d, K0, [InstanceInput(OBJ, scene["mask"])])
    r = res.depth_report
    assert (r.non_finite, r.negative, r.beyond_max, r.invalidated) == (9, 5, 3, 17)
    clean = scene["est"].estimate_image(scene["rgb"], scene["depth"], K0, [InstanceInput(OBJ, scene["mask"])])
    assert clean.depth_report.invalidated == 0


# ---- random inputs (hypothesis) ----------------------------------------------------------------

BAD_DEPTH = [np.nan, np.inf, -np.inf, -5.0, 0.0, 1e9, 1e-30]


@st.composite
def random_masks(draw):
    """Union of up to 3 random boxes, salt noise and/or the object's own mask (or nothing)."""
    boxes = draw(st.lists(st.tuples(st.integers(0, H - 1), st.integers(0, W - 1), st.integers(1, 300),
                                    st.integers(1, 300)), max_size=3))
    salt = draw(st.sampled_from([0.0, 0.0, 0.001, 0.05]))
    with_object = draw(st.booleans())
    seed = draw(st.integers(0, 2 ** 16))
    return boxes, salt, with_object, seed


def _build_mask(spec, obj_mask):
    boxes, salt, with_object, seed = spec
    m = obj_mask.copy() if with_object else np.zeros_like(obj_mask)
    for y, x, h, w in boxes:
        m[y:y + h, x:x + w] = True
    if salt:
        m |= np.random.default_rng(seed).random(m.shape) < salt
    return m


@given(spec=random_masks())
@FUZZ
def test_random_masks(scene, spec):
    m = _build_mask(spec, scene["mask"])
    out = outcome(scene["est"], scene["rgb"], scene["depth"], K0, [InstanceInput(OBJ, m)])
    assert not isinstance(out, Exception), out  # a valid mask of the right shape is never an error
    if not m.any():
        assert out.poses[0].fallback == "empty mask"


@given(base=st.sampled_from(["scene", "zeros", "uniform"]),
       corruptions=st.lists(st.tuples(st.sampled_from(BAD_DEPTH), st.floats(0.0, 1.0)), max_size=4),
       sigma=st.sampled_from([0.0, 0.0, 5.0, 200.0]), dtype=st.sampled_from(["float32", "float64", "float16"]),
       seed=st.integers(0, 2 ** 16))
@FUZZ
def test_random_depth(scene, base, corruptions, sigma, dtype, seed):
    rng = np.random.default_rng(seed)
    d = {"scene": scene["depth"].astype(np.float64), "zeros": np.zeros((H, W)),
         "uniform": rng.uniform(0, 3000, (H, W))}[base]
    d = d + rng.normal(0, sigma, d.shape) if sigma else d.copy()
    for value, fraction in corruptions:
        d[rng.random(d.shape) < fraction] = value
    with np.errstate(over="ignore"):
        d = d.astype(dtype)
    canon, report = I.normalize_depth(d, (H, W))
    assert canon.dtype == np.float32 and np.all(np.isfinite(canon))
    assert np.all((canon == 0) | ((canon > 0) & (canon <= I.MAX_DEPTH_MM)))
    d64 = d.astype(np.float64)  # float16 cannot hold MAX_DEPTH_MM: compare in float64
    bad = ~np.isfinite(d64) | (d64 < 0) | (d64 > I.MAX_DEPTH_MM)
    assert report.invalidated == int(bad.sum()) and np.all(canon[bad] == 0)
    out = outcome(scene["est"], scene["rgb"], d, K0, [InstanceInput(OBJ, scene["mask"])])
    assert not isinstance(out, Exception), out


@given(dcx=st.floats(-900, 900), dcy=st.floats(-700, 700), aspect=st.floats(0.25, 4.0),
       f_scale=st.sampled_from([1e-2, 0.5, 1.0, 2.0, 100.0]), whole=st.booleans())
@FUZZ
def test_random_intrinsics(scene, dcx, dcy, aspect, f_scale, whole):
    K = _K(fx=572.4 * f_scale, fy=572.4 * f_scale * aspect, cx=325.3 + dcx, cy=242.0 + dcy)
    m = np.ones((H, W), bool) if whole else scene["mask"]
    out = outcome(scene["est"], scene["rgb"], scene["depth"], K, [InstanceInput(OBJ, m)])
    assert not isinstance(out, Exception), out


@given(h=st.integers(1, 700), w=st.integers(1, 900), channels=st.sampled_from(["gray", "gray1", "rgb", "rgba"]),
       bits=st.sampled_from([8, 16]))
@FUZZ
def test_random_image_sizes_and_formats(scene, h, w, channels, bits):
    rgb, depth, K, mask = _resized(scene, h, w)
    img = {"gray": cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), "rgb": rgb,
           "rgba": np.dstack([rgb, np.full((h, w), 255, np.uint8)])}.get(channels)
    if img is None:
        img = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None]
    if bits == 16:
        img = img.astype(np.uint16) * 257
    out = outcome(scene["est"], img, depth, K, [InstanceInput(OBJ, mask)])
    assert not isinstance(out, Exception), out


# ---- Kabsch kernels on degenerate point sets (found by the fuzz above: a 2 px object) ------------


@given(seed=st.integers(0, 2 ** 16), n=st.integers(3, 12), k=st.integers(1, 2), z=st.sampled_from([600.0, 30000.0]))
@settings(max_examples=60, derandomize=True, deadline=None, database=None)
def test_refit_on_coincident_scene_points_is_rigid_or_refused(seed, n, k, z):
    """Many patches of a tiny object land on 1-2 pixels: H has rank <= 1 and the refit must refuse
    (it returned a rank-deficient 'rotation' before)."""
    from geo6dpose.inference.ransac import _fit

    rng = np.random.default_rng(seed)
    dst = (rng.uniform(-50, 50, (k, 3)) + [0, 0, z])[rng.integers(0, k, n)]
    src = rng.uniform(-60, 60, (n, 3))
    R, t = np.empty((3, 3)), np.empty(3)
    if _fit(src, dst, np.arange(n), n, R, t, np.empty((12, 3))):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


@given(seed=st.integers(0, 2 ** 16), log_eps=st.floats(-12, 0))
@settings(max_examples=60, derandomize=True, deadline=None, database=None)
def test_sample_fit_on_near_collinear_triangles_is_rigid(seed, log_eps):
    from geo6dpose.inference.ransac import _fit3

    rng = np.random.default_rng(seed)
    src = rng.uniform(-60, 60, (3, 3))
    dst = rng.uniform(-60, 60, (3, 3))
    dst[2] = 2 * dst[1] - dst[0] + rng.normal(0, 10.0 ** log_eps, 3)
    R, t = np.empty((3, 3)), np.empty(3)
    if _fit3(src, dst, 0, 1, 2, R, t):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


# ---- the normaliser itself ---------------------------------------------------------------------


def test_rgb_normalisation_values():
    g = np.array([[0, 128, 255]], np.uint8)
    assert np.array_equal(I.normalize_rgb(g), np.repeat(g[..., None], 3, 2))
    assert np.array_equal(I.normalize_rgb(g[..., None]), np.repeat(g[..., None], 3, 2))
    rgba = np.array([[[1, 2, 3, 4]]], np.uint8)
    assert I.normalize_rgb(rgba).tolist() == [[[1, 2, 3]]]
    u16 = np.array([[0, 128, 257, 32896, 65535]], np.uint16)  # v / 257 rounded
    assert I.normalize_rgb(u16)[0, :, 0].tolist() == [0, 0, 1, 128, 255]
    f = np.array([[0.0, 0.5, 1.0]])
    assert I.normalize_rgb(f)[0, :, 0].tolist() == [0, 128, 255]
    assert I.normalize_rgb(np.zeros((2, 3, 3), np.uint8)).flags["C_CONTIGUOUS"]


def test_depth_normalisation_counts_and_bounds():
    d = np.array([[np.nan, np.inf, -np.inf, -1.0, 0.0, 500.0, I.MAX_DEPTH_MM, I.MAX_DEPTH_MM * 1.001]])
    keep = d.copy()
    canon, rep = I.normalize_depth(d, d.shape)
    assert canon.tolist() == [[0, 0, 0, 0, 0, 500.0, I.MAX_DEPTH_MM, 0]]
    assert (rep.non_finite, rep.negative, rep.beyond_max, rep.invalidated) == (3, 1, 1, 5)
    assert np.array_equal(d, keep, equal_nan=True)  # the caller's array is untouched
    assert I.normalize_depth(None, (2, 2)) == (None, I.DepthReport())


@pytest.mark.parametrize("bad, where", [
    (lambda: I.normalize_rgb(np.zeros((0, 4, 3), np.uint8)), "rgb:"),
    (lambda: I.normalize_rgb([[1, 2], [3]]), "rgb:"),
    (lambda: I.normalize_rgb(np.zeros((4, 4, 5), np.uint8)), "rgb:"),
    (lambda: I.normalize_depth(np.zeros((3, 3), complex), (3, 3)), "depth:"),
    (lambda: I.validate_K(np.eye(4)), "K:"),
    (lambda: I.validate_K([[1, 0, 0], [0, np.inf, 0], [0, 0, 1]]), "K:"),
    (lambda: I.normalize_mask(np.zeros((3, 3, 2)), (3, 3), "instances[4].mask"), "instances[4].mask:"),
    (lambda: I.validate_instances([InstanceInput(1.5, np.zeros((2, 2)))], (2, 2), [1]), "instances[0].obj_id:"),
    (lambda: I.validate_instances([object()], (2, 2), [1]), "instances[0]:"),
])
def test_errors_are_one_line_and_name_the_input(bad, where):
    with pytest.raises(Geo6DError) as e:
        bad()
    msg = str(e.value)
    assert msg.startswith(where) and "\n" not in msg, msg
    if isinstance(e.value, I.InputError):
        assert msg.startswith(e.value.input + ":")


# ---- evaluator: pose errors of fuzzed estimates ------------------------------------------------

SPECIAL = [np.nan, np.inf, -np.inf, 0.0, 1e300, -1e300, 1e-300]
EVAL_W, EVAL_H = 160, 120  # VSD renders at a quarter of LM-O's size: same code path, 16x fewer pixels
K_EVAL = np.array([[143.1, 0, 81.3], [0, 143.4, 60.5], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def eval_scene():
    mesh = procedural_objects(0)[3]
    R_gt = Rotation.from_euler("xyz", [20, 40, -10], degrees=True).as_matrix()
    T_gt = make_transform(R_gt, np.array([10.0, -5, 600]))
    with Renderer(EVAL_W, EVAL_H, znear=S.VSD_ZNEAR, zfar=S.VSD_ZFAR) as r:
        depth = r.render([mesh], T_gt[None], K_EVAL, depth_only=True).depth
        yield mesh, T_gt, depth, r


@st.composite
def fuzzed_poses(draw):
    """A near-GT pose with some entries replaced by specials, scaled, sheared or collapsed."""
    R = Rotation.from_rotvec(draw(st.tuples(*[st.floats(-0.3, 0.3)] * 3))).as_matrix()
    t = np.array(draw(st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-60, 60))))
    kind = draw(st.sampled_from(["rigid", "special", "scaled", "sheared", "zero R", "huge t"]))
    if kind == "special":
        flat = np.concatenate([R.ravel(), t])
        for i, v in draw(st.lists(st.tuples(st.integers(0, 11), st.sampled_from(SPECIAL)), min_size=1, max_size=3)):
            flat[i] = v
        R, t = flat[:9].reshape(3, 3), flat[9:]
    elif kind == "scaled":
        R = R * draw(st.sampled_from([1e-6, 0.5, 1.5, 1e6]))
    elif kind == "sheared":
        R = R + np.triu(np.full((3, 3), draw(st.floats(-0.5, 0.5))), 1)
    elif kind == "zero R":
        R = np.zeros((3, 3))
    elif kind == "huge t":
        t = t + np.array(draw(st.sampled_from([[0, 0, 1e300], [1e300, 0, 0], [0, 0, -1e9]])))
    return kind, R, t


@given(pose=fuzzed_poses())
@settings(max_examples=2 * N_EXAMPLES, derandomize=True, deadline=None, database=None)
def test_pose_errors_of_fuzzed_estimates(eval_scene, pose):
    mesh, T_gt, depth, renderer = eval_scene
    kind, R, t = pose
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    pts, syms = mesh.vertices, np.eye(4)[None]
    with np.errstate(invalid="ignore", over="ignore"):
        R_e, t_e = R @ R_gt, t_gt + t  # the perturbation applied to the GT (specials propagate)
    e_mssd = float(M.mssd(R_e, t_e, R_gt, t_gt, pts, syms, diameter=mesh.diameter))
    e_mspd = float(M.mspd(R_e, t_e, R_gt, t_gt, K_EVAL, pts, syms))
    for e in (e_mssd, e_mspd):
        assert not np.isnan(e) and (e >= 0), (kind, e)  # finite >= 0 or +inf; never NaN
    finite_pose = np.all(np.isfinite(R_e)) and np.all(np.isfinite(t_e))
    if not finite_pose:
        assert e_mssd == np.inf and e_mspd == np.inf
    e_vsd = M.vsd(R_e, t_e, R_gt, t_gt, depth, K_EVAL, mesh, mesh.diameter, renderer=renderer)
    assert e_vsd.shape == (len(M.VSD_TAUS),) and np.all((e_vsd >= 0) & (e_vsd <= 1)), (kind, e_vsd)
    if not finite_pose or kind == "zero R":  # nothing to draw: the worst VSD
        assert np.all(e_vsd == 1)


def test_vsd_applies_a_non_rigid_rotation_as_given(eval_scene):
    """A uniformly scaled R is drawn scaled (bop_toolkit applies the matrix), not normalised away."""
    mesh, T_gt, _, r = eval_scene
    T = T_gt.copy()
    T[:3, :3] *= 0.5
    half = M.render_distance(r, mesh, T, K_EVAL, EVAL_W, EVAL_H)
    full = M.render_distance(r, mesh, T_gt, K_EVAL, EVAL_W, EVAL_H)
    nothing = M.render_distance(r, mesh, np.full((4, 4), np.nan), K_EVAL, EVAL_W, EVAL_H)
    assert 0 < (half > 0).sum() < 0.5 * (full > 0).sum()  # area ~ 1/4
    assert not nothing.any()


# ---- evaluator: whole evaluations on the real LM-O image ---------------------------------------

COLS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


@pytest.fixture(scope="module")
def lmo_image3(bop_root, shared_data):
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.bop.results import ResultTable, read_results_csv

    ds = BopDataset(bop_root, "lmo")
    gt = read_results_csv(shared_data / "bop_results" / "gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv")
    sel = np.flatnonzero((gt.scene_id == 2) & (gt.im_id == 3))
    table = ResultTable(*(getattr(gt, k)[sel].copy() for k in COLS))
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)]
    return ds, table, targets


def _table(base, **rows):
    from geo6dpose.bop.results import ResultTable

    return ResultTable(*(rows.get(k, getattr(base, k)).copy() for k in COLS))


@pytest.mark.parametrize("case", ["NaN R", "inf t", "NaN t", "huge t", "zero R", "sheared R"])
def test_evaluation_of_broken_estimates(lmo_image3, case):
    """Broken estimates of 3 of the 8 targets: those 3 miss (VSD, MSSD, MSPD), the others still match."""
    ds, gt, targets = lmo_image3
    R, t = gt.R.copy(), gt.t.copy()
    bad = slice(0, 3)
    if case == "NaN R":
        R[bad] = np.nan
    elif case == "inf t":
        t[bad, 2] = np.inf
    elif case == "NaN t":
        t[bad, 0] = np.nan
    elif case == "huge t":
        t[bad] = 1e300
    elif case == "zero R":
        R[bad] = 0.0
    else:
        R[bad] = R[bad] + np.triu(np.full((3, 3), 5.0), 1)
    metrics = ("vsd", "mssd", "mspd") if case in ("NaN R", "zero R") else ("mssd", "mspd")
    res = S.evaluate(ds, _table(gt, R=R, t=t), targets, metrics=metrics, progress=False)
    n = len(targets)
    for m in metrics:
        rec = res.metrics[m]
        assert np.all(np.isfinite(rec.recalls))
        if case == "zero R" and m == "mspd":  # a point-sized projection can be within 50 px of a small object
            assert (n - 3) / n <= rec.average_recall <= 1.0
        else:
            assert rec.average_recall == pytest.approx((n - 3) / n), (m, rec.recalls)
    assert np.isfinite(res.average_time_per_image)


def test_evaluation_of_empty_duplicate_and_misplaced_estimates(lmo_image3):
    ds, gt, targets = lmo_image3
    empty = S.evaluate(ds, _table(gt, **{k: getattr(gt, k)[:0] for k in COLS}), targets, progress=False)
    assert empty.estimates_evaluated == 0 and empty.scores()["bop19_average_recall"] == 0.0
    assert empty.average_time_per_image == -1.0
    dup = _table(gt, **{k: np.concatenate([getattr(gt, k)] * 3) for k in COLS})
    r = S.evaluate(ds, dup, targets, metrics=("mssd", "mspd"))
    assert r.estimates_evaluated == len(targets) and r.metrics["mssd"].average_recall == 1.0
    # estimates of known objects in an image whose targets do not include them are ignored
    other = _table(gt, im_id=np.full(len(gt), 4))
    r = S.evaluate(ds, other, targets, metrics=("mssd",))
    assert r.estimates_evaluated == 0 and r.metrics["mssd"].average_recall == 0.0
    # NaN scores rank last, NaN / inf times are "unknown" (-1), never a NaN in scores_bop19.json
    r = S.evaluate(ds, _table(gt, score=np.full(len(gt), np.nan), time=np.full(len(gt), np.nan)), targets,
                   metrics=("mssd",))
    assert r.metrics["mssd"].average_recall == 1.0 and r.scores()["bop19_average_time_per_image"] == -1.0
    with pytest.raises(ConfigError) as e:
        S.evaluate(ds, _table(gt, obj_id=np.full(len(gt), 99)), targets, metrics=("mssd",))
    assert "\n" not in str(e.value) and "99" in str(e.value)
