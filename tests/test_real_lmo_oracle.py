"""The pipeline on the real LM-O image 3 with oracle descriptors (GT model coordinates as colours).

Real depth, real GT visible masks, real intrinsics: only the descriptors are idealised, so this
checks crop, back-projection, matching, RANSAC-Kabsch and WAE on real sensor data.
"""
import numpy as np
import pytest

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.metrics import mspd, mssd, symmetry_transforms
from geo6dpose.config import InferenceConfig
from geo6dpose.inference.estimator import Geo6DPoseEstimator, InstanceInput, ObjectModel
from geo6dpose.onboarding.onboard import onboard_object, resolve_template_distance
from geo6dpose.onboarding.templates import model_centre
from geo6dpose.render import Renderer

from oracle import FLAT, OracleBackbone, coordinate_coloured, oracle_onboarding


@pytest.fixture(scope="module")
def lmo(bop_root):
    ds = BopDataset(bop_root, "lmo")
    targets = [t for t in ds.targets() if (t.scene_id, t.im_id) == (2, 3)]
    priors = protocols.build_priors(ds, "gt", targets=targets)[(2, 3)]
    gts = {g.obj_id: g for g in ds.gt(2, 3)}
    cam = ds.camera(2, 3)
    meshes = {o: coordinate_coloured(ds.model(o)) for o in gts}
    with Renderer(cam.width, cam.height) as r:
        oids = sorted(gts)
        coords = r.render([meshes[o] for o in oids], np.stack([gts[o].T_cam_from_obj for o in oids]), cam.K, **FLAT).rgb
    # the default geometry: templates at LM-O's typical depth, as onboard_dataset resolves it
    backbone, cfg = OracleBackbone(), resolve_template_distance(oracle_onboarding(alpha=60.0), ds)
    assert cfg.scene_distance_mm is not None
    with Renderer(420, 420) as r:
        dbs = {o: onboard_object(meshes[o], o, ds.models_info[o].diameter, cam, cfg, backbone, r, progress=False)
               for o in oids}
    objects = {o: ObjectModel(ds.models_info[o].diameter, ds.model_eval_points(o)[::20].astype(np.float32),
                              model_centre(meshes[o])) for o in oids}
    est = Geo6DPoseEstimator(dbs, objects, backbone, InferenceConfig(), cfg.object_px)
    res = est.estimate_image(coords, ds.depth(2, 3), cam.K, [InstanceInput(p.obj_id, p.mask) for p in priors])
    return ds, gts, cam, res


def test_oracle_on_real_depth_recovers_visible_objects(lmo):
    ds, gts, cam, res = lmo
    rows = []
    for p in res.poses:
        g, info = gts[p.obj_id], ds.models_info[p.obj_id]
        pts, syms = ds.model_eval_points(p.obj_id), symmetry_transforms(info)
        Te, Tg = p.T_cam_from_obj, g.T_cam_from_obj
        e_mssd = float(mssd(Te[:3, :3], Te[:3, 3], Tg[:3, :3], Tg[:3, 3], pts, syms))
        e_mspd = float(mspd(Te[:3, :3], Te[:3, 3], Tg[:3, :3], Tg[:3, 3], cam.K, pts, syms))
        rows.append((p.obj_id, g.visib_fract, e_mssd / info.diameter, e_mspd, p.fallback))
    print("\nobj visib MSSD/d MSPD(px) fallback")
    for r in rows:
        print(f"{r[0]:3d} {r[1]:.2f} {r[2]:.3f} {r[3]:6.1f} {r[4]}")
    good = [r for r in rows if r[1] > 0.5]
    assert len(good) >= 6
    # real depth is noisy and the eggbox/glue are half hidden by unannotated clutter: most, not all
    assert sum(r[2] < 0.05 for r in good) >= len(good) - 1, rows
    assert all(r[2] < 0.1 for r in good), rows
