"""Command line: thin wrappers that parse, call the library, and print.

Errors a user can fix (:class:`geo6dpose.errors.Geo6DError`) print one line and exit 2.
Each command imports what it runs inside its function: ``geo6dpose --help`` and a bad argument
answer without importing torch, Ray or pyrender (seconds on this machine).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from geo6dpose.paths import datasets_root
from geo6dpose.errors import Geo6DError


def _int_list(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _add_backbone_args(p: argparse.ArgumentParser, layer_default: int | None = 9) -> None:
    p.add_argument("--backbone", default="dinov2_vitb14",
                   help="torch.hub name (dinov2_vits14, dinov2_vitb14, ..., dinov3_vits16) or 'classical' (weight-free)")
    p.add_argument("--weights", default=None, help="official *_pretrain.pth, HF directory or hub id")
    p.add_argument("--layer", type=int, default=layer_default, help="1-based block whose output is used (12 = last of ViT-B)")
    p.add_argument("--final-norm", action="store_true", help="apply the final LayerNorm (FoundPose: --layer 10 --final-norm)")
    p.add_argument("--random-weights", action="store_true", help="random init of the same architecture (timing only)")


def _backbone_config(a):
    from geo6dpose.config import BackboneConfig

    return BackboneConfig(name=a.backbone, layer=a.layer, final_norm=a.final_norm, weights=a.weights,
                          random_init=a.random_weights)


def cmd_onboard(a) -> int:
    from dataclasses import replace

    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.config import OnboardingConfig
    from geo6dpose.onboarding.onboard import onboard_dataset

    ds = BopDataset(datasets_root(a.dataset_root), a.dataset, a.split)
    cfg = replace(OnboardingConfig(), backbone=_backbone_config(a), alpha_deg=a.alpha, delta_deg=a.delta,
                  pca_dim=None if a.pca_dim == 0 else a.pca_dim, feature_dtype=a.feature_dtype)
    dirs = onboard_dataset(ds, a.objects, cfg, a.out, device=a.device)
    print(f"template databases: {Path(next(iter(dirs.values()))).parent if dirs else a.out}")
    return 0


def cmd_features(a) -> int:
    from geo6dpose.features.backbones import features_command

    out = features_command(a.backbone, a.weights, a.layer, a.image, a.out, final_norm=a.final_norm,
                           random_init=a.random_weights)
    print(f"wrote {out}")
    return 0


def estimate_from_args(a) -> dict:
    """The ``estimate`` arguments -> :func:`geo6dpose.inference.runner.run_estimate`; its side-file dict."""
    from geo6dpose.config import InferenceConfig
    from geo6dpose.inference.runner import run_estimate

    return run_estimate(a.dataset, a.templates, a.out, dataset_root=a.dataset_root, split=a.split,
                        detections=a.detections, protocol=a.protocol, targets=a.targets, max_images=a.max_images,
                        size_gate=a.size_gate,
                        inference=InferenceConfig(selector=a.selector, top_k=a.top_k, device=a.device,
                                                  refine=a.refine))


def cmd_estimate(a) -> int:
    estimate_from_args(a)
    return 0


def cmd_evaluate(a) -> int:
    from geo6dpose.bop.scoring import run_evaluation

    metrics = tuple(m.strip() for m in a.metrics.split(",") if m.strip())
    scores = run_evaluation(datasets_root(a.dataset_root), a.dataset, a.split, a.result, targets_path=a.targets,
                            metrics=metrics, out_dir=a.out, workers=a.workers)
    for k, v in scores.items():
        print(f"{k}: {v}")
    return 0


def cmd_demo(a) -> int:
    from geo6dpose.demo import run_demo

    run_demo(out=Path(a.out), detections=a.detections, backbone=a.backbone, weights=a.weights, device=a.device,
             refine=a.refine)
    return 0


def cmd_tables(a) -> int:
    from geo6dpose.experiments import grid, tasks

    chunk = a.chunk_images if a.chunk_images is not None else tasks.CHUNK_IMAGES
    if a.dry_run:
        grid.dry_run(Path(a.out), a.tables, a.subset, chunk_images=chunk, device=a.device)
    else:
        grid.make_tables(Path(a.out), a.tables, a.subset, executor="serial" if a.serial else "ray",
                         ray_address=a.ray_address, chunk_images=chunk, device=a.device)
    return 0


def cmd_bench(a) -> int:
    from geo6dpose.diagnostics.bench import bench_command

    bench_command(out=Path(a.out), device=a.device, quick=a.quick)
    return 0


def cmd_consistency(a) -> int:
    from geo6dpose.bop.dataset import BopDataset
    from geo6dpose.diagnostics.consistency import run_consistency

    ds = BopDataset(datasets_root(a.dataset_root), a.dataset, a.split)
    run_consistency(ds, ["scene", "paper"] if a.rule == "both" else [a.rule], Path(a.out),
                    max_instances=a.max_instances, progress=not a.quiet)
    return 0


def cmd_sweep(a) -> int:
    """Exit status 0 when no error was recorded, 1 otherwise."""
    from dataclasses import replace

    from geo6dpose.config import InferenceConfig, OnboardingConfig
    from geo6dpose.diagnostics.sweep import backbone_config, run_sweep

    protocols = tuple(p.strip() for p in a.protocols.split(",") if p.strip())
    onboarding = replace(OnboardingConfig(), backbone=backbone_config(a.backbone), alpha_deg=a.alpha,
                         delta_deg=a.delta)
    s = run_sweep(a.out, a.datasets_root, protocols=protocols, max_images=a.max_images, onboarding=onboarding,
                  inference=InferenceConfig(device=a.device))
    return 1 if s["totals"]["errors"] else 0


def cmd_onboard_mesh(a) -> int:
    from geo6dpose.api import onboard_mesh

    onboard_mesh(a.mesh, a.units, a.out, _backbone_config(a), alpha_deg=a.alpha, delta_deg=a.delta,
                 working_distance_mm=a.working_distance_mm, template_focal_px=a.template_focal, device=a.device)
    return 0


def cmd_pose(a) -> int:
    from geo6dpose.api import pose_from_files

    pose_from_files(a.templates, a.rgb, a.depth, a.mask, a.out, K=a.K, camera=a.camera, depth_scale=a.depth_scale,
                    overlay=a.overlay, refine=a.refine, device=a.device)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="geo6dpose", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def data_args(q):
        q.add_argument("--dataset-root", default=None, help="folder holding the BOP datasets (default $GEO6D_DATASETS or data/bop)")
        q.add_argument("--dataset", required=True, help="lmo, tless, tudl, icbin, itodd, hb, ycbv or a BOP-format folder name")
        q.add_argument("--split", default="test")

    q = sub.add_parser("onboard", help="render templates and build the template database of objects")
    data_args(q)
    q.add_argument("--objects", type=_int_list, default=None, help="e.g. 1,5 (default: all)")
    _add_backbone_args(q)
    q.add_argument("--alpha", type=float, default=25.0, help="view spacing on the sphere (deg)")
    q.add_argument("--delta", type=float, default=60.0, help="in-plane rotation step (deg)")
    q.add_argument("--pca-dim", type=int, default=256, help="0 = no PCA")
    q.add_argument("--feature-dtype", choices=["float32", "bfloat16"], default="float32",
                   help="backbone precision of the template features (part of the cache key; default float32)")
    q.add_argument("--device", default="cpu")
    q.add_argument("--out", required=True)
    q.set_defaults(func=cmd_onboard)

    q = sub.add_parser("features", help="patch features of one image (h x w x D float32 .npy)")
    _add_backbone_args(q, layer_default=12)
    q.add_argument("--image", required=True)
    q.add_argument("--out", required=True)
    q.set_defaults(func=cmd_features)

    q = sub.add_parser("estimate", help="estimate poses and write a BOP'19 result CSV")
    data_args(q)
    q.add_argument("--detections", default="gt", help="'gt' (GT visible masks) or a CNOS detections JSON")
    q.add_argument("--protocol", choices=["cnos-tgt", "cnos-count", "cnos-conf", "gt"], default=None,
                   help="detection prior (default: gt for --detections gt, else cnos-tgt)")
    q.add_argument("--templates", required=True, help="template database folder (from onboard)")
    q.add_argument("--targets", default=None, help="targets JSON (default: the dataset's test_targets_bop19.json)")
    q.add_argument("--out", required=True, help="result CSV path ({method}_{dataset}-{split}.csv)")
    q.add_argument("--selector", choices=["wae", "max_inliers"], default="wae")
    q.add_argument("--top-k", type=int, default=15)
    q.add_argument("--size-gate", action="store_true", help="reject masks implausible for the object's size")
    q.add_argument("--device", default="cpu")
    q.add_argument("--max-images", type=int, default=None)
    q.add_argument("--refine", choices=["none", "icp"], default="none",
                   help="refine the selected pose: icp = point-to-plane ICP with a trust region (default none)")
    q.set_defaults(func=cmd_estimate)

    q = sub.add_parser("evaluate", help="BOP'19 scores (VSD, MSSD, MSPD, AR) of a result CSV")
    data_args(q)
    q.add_argument("--result", required=True)
    q.add_argument("--targets", default=None)
    q.add_argument("--metrics", default="vsd,mssd,mspd")
    q.add_argument("--workers", type=int, default=1)
    q.add_argument("--out", required=True)
    q.set_defaults(func=cmd_evaluate)

    q = sub.add_parser("demo", help="the whole pipeline on the real LM-O image (or a synthetic scene)")
    q.add_argument("--out", default="demo_out")
    q.add_argument("--detections", default=None, help="CNOS detections JSON (default: GT visible masks)")
    q.add_argument("--backbone", default=None, help="default: dinov2_vitb14 if its weights exist, else classical")
    q.add_argument("--weights", default=None)
    q.add_argument("--device", default="cpu")
    q.add_argument("--refine", choices=["none", "icp"], default="none", help="ICP after pose selection (default none)")
    q.set_defaults(func=cmd_demo)

    q = sub.add_parser("tables", help="run the experiment grid behind paper Tables 1-6 and render them")
    q.add_argument("--out", default="results")
    q.add_argument("--tables", default="all", help="comma-separated table ids, e.g. 2,6")
    q.add_argument("--subset", default=os.environ.get("GEO6D_SUBSET", "tiny"), choices=["tiny", "full"])
    q.add_argument("--ray-address", default=None,
                   help="Ray cluster to run on (default $RAY_ADDRESS, else a local instance); see docs/cluster.md")
    q.add_argument("--serial", action="store_true", help="run in this process, without Ray")
    q.add_argument("--dry-run", action="store_true", help="print the plan (tasks, images, estimated time); run nothing")
    q.add_argument("--chunk-images", type=int, default=None, help="images per estimation task (default 50)")
    q.add_argument("--device", default="cpu", help="backbone device of the Ray tasks: cpu or cuda (one GPU per task)")
    q.set_defaults(func=cmd_tables)

    q = sub.add_parser("bench", help="per-stage timings next to their compute floor")
    q.add_argument("--out", default="bench")
    q.add_argument("--device", default="cpu")
    q.add_argument("--quick", action="store_true")
    q.set_defaults(func=cmd_bench)

    q = sub.add_parser("consistency", help="do scene crops and templates show GT instances alike? (weight-free)")
    data_args(q)
    q.add_argument("--out", required=True, help="JSON: iou, scale_ratio, centre_offset_px (median/p10/p90), settings")
    q.add_argument("--rule", choices=["scene", "paper", "both"], default="scene", help="template distance rule")
    q.add_argument("--max-instances", type=int, default=None)
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=cmd_consistency)

    q = sub.add_parser("sweep", help="estimator over every image present, all protocols; exit 1 on any error")
    q.add_argument("--datasets-root", default=None, help="BOP datasets to include (default $GEO6D_DATASETS or data/bop)")
    q.add_argument("--out", default="results/sweep")
    q.add_argument("--backbone", default="classical",
                   help="classical (weight-free, default), auto (DINOv2-B when its weights exist) or a backbone name")
    q.add_argument("--protocols", default="gt,cnos-tgt,cnos-conf")
    q.add_argument("--max-images", type=int, default=None, help="per dataset (default: all)")
    q.add_argument("--alpha", type=float, default=25.0, help="template view spacing (deg), as onboard")
    q.add_argument("--delta", type=float, default=60.0, help="template in-plane step (deg), as onboard")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=cmd_sweep)

    q = sub.add_parser("onboard-mesh", help="onboard your own object from a mesh file (no BOP dataset needed)")
    q.add_argument("--mesh", required=True, help="mesh file trimesh reads: .ply, .obj, .glb, ... (textured or vertex-coloured)")
    q.add_argument("--units", required=True, choices=["mm", "m"], help="what one mesh unit is (never guessed)")
    q.add_argument("--out", required=True, help="object database folder to write")
    _add_backbone_args(q)
    q.add_argument("--alpha", type=float, default=25.0, help="view spacing on the sphere (deg; 40 = quick try)")
    q.add_argument("--delta", type=float, default=60.0, help="in-plane rotation step (deg)")
    q.add_argument("--working-distance-mm", type=float, default=None,
                   help="typical camera-object distance of your images: templates are rendered at it")
    q.add_argument("--template-focal", type=float, default=600.0, help="template focal length (px), default 600")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=cmd_onboard_mesh)

    q = sub.add_parser("pose", help="pose of your own object in one RGB-D image, one or more masks")
    q.add_argument("--templates", required=True, help="object database folder (from onboard-mesh)")
    q.add_argument("--rgb", required=True, help="colour image")
    q.add_argument("--depth", required=True, help="depth image (16-bit PNG or float .npy)")
    q.add_argument("--depth-scale", type=float, default=None,
                   help="mm per depth unit (1 = mm, 1000 = metres); default: the camera JSON's depth_scale, else 1")
    cam = q.add_mutually_exclusive_group(required=True)
    cam.add_argument("--K", default=None, help="intrinsics fx,fy,cx,cy in pixels")
    cam.add_argument("--camera", default=None, help="camera JSON (fx, fy, cx, cy[, width, height, depth_scale], or cam_K)")
    q.add_argument("--mask", required=True, action="append", help="mask image of one instance (repeat for several)")
    q.add_argument("--out", required=True, help="pose JSON to write")
    q.add_argument("--overlay", default=None, help="PNG with the estimated outline drawn on the image")
    q.add_argument("--refine", choices=["none", "icp"], default="none", help="ICP after pose selection (default none)")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=cmd_pose)
    return p


def main(argv: list[str] | None = None) -> int:
    from geo6dpose.runtime import retain_freed_memory

    args = build_parser().parse_args(argv)
    retain_freed_memory()  # ~10 % faster CPU forwards; see geo6dpose.runtime
    try:
        return args.func(args)
    except Geo6DError as e:
        print(f"geo6dpose {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
