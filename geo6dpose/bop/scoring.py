"""BOP'19 scoring: match estimates to GT, recalls, Average Recall -- bop_toolkit's numbers, in-process.

What :func:`evaluate` reproduces (bop_toolkit ``scripts/eval_bop19_pose.py`` with its defaults:
``n_top = -1``, ``visib_gt_min = -1``, localization mode):

1. Targets (``test_targets_bop19.json``) name the images and, per object, ``inst_count``. Only
   those images are evaluated, and per (image, object) only the ``inst_count`` estimates with the
   highest score (stable sort: ties keep file order) are kept.
2. Valid GT: per image, the ``inst_count`` GT instances of each target object with the largest
   ``visib_fract`` (stable); the number of valid GT instances is the number of targets.
3. Errors of each kept estimate against every GT instance of its object in the image:
   VSD (10 taus, ``delta`` from the dataset spec, pre-check on projected bounding spheres),
   MSSD / diameter (``inf`` when ``||t_e - t_g|| >= diameter``), MSPD * 640 / image width.
4. Greedy matching per (image, object), per error variant and threshold: estimates in descending
   score each take the unmatched valid GT with the lowest error that is strictly below the
   threshold (first GT in ``scene_gt`` order on ties).
5. Recall = matched valid GT / valid GT over the whole dataset; AR_VSD = mean of 10 taus x 10
   thresholds, AR_MSSD / AR_MSPD = mean over their 10 thresholds, AR = mean of the three.
6. Time: mean over the images of the result file of the per-image time (-1 if any time < 0).

One deliberate leniency: VSD needs the depth image only of target images that have estimates
(bop_toolkit loads it for every target image and fails on a missing one); the scores are the same.

Pose errors are computed by :mod:`geo6dpose.bop.metrics`, vectorised over all pairs of an object.
"""
from __future__ import annotations

import csv
import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numba
import numpy as np

from geo6dpose.bop import metrics as M
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.results import ResultTable, parse_result_filename, read_results_csv
from geo6dpose.camera import CameraIntrinsics
from geo6dpose.errors import ConfigError, DataError
from geo6dpose.io import atomic_write, write_json
from geo6dpose.mesh import Mesh, load_ply

METRICS = ("vsd", "mssd", "mspd")
SCORES_FILENAME = "scores_bop19.json"
PER_OBJECT_FILENAME = "per_object_recalls.csv"
RECALLS_FILENAME = "recalls_bop19.json"
# Clipping planes of the VSD renders (mm). bop_toolkit's renderer fits them to the model's
# bounding box, i.e. never clips the model; these only clip surfaces closer than 1 cm or
# farther than 100 m, and keep the depth buffer's resolution at ~0.01 mm at 1 m.
VSD_ZNEAR, VSD_ZFAR = 10.0, 1e5


@dataclass(frozen=True)
class MetricRecalls:
    """Recalls of one error type.

    Attributes:
        metric: ``vsd``, ``mssd`` or ``mspd``.
        thresholds: (T,) correctness thresholds (VSD: theta; MSSD: fraction of the diameter;
            MSPD: px at 640 px image width).
        taus: (K,) VSD misalignment tolerances (fractions of the diameter); (1,) NaN otherwise.
        recalls: (KxT) recall over all targets for each (tau, threshold).
        tp_counts: (KxT) matched valid GT instances.
        object_recalls: obj_id -> (KxT) recalls over that object's targets.
    """

    metric: str
    thresholds: np.ndarray
    taus: np.ndarray
    recalls: np.ndarray
    tp_counts: np.ndarray
    object_recalls: dict[int, np.ndarray]

    @property
    def average_recall(self) -> float:
        return float(np.mean(self.recalls))

    def object_average_recall(self, obj_id: int) -> float:
        return float(np.mean(self.object_recalls[obj_id]))


