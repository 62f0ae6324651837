"""Onboarding of objects: render templates, describe their patches, fit the PCA, store the database.

Outputs are cached under ``<out>/<config hash>/obj_XXXXXX``; the hash covers the onboarding
config, the template camera and the model file, so any change re-onboards and nothing else does.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from tqdm.auto import tqdm

from geo6dpose.camera import CameraIntrinsics
from geo6dpose.config import OnboardingConfig, config_hash, to_dict, torch_dtype
from geo6dpose.errors import ConfigError
from geo6dpose.features.patches import foreground_patches, patch_points
from geo6dpose.features.pca import fit_pca
from geo6dpose.io import file_digest, read_json
from geo6dpose.mesh import Mesh
from geo6dpose.onboarding.database import TemplateDatabase
from geo6dpose.onboarding.templates import (TemplateView, model_centre, render_templates, scene_distance,
                                             surface_to_centre_mm, template_camera, template_focal, template_poses)
from geo6dpose.provenance import provenance

#: Rendered templates the render thread may hold ahead of the feature extractor.
_PREFETCH = 16


def hashed_config(cfg: OnboardingConfig) -> dict:
    """The dict that keys a template database: ``to_dict(cfg)`` without ``feature_dtype`` when it
    is float32 (the field is newer than the float32 caches, whose keys it must not change)."""
    d = to_dict(cfg)
    if d.get("feature_dtype") == "float32":
        del d["feature_dtype"]
    return d


def _prefetched(views: Iterator[TemplateView], renderer, depth: int = _PREFETCH) -> Iterator[TemplateView]:
    """Iterate ``views`` (a render generator) in a thread that renders ahead of the consumer.

    The GL context is thread-bound: it is released here, made current by the render thread
    (``Renderer.render`` does on every call) and released again when that thread ends, so the
    caller's thread can use the renderer afterwards. Rendering then overlaps the feature
    extraction (a gain when the backbone is on a GPU, see :func:`onboard_object`). Errors in the
    render thread are re-raised here.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    end, stop = object(), threading.Event()

    def work():
        try:
            for v in views:
                if stop.is_set():
                    return
                q.put(v)
            q.put(end)
        except BaseException as e:  # handed to the consumer, which raises it
            q.put(e)
        finally:
            renderer.release_context()

    renderer.release_context()
    thread = threading.Thread(target=work, name="geo6d-render", daemon=True)
    thread.start()
    try:
        while (item := q.get()) is not end:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a worker waiting on a full queue
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        thread.join()


