"""The Geo6DPose estimator: detected instance -> 6D pose (paper Sec. 3.4-3.5).

Per image: crop every instance with its virtual camera, describe all crops in one backbone
pass, then per instance: PCA-project the foreground scene patches that have valid depth (N_s),
mutual nearest neighbours against all templates of the object at once, template scores and
top-k, RANSAC-Kabsch on the 3D-3D correspondences of each top-k template (one batched call),
and selection by the Weighted Alignment Error (or max inliers, the ablation).

Fallback (never a crash): with fewer than ``min_scene_points`` valid scene patches, or no
hypothesis with ``min_inliers`` inliers, the best-scoring template's rotation is placed with the
model centre at the crop's centre range (the masked depth's median range plus the object's
surface-to-centre offset; box scale when depth is missing) on the ray through the mask box's
centre; the estimate is flagged with the reason.

Confidence (the CSV ``score`` that BOP's top-inst_count selection uses):
``score = 1 / (1 + WAE / tau)`` with tau = 0.05 d, in (0, 1], floored at 0.002; fallback poses
get ``0.001 * template score`` (at most 0.001) so they rank below every geometric estimate.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from geo6dpose.config import InferenceConfig, torch_dtype
from geo6dpose.errors import ConfigError
from geo6dpose.features.patches import foreground_patches, patch_centres
from geo6dpose.geometry import make_transform
from geo6dpose.inference import crop as cropping
from geo6dpose.inference.inputs import DepthReport, prepare_inputs
from geo6dpose.inference.matching import match_layout, pack_flat, template_scores, top_k_templates
from geo6dpose.inference.ransac import ransac_kabsch
from geo6dpose.inference.refine import IcpParams, RefineResult, check_refiner, load_open3d, refine_pose
from geo6dpose.inference.wae import select_hypothesis, weighted_alignment_error
from geo6dpose.onboarding.database import TemplateDatabase

STAGES = ("crop", "backbone", "pca", "matching", "ransac", "wae", "refine")
FALLBACK_SCORE_SCALE = 1e-3  # fallback score = this x the best template's score (<= 1)
GEOMETRIC_SCORE_FLOOR = 2e-3  # every geometric estimate scores at least this
SCENE_CLOUD_POINTS = 4000  # the WAE's scene cloud: a seeded subsample of the masked depth


@dataclass
class TemplateRanking:
    """The templates of one object ranked against one crop (V templates, k = top-k).

    Attributes:
        match: the mutual-NN result (:func:`geo6dpose.inference.matching.match_layout`).
        scores: (V,) template scores.  top: (k,) template indices that reach RANSAC, best first.
    """

    match: object
    scores: torch.Tensor
    top: torch.Tensor


@dataclass
class Hypotheses:
    """RANSAC-Kabsch on the top-k templates' correspondences (N = described scene patches).

    Attributes:
        src: (k x N x 3) model-frame template points matched to each scene patch (mm).
        valid: (k x N) bool, mutual matches.  ransac: :class:`geo6dpose.inference.ransac` result
        (``T_scene_from_model (k x 4 x 4)``, ``n_inliers``, ``valid``).  tau: inlier threshold (mm).
    """

    src: torch.Tensor
    valid: torch.Tensor
    ransac: object
    tau: float


@dataclass(frozen=True)
class Selection:
    """What RANSAC-Kabsch and the WAE made of one instance's template ranking (k = top-k).

    Attributes:
        hypotheses: :class:`Hypotheses` of the top-k templates; None when there were too few
            scene points to run RANSAC.
        cloud: (<=4000 x 3) the masked depth's point cloud the WAE read (mm), or None.
        wae: (k,) float64 WAE of every hypothesis (mm; inf where undefined), or None.
        best: index into the top-k of the selected hypothesis, or None.
        fallback: None, or why the estimator falls back (every field after the failing stage is None).
    """

    hypotheses: Hypotheses | None = None
    cloud: np.ndarray | None = None
    wae: np.ndarray | None = None
    best: int | None = None
    fallback: str | None = None

    @property
    def T_cam_from_obj(self) -> np.ndarray | None:
        """(4x4) float64 the selected hypothesis' pose, or None."""
        if self.best is None:
            return None
        return torch.as_tensor(self.hypotheses.ransac.T_scene_from_model)[self.best].cpu().numpy().astype(np.float64)


