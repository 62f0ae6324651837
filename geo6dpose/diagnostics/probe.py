"""The estimator's intermediates per instance, for the ablation pages (Tables 5 and 6).

:func:`probe_instance` calls the estimator's own stage methods (``crop``, ``describe_crops``,
``scene_patches``, ``project_patches``, ``rank_templates``, ``hypotheses``, ``scene_cloud``,
``alignment_errors``: what :meth:`Geo6DPoseEstimator._estimate_instance` calls, so the two cannot
drift) and keeps what the estimator throws away: every template's score,
every top-k hypothesis with its inlier count and both terms of its WAE (numerator = WAE x
denominator, the denominator being :func:`geo6dpose.inference.wae.mask_support`). It has no
fallback and no refiner; ``tests/test_probe.py`` checks that its WAE choice is the estimator's
pose. :func:`scores_at_dims` scores the templates with descriptors cut to fewer PCA components
(Table 3's sweep). :func:`probe_run` applies them to the instances of one grid run (its data,
protocol, objects, templates and inference settings).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from geo6dpose import pipeline
from geo6dpose.experiments.specs import dataset_run
from geo6dpose.inference import crop as cropping
from geo6dpose.inference.matching import match_layout, pack_flat, template_scores
from geo6dpose.inference.wae import mask_support, select_hypothesis


@dataclass
class InstanceProbe:
    """One instance's intermediates (k = ``top_k``, V = templates of the object).

    Attributes:
        scene_id, im_id, obj_id: the instance.
        T_gt: (4x4) GT ``T_cam_from_obj`` (None when the image has no single GT of the object).
        R_crop_from_cam: (3x3) the crop camera's rotation (the frame templates are compared in).
        scores: (V,) template scores (sparse mutual-NN score, ``matching.template_scores``).
        top: (k,) template indices that reach RANSAC, best score first.
        T_hyp: (kx4x4) RANSAC hypotheses ``T_cam_from_obj``.
        n_inliers: (k,) inliers per hypothesis.  valid: (k,) bool, >= ``min_inliers``.
        wae_num: (k,) mean distance (mm) of the transformed correspondences to the scene cloud.
        wae_den: (k,) fraction of model points projecting into the mask.
        n_scene: N_s, foreground scene patches with depth.
    """

    scene_id: int
    im_id: int
    obj_id: int
    T_gt: np.ndarray | None
    R_crop_from_cam: np.ndarray
    scores: np.ndarray
    top: np.ndarray
    T_hyp: np.ndarray
    n_inliers: np.ndarray
    valid: np.ndarray
    wae_num: np.ndarray
    wae_den: np.ndarray
    n_scene: int

    @property
    def wae(self) -> np.ndarray:
        """(k,) WAE = numerator / denominator (inf where the denominator is 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.wae_den > 0, self.wae_num / np.where(self.wae_den > 0, self.wae_den, 1), np.inf)

    def choice(self, selector: str) -> int | None:
        """Index into the hypotheses chosen by ``selector`` (``wae`` | ``max_inliers``)."""
        return select_hypothesis(self.wae, self.n_inliers, self.valid, selector)


def scene_stage(est, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, obj_id: int, mask: np.ndarray):
    """The estimator's crop, backbone and PCA of one instance (its own stage methods): ``(crop
    camera, desc (N x D_pca) unit-norm, use (g*g,) bool patches described, n_s, xyz (g*g x 3)
    patch points)``, or None for an empty mask / no foreground patch."""
    mask = np.asarray(mask, bool)
    cam = est.crop(obj_id, mask, depth, K)
    if cam is None:
        return None
    feat = est.describe_crops([cropping.warp(rgb, cam)])[0]
    use, n_s, xyz = est.scene_patches(cam, mask, depth, K)
    if not use.any():
        return None
    return cam, est.project_patches(obj_id, feat, use), use, n_s, xyz


_truncated: dict = {}


def truncated_layout(est, obj_id: int, dim: int):
    """The object's templates packed for matching with only the first ``dim`` PCA components.

    The stored descriptors are ``normalize(W^T (x - mean))``; keeping the first ``dim`` columns
    and renormalising gives exactly the ``dim``-component PCA projection (the components are
    the covariance's eigenvectors by decreasing variance), so no refit is needed."""
    key = (id(est), obj_id, dim)
    if key not in _truncated:
        db = est.databases[obj_id]
        d = torch.from_numpy(np.asarray(db.descriptors[:, :dim], np.float32))
        _truncated.clear()  # one at a time: a 396-template float32 copy is ~100 MB
        _truncated[key] = pack_flat(torch.nn.functional.normalize(d, dim=-1), db.offsets, torch.float32, est.device)
    return _truncated[key]


def scores_at_dims(est, obj_id: int, desc: torch.Tensor, dims) -> dict[int, np.ndarray]:
    """``{dim: (V,) template scores}`` with scene and template descriptors cut to ``dim`` PCA components."""
    out = {}
    for dim in dims:
        q = torch.nn.functional.normalize(desc[:, :dim].float(), dim=-1)
        match = match_layout(q, truncated_layout(est, obj_id, dim), dtype=torch.float32)
        out[dim] = template_scores(match, len(q), est.cfg.gamma).float().cpu().numpy()
    return out