def onboard_object(mesh: Mesh, obj_id: int, diameter: float, camera: CameraIntrinsics,
                   cfg: OnboardingConfig, backbone, renderer, *, batch_size: int = 8,
                   feature_dtype: str | None = None, prefetch: bool | None = None,
                   progress: bool = True) -> TemplateDatabase:
    """Build the template database of one object.

    Args:
        mesh: model in mm.  diameter: models_info diameter (mm).
        camera: dataset intrinsics (only its focal length is used, and only by the ``paper``
            template rule or when ``cfg.scene_distance_mm`` is None; see ``templates``).
        backbone: a loaded :class:`geo6dpose.features.backbones.Backbone`.
        renderer: a :class:`geo6dpose.render.Renderer`.
        feature_dtype: overrides ``cfg.feature_dtype`` (``float32`` | ``bfloat16``); the database's
            ``meta["config"]`` records the one used.
        prefetch: render in a background thread, ahead of the feature extraction (same output).
            None = only when the backbone is not on the CPU: on the 2-core CPU machine the render
            thread slowed the 2-thread ViT more than it hid (30 ViT-B templates: 6.8 s with,
            6.2 s without, best of 3), while a GPU backbone leaves the cores to the renderer.
    """
    if feature_dtype is not None:
        cfg = replace(cfg, feature_dtype=feature_dtype)
    dtype = torch_dtype("OnboardingConfig.feature_dtype", cfg.feature_dtype)
    t0 = time.perf_counter()
    S, P, g = backbone.input_size, backbone.patch_size, backbone.grid
    K_R = template_camera(camera, S, template_focal(camera, diameter, cfg.template_distance, cfg.object_px,
                                                    cfg.scene_distance_mm))
    poses = template_poses(mesh, diameter, K_R, cfg.alpha_deg, cfg.delta_deg, cfg.object_px)
    centre = model_centre(mesh)
    feats, pts, pidx, counts, gaps = [], [], [], [], []
    views = render_templates(mesh, poses, K_R, renderer, supersample=cfg.supersample, ambient=cfg.ambient,
                             light_intensity=cfg.light_intensity)
    if prefetch is None:
        prefetch = torch.device(getattr(backbone, "device", "cpu")).type != "cpu"
    if prefetch and hasattr(renderer, "release_context"):
        views = _prefetched(views, renderer)
    bar = tqdm(total=len(poses), desc=f"onboard obj {obj_id}", unit="tpl", disable=not progress, leave=False)
    t_render = t_feat = 0.0  # with prefetch, t_render is the time spent waiting for renders
    while True:
        ts = time.perf_counter()
        batch = [v for _, v in zip(range(batch_size), views)]
        t_render += time.perf_counter() - ts
        if not batch:
            break
        ts = time.perf_counter()
        imgs = torch.from_numpy(np.stack([v.rgb for v in batch])).permute(0, 3, 1, 2).float() / 255.0
        f = backbone.extract(imgs.to(backbone.device), dtype=dtype).float().cpu().numpy()  # (B x g x g x D)
        t_feat += time.perf_counter() - ts
        for v, fv in zip(batch, f):
            fg = foreground_patches(v.mask, g, P)
            feats.append(fv.reshape(g * g, -1)[fg].astype(np.float16))
            pts.append(patch_points(v.xyz, fg, g, P)[fg])
            pidx.append(np.nonzero(fg)[0].astype(np.int16))
            counts.append(int(fg.sum()))
            gaps.append(surface_to_centre_mm(v.xyz, v.mask, v.T_cam_from_obj, centre))
        bar.update(len(batch))
    bar.close()
    raw = np.concatenate(feats) if feats else np.zeros((0, backbone.feature_dim), np.float16)
    ts = time.perf_counter()
    pca = fit_pca(raw, cfg.pca_dim, seed=cfg.pca_seed)
    desc = pca.project(torch.from_numpy(raw)).numpy().astype(np.float16)  # float16 in, float32 chunks
    t_pca = time.perf_counter() - ts
    meta = {
        "config": to_dict(cfg), "config_hash": config_hash(hashed_config(cfg)), "backbone": backbone.name,
        "backbone_weights": backbone.weights_label, "feature_dtype": cfg.feature_dtype, "diameter": float(diameter),
        "num_templates": len(poses), "feature_dim": int(raw.shape[1]), "pca_dim": pca.out_dim,
        # the crop's scale reference (geo6dpose.inference.crop): median over the templates of the
        # model centre's range minus the visible surface's median range
        "template_distance_mm": float(K_R.f_mean * diameter / cfg.object_px),
        "surface_to_centre_mm": float(np.median(gaps)) if gaps else 0.0,
        "timings_s": {"render": t_render, "features": t_feat, "pca": t_pca, "total": time.perf_counter() - t0},
        **provenance(),
    }
    return TemplateDatabase(obj_id, desc, np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
                            np.concatenate(pidx) if pidx else np.zeros(0, np.int16),
                            np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), poses,
                            K_R.K, pca, meta)


@dataclass(frozen=True)
class TemplateSource:
    """What a template database is rendered from, besides its config and template focal length.

    Either ``dataset``, a BOP dataset's name (its model files are checked object by object, through
    ``meta.json``'s ``model_digest``), or ``mesh_digest`` and ``units``, an own object's mesh file
    (:func:`geo6dpose.io.file_digest`) and what one of its units is (``"mm"`` or ``"m"``).
    """

    dataset: str | None = None
    mesh_digest: str | None = None
    units: str | None = None

    def __post_init__(self):
        if (self.dataset is None) == (self.mesh_digest is None) or (self.mesh_digest is None) != (self.units is None):
            raise ConfigError(f"template source: a dataset name, or a mesh digest and its units; got {self}")


def database_key(cfg: OnboardingConfig, template_focal_px: float, source: TemplateSource) -> str:
    """The cache key of a template database: a hash of its config, template focal (px) and source.

    The one key function (the dataset caches' :func:`onboarding_key` and the own objects'
    ``object.json`` both come here). Its two layouts are kept as they were first written, so
    existing caches keep their keys: a dataset key carries a non-float32 ``feature_dtype`` beside
    the config (where the former keyword argument put it), an own-object key inside it. The focal
    is rounded as given (a dataset's ``camera.f_mean`` is a numpy float, rounded the numpy way).
    """
    d = hashed_config(cfg)
    f = round(template_focal_px, 6)
    if source.dataset is None:
        return config_hash({"onboarding": d, "f": f, "mesh": source.mesh_digest, "units": source.units})
    dt = d.pop("feature_dtype", "float32")
    key = {"onboarding": d, "f": f, "dataset": source.dataset}
    if dt != "float32":
        key["feature_dtype"] = dt
    return config_hash(key)