@dataclass(frozen=True)
class InstanceInput:
    """One instance to estimate: which object, where (visible mask), and the detector's score."""

    obj_id: int
    mask: np.ndarray
    det_score: float = 1.0


@dataclass
class PoseResult:
    """The estimate of one instance.

    Attributes:
        T_cam_from_obj: (4x4) mm.  score: confidence (see module doc).
        fallback: None, or why the geometric pipeline could not produce the pose.
        template_index: the template the pose came from (-1 if none).
        n_scene_points: N_s.  n_correspondences / n_inliers: of the selected hypothesis.
        wae: its Weighted Alignment Error (mm; inf when undefined); of the refined pose when refined.
        refinement: None when ``InferenceConfig.refine == "none"`` or the pose is a fallback; else the
            refiner's outcome (applied / rejected / skipped, why, ICP statistics, its time).
    """

    obj_id: int
    T_cam_from_obj: np.ndarray
    score: float
    fallback: str | None
    template_index: int
    n_scene_points: int
    n_correspondences: int = 0
    n_inliers: int = 0
    wae: float = float("inf")
    det_score: float = 1.0
    refinement: RefineResult | None = None


def fallback_kind(reason: str) -> str:
    """A fallback reason with its numbers replaced by N: the key summaries group fallbacks by
    ("3 valid scene points < 20" and "17 valid scene points < 20" are one kind)."""
    return re.sub(r"\d+(\.\d+)?", "N", reason)


@dataclass
class ImageResult:
    """The poses of one image, its time (s) in all and per stage, and what input cleaning did:
    ``depth_report`` counts the depth pixels set to 0 (NaN/inf, negative, beyond 100 m)."""

    poses: list[PoseResult]
    time_s: float
    stage_s: dict = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    depth_report: DepthReport = field(default_factory=DepthReport)


@dataclass
class ObjectModel:
    """What inference needs of an object besides its templates."""

    diameter: float
    model_points: np.ndarray  # (P x 3) CAD points for the WAE denominator (seeded subsample)
    centre: np.ndarray  # (3,) the point templates look at (model box centre)
    surface_points: np.ndarray | None = None  # (Qx3) area-uniform surface samples for ICP (seeded)
    surface_normals: np.ndarray | None = None  # (Qx3) their unit face normals


class _Clock:
    def __init__(self, device: torch.device):
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        self.t = {s: 0.0 for s in STAGES}

    def __call__(self, stage: str, t0: float) -> float:
        self.sync()
        now = time.perf_counter()
        self.t[stage] += now - t0
        return now