@dataclass(frozen=True)
class EvaluationResult:
    """Outcome of :func:`evaluate`.

    Attributes:
        dataset, split: what was evaluated.
        metrics: metric name -> :class:`MetricRecalls` (only the computed ones).
        targets_count: number of valid GT instances (= sum of ``inst_count`` capped by the GT).
        object_targets: obj_id -> its number of targets.
        estimates_evaluated: estimates kept after the top-``inst_count`` selection.
        average_time_per_image: bop_toolkit's ``bop19_average_time_per_image`` (s; -1 = unknown).
    """

    dataset: str
    split: str
    metrics: dict[str, MetricRecalls]
    targets_count: int
    object_targets: dict[int, int]
    estimates_evaluated: int
    average_time_per_image: float

    @property
    def average_recall(self) -> float | None:
        """mean(AR_VSD, AR_MSSD, AR_MSPD), or None unless all three were computed."""
        if not all(m in self.metrics for m in METRICS):
            return None
        return float(np.mean([self.metrics[m].average_recall for m in METRICS]))

    def scores(self) -> dict[str, float]:
        """The content of bop_toolkit's ``scores_bop19.json`` (absent metrics are left out)."""
        out = {f"bop19_average_recall_{m}": self.metrics[m].average_recall
               for m in METRICS if m in self.metrics}
        if self.average_recall is not None:
            out["bop19_average_recall"] = self.average_recall
        out["bop19_average_time_per_image"] = float(self.average_time_per_image)
        return out


# ---- problem layout ----------------------------------------------------------------------------


@dataclass
class _Problem:
    """Targets, GT and selected estimates laid out as flat arrays.

    GT instances are ordered image by image and, inside an image, object by object (``scene_gt``
    order kept), so each (image, object) group owns a contiguous GT range. ``pair_*`` lists every
    (kept estimate, GT of the same object in the image), group by group, estimate-major.
    """

    images: list[tuple[int, int]] = field(default_factory=list)
    cameras: list[CameraIntrinsics] = field(default_factory=list)
    gt_image: list[int] = field(default_factory=list)
    gt_obj: list[int] = field(default_factory=list)
    gt_T: list[np.ndarray] = field(default_factory=list)
    gt_valid: list[bool] = field(default_factory=list)
    est_rows: list[int] = field(default_factory=list)  # rows of the ResultTable, group by group
    group_pair_start: list[int] = field(default_factory=list)
    group_n_est: list[int] = field(default_factory=list)
    group_gt_start: list[int] = field(default_factory=list)
    group_n_gt: list[int] = field(default_factory=list)
    pair_est: list[int] = field(default_factory=list)  # index into est_rows
    pair_gt: list[int] = field(default_factory=list)


def bop19_valid_gt(visib: Sequence[float | None], objs: Sequence[int], wanted: dict[int, int]) -> list[bool]:
    """Which GT instances of an image are targets (bop_toolkit's rule for ``visib_gt_min = -1``).

    Args:
        visib: visib_fract per GT instance (``scene_gt`` order; None without scene_gt_info).
        objs: obj_id per GT instance.
        wanted: obj_id -> inst_count of the image's targets.

    Returns:
        Per GT instance, True for the ``inst_count`` most visible instances of each target object
        (stable sort, so ties and missing visib_fract keep ``scene_gt`` order).
    """
    order = sorted(range(len(objs)), key=lambda i: -1.0 if visib[i] is None else visib[i], reverse=True)
    left = dict(wanted)
    valid = [False] * len(objs)
    for i in order:
        if left.get(objs[i], 0) > 0:
            valid[i] = True
            left[objs[i]] -= 1
    return valid


def _organize_targets(targets: Iterable[Target],
                      known_objs: set[int]) -> dict[tuple[int, int], dict[int, int]]:
    out: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        if t.obj_id not in known_objs:
            raise ConfigError(f"target scene {t.scene_id} image {t.im_id}: unknown object id "
                              f"{t.obj_id} (dataset objects: {sorted(known_objs)})")
        out.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    return out


