"""One detected instance through the estimator's stages, every intermediate kept (the book's walk-through).

:func:`walkthrough` is what the pages ``01_problem_and_data`` (Fig. 2), ``03_mutual_filtering`` and
``04_pose_hypotheses_wae`` display: crop -> backbone -> PCA (:func:`geo6dpose.diagnostics.probe.scene_stage`)
-> mutual nearest neighbours, template scores and top-k (``rank_templates``) -> RANSAC-Kabsch per
top-k template (``hypotheses``) -> WAE of each hypothesis (``scene_cloud``, ``alignment_errors``)
-> selection; the last three are one estimator stage, ``select`` (its fallback rules included). Every
stage is the estimator's own method, the ones :meth:`Geo6DPoseEstimator._estimate_instance` calls, so
the record cannot drift from the estimator; ``tests/test_walkthrough.py`` checks that its selected pose
is the estimator's. Like the probe it places no fallback pose and runs no refiner: where the
estimator would fall back, the later fields are None and ``fallback`` says why.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from geo6dpose.diagnostics.probe import scene_stage
from geo6dpose.inference import crop as cropping
from geo6dpose.inference.estimator import Hypotheses, TemplateRanking


@dataclass(frozen=True)
class Walkthrough:
    """The intermediates of one instance (g = backbone grid, N = described scene patches, V =
    templates of the object, k = top-k; mm and the camera frame throughout).

    Attributes:
        obj_id: the object.  mask: (HxW) bool, the instance mask.
        crop: the virtual crop camera (:class:`geo6dpose.inference.crop.CropCamera`; ``range_mm`` = rho).
        crop_rgb: (S x S x 3) uint8, the image warped into the crop (what the backbone sees).
        use: (g*g,) bool, the crop patches described; ``scene_idx`` (N,) their indices.
        n_scene: N_s, foreground patches with valid depth (N = N_s unless N_s < ``min_scene_points``).
        xyz: (g*g x 3) the crop patches' scene points (camera frame).
        desc: (N x D_pca) unit-norm PCA descriptors of the described patches.
        ranking: :class:`geo6dpose.inference.estimator.TemplateRanking`: ``match`` (mutual NN,
            :class:`geo6dpose.inference.matching.MatchResult`, V x N), ``scores`` (V,), ``top`` (k,).
        hypotheses: :class:`geo6dpose.inference.estimator.Hypotheses`: ``src`` (k x N x 3) model-frame
            template points matched to each scene patch, ``valid`` (k x N) mutual, ``ransac``
            (``T_scene_from_model`` (k x 4 x 4) = T_cam_from_obj, ``n_inliers`` (k,), ``inlier_mask``
            (k x N), ``valid`` (k,)), ``tau`` (mm); None where the estimator falls back before RANSAC.
        dst: (k x N x 3) the scene points of the correspondences (camera frame), or None.
        cloud: (<=4000 x 3) the masked depth's seeded point cloud the WAE reads, or None.
        wae: (k,) WAE of every hypothesis (mm; inf where undefined), or None.
        selected: index into ``top`` of the hypothesis ``selector`` picks, or None.
        T_cam_from_obj: (4x4) the selected pose (float64), or None.
        fallback: None, or why the estimator would fall back (then the fields after it are None).
    """

    obj_id: int
    mask: np.ndarray
    crop: cropping.CropCamera
    crop_rgb: np.ndarray
    use: np.ndarray
    n_scene: int
    xyz: np.ndarray
    desc: torch.Tensor
    ranking: TemplateRanking
    hypotheses: Hypotheses | None = None
    dst: torch.Tensor | None = None
    cloud: np.ndarray | None = None
    wae: np.ndarray | None = None
    selected: int | None = None
    T_cam_from_obj: np.ndarray | None = None
    fallback: str | None = None

    @property
    def scene_idx(self) -> np.ndarray:
        """(N,) indices into the g*g crop patches of the described ones."""
        return np.nonzero(self.use)[0]

    @property
    def match(self):
        """The mutual nearest-neighbour result against every template (``ranking.match``)."""
        return self.ranking.match

    @property
    def scores(self) -> np.ndarray:
        """(V,) template scores (float)."""
        return self.ranking.scores.float().cpu().numpy()

    @property
    def top(self) -> np.ndarray:
        """(k,) template indices that reach RANSAC, best score first."""
        return self.ranking.top.cpu().numpy()

    @property
    def template_index(self) -> int | None:
        """The template of the selected hypothesis (None without one)."""
        return None if self.selected is None else int(self.top[self.selected])


def walkthrough(est, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, obj_id: int, mask: np.ndarray,
                selector: str | None = None, ransac: bool = True) -> Walkthrough | None:
    """One instance (``mask`` (HxW) of object ``obj_id`` in ``rgb`` (HxWx3) uint8, ``depth`` (HxW) mm,
    ``K`` (3x3)) through the stages of estimator ``est`` (a :class:`Geo6DPoseEstimator`).

    ``selector`` (``wae`` | ``max_inliers``) overrides ``est.cfg.selector``; ``ransac=False`` stops
    after the template ranking (the fields from ``hypotheses`` on stay None, ``fallback`` too). Inputs are used as given
    (the estimator's :func:`prepare_inputs` cleaning is not applied: pass clean BOP data). Returns None
    for an empty mask or a crop without a foreground patch (the estimator's fallbacks before matching).
    """
    mask = np.asarray(mask, bool)
    stage = scene_stage(est, rgb, depth, K, obj_id, mask)
    if stage is None:
        return None
    cam, desc, use, n_s, xyz = stage
    ranking = est.rank_templates(obj_id, desc)
    head = dict(obj_id=obj_id, mask=mask, crop=cam, crop_rgb=cropping.warp(rgb, cam), use=use, n_scene=n_s, xyz=xyz,
                desc=desc, ranking=ranking)
    if not ransac:
        return Walkthrough(**head)
    sel = est.select(obj_id, ranking, use, n_s, xyz, mask, depth, K, selector=selector)
    dst = None if sel.hypotheses is None else \
        torch.from_numpy(xyz[np.nonzero(use)[0]]).to(est.device)[None].expand(len(ranking.top), -1, -1)
    return Walkthrough(**head, hypotheses=sel.hypotheses, dst=dst, cloud=sel.cloud, wae=sel.wae, selected=sel.best,
                       T_cam_from_obj=sel.T_cam_from_obj, fallback=sel.fallback)