class Geo6DPoseEstimator:
    """Estimates poses of instances of onboarded objects.

    Args:
        databases: ``{obj_id: TemplateDatabase}`` built with the same backbone.
        objects: ``{obj_id: ObjectModel}``.
        backbone: a loaded Backbone (``extract``, ``input_size``, ``patch_size``, ``grid``).
        cfg: inference options.  object_px: d_px used at onboarding (crop scale).
    """

    def __init__(self, databases: dict[int, TemplateDatabase], objects: dict[int, ObjectModel], backbone,
                 cfg: InferenceConfig = InferenceConfig(), object_px: float | None = None):
        self.cfg, self.backbone, self.objects, self.databases = cfg, backbone, objects, databases
        if check_refiner(cfg.refine) == "icp":
            load_open3d()  # its ~1 s import would otherwise land in the first instance's refine time
        for name, allowed in (("patch_depth", ("median", "centre")), ("crop_reference", ("centre", "surface"))):
            if getattr(cfg, name) not in allowed:
                raise ConfigError(f"InferenceConfig.{name} must be one of {allowed}, got {getattr(cfg, name)!r}")
        self.device = torch.device(cfg.device)
        self.dtype = torch_dtype("InferenceConfig.dtype", cfg.dtype)  # backbone
        self.matching_dtype = torch_dtype("InferenceConfig.matching_dtype", cfg.matching_dtype)
        first = next(iter(databases.values()))
        self.object_px = object_px or float(first.meta.get("config", {}).get("object_px", 336.0))
        self._templates: dict[int, tuple] = {}
        g, P = backbone.grid, backbone.patch_size
        self.uv_crop = patch_centres(g, P)

    def surface_to_centre_mm(self, obj_id: int) -> float:
        """The object's crop scale reference offset (:mod:`geo6dpose.inference.crop`), from its
        database (0 for databases built before it was stored, or with ``crop_reference="surface"``)."""
        if self.cfg.crop_reference == "surface":
            return 0.0
        return float(self.databases[obj_id].meta.get("surface_to_centre_mm", 0.0))

    def padded(self, obj_id: int):
        """The object's templates as padded tensors in the matching dtype (for notebooks; built
        on each call: inference itself keeps only :meth:`templates`)."""
        return self.databases[obj_id].padded(self.device, self.matching_dtype)

    def templates(self, obj_id: int):
        """(packed descriptors, padded geometry) of one object, made once and kept on the device.

        The descriptors are held once, packed for matching (:func:`pack_flat`), in the database's
        float16 when matching runs in float32 (upcast per chunk: the same similarities as a
        float32 copy, half the memory), else in the matching dtype; the geometry (valid mask,
        model-frame patch centres) is padded V x N_max.
        """
        if obj_id not in self._templates:
            db = self.databases[obj_id]
            store = torch.float16 if (self.matching_dtype == torch.float32 and db.descriptors.dtype == np.float16) \
                else self.matching_dtype
            self._templates[obj_id] = (pack_flat(db.descriptors, db.offsets, store, self.device),
                                       db.padded_geometry(self.device))
        return self._templates[obj_id]

    def estimate_image(self, rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray,
                       instances: list[InstanceInput]) -> ImageResult:
        """Poses of all ``instances`` in one RGB-D image (``rgb (HxWx3) uint8``, ``depth (HxW)`` mm).

        Inputs are first brought to canonical form by :func:`geo6dpose.inference.inputs.prepare_inputs`
        (grayscale/RGBA/16-bit colour, NaN/inf/negative/huge depth -> 0, K and mask checks); what
        cannot be used raises a one-line :class:`geo6dpose.inference.inputs.InputError` naming it.
        """
        t_start = time.perf_counter()
        known = [o for o in self.databases if o in self.objects]
        canon = prepare_inputs(rgb, depth, K, instances, known)
        rgb, depth, K, instances = canon.rgb, canon.depth, canon.K, canon.instances
        clock = _Clock(self.device)
        t = time.perf_counter()
        crops = [self.crop(inst.obj_id, inst.mask, depth, K) for inst in instances]
        images = [cropping.warp(rgb, cam) for cam in crops if cam is not None]
        t = clock("crop", t)
        feats = self.describe_crops(images) if images else None
        t = clock("backbone", t)
        poses, b = [], 0
        for inst, cam in zip(instances, crops):
            if cam is None:
                poses.append(self._fallback(inst, None, None, -1, 0, "empty mask", depth, K))
                continue
            poses.append(self._estimate_instance(inst, cam, feats[b], depth, K, clock))
            b += 1
        return ImageResult(poses, time.perf_counter() - t_start, clock.t, canon.depth_report)

    def crop(self, obj_id: int, mask: np.ndarray, depth, K):
        """The virtual crop camera of one instance (:func:`geo6dpose.inference.crop.crop_camera`), or
        None for an empty mask."""
        obj = self.objects[obj_id]
        return cropping.crop_camera(K, np.asarray(mask, bool), depth, obj.diameter, self.object_px,
                                    self.backbone.input_size, self.surface_to_centre_mm(obj_id))

    def describe_crops(self, images: list[np.ndarray]) -> torch.Tensor:
        """Backbone features of crops ``images`` (each ``S x S x 3`` uint8, :func:`cropping.warp`),
        in one pass: ``(B x g x g x D)``."""
        batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).to(self.device).float() / 255.0
        return self.backbone.extract(batch, dtype=self.dtype if self.dtype == torch.bfloat16 else torch.float32)

    def scene_patches(self, cam, mask: np.ndarray, depth, K) -> tuple[np.ndarray, int, np.ndarray]:
        """The crop's patches to describe: ``(use (g*g,) bool, N_s, xyz (g*g x 3) camera-frame points)``.

        N_s counts the foreground patches with valid depth; when fewer than ``min_scene_points``,
        ``use`` falls back to all foreground patches, so templates are still ranked for the fallback.
        """
        g, P = self.backbone.grid, self.backbone.patch_size
        fg = foreground_patches(cropping.warp(mask, cam, nearest=True), g, P)
        has_depth, xyz = cropping.scene_patch_points(cam, self.uv_crop, mask, depth, K,
                                                     patch_size=P if self.cfg.patch_depth == "median" else None)
        keep = fg & has_depth
        n_s = int(keep.sum())
        return (keep if n_s >= self.cfg.min_scene_points else fg), n_s, xyz

    def project_patches(self, obj_id: int, feat: torch.Tensor, use: np.ndarray) -> torch.Tensor:
        """The described patches ``use (g*g,)`` of one crop's features ``feat (g x g x D)`` in the
        object's PCA space: ``(N x D_pca)``, unit-norm."""
        g = self.backbone.grid
        idx = torch.from_numpy(np.nonzero(use)[0]).to(self.device)
        return self.databases[obj_id].pca.project(feat.reshape(g * g, -1)[idx].float())

    def rank_templates(self, obj_id: int, desc: torch.Tensor, top_k: int | None = None) -> TemplateRanking:
        """Mutual nearest neighbours of the scene descriptors ``desc (N x D_pca)`` against every
        template of the object, the template scores and the top-k (``top_k`` overrides the config's)."""
        cfg = self.cfg
        k = cfg.top_k if top_k is None else top_k
        layout, _ = self.templates(obj_id)
        # both sides are unit-norm already (PCAProjection.project normalises)
        match = match_layout(desc, layout, dtype=self.matching_dtype)
        scores = template_scores(match, len(desc), cfg.gamma)
        if cfg.dense_prefilter_k:
            # Table 5's dense pre-filter: rank by mean best similarity of every scene patch
            # (no mutual check) first, then by the sparse score among the survivors.
            dense = match.similarity.float().mean(1)
            keep = top_k_templates(dense, cfg.dense_prefilter_k)
            top = keep[top_k_templates(scores[keep], k)]
        else:
            top = top_k_templates(scores, k)
        return TemplateRanking(match, scores, top)

    def hypotheses(self, obj_id: int, ranking: TemplateRanking, use: np.ndarray, xyz: np.ndarray) -> Hypotheses:
        """RANSAC-Kabsch on the 3D-3D correspondences of each top-k template (one batched call)."""
        cfg, obj = self.cfg, self.objects[obj_id]
        _, tpl = self.templates(obj_id)
        top, match = ranking.top, ranking.match
        dst = torch.from_numpy(xyz[np.nonzero(use)[0]]).to(self.device)  # (N_s x 3) camera frame
        nn = match.scene_to_template[top].clamp_min(0)  # (k x N_s); -1 = empty template, never mutual
        src = torch.gather(tpl.points_model[top], 1, nn[..., None].expand(-1, -1, 3))  # (k x N_s x 3)
        valid = match.mutual[top]
        dst_k = dst[None].expand(len(top), -1, -1)
        tau = cfg.tau_diameter_fraction * obj.diameter
        hyp = ransac_kabsch(src, dst_k, valid, tau, iterations=cfg.ransac_iterations, min_inliers=cfg.min_inliers,
                            seed=cfg.seed, refit=cfg.refit_inliers)
        return Hypotheses(src, valid, hyp, tau)

    def scene_cloud(self, mask: np.ndarray, depth, K) -> np.ndarray:
        """The masked depth as a seeded point cloud of at most :data:`SCENE_CLOUD_POINTS` (mm, camera frame)."""
        return cropping.scene_cloud(mask, depth, K, max_points=SCENE_CLOUD_POINTS, seed=self.cfg.seed)

    def alignment_errors(self, obj_id: int, hyps: Hypotheses, cloud: np.ndarray, mask: np.ndarray, K) -> np.ndarray:
        """``(k,)`` Weighted Alignment Error of every hypothesis (mm; inf where undefined)."""
        obj = self.objects[obj_id]
        T = torch.as_tensor(hyps.ransac.T_scene_from_model)
        if self.device.type == "cpu":  # the KD-tree path (numpy) is the fast one on CPU
            return weighted_alignment_error(T.numpy(), hyps.src.numpy(), hyps.valid.numpy(), cloud, obj.model_points,
                                            mask, K)
        dev = self.device  # stay on the device: chunked torch nearest neighbours
        return weighted_alignment_error(T, hyps.src, hyps.valid, torch.from_numpy(cloud).to(dev),
                                        torch.from_numpy(obj.model_points).to(dev), torch.from_numpy(mask).to(dev),
                                        torch.as_tensor(K, device=dev))

    def select(self, obj_id: int, ranking: TemplateRanking, use: np.ndarray, n_s: int, xyz: np.ndarray,
               mask: np.ndarray, depth, K, selector: str | None = None, clock=None) -> Selection:
        """RANSAC-Kabsch on the top-k templates, the WAE of each hypothesis and the selection,
        stopping where the estimator falls back (too few scene points, no hypothesis with enough
        inliers, no finite WAE). ``selector`` overrides the config's; ``clock(stage, t) -> t``
        times the ``ransac`` and ``wae`` stages."""
        cfg = self.cfg
        clock = clock or (lambda stage, t: t)
        if n_s < cfg.min_scene_points:
            return Selection(fallback=f"{n_s} valid scene points < {cfg.min_scene_points}")
        t = time.perf_counter()
        hyps = self.hypotheses(obj_id, ranking, use, xyz)
        t = clock("ransac", t)
        if not bool(torch.as_tensor(hyps.ransac.valid).any()):
            return Selection(hyps, fallback=f"no hypothesis with >= {cfg.min_inliers} inliers")
        cloud = self.scene_cloud(mask, depth, K)
        wae = np.asarray(torch.as_tensor(self.alignment_errors(obj_id, hyps, cloud, mask, K)).cpu().numpy(), np.float64)
        best = select_hypothesis(wae, torch.as_tensor(hyps.ransac.n_inliers).cpu().numpy(),
                                 torch.as_tensor(hyps.ransac.valid).cpu().numpy(), selector or cfg.selector)
        clock("wae", t)
        return Selection(hyps, cloud, wae, best, None if best is not None else "no hypothesis with a finite WAE")

    def _estimate_instance(self, inst: InstanceInput, cam, feat: torch.Tensor, depth, K, clock) -> PoseResult:
        cfg = self.cfg
        db, obj = self.databases[inst.obj_id], self.objects[inst.obj_id]
        mask = np.asarray(inst.mask, bool)
        t = time.perf_counter()
        use, n_s, xyz = self.scene_patches(cam, mask, depth, K)
        t = clock("crop", t)
        if not use.any():
            return self._fallback(inst, cam, None, -1, n_s, "no foreground patch in the crop", depth, K)
        desc = self.project_patches(inst.obj_id, feat, use)
        t = clock("pca", t)
        ranking = self.rank_templates(inst.obj_id, desc)
        top, scores = ranking.top, ranking.scores
        clock("matching", t)
        sel = self.select(inst.obj_id, ranking, use, n_s, xyz, mask, depth, K, clock=clock)
        if sel.fallback is not None:
            return self._fallback(inst, cam, db, int(top[0]), n_s, sel.fallback, depth, K, float(scores[top[0]]))
        best, wae, cloud = sel.best, sel.wae, sel.cloud
        hyp, src, valid, tau = sel.hypotheses.ransac, sel.hypotheses.src, sel.hypotheses.valid, sel.hypotheses.tau
        t = time.perf_counter()
        w = float(wae[best])
        T_best = sel.T_cam_from_obj
        refinement = None
        if cfg.refine == "icp":
            refinement = self._refine(T_best, w, obj, cloud, src[best].cpu().numpy(), valid[best].cpu().numpy(),
                                      mask, K)
            clock("refine", t)
            T_best, w = refinement.T_cam_from_obj, refinement.wae
        # floored above every fallback's score (<= 1e-3): a geometric estimate always outranks a
        # fallback in BOP's top-n, even with a huge or undefined WAE (max-inliers selection)
        conf = max(1.0 / (1.0 + w / tau) if np.isfinite(w) else 0.0, GEOMETRIC_SCORE_FLOOR)
        return PoseResult(inst.obj_id, T_best, conf, None, int(top[best]), n_s, int(valid[best].sum()),
                          int(torch.as_tensor(hyp.n_inliers)[best]), w, inst.det_score, refinement)

    def _refine(self, T_coarse, wae_coarse, obj: ObjectModel, cloud, corr_model, corr_valid, mask, K) -> RefineResult:
        """ICP after selection; the WAE test uses the selected hypothesis' correspondences
        ``corr_model (Nx3)``, ``corr_valid (N,)`` and the same scene cloud the selection used."""
        t0 = time.perf_counter()
        model_points = obj.model_points

        def wae_of(T_cam_from_obj):
            return float(weighted_alignment_error(T_cam_from_obj[None], corr_model[None], corr_valid[None], cloud,
                                                  model_points, mask, K)[0])

        r = refine_pose(T_coarse, obj.surface_points, obj.surface_normals, cloud, obj.diameter,
                        IcpParams.from_config(self.cfg), wae_of=wae_of, wae_coarse=wae_coarse,
                        check_points=model_points)
        return replace(r, time_s=time.perf_counter() - t0)

    def _fallback(self, inst, cam, db, tpl_index, n_s, reason, depth, K, tpl_score: float = 0.0) -> PoseResult:
        """Best template's rotation with the model centre at the crop's centre range (``cam.range_mm``),
        on the ray through the mask box centre."""
        obj = self.objects[inst.obj_id]
        db = db or self.databases[inst.obj_id]
        T_tpl = db.T_cam_from_obj[max(tpl_index, 0)]
        z_R = float(np.linalg.norm(T_tpl[:3, :3] @ obj.centre + T_tpl[:3, 3]))
        if cam is None:  # empty mask: nothing tells where; the principal ray at template distance
            R_cam_from_crop, rho = np.eye(3), z_R
        else:
            R_cam_from_crop = cam.R_crop_from_cam.T
            rho = cam.range_mm if cam.range_mm is not None else z_R * cam.K_crop[0, 0] / db.K_R[0, 0]
        R = R_cam_from_crop @ T_tpl[:3, :3]
        t = R_cam_from_crop @ np.array([0.0, 0.0, rho]) - R @ obj.centre
        return PoseResult(inst.obj_id, make_transform(R, t), FALLBACK_SCORE_SCALE * min(max(tpl_score, 0.0), 1.0),
                          reason, tpl_index, n_s,
                          det_score=inst.det_score)