def probe_instance(est, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, obj_id: int, mask: np.ndarray,
                   top_k: int | None = None, ransac: bool = True, stage=None
                   ) -> tuple[np.ndarray, np.ndarray, "InstanceProbe | None"]:
    """Intermediates of one instance under estimator ``est``; ``top_k`` overrides ``est.cfg.top_k``;
    ``ransac=False`` stops after the template scores (probe None); ``stage``: a
    :func:`scene_stage` result to reuse.

    Returns ``(scores (V,), R_crop_from_cam (3x3), probe)``; ``probe`` is None (scores still
    returned, RANSAC not run) where the estimator would fall back (too few scene points or no
    valid hypothesis). Scores and rotation are None when the mask is empty or has no patch.
    """
    cfg = est.cfg
    mask = np.asarray(mask, bool)
    stage = scene_stage(est, rgb, depth, K, obj_id, mask) if stage is None else stage
    if stage is None:
        return None, None, None
    cam, desc, use, n_s, xyz = stage
    ranking = est.rank_templates(obj_id, desc, top_k)
    scores_np = ranking.scores.float().cpu().numpy()
    if n_s < cfg.min_scene_points or not ransac:
        return scores_np, cam.R_crop_from_cam, None
    hyps = est.hypotheses(obj_id, ranking, use, xyz)
    if not bool(torch.as_tensor(hyps.ransac.valid).any()):
        return scores_np, cam.R_crop_from_cam, None
    cloud = est.scene_cloud(mask, depth, K)
    wae = est.alignment_errors(obj_id, hyps, cloud, mask, K)
    T = torch.as_tensor(hyps.ransac.T_scene_from_model).cpu().numpy().astype(np.float64)
    obj = est.objects[obj_id]
    den = mask_support(T, np.asarray(obj.model_points, np.float64), mask, np.asarray(K, np.float64))
    num = np.where(np.isfinite(wae), wae * den, np.inf)  # WAE = num / den (wae.py): undo the division
    probe = InstanceProbe(0, 0, obj_id, None, cam.R_crop_from_cam, scores_np, ranking.top.cpu().numpy(), T,
                          torch.as_tensor(hyps.ransac.n_inliers).cpu().numpy(),
                          torch.as_tensor(hyps.ransac.valid).cpu().numpy(), num, den, n_s)
    return scores_np, cam.R_crop_from_cam, probe


@dataclass
class RunProbe:
    """:func:`probe_run`'s output. ``instances``: one dict per instance with ``scene_id``, ``im_id``,
    ``obj_id``, ``scores`` (V,), ``R_crop_from_cam`` (3x3), ``T_gt`` (4x4 or None), ``probe``
    (:class:`InstanceProbe` or None) and ``scores_by_dim`` ({D: (V,)})."""

    instances: list[dict]
    template_rotations: np.ndarray  # (V x 3 x 3) R_cam_from_obj of the templates (crop frame)
    dataset: object  # the BopDataset
    estimator: object


def probe_run(spec, src, top_k: int | None = None, with_ransac: bool = True, pca_dims=(), log=None) -> RunProbe:
    """:func:`probe_instance` over the instances of grid run ``spec`` on data source ``src``.

    Uses the run's onboarding (cached templates; onboarded if missing), protocol and objects.
    ``with_ransac=False`` stops after the template scores (Table 5's ranking needs no more);
    ``pca_dims``: also each instance's ``scores_by_dim`` (:func:`scores_at_dims`).
    """
    ds = src.dataset()
    run = dataset_run(spec, src)
    priors = pipeline.build_priors(ds, run, pipeline.select_targets(ds, run))
    obj_ids = pipeline.prior_objects(priors, ds)
    tdirs = pipeline.onboard(ds, obj_ids, spec.onboarding, device=spec.inference.device, log=log or (lambda *a: None))
    est = pipeline.make_estimator(ds, tdirs, spec.inference, obj_ids)
    out = []
    for (scene_id, im_id), ps in sorted(priors.items()):
        rgb, depth, K = ds.rgb(scene_id, im_id), ds.depth(scene_id, im_id), ds.camera(scene_id, im_id).K
        gts = ds.gt(scene_id, im_id)
        for p in ps:
            same = [g for g in gts if g.obj_id == p.obj_id]
            stage = scene_stage(est, rgb, depth, K, p.obj_id, p.mask)
            scores, R_crop, probe = probe_instance(est, rgb, depth, K, p.obj_id, p.mask, top_k, with_ransac, stage)
            if probe is not None:
                probe.scene_id, probe.im_id = scene_id, im_id
                probe.T_gt = same[0].T_cam_from_obj if len(same) == 1 else None
            out.append({"scene_id": scene_id, "im_id": im_id, "obj_id": p.obj_id, "scores": scores,
                        "R_crop_from_cam": R_crop, "T_gt": same[0].T_cam_from_obj if len(same) == 1 else None,
                        "probe": probe, "scores_by_dim": {},
                        "_desc": None if stage is None else stage[1]})
    for dim in pca_dims:  # dimension-major: each truncated template layout is built once
        for inst in out:
            if inst["_desc"] is not None:
                inst["scores_by_dim"].update(scores_at_dims(est, inst["obj_id"], inst["_desc"], [dim]))
    for inst in out:
        del inst["_desc"]
    R_tpl = {o: est.databases[o].T_cam_from_obj[:, :3, :3] for o in obj_ids}
    return RunProbe(out, R_tpl[obj_ids[0]] if len(obj_ids) == 1 else R_tpl, ds, est)
