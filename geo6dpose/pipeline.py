"""One BOP dataset through the method: targets -> priors -> onboarding -> estimation -> evaluation.

Every application of the estimator to a dataset (the grid's tasks and its serial path, the demo,
the fidelity variants, the probe of the ablation pages) goes through these stage functions, in
this order; :func:`run_dataset` chains them for one whole dataset and returns a
:class:`DatasetResult`. The stages take typed arguments and return plain values, so the grid can
cut the estimation into chunks of images and still call the same code.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from geo6dpose.bop import protocols
from geo6dpose.bop.dataset import BopDataset, Target
from geo6dpose.bop.results import result_filename
from geo6dpose.bop.scoring import run_evaluation
from geo6dpose.config import InferenceConfig, OnboardingConfig
from geo6dpose.inference.estimator import Geo6DPoseEstimator
from geo6dpose.inference.runner import estimate_dataset, load_estimator
from geo6dpose.io import write_json
from geo6dpose.onboarding.onboard import onboard_dataset
from geo6dpose.paths import templates_cache


@dataclass(frozen=True)
class DatasetRun:
    """What to run: a protocol and the method's configs on (part of) one dataset's test split.

    Attributes:
        protocol: ``gt`` | ``cnos-tgt`` | ``cnos-count`` | ``cnos-conf`` (:mod:`geo6dpose.bop.protocols`).
        targets_path: a BOP'19 targets file (default: the dataset's ``test_targets_bop19.json``).
        detections_path: CNOS-format detections (the ``cnos-*`` protocols).
        objects: keep only these objects' targets and priors (the tiny ablations).
        images: keep only these ``(scene_id, im_id)`` (the demo's one image; a chunk of the grid).
    """

    protocol: str
    onboarding: OnboardingConfig
    inference: InferenceConfig
    targets_path: Path | None = None
    detections_path: Path | None = None
    objects: tuple[int, ...] | None = None
    images: tuple[tuple[int, int], ...] | None = None


@dataclass
class DatasetResult:
    """What :func:`run_dataset` produced: the BOP'19 result CSV, its side file (``info``, the
    runner's format), the BOP'19 scores (empty when the split has no public GT), the targets it
    was scored on, the onboarded objects, the estimator, the wall time (s) in all and per stage
    (``stage_s``: onboard, estimate, evaluate) and the template database folders."""

    csv: Path
    info: dict
    scores: dict
    targets: list[Target]
    obj_ids: list[int]
    estimator: Geo6DPoseEstimator
    wall_s: float
    stage_s: dict[str, float] = field(default_factory=dict)
    template_dirs: dict[int, Path] = field(default_factory=dict)


def select_targets(ds: BopDataset, run: DatasetRun) -> list[Target]:
    """The BOP'19 targets of ``run`` (its targets file, restricted to its objects and images)."""
    images = None if run.images is None else set(run.images)
    return [t for t in ds.targets(run.targets_path)
            if (run.objects is None or t.obj_id in run.objects)
            and (images is None or (t.scene_id, t.im_id) in images)]


def build_priors(ds: BopDataset, run: DatasetRun, targets: list[Target]) -> dict:
    """``{(scene_id, im_id): [prior]}`` of ``targets``' images under the run's protocol (priors of
    objects outside ``run.objects`` dropped)."""
    priors = protocols.build_priors(ds, run.protocol, detections_path=run.detections_path, targets=targets)
    if run.objects is not None:
        priors = {k: [p for p in v if p.obj_id in run.objects] for k, v in priors.items()}
    return priors


def prior_objects(priors: dict, ds: BopDataset) -> list[int]:
    """The dataset's objects that have at least one prior: the ones to onboard and estimate."""
    return sorted({p.obj_id for ps in priors.values() for p in ps} & set(ds.obj_ids))


def onboard(ds: BopDataset, obj_ids: list[int], onboarding: OnboardingConfig, *, templates: Path | None = None,
            device: str = "cpu", backbone=None, progress: bool = False, log=print) -> dict[int, Path]:
    """Template databases of ``obj_ids`` (built once, then found in the cache ``templates``):
    ``{obj_id: folder}``. ``ds`` may be a view that replaces the images (the oracle backbone's)."""
    return onboard_dataset(ds, obj_ids, onboarding, templates or templates_cache(), device=device,
                           backbone=backbone, progress=progress, log=log)


def make_estimator(ds: BopDataset, template_dirs: dict[int, Path], inference: InferenceConfig, obj_ids: list[int],
                   backbone=None) -> Geo6DPoseEstimator:
    """The estimator over the databases ``template_dirs`` of ``obj_ids`` (one template cache folder)."""
    return load_estimator(ds, Path(next(iter(template_dirs.values()))).parent, inference, obj_ids, backbone=backbone)


def estimate(ds: BopDataset, est: Geo6DPoseEstimator, priors: dict, csv: Path, *, extra_info: dict | None = None,
             progress: bool = False, log=None) -> dict:
    """Poses of every prior into the BOP'19 result CSV ``csv`` and its side file; returns the side file."""
    return estimate_dataset(ds, est, priors, csv, progress=progress, log=log, extra_info=extra_info)


def write_targets(targets: list[Target], path: Path) -> Path:
    """The targets as a BOP'19 targets file (what the evaluator scores against)."""
    write_json(path, [vars(t) for t in targets])
    return path


def evaluate(ds: BopDataset, csv: Path, targets_path: Path, out_dir: Path) -> dict:
    """BOP'19 scores of ``csv`` against ``targets_path`` (score files into ``out_dir``); ``{}``
    when the split has no public GT (HB / ITODD test: the BOP server scores those CSVs)."""
    if not ds.has_gt:
        return {}
    return run_evaluation(ds.path.parent, ds.name, "test", csv, targets_path=targets_path, out_dir=out_dir,
                          progress=False)


def run_dataset(ds: BopDataset, run: DatasetRun, out_dir: Path, *, method: str = "geo6d",
                templates: Path | None = None, view: BopDataset | None = None, backbone=None,
                extra_info: dict | None = None, scores_dir: Path | None = None, progress: bool = False,
                log=print) -> DatasetResult:
    """Every stage on one dataset: targets, priors, onboarding, estimation, evaluation.

    ``out_dir`` receives ``targets.json``, the CSV ``<method>_<dataset>-test.csv`` with its side file
    and the score files. ``view``: what onboarding and estimation see instead of ``ds`` (the oracle
    backbone's dataset view); priors and scores always come from ``ds``. ``backbone``: a loaded
    backbone instead of the one the onboarding config names. ``scores_dir``: where the score files
    go (default ``out_dir``). ``progress``: progress bars for onboarding and estimation.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seen = view or ds
    targets = select_targets(ds, run)
    targets_path = write_targets(targets, out_dir / "targets.json")
    priors = build_priors(ds, run, targets)
    obj_ids = prior_objects(priors, ds)
    t = time.perf_counter()
    tdirs = onboard(seen, obj_ids, run.onboarding, templates=templates, device=run.inference.device,
                    backbone=backbone, progress=progress, log=log)
    stage_s = {"onboard": time.perf_counter() - t}
    t = time.perf_counter()
    est = make_estimator(seen, tdirs, run.inference, obj_ids, backbone=backbone)
    csv = out_dir / result_filename(method, ds.name, "test")
    info = estimate(seen, est, priors, csv, extra_info={"protocol": run.protocol, **(extra_info or {})},
                    progress=progress)
    stage_s["estimate"] = time.perf_counter() - t
    t = time.perf_counter()
    scores = evaluate(ds, csv, targets_path, scores_dir or out_dir)
    stage_s["evaluate"] = time.perf_counter() - t
    return DatasetResult(csv, info, scores, targets, obj_ids, est, time.perf_counter() - t0, stage_s, tdirs)