def _index_estimates(results: ResultTable, known_objs: set[int]) -> dict[tuple[int, int, int], np.ndarray]:
    """Rows of each (scene, image, object), sorted by descending score (stable)."""
    unknown = sorted(set(np.unique(results.obj_id).tolist()) - known_objs)
    if unknown:
        row = int(np.flatnonzero(np.isin(results.obj_id, unknown))[0])
        raise ConfigError(f"results contain unknown object id(s) {unknown} (first at estimate "
                          f"{row}; dataset objects: {sorted(known_objs)})")
    n = len(results)
    if n == 0:
        return {}
    order = np.lexsort((np.arange(n), -results.score, results.obj_id, results.im_id, results.scene_id))
    keys = np.stack([results.scene_id[order], results.im_id[order], results.obj_id[order]], 1)
    cut = np.flatnonzero(np.any(keys[1:] != keys[:-1], axis=1)) + 1
    return {tuple(int(x) for x in keys[s]): rows
            for s, rows in zip(np.r_[0, cut], np.split(order, cut))}


def _build_problem(dataset: BopDataset, results: ResultTable, targets: Iterable[Target]) -> _Problem:
    known = set(dataset.obj_ids)
    by_image = _organize_targets(targets, known)
    ests = _index_estimates(results, known)
    p = _Problem()
    for (scene_id, im_id), wanted in by_image.items():
        gts = dataset.gt(scene_id, im_id)
        valid = bop19_valid_gt([g.visib_fract for g in gts], [g.obj_id for g in gts], wanted)
        img = len(p.images)
        p.images.append((scene_id, im_id))
        p.cameras.append(dataset.camera(scene_id, im_id))
        for obj_id in dict.fromkeys(g.obj_id for g in gts):  # objects in scene_gt order
            members = [i for i, g in enumerate(gts) if g.obj_id == obj_id]
            gt0 = len(p.gt_obj)
            for i in members:
                p.gt_image.append(img)
                p.gt_obj.append(obj_id)
                p.gt_T.append(gts[i].T_cam_from_obj)
                p.gt_valid.append(valid[i])
            rows = ests.get((scene_id, im_id, obj_id))
            if obj_id not in wanted or rows is None:
                continue
            rows = rows[: wanted[obj_id]]
            e0 = len(p.est_rows)
            p.est_rows.extend(rows.tolist())
            p.group_pair_start.append(len(p.pair_est))
            p.group_n_est.append(len(rows))
            p.group_gt_start.append(gt0)
            p.group_n_gt.append(len(members))
            for i in range(len(rows)):
                p.pair_est.extend([e0 + i] * len(members))
                p.pair_gt.extend(range(gt0, gt0 + len(members)))
    return p


# ---- matching ----------------------------------------------------------------------------------


@numba.njit(cache=True)
def _greedy_match(err, pair_start, n_est, gt_start, n_gt, gt_valid, thresholds):  # pragma: no cover
    """matched (G x K x T): GT instances taken by bop_toolkit's ``match_poses`` for every error
    variant k (VSD tau) and threshold t. ``err (P x K)`` holds each group's (n_est x n_gt) block."""
    G, K, T = gt_valid.shape[0], err.shape[1], thresholds.shape[0]
    matched = np.zeros((G, K, T), np.bool_)
    for g in range(pair_start.shape[0]):
        ne, ng, g0, p0 = n_est[g], n_gt[g], gt_start[g], pair_start[g]
        for k in range(K):
            for t in range(T):
                for i in range(ne):
                    best, best_e = -1, thresholds[t]
                    for j in range(ng):
                        if gt_valid[g0 + j] and not matched[g0 + j, k, t]:
                            e = err[p0 + i * ng + j, k]
                            if e < best_e:
                                best, best_e = j, e
                    if best >= 0:
                        matched[g0 + best, k, t] = True
    return matched