def onboarding_key(cfg: OnboardingConfig, camera: CameraIntrinsics, dataset_name: str,
                   feature_dtype: str | None = None) -> str:
    """Cache key of a dataset's template databases: config + template focal + dataset name
    (:func:`database_key`; ``feature_dtype``, the former keyword, overrides ``cfg``'s)."""
    if feature_dtype is not None:
        cfg = replace(cfg, feature_dtype=feature_dtype)
    return database_key(cfg, camera.f_mean, TemplateSource(dataset=dataset_name))


def resolve_template_distance(cfg: OnboardingConfig, dataset, log=None) -> OnboardingConfig:
    """``cfg`` with ``scene_distance_mm`` set from ``dataset`` under the ``scene`` rule (unchanged
    otherwise, or when the dataset has no distance to give: the paper rule then applies, and
    ``log`` is told why). Reads no ground truth (:func:`scene_distance`)."""
    if cfg.template_distance != "scene" or cfg.scene_distance_mm is not None:
        return cfg
    z, why = scene_distance(dataset)
    if z is None:
        if log:
            log(f"template distance: {why}; the paper rule z = f d / d_px applies")
        return cfg
    return replace(cfg, scene_distance_mm=round(z, 2))


def database_dir(out: Path, key: str, obj_id: int) -> Path:
    return Path(out) / key / f"obj_{obj_id:06d}"


def onboard_dataset(dataset, obj_ids: list[int] | None, cfg: OnboardingConfig, out: str | Path, *,
                    device: str = "cpu", backbone=None, feature_dtype: str | None = None,
                    progress: bool = True, log=print) -> dict[int, Path]:
    """Onboard objects of a :class:`BopDataset` into ``out``; objects already done are skipped.

    Returns ``{obj_id: database folder}``. Under the ``scene`` template rule an unset
    ``cfg.scene_distance_mm`` is resolved here (:func:`scene_distance`), and templates do not
    depend on the dataset camera at all, so per-image cameras (YCB-V) change nothing; under the
    ``paper`` rule the template focal length is the first test image's (exact for datasets with
    one fixed camera). The scene crop always uses each image's own K.
    """
    from geo6dpose.features.backbones import load_backbone
    from geo6dpose.render import Renderer

    obj_ids = list(dataset.obj_ids if obj_ids is None else obj_ids)
    unknown = sorted(set(obj_ids) - set(dataset.obj_ids))
    if unknown:
        raise ConfigError(f"{dataset.name}: unknown object id(s) {unknown}; known: {dataset.obj_ids}")
    scene = dataset.scene_ids[0]
    camera = dataset.camera(scene, dataset.image_ids(scene)[0])
    if feature_dtype is not None:  # the former keyword; the config field is the setting
        cfg = replace(cfg, feature_dtype=feature_dtype)
    torch_dtype("OnboardingConfig.feature_dtype", cfg.feature_dtype)
    cfg = resolve_template_distance(cfg, dataset, log)
    key = onboarding_key(cfg, camera, dataset.name)
    todo, done = [], {}
    for oid in obj_ids:
        folder = database_dir(Path(out), key, oid)
        model_digest = file_digest(Path(dataset.models_path) / f"obj_{oid:06d}.ply")
        meta = folder / "meta.json"
        if meta.is_file():
            if read_json(meta).get("model_digest") == model_digest:
                done[oid] = folder
                continue
        todo.append((oid, folder, model_digest))
    if todo:
        backbone = backbone or load_backbone(cfg.backbone, device=device)
        where = (f"templates at {cfg.scene_distance_mm:g} mm (scene rule)"
                 if cfg.template_distance == "scene" and cfg.scene_distance_mm is not None
                 else "templates at z = f d / d_px (paper rule)")
        log(f"onboarding {len(todo)} object(s) of {dataset.name} with {backbone.name} "
            f"[{backbone.weights_label}], {where} -> {Path(out) / key}")
        renderer = Renderer(backbone.input_size, backbone.input_size)
        try:
            for oid, folder, digest in todo:
                info = dataset.models_info[oid]
                db = onboard_object(dataset.model(oid), oid, info.diameter, camera, cfg, backbone, renderer,
                                    progress=progress)
                db.meta["model_digest"] = digest
                db.meta["dataset"] = dataset.name
                db.save(folder)
                done[oid] = folder
                t = db.meta["timings_s"]
                log(f"  obj {oid}: {db.num_templates} templates, {db.counts().mean():.0f} patches/template, "
                    f"{db.storage_bytes() / 2**20:.1f} MiB, {t['total']:.1f} s "
                    f"(render {t['render']:.1f} s, features {t['features']:.1f} s)")
        finally:
            renderer.close()
    return {oid: done[oid] for oid in obj_ids}
