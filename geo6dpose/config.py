"""Every tunable of the method, with the paper's symbols and defaults (Sec. 3.3-3.5).

A :class:`Geo6DConfig` is resolved once, saved next to every output (``to_dict``), and hashed
(``config_hash``) to key caches: the template database depends only on ``OnboardingConfig``,
results on the whole config.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from geo6dpose.errors import ConfigError


@dataclass(frozen=True)
class BackboneConfig:
    """Feature extractor.

    Attributes:
        name: registry name as torch.hub spells it (``dinov2_vitb14``, ``dinov3_vits16``, ...) or
            ``classical`` (weight-free, see :mod:`geo6dpose.features.backbones`).
        layer: 1-based block index: layer L is the output of block L (layer 12 is the last block
            of ViT-B). FoundPose's ``blocks[9]`` (0-based) is ``layer=10``.
        final_norm: apply the final LayerNorm to the chosen layer (FoundPose does).
        weights: hub id, local directory or ``*_pretrain.pth`` path; ``None`` = default location.
        random_init: random weights of the same architecture (timing only; labelled as such).
        image_size: network input side in px (30x30 patches at patch 14 -> 420).
    """

    name: str = "dinov2_vitb14"
    layer: int = 9
    final_norm: bool = False
    weights: str | None = None
    random_init: bool = False
    image_size: int = 420


@dataclass(frozen=True)
class OnboardingConfig:
    """Template rendering and database (Sec. 3.3)."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    alpha_deg: float = 25.0  # view spacing on the Fibonacci sphere
    delta_deg: float = 60.0  # in-plane rotation step
    object_px: float = 420.0 * 0.8  # d_px: apparent object diameter in the 420 px template
    # How far templates are rendered (geo6dpose.onboarding.templates): "scene" = at the test split's
    # typical object distance, focal scaled to keep d_px (FoundPose; the scene's perspective);
    # "paper" = the dataset focal and z = f d / d_px (the paper's literal rule, ~1.7 d on LM-O).
    template_distance: str = "scene"
    scene_distance_mm: float | None = None  # the "scene" distance; None = resolved from the dataset at onboarding
    pca_dim: int | None = 256  # None = no PCA
    pca_seed: int = 0
    supersample: int = 2  # anti-aliasing factor of the template renders
    ambient: float = 0.3
    light_intensity: float | None = None  # directional light at the camera; None = renderer default
    # backbone precision of the template features: float32 | bfloat16 (the compact ViT's bf16
    # path, several times faster on AMX CPUs; bench/results.md measures it and what it changes).
    # Hashed into the template cache key only when not float32, so float32 caches keep their keys.
    feature_dtype: str = "float32"


@dataclass(frozen=True)
class InferenceConfig:
    """Matching, hypotheses and selection (Sec. 3.4-3.5)."""

    gamma: float = 0.3
    top_k: int = 15
    dense_prefilter_k: int | None = None  # Table 5: keep this many templates by dense similarity first
    ransac_iterations: int = 1000
    tau_diameter_fraction: float = 0.05
    min_inliers: int = 6
    min_scene_points: int = 20
    # Scene geometry (geo6dpose.inference.crop): a patch's depth is the "median" of the valid in-mask
    # depths over the patch, or the "centre" pixel's; the crop scale is referenced to the
    # model "centre" (the templates' reference) or to the visible "surface" (the former rule).
    patch_depth: str = "median"
    crop_reference: str = "centre"
    selector: str = "wae"  # "wae" | "max_inliers"
    refit_inliers: bool = True  # final Kabsch on all inliers (the paper does not say)
    wae_model_points: int = 1000
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"  # backbone precision: float32 | bfloat16 (scene crops; see bench/results.md)
    # MNN matmul precision: float32 | bfloat16. bf16 rounds similarities to 8 mantissa bits, which
    # ties and reorders near-equal matches and moves poses (bench/results.md); float32 keeps them.
    matching_dtype: str = "float32"
    # Optional refinement after selection (not in the paper; see geo6dpose.inference.refine).
    # Lengths are fractions of the object diameter d.
    refine: str = "none"  # "none" | "icp"
    refine_iterations: int = 30  # ICP iteration cap
    refine_kernel_fraction: float = 0.05  # Tukey k (point-to-plane residual)
    refine_max_corr_fraction: float = 0.1  # correspondence search radius
    refine_max_move_fraction: float = 0.25  # trust region: largest model-point displacement
    refine_wae_tolerance: float = 0.1  # reject when the refined WAE exceeds the coarse by this fraction
    refine_min_points: int = 50  # fewest scene points to attempt ICP
    refine_surface_points: int = 2000  # model surface samples (with normals) ICP registers onto


@dataclass(frozen=True)
class Geo6DConfig:
    onboarding: OnboardingConfig = field(default_factory=OnboardingConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Precision names the configs accept (``OnboardingConfig.feature_dtype``, ``InferenceConfig.dtype``
#: and ``.matching_dtype``).
DTYPES = ("float32", "bfloat16")


def torch_dtype(setting: str, name: str):
    """The torch dtype of a precision setting; ``setting`` (e.g. ``"InferenceConfig.dtype"``)
    names it in the one-line ConfigError for an unknown ``name``."""
    import torch  # config stays importable without torch's import cost

    if name not in DTYPES:
        raise ConfigError(f"{setting} must be {' or '.join(DTYPES)}, got {name!r}")
    return getattr(torch, name)


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _numbers_as_floats(x):
    """25 and 25.0 are the same setting: hash them alike (bools stay bools)."""
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, (int, float)):
        return float(x)
    if isinstance(x, dict):
        return {k: _numbers_as_floats(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_numbers_as_floats(v) for v in x]
    return x


def config_hash(cfg) -> str:
    """Short stable hash of a config dataclass (or dict): the cache key of its outputs."""
    d = cfg if isinstance(cfg, dict) else dataclasses.asdict(cfg)
    blob = json.dumps(_numbers_as_floats(d), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def from_dict(cls, d: dict):
    """Rebuild a (nested) config dataclass, rejecting unknown keys with a clear message."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} option(s): {sorted(unknown)}")
    kw = {}
    for k, v in d.items():
        ft = names[k].type
        sub = {"BackboneConfig": BackboneConfig, "OnboardingConfig": OnboardingConfig,
               "InferenceConfig": InferenceConfig}.get(ft if isinstance(ft, str) else ft.__name__)
        kw[k] = from_dict(sub, v) if sub is not None and isinstance(v, dict) else v
    return cls(**kw)
