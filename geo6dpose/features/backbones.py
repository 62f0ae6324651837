"""Feature backbones (paper Sec. 3.3): registry, weight loading and dense patch features.

Geometry. Every backbone takes square RGB crops of ``input_size = BackboneConfig.image_size``
px (420) and returns a ``grid x grid`` map with ``grid = input_size / 14`` (30): the crop patch
is always 14 px, so template intrinsics K_R and patch centres ``((j + 0.5) * 14 - 0.5)`` px do
not depend on the backbone. DINOv2 (patch 14) sees the crop as is. DINOv3 (patch 16) sees it
resized bilinearly to ``grid * 16`` px (480): network patch j covers exactly crop patch j, so the
grid stays 30x30 with the same centres (420 px is not a multiple of 16; 416 px would give 26x26).

Layers. ``BackboneConfig.layer`` is 1-based: layer L is the output of block L (``layer=12`` is
the last block of ViT-S/B, the paper's "final layer 12"), before the final LayerNorm unless
``final_norm=True``. FoundPose hooks ``blocks[9]`` (0-based) and applies the final norm: that is
``layer=10, final_norm=True``. ``layer=12, final_norm=True`` is the official
``forward_features()["x_norm_patchtokens"]``. Only the first L blocks are evaluated.

Weights, for DINOv2 and DINOv3, never silently replaced by anything else:

(a) an official torch.hub ``*_pretrain.pth`` (DINOv2) loaded into the compact ViT of
    :mod:`geo6dpose.features.vit` (the official position-embedding interpolation);
(b) a local Hugging Face directory or a hub id already in the local HF cache, through
    transformers (``Dinov2Model``, ``Dinov2WithRegistersModel``, ``DINOv3ViTModel``); for plain
    DINOv2 the embeddings' interpolation is replaced by the official one so that (a) and (b)
    give the same features;
(c) ``random_init=True``: the same architecture with seeded random weights (timing only).

Default location: ``$GEO6D_WEIGHTS/<name>_pretrain.pth`` (``GEO6D_WEIGHTS`` defaults to
``~/.cache/geo6dpose/weights``); for DINOv3 ``$GEO6D_WEIGHTS/<name>/``, an HF-format folder
(official DINOv3 ``.pth`` files are not supported: use the HF conversion). ``make weights
BACKBONE=<name>`` fetches them.

``classical`` is the weight-free backbone of :mod:`geo6dpose.features.classical`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from geo6dpose.config import BackboneConfig
from geo6dpose.errors import ConfigError, DataError, WeightsError
from geo6dpose.features import classical
from geo6dpose.features.vit import Bf16ViT, DinoViT, ViTArch, interpolate_pos_embed
from geo6dpose.io import atomic_write, read_image
from geo6dpose.paths import weights_dir

CROP_PATCH_PX = 14  # crop pixels per grid cell, for every backbone (see module docstring)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RANDOM_INIT_SEED = 0
#: Crops per bf16 forward pass of the compact ViT. Measured on the 2-core AVX-512/AMX machine
#: (ViT-B, layer 9, 420 px, 1/2/4/8 crops): 2 is fastest, 8 ~1.2x slower per crop. Likely cause
#: (not profiled further): 2-crop activations (2 x 901 x 3072 bf16 = 11 MB) are reused by the
#: allocator, 8-crop ones (44 MB, above glibc's mmap threshold) are page-faulted on every op.
BF16_MICRO_BATCH = 2
_DINOV2_URL = "https://dl.fbaipublicfiles.com/dinov2/{arch}/{arch}{reg}_pretrain.pth"


CLASSICAL = "classical"  # the weight-free backbone's name (geo6dpose.features.classical)


@dataclass(frozen=True)
class BackboneSpec:
    """One registry entry.

    Attributes:
        name: torch.hub name.
        family: ``dinov2`` | ``dinov3`` | ``classical``.
        embed_dim, depth, heads, patch_size, registers: architecture (patch in network px).
        ffn: ``mlp`` | ``swiglu`` (ViT-G) | ``none`` (classical).
        url: official checkpoint URL (``None``: DINOv3 links are issued per user after the
            licence form; classical has no weights).
        hf_id: Hugging Face hub id of the converted weights.
        title: the name papers and captions print (``DINOv2-B``).
        short: the compact name of table rows (``DINOv2b``).
    """

    name: str
    family: str
    embed_dim: int
    depth: int
    heads: int
    patch_size: int
    registers: int
    ffn: str
    url: str | None
    hf_id: str | None
    title: str = ""
    short: str = ""

    def vit_arch(self) -> ViTArch:
        """The compact-ViT architecture (DINOv2 only); ``_reg`` models resample as torch.hub does."""
        return ViTArch(self.embed_dim, self.depth, self.heads, self.patch_size, self.registers, self.ffn,
                       interpolate_offset=0.0 if self.registers else 0.1,
                       interpolate_antialias=bool(self.registers))


def _dinov2(size: str, dim: int, depth: int, heads: int, reg: bool) -> BackboneSpec:
    arch = f"dinov2_vit{size}14"
    hf = {"s": "small", "b": "base", "l": "large", "g": "giant"}[size]
    return BackboneSpec(
        name=arch + ("_reg" if reg else ""), family="dinov2", embed_dim=dim, depth=depth, heads=heads,
        patch_size=14, registers=4 if reg else 0, ffn="swiglu" if size == "g" else "mlp",
        url=_DINOV2_URL.format(arch=arch, reg="_reg4" if reg else ""),
        hf_id=f"facebook/dinov2-with-registers-{hf}" if reg else f"facebook/dinov2-{hf}",
        title=f"DINOv2-{size.upper()}" + (" (registers)" if reg else ""), short=f"DINOv2{size}" + ("reg" if reg else ""))


def _dinov3(size: str, dim: int, heads: int) -> BackboneSpec:
    return BackboneSpec(name=f"dinov3_vit{size}16", family="dinov3", embed_dim=dim, depth=12, heads=heads,
                        patch_size=16, registers=4, ffn="mlp", url=None,
                        hf_id=f"facebook/dinov3-vit{size}16-pretrain-lvd1689m", title=f"DINOv3-{size.upper()}",
                        short=f"DINOv3{size}")


BACKBONES: dict[str, BackboneSpec] = {
    s.name: s
    for reg in (False, True)
    for s in (_dinov2("s", 384, 12, 6, reg), _dinov2("b", 768, 12, 12, reg),
              _dinov2("l", 1024, 24, 16, reg), _dinov2("g", 1536, 40, 24, reg))
}
BACKBONES.update({s.name: s for s in (_dinov3("s", 384, 6), _dinov3("b", 768, 12))})
BACKBONES[CLASSICAL] = BackboneSpec(CLASSICAL, "classical", classical.FEATURE_DIM, 0, 0, CROP_PATCH_PX,
                                     0, "none", None, None, title="classical", short="classical")


class Backbone:
    """A loaded feature extractor; see the module docstring for geometry and layer semantics.

    Attributes:
        name, spec: registry entry.
        input_size: side of the RGB crops :meth:`extract` takes (px).
        grid: patches per side of the output map (input_size / patch_size).
        patch_size: crop px per grid cell (14 for every backbone; ``spec.patch_size`` is the
            network's).
        network_size: side the network sees (``grid * spec.patch_size``).
        feature_dim: D.
        layer, final_norm: the configured output (``None`` for classical).
        weights_label: where the weights came from, for logs and tables.
    """

    def __init__(self, spec: BackboneSpec, input_size: int, feature_dim: int, weights_label: str,
                 forward: Callable[[torch.Tensor], torch.Tensor], device: torch.device,
                 layer: int | None, final_norm: bool | None,
                 forward_bf16: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.name = spec.name
        self.spec = spec
        self.input_size = input_size
        self.grid = input_size // CROP_PATCH_PX
        self.patch_size = CROP_PATCH_PX
        self.network_size = self.grid * spec.patch_size
        self.feature_dim = feature_dim
        self.layer = layer
        self.final_norm = final_norm
        self.weights_label = weights_label
        self.device = device
        self._forward = forward
        self._forward_bf16 = forward_bf16

    def __repr__(self) -> str:
        return (f"Backbone({self.name}, layer={self.layer}, final_norm={self.final_norm}, "
                f"{self.input_size}px -> {self.grid}x{self.grid}x{self.feature_dim}, {self.weights_label})")

    def extract(self, images: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Patch features of a batch, in one pass.

        Args:
            images (Bx3xSxS): float RGB in [0, 1], S = ``input_size``, any device (moved to the
                backbone's). ImageNet normalisation happens inside.
            dtype: ``torch.float32``, or ``torch.bfloat16``: the compact DINOv2 ViT runs its bf16
                path (:class:`geo6dpose.features.vit.Bf16ViT`, weights cast once, in micro-batches
                of ``BF16_MICRO_BATCH``); transformers models run under bf16 autocast.

        Returns:
            (B x grid x grid x D) float32 on the backbone's device.
        """
        s = self.input_size
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, s, s) or not images.is_floating_point():
            raise DataError(None, f"{self.name}: images must be float Bx3x{s}x{s} RGB in [0,1], got "
                                  f"{images.dtype} {tuple(images.shape)}")
        if dtype not in (torch.float32, torch.bfloat16):
            raise ConfigError(f"extract dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        x = images.to(self.device, torch.float32)
        if self.network_size != s:
            x = F.interpolate(x, size=(self.network_size,) * 2, mode="bilinear", align_corners=False)
        with torch.inference_mode():
            if dtype == torch.bfloat16 and self._forward_bf16 is not None:
                feats = torch.cat([self._forward_bf16(c) for c in x.split(BF16_MICRO_BATCH)])
            else:
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
                    feats = self._forward(x)
        return feats.float().reshape(images.shape[0], self.grid, self.grid, -1)


def default_weights_path(name: str) -> Path:
    """Where ``make weights BACKBONE=name`` puts the weights and :func:`load_backbone` looks."""
    spec = get_spec(name)
    return weights_dir() / (name if spec.family == "dinov3" else f"{name}_pretrain.pth")


def get_spec(name: str) -> BackboneSpec:
    try:
        return BACKBONES[name]
    except KeyError:
        raise ConfigError(f"unknown backbone {name!r}; known: {', '.join(BACKBONES)}") from None


def load_backbone(cfg: BackboneConfig, device: str | torch.device = "cpu") -> Backbone:
    """Build the backbone ``cfg`` names, with its weights, on ``device``.

    Raises:
        ConfigError: unknown name, layer out of range, image size not a multiple of 14.
        WeightsError: weights missing (the message names ``make weights BACKBONE=<name>``),
            unreadable, or not fitting the architecture (first mismatching key and shapes).
    """
    spec = get_spec(cfg.name)
    if cfg.image_size <= 0 or cfg.image_size % CROP_PATCH_PX:
        raise ConfigError(f"backbone image_size {cfg.image_size} is not a positive multiple of {CROP_PATCH_PX}")
    device = torch.device(device)
    if spec.family == "classical":
        if cfg.weights is not None:
            raise ConfigError(f"the classical backbone is weight-free; got weights {cfg.weights!r}")
        return _classical_backbone(spec, cfg.image_size, device)
    if not 1 <= cfg.layer <= spec.depth:
        raise ConfigError(f"backbone layer {cfg.layer} outside 1..{spec.depth} for {spec.name} "
                          "(1-based: layer L = output of block L)")
    if cfg.random_init:
        label = "random init (timing only)"
        net = _random_dinov2(spec) if spec.family == "dinov2" else _random_dinov3(spec)
    else:
        net, label = _load_weights(spec, cfg.weights)
    net = net.to(device).eval().requires_grad_(False)
    if isinstance(net, DinoViT):
        forward, forward_bf16 = _vit_forward(net, cfg.layer, cfg.final_norm), \
            _vit_forward_bf16(net, cfg.layer, cfg.final_norm)
    else:
        forward, forward_bf16 = _hf_forward(net, spec, cfg.layer, cfg.final_norm), None
    return Backbone(spec, cfg.image_size, spec.embed_dim, label, forward, device, cfg.layer, cfg.final_norm,
                    forward_bf16)


def _normalise(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def _vit_forward(net: DinoViT, layer: int, final_norm: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: net.patch_features(_normalise(x), layer, final_norm)


def _vit_forward_bf16(net: DinoViT, layer: int, final_norm: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    """The bf16 forward; its weight copy is made on first use (fp32-only users never pay for it)."""
    fast: list[Bf16ViT] = []

    def forward(x: torch.Tensor) -> torch.Tensor:
        if not fast:
            fast.append(Bf16ViT(net, layer))
        return fast[0].patch_features(_normalise(x), final_norm)

    return forward


def _hf_forward(net, spec: BackboneSpec, layer: int, final_norm: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    blocks = net.model.layer if spec.family == "dinov3" else net.encoder.layer
    del blocks[layer:]  # blocks after the chosen layer never run
    prefix = 1 + spec.registers

    def forward(x: torch.Tensor) -> torch.Tensor:
        out = net(pixel_values=_normalise(x), output_hidden_states=True)
        # with the blocks truncated, last_hidden_state is the final norm of block `layer`
        tokens = out.last_hidden_state if final_norm else out.hidden_states[-1]
        return tokens[:, prefix:]

    return forward


def _classical_backbone(spec: BackboneSpec, input_size: int, device: torch.device) -> Backbone:
    grid = input_size // CROP_PATCH_PX

    def forward(x: torch.Tensor) -> torch.Tensor:
        rgb = (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        feats = np.stack([classical.classical_features(np.ascontiguousarray(im), grid) for im in rgb])
        return torch.from_numpy(feats).to(x.device)

    return Backbone(spec, input_size, classical.FEATURE_DIM,
                    "weight-free (classical SIFT+colour), not DINOv2", forward, device, None, None)


def _random_dinov2(spec: BackboneSpec) -> DinoViT:
    net = DinoViT(spec.vit_arch())
    net.init_random(RANDOM_INIT_SEED)
    return net


def _dinov3_config(spec: BackboneSpec):
    from transformers import DINOv3ViTConfig

    return DINOv3ViTConfig(hidden_size=spec.embed_dim, intermediate_size=4 * spec.embed_dim,
                           num_hidden_layers=spec.depth, num_attention_heads=spec.heads,
                           patch_size=spec.patch_size, num_register_tokens=spec.registers)


def _random_dinov3(spec: BackboneSpec):
    from transformers import DINOv3ViTModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(RANDOM_INIT_SEED)
        return DINOv3ViTModel(_dinov3_config(spec))


_HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")
_FILE_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")


def _load_weights(spec: BackboneSpec, weights: str | None):
    fetch = f"fetch them with: make weights BACKBONE={spec.name}"
    if weights is None:
        path = default_weights_path(spec.name)
        if not path.exists():
            raise WeightsError(f"no weights for {spec.name} at {path}; {fetch} "
                               "(or pass --weights PATH / set GEO6D_WEIGHTS)")
    else:
        path = Path(weights).expanduser()
    if path.is_dir():
        return _load_hf(spec, str(path))
    if path.is_file():
        if spec.family != "dinov2":
            raise WeightsError(f"{path}: official {spec.family} .pth checkpoints are not supported; pass an "
                               f"HF-format folder or hub id ({spec.hf_id}) instead")
        return _load_official(spec, path), f"official checkpoint {path}"
    if _HUB_ID.fullmatch(weights) and not weights.endswith(_FILE_SUFFIXES):
        return _load_hf(spec, weights)
    raise WeightsError(f"weights file not found: {path}; {fetch}")


def _describe_checkpoint(sd: dict) -> str:
    """Registry names whose architecture fits a DINOv2 state dict (for the error message)."""
    if not isinstance(sd.get("cls_token"), torch.Tensor):
        return ""
    dim = sd["cls_token"].shape[-1]
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    reg = sd["register_tokens"].shape[1] if "register_tokens" in sd else 0
    fits = [s.name for s in BACKBONES.values()
            if s.family == "dinov2" and (s.embed_dim, s.depth, s.registers) == (dim, depth, reg)]
    return f" (the file looks like {' / '.join(fits)})" if fits else ""


def _unreadable_checkpoint(source, spec: BackboneSpec, e: Exception) -> WeightsError:
    """One-line WeightsError for a checkpoint that ``torch.load(weights_only=True)`` refuses.

    torch's own message spans several lines and suggests ``weights_only=False``, i.e. running
    whatever the file's pickle says: never do that with downloaded data.
    """
    fetch = f"fetch the official weights with: make weights BACKBONE={spec.name}"
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    detail = lines[0] if lines else ""
    for i, ln in enumerate(lines):  # torch: "... WeightsUnpickler error: <why>" (why maybe on the next line)
        if "WeightsUnpickler error:" in ln:
            why = ln.split("WeightsUnpickler error:", 1)[1].strip() or (lines[i + 1] if i + 1 < len(lines) else "")
            detail = why.split(". Please", 1)[0]
            break
    if detail.startswith("Unsupported global"):  # a well-formed pickle asking for a class or function
        return WeightsError(f"{source}: refused to unpickle: the checkpoint holds more than tensors "
                            f"({detail}); only plain state dicts load (weights_only=True); {fetch}")
    return WeightsError(f"{source}: not a readable torch checkpoint ({type(e).__name__}: {detail}); {fetch}")


def _load_official(spec: BackboneSpec, path: Path) -> DinoViT:
    try:  # weights_only: tensors and plain containers only, never arbitrary pickled objects
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any unpickling / zip failure means the same thing to the user
        raise _unreadable_checkpoint(path, spec, e) from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WeightsError(f"{path}: expected a state dict of tensors (an official *_pretrain.pth); "
                           f"fetch it with: make weights BACKBONE={spec.name}")
    with torch.device("meta"):  # parameters come from the file: skip the random initialisation
        net = DinoViT(spec.vit_arch())
    expected = net.state_dict()
    hint = _describe_checkpoint(sd)
    for key, ref in expected.items():
        if key not in sd:
            raise WeightsError(f"{path}: checkpoint does not fit {spec.name}: missing key '{key}'{hint}")
        if sd[key].shape != ref.shape:
            raise WeightsError(f"{path}: checkpoint does not fit {spec.name}: key '{key}' has shape "
                               f"{tuple(sd[key].shape)}, expected {tuple(ref.shape)}{hint}")
    extra = [k for k in sd if k not in expected]
    if extra:
        raise WeightsError(f"{path}: checkpoint does not fit {spec.name}: unexpected key '{extra[0]}'{hint}")
    net.load_state_dict(sd, assign=True)
    return net


def _load_hf(spec: BackboneSpec, source: str):
    import transformers

    try:
        config = transformers.AutoConfig.from_pretrained(source, local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        where = ("is a folder without a readable HF config.json" if Path(source).is_dir() else
                 "is neither a local file/folder nor a model in the local HF cache (offline only)")
        raise WeightsError(f"{source} {where}; fetch the weights with: make weights BACKBONE={spec.name} "
                           f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    want = {"dinov2": "dinov2_with_registers" if spec.registers else "dinov2", "dinov3": "dinov3_vit"}[spec.family]
    found = (config.model_type, config.hidden_size, config.num_hidden_layers,
             getattr(config, "num_register_tokens", 0), config.patch_size)
    expect = (want, spec.embed_dim, spec.depth, spec.registers, spec.patch_size)
    if found != expect:
        raise WeightsError(f"{source}: HF config (model_type, hidden_size, layers, registers, patch) = {found} "
                           f"does not fit {spec.name} {expect}")
    cls = {"dinov2": transformers.Dinov2Model, "dinov2_with_registers": transformers.Dinov2WithRegistersModel,
           "dinov3_vit": transformers.DINOv3ViTModel}[want]
    try:  # weights_only (transformers' default, made explicit): a pickled .bin may hold only tensors
        net, info = cls.from_pretrained(source, local_files_only=True, output_loading_info=True, weights_only=True)
    except Exception as e:  # unpickling refused, truncated safetensors, ...: one line, no traceback
        raise _unreadable_checkpoint(source, spec, e) from None
    # the mask token only serves masked-image training; everything else must be in the file
    missing = [k for k in info["missing_keys"] if "mask_token" not in k]
    if missing or info["mismatched_keys"]:
        first = missing[0] if missing else info["mismatched_keys"][0]
        raise WeightsError(f"{source}: HF weights do not fit {spec.name}: {first}")
    label = f"transformers {cls.__name__} {source}"
    if want == "dinov2":
        _use_official_interpolation(net)
        label += " (official pos-embed interpolation)"
    return net, label


def _use_official_interpolation(net) -> None:
    """Replace transformers' ``size=(G, G)`` resampling of plain DINOv2 by the official one."""
    emb = net.embeddings
    ph, pw = emb.patch_embeddings.patch_size

    def interpolate_pos_encoding(embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
        return interpolate_pos_embed(emb.position_embeddings, height // ph, width // pw, 0.1, False)

    emb.interpolate_pos_encoding = interpolate_pos_encoding


def image_features(image_rgb: np.ndarray, backbone: Backbone, dtype: torch.dtype = torch.float32) -> np.ndarray:
    """Patch features of one RGB image.

    The image is resized to ``input_size`` x ``input_size`` (aspect ratio not kept: pass a square
    crop) with ``cv2.INTER_AREA`` when shrinking and ``cv2.INTER_LINEAR`` when enlarging.

    Args:
        image_rgb (HxWx3 uint8): RGB.

    Returns:
        (grid x grid x D) float32.
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise DataError(None, f"need an HxWx3 uint8 RGB image, got {image_rgb.dtype} {image_rgb.shape}")
    s = backbone.input_size
    h, w = image_rgb.shape[:2]
    if (h, w) != (s, s):
        interp = cv2.INTER_AREA if h > s or w > s else cv2.INTER_LINEAR
        image_rgb = cv2.resize(image_rgb, (s, s), interpolation=interp)
    x = torch.from_numpy(np.ascontiguousarray(image_rgb)).permute(2, 0, 1)[None].float() / 255.0
    return backbone.extract(x, dtype=dtype)[0].cpu().numpy()


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as HxWx3 uint8 RGB (grey expanded, alpha dropped, 16 bit scaled to 8)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    bgr = read_image(path, cv2.IMREAD_COLOR)  # DataError naming the file if truncated / broken
    return np.ascontiguousarray(bgr[:, :, ::-1])


def features_command(backbone: str, weights: str | None, layer: int, image: str | Path, out: str | Path,
                     final_norm: bool = False, random_init: bool = False, device: str = "cpu") -> Path:
    """``geo6dpose features``: patch features of one image written atomically to ``out`` (.npy).

    Returns:
        ``out``; the file holds a (grid x grid x D) float32 array.
    """
    cfg = BackboneConfig(name=backbone, layer=layer, final_norm=final_norm, weights=weights,
                         random_init=random_init)
    feats = image_features(read_rgb(image), load_backbone(cfg, device))
    out = Path(out)
    with atomic_write(out, "wb") as f:
        np.save(f, feats)
    return out