def match_and_count(p: _Problem, err: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(G x K x T) bool: valid GT instances matched for each error variant and threshold."""
    gt_valid = np.asarray(p.gt_valid, dtype=np.bool_)
    if not p.group_pair_start:
        return np.zeros((len(gt_valid), err.shape[1], len(thresholds)), np.bool_)
    matched = _greedy_match(np.ascontiguousarray(err, dtype=np.float64),
                            np.asarray(p.group_pair_start, np.int64), np.asarray(p.group_n_est, np.int64),
                            np.asarray(p.group_gt_start, np.int64), np.asarray(p.group_n_gt, np.int64),
                            gt_valid, np.asarray(thresholds, np.float64))
    return matched & gt_valid[:, None, None]


# ---- errors ------------------------------------------------------------------------------------


def _pair_poses(p: _Problem, results: ResultTable):
    rows = np.asarray(p.est_rows, np.int64)[np.asarray(p.pair_est, np.int64)]
    gt = np.asarray(p.pair_gt, np.int64)
    T_gt = np.asarray(p.gt_T).reshape(-1, 4, 4)[gt]
    return results.R[rows], results.t[rows], T_gt[:, :3, :3], T_gt[:, :3, 3]


def _pair_objects(p: _Problem) -> np.ndarray:
    return np.asarray(p.gt_obj, np.int64)[np.asarray(p.pair_gt, np.int64)]


def mssd_errors(p: _Problem, results: ResultTable, dataset: BopDataset, device=None) -> np.ndarray:
    """(P x 1) MSSD / diameter of every pair (inf where the bounding spheres do not overlap)."""
    err = np.full((len(p.pair_est), 1), np.inf)
    if not p.pair_est:
        return err
    R_e, t_e, R_g, t_g = _pair_poses(p, results)
    objs = _pair_objects(p)
    for obj_id in np.unique(objs).tolist():
        sel = objs == obj_id
        info = dataset.models_info[obj_id]
        pts = M.hull_points(dataset.model_eval_points(obj_id))
        e = M.mssd(R_e[sel], t_e[sel], R_g[sel], t_g[sel], pts, M.symmetry_transforms(info),
                   diameter=info.diameter, device=device)
        err[sel, 0] = e / info.diameter
    return err


def mspd_errors(p: _Problem, results: ResultTable, dataset: BopDataset, device=None) -> np.ndarray:
    """(P x 1) MSPD of every pair in px scaled by 640 / image width (bop_toolkit's normalisation)."""
    err = np.full((len(p.pair_est), 1), np.inf)
    if not p.pair_est:
        return err
    R_e, t_e, R_g, t_g = _pair_poses(p, results)
    objs = _pair_objects(p)
    img = np.asarray(p.gt_image, np.int64)[np.asarray(p.pair_gt, np.int64)]
    Ks = np.stack([c.K for c in p.cameras])[img]
    factor = np.array([M.MSPD_REFERENCE_WIDTH / c.width for c in p.cameras])[img]
    for obj_id in np.unique(objs).tolist():
        sel = objs == obj_id
        syms = M.symmetry_transforms(dataset.models_info[obj_id])
        e = M.mspd(R_e[sel], t_e[sel], R_g[sel], t_g[sel], Ks[sel], dataset.model_eval_points(obj_id),
                   syms, device=device)
        err[sel, 0] = factor[sel] * e
    return err


@dataclass(frozen=True)
class _VsdJob:
    """VSD pairs of one image: poses (4x4) of its kept estimates and GT, pairs as local indices."""

    depth: np.ndarray
    K: np.ndarray
    width: int
    height: int
    est_T: np.ndarray
    gt_T: np.ndarray
    gt_obj: np.ndarray
    pairs: np.ndarray  # (n x 2) local (estimate, gt) indices


class _VsdContext:
    """Meshes, diameters and a lazily created renderer: everything a VSD job needs besides itself."""

    def __init__(self, meshes: dict[int, Mesh], diameters: dict[int, float], delta: float, taus: np.ndarray):
        self.meshes, self.diameters, self.delta, self.taus = meshes, diameters, delta, taus
        self._renderer = None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _render(self, obj_id: int, T: np.ndarray, job: _VsdJob) -> np.ndarray:
        if self._renderer is None:
            from geo6dpose.render import Renderer

            self._renderer = Renderer(job.width, job.height, znear=VSD_ZNEAR, zfar=VSD_ZFAR)
        return M.render_distance(self._renderer, self.meshes[obj_id], T, job.K, job.width, job.height)

    def errors(self, job: _VsdJob) -> np.ndarray:
        """(n x len(taus)) VSD errors of the job's pairs (renders cached per estimate and GT)."""
        out = np.ones((len(job.pairs), len(self.taus)))
        dist_test = M.depth_to_distance(job.depth, job.K)
        est_cache: dict[int, np.ndarray] = {}
        gt_cache: dict[int, np.ndarray] = {}
        for n, (e, g) in enumerate(job.pairs.tolist()):
            obj_id = int(job.gt_obj[g])
            diameter = self.diameters[obj_id]
            if not M.sphere_projections_overlap(job.est_T[e, :3, 3], job.gt_T[g, :3, 3], 0.5 * diameter):
                continue
            if e not in est_cache:
                est_cache[e] = self._render(obj_id, job.est_T[e], job)
            if g not in gt_cache:
                gt_cache[g] = self._render(obj_id, job.gt_T[g], job)
            out[n] = M.vsd_from_distances(dist_test, est_cache[e], gt_cache[g], self.delta, diameter,
                                          self.taus)
        return out


_WORKER: _VsdContext | None = None


def _worker_init(meshes, diameters, delta, taus) -> None:
    global _WORKER
    _WORKER = _VsdContext(meshes, diameters, delta, taus)


def _worker_run(job: _VsdJob) -> np.ndarray:
    return _WORKER.errors(job)


def _eval_meshes(dataset: BopDataset, obj_ids: Iterable[int]) -> dict[int, Mesh]:
    """The evaluation meshes (``models_eval`` when present, as bop_toolkit renders VSD with)."""
    out = {}
    for obj_id in obj_ids:
        if dataset.eval_models_path == dataset.models_path:
            out[obj_id] = dataset.model(obj_id)
        else:
            out[obj_id] = load_ply(dataset.eval_models_path / f"obj_{obj_id:06d}.ply")
    return out


def _depth_path_hint(dataset: BopDataset, scene_id: int, im_id: int) -> Path:
    return dataset.split_path / f"{scene_id:06d}" / "depth" / f"{im_id:06d}{dataset.spec.depth_ext}"


def _vsd_jobs(p: _Problem, results: ResultTable, dataset: BopDataset) -> Iterator[tuple[np.ndarray, _VsdJob]]:
    """(pair indices, job) per image with pairs; DataError naming the depth file if it is absent."""
    img = np.asarray(p.gt_image, np.int64)[np.asarray(p.pair_gt, np.int64)]
    est_rows = np.asarray(p.est_rows, np.int64)
    pair_est, pair_gt = np.asarray(p.pair_est, np.int64), np.asarray(p.pair_gt, np.int64)
    gt_T = np.asarray(p.gt_T).reshape(-1, 4, 4)
    gt_obj = np.asarray(p.gt_obj, np.int64)
    for i in np.unique(img).tolist():
        scene_id, im_id = p.images[i]
        depth = dataset.depth(scene_id, im_id)
        if depth is None:
            raise DataError(_depth_path_hint(dataset, scene_id, im_id),
                            f"VSD needs the depth image of scene {scene_id} image {im_id}, which is "
                            f"missing (evaluate with metrics=('mssd', 'mspd') or restrict the targets)")
        sel = np.flatnonzero(img == i)
        e_u, e_loc = np.unique(pair_est[sel], return_inverse=True)
        g_u, g_loc = np.unique(pair_gt[sel], return_inverse=True)
        rows = est_rows[e_u]
        est_T = np.tile(np.eye(4), (len(rows), 1, 1))
        est_T[:, :3, :3], est_T[:, :3, 3] = results.R[rows], results.t[rows]
        cam = p.cameras[i]
        yield sel, _VsdJob(depth, cam.K, cam.width, cam.height, est_T, gt_T[g_u], gt_obj[g_u],
                           np.stack([e_loc, g_loc], 1))


def vsd_errors(p: _Problem, results: ResultTable, dataset: BopDataset, workers: int = 1,
               progress: bool = True) -> np.ndarray:
    """(P x 10) VSD errors of every pair, one column per tau (1 where the pre-check fails)."""
    from tqdm import tqdm

    err = np.ones((len(p.pair_est), len(M.VSD_TAUS)))
    if not p.pair_est:
        return err
    objs = sorted(set(_pair_objects(p).tolist()))
    meshes = _eval_meshes(dataset, objs)
    diameters = {o: dataset.models_info[o].diameter for o in objs}
    delta = float(dataset.spec.vsd_delta)
    n_images = len(set(np.asarray(p.gt_image)[np.asarray(p.pair_gt)].tolist()))
    jobs = _vsd_jobs(p, results, dataset)
    bar = tqdm(total=n_images, desc="VSD", unit="image", disable=not progress)
    try:
        if workers <= 1:
            ctx = _VsdContext(meshes, diameters, delta, M.VSD_TAUS)
            try:
                for sel, job in jobs:
                    err[sel] = ctx.errors(job)
                    bar.update()
            finally:
                ctx.close()
        else:
            # spawn: every worker opens its own OpenGL context (a forked one is not usable).
            mp = multiprocessing.get_context("spawn")
            with mp.Pool(workers, _worker_init, (meshes, diameters, delta, M.VSD_TAUS)) as pool:
                pending = []
                for sel, job in jobs:
                    pending.append((sel, pool.apply_async(_worker_run, (job,))))
                for sel, res in pending:
                    err[sel] = res.get()
                    bar.update()
    finally:
        bar.close()
    return err


# ---- driver ------------------------------------------------------------------------------------


def average_time_per_image(results: ResultTable) -> float:
    """bop_toolkit's ``bop19_average_time_per_image``: mean of the first time seen per image of
    the result file; -1 when the file has no estimates or any time is negative (unknown).

    A NaN or infinite time also means unknown (-1) here, where bop_toolkit would average it into
    a NaN / inf that ``scores_bop19.json`` cannot hold as valid JSON."""
    if len(results) == 0 or np.any(results.time < 0) or not np.all(np.isfinite(results.time)):
        return -1.0
    key = results.scene_id.astype(np.int64) * (1 << 32) + results.im_id.astype(np.int64)
    _, first = np.unique(key, return_index=True)
    return float(np.mean(results.time[first]))


def _recalls(metric: str, p: _Problem, matched: np.ndarray, taus: np.ndarray,
             thresholds: np.ndarray) -> MetricRecalls:
    valid = np.asarray(p.gt_valid, np.bool_)
    objs = np.asarray(p.gt_obj, np.int64)
    n = int(valid.sum())
    tp = matched.sum(0)
    per_obj = {}
    for o in sorted(set(objs[valid].tolist())):
        sel = valid & (objs == o)
        per_obj[o] = matched[sel].sum(0) / float(sel.sum())
    recalls = tp / float(n) if n else np.zeros(tp.shape)
    return MetricRecalls(metric, np.asarray(thresholds, np.float64), np.asarray(taus, np.float64),
                         recalls, tp, per_obj)


def evaluate(dataset: BopDataset, results: ResultTable, targets: list[Target] | None = None,
             metrics: Sequence[str] = METRICS, workers: int = 1, device=None,
             progress: bool = True) -> EvaluationResult:
    """BOP'19 evaluation of ``results`` on ``dataset`` (see the module docstring for the protocol).

    Args:
        dataset: the split with GT.
        results: estimates (e.g. :func:`geo6dpose.bop.results.read_results_csv`).
        targets: targets to evaluate (default: the dataset's ``test_targets_bop19.json``).
        metrics: any of ``vsd``, ``mssd``, ``mspd``.
        workers: processes for VSD rendering (1 = in this process).
        device: torch device for MSSD / MSPD (default CPU).
        progress: show a progress bar for VSD.
    """
    unknown = [m for m in metrics if m not in METRICS]
    if unknown or not metrics:
        raise ConfigError(f"unknown metric(s) {unknown or list(metrics)}; choose from {list(METRICS)}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    targets = dataset.targets() if targets is None else targets
    p = _build_problem(dataset, results, targets)
    out: dict[str, MetricRecalls] = {}
    nan = np.array([np.nan])
    for m in [m for m in METRICS if m in metrics]:  # VSD first: it is the one that may miss data
        if m == "vsd":
            err = vsd_errors(p, results, dataset, workers, progress)
            taus, th = M.VSD_TAUS, M.VSD_THRESHOLDS
        elif m == "mssd":
            err, taus, th = mssd_errors(p, results, dataset, device), nan, M.MSSD_THRESHOLDS
        else:
            err, taus, th = mspd_errors(p, results, dataset, device), nan, M.MSPD_THRESHOLDS
        out[m] = _recalls(m, p, match_and_count(p, err, th), taus, th)
    valid = np.asarray(p.gt_valid, np.bool_)
    objs = np.asarray(p.gt_obj, np.int64)[valid]
    return EvaluationResult(
        dataset=dataset.name, split=dataset.split, metrics=out, targets_count=int(valid.sum()),
        object_targets={o: int((objs == o).sum()) for o in sorted(set(objs.tolist()))},
        estimates_evaluated=len(p.est_rows), average_time_per_image=average_time_per_image(results))


def write_scores(out_dir: str | Path, result: EvaluationResult) -> dict[str, float]:
    """Write, atomically, into ``out_dir``:

    * ``scores_bop19.json``: bop_toolkit's keys (a metric not computed is absent, and so is
      ``bop19_average_recall`` unless all three are);
    * ``per_object_recalls.csv``: obj_id, targets, AR per computed metric (and AR);
    * ``recalls_bop19.json``: every recall behind the averages, with thresholds and counts.

    Returns the scores dict.
    """
    out_dir = Path(out_dir)
    scores = result.scores()
    write_json(out_dir / SCORES_FILENAME, scores)
    names = [m for m in METRICS if m in result.metrics]
    with atomic_write(out_dir / PER_OBJECT_FILENAME, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["obj_id", "targets"] + [f"ar_{m}" for m in names]
                   + (["ar"] if result.average_recall is not None else []))
        for o, n in result.object_targets.items():
            ars = [result.metrics[m].object_average_recall(o) for m in names]
            w.writerow([o, n] + [repr(a) for a in ars]
                       + ([repr(float(np.mean(ars)))] if result.average_recall is not None else []))
    detail = {
        "dataset": result.dataset, "split": result.split, "targets_count": result.targets_count,
        "estimates_evaluated": result.estimates_evaluated,
        "metrics": {m: {"thresholds": r.thresholds.tolist(),
                        "taus": None if np.isnan(r.taus).all() else r.taus.tolist(),
                        "recalls": r.recalls.tolist(), "tp_counts": r.tp_counts.tolist(),
                        "average_recall": r.average_recall}
                    for m, r in result.metrics.items()},
    }
    write_json(out_dir / RECALLS_FILENAME, detail)
    return scores


def run_evaluation(datasets_root: str | Path, dataset: str | None, split: str | None,
                   result_path: str | Path, targets_path: str | Path | None = None,
                   metrics: Sequence[str] = METRICS, out_dir: str | Path | None = None,
                   workers: int = 1, progress: bool = True) -> dict[str, float]:
    """Evaluate a BOP'19 result CSV and write the score files (what ``geo6dpose evaluate`` runs).

    Args:
        datasets_root: folder holding the dataset folder.
        dataset, split: e.g. ``lmo``, ``test``; None = parsed from the result file name as
            bop_toolkit does (``METHOD_DATASET-SPLIT.csv``).
        result_path: the CSV.
        targets_path: targets JSON (default: ``datasets_root/dataset/test_targets_bop19.json``).
        out_dir: output folder (default: ``<result folder>/eval/<result file stem>``, like
            bop_toolkit's ``eval_path/result_name``).

    Returns:
        The scores of ``scores_bop19.json``.
    """
    result_path = Path(result_path)
    if dataset is None or split is None:
        _, ds_name, sp_name = parse_result_filename(result_path)
        dataset = dataset or ds_name
        split = split or sp_name
    ds = BopDataset(datasets_root, dataset, split)
    results = read_results_csv(result_path)
    targets = ds.targets(targets_path)
    result = evaluate(ds, results, targets, metrics=metrics, workers=workers, progress=progress)
    out_dir = Path(out_dir) if out_dir is not None else result_path.parent / "eval" / result_path.stem
    return write_scores(out_dir, result)
