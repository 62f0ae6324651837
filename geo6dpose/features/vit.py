"""A compact DINOv2 vision transformer that loads the official ``*_pretrain.pth`` checkpoints.

Parameter names equal those of ``dinov2.models.vision_transformer.DinoVisionTransformer`` built
as torch.hub builds it (``img_size=518, patch_size=14, init_values=1.0, block_chunks=0``), so an
official state dict loads with no renaming: ``patch_embed.proj``, ``cls_token``, ``pos_embed``,
``register_tokens``, ``mask_token``, ``blocks.{i}.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.*,
ls2.gamma}``, ``norm``.

Position embeddings are interpolated exactly as the official code does (the trap of Sec. 2 of
the guide): the 37x37 grid of the 518 px pretraining is resampled bicubically with
``scale_factor = (G + 0.1) / 37`` (``interpolate_offset=0.1``, no antialias) for the plain models,
and with ``size = (G, G)`` and antialias for the ``_reg`` models (torch.hub passes
``interpolate_offset=0.0, interpolate_antialias=True`` for those). transformers' ``Dinov2Model``
uses ``size=(G, G)`` for the plain models, which shifts the embeddings by up to ~0.02.

Only inference is supported: no drop-path, no masking, no nested tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class ViTArch:
    """Architecture of one DINOv2 ViT.

    Attributes:
        embed_dim, depth, heads: width, number of blocks, attention heads.
        patch_size: px per patch side (14).
        registers: number of register tokens (0 or 4).
        ffn: ``"mlp"`` (GELU MLP, ratio 4) or ``"swiglu"`` (ViT-G: fused SwiGLU, hidden 2/3*4*D
            rounded up to a multiple of 8, parameters ``mlp.w12`` / ``mlp.w3``).
        pos_grid: side of the learnt position-embedding grid (518 / 14 = 37).
        interpolate_offset, interpolate_antialias: official position-embedding resampling.
    """

    embed_dim: int
    depth: int
    heads: int
    patch_size: int = 14
    registers: int = 0
    ffn: str = "mlp"
    pos_grid: int = 37
    interpolate_offset: float = 0.1
    interpolate_antialias: bool = False


def interpolate_pos_embed(pos_embed: torch.Tensor, grid_h: int, grid_w: int, offset: float,
                          antialias: bool) -> torch.Tensor:
    """Official DINOv2 position-embedding resampling.

    Args:
        pos_embed (1x(1+M*M)xD): class embedding followed by the MxM patch grid, row-major.
        grid_h, grid_w: target patch grid.
        offset: > 0 resamples with ``scale_factor=(grid+offset)/M`` (the official kludge that
            also sets the sampling positions); 0 resamples to ``size=(grid_h, grid_w)``.
        antialias: passed to bicubic ``F.interpolate``.

    Returns:
        (1x(1+grid_h*grid_w)xD) in the dtype of ``pos_embed``, computed in float32.
    """
    n = pos_embed.shape[1] - 1
    m = int(math.isqrt(n))
    if m * m != n:
        raise ValueError(f"position embedding has {n} patch entries, not a square grid")
    if grid_h == m and grid_w == m:
        return pos_embed
    dim = pos_embed.shape[-1]
    cls_pos, patch_pos = pos_embed[:, :1].float(), pos_embed[:, 1:].float()
    patch_pos = patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2)
    if offset:
        kw = {"scale_factor": ((grid_h + offset) / m, (grid_w + offset) / m)}
    else:
        kw = {"size": (grid_h, grid_w)}
    patch_pos = F.interpolate(patch_pos, mode="bicubic", antialias=antialias, **kw)
    assert patch_pos.shape[-2:] == (grid_h, grid_w)
    patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
    return torch.cat((cls_pos, patch_pos), dim=1).to(pos_embed.dtype)


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8  # the official SwiGLUFFNFused rounding
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, arch: ViTArch):
        super().__init__()
        d = arch.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = _Attention(d, arch.heads)
        self.ls1 = _LayerScale(d)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = (_SwiGLU if arch.ffn == "swiglu" else _Mlp)(d, 4 * d)
        self.ls2 = _LayerScale(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoViT(nn.Module):
    """DINOv2 ViT with the official parameter names; see the module docstring."""

    def __init__(self, arch: ViTArch):
        super().__init__()
        if arch.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"unknown ffn {arch.ffn!r}")
        d = arch.embed_dim
        self.arch = arch
        self.patch_embed = _PatchEmbed(arch.patch_size, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + arch.pos_grid ** 2, d))
        if arch.registers:
            self.register_tokens = nn.Parameter(torch.zeros(1, arch.registers, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference; in every checkpoint
        self.blocks = nn.ModuleList(_Block(arch) for _ in range(arch.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def init_random(self, seed: int) -> None:
        """The official initialisation (timm trunc-normal, layer scale 1.0), seeded, in place.

        The global torch RNG is left untouched.
        """
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, p in self.named_parameters():
                if name == "cls_token":
                    p.copy_(torch.randn(p.shape, generator=gen) * 1e-6)
                elif name in ("pos_embed", "register_tokens") or (name.endswith(".weight") and p.ndim == 2):
                    # timm's trunc_normal_(std=0.02) cuts at +-2 absolute (100 std): a plain normal
                    p.copy_(torch.randn(p.shape, generator=gen) * 0.02)
                elif name.endswith(".gamma") or (name.endswith(".weight") and p.ndim == 1):
                    p.fill_(1.0)
                elif name == "patch_embed.proj.weight":
                    bound = 1 / math.sqrt(p[0].numel())  # torch's Conv2d default (kaiming-uniform a=sqrt 5)
                    p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) * bound)
                else:
                    p.zero_()

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Input tokens: [cls, registers..., patches] with position embeddings.

        Args:
            x (Bx3xHxW): ImageNet-normalised images, H and W multiples of the patch size.

        Returns:
            (Bx(1+R+H/p*W/p)xD).
        """
        b, _, h, w = x.shape
        p = self.arch.patch_size
        patches = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        t = torch.cat((self.cls_token.expand(b, -1, -1).to(patches.dtype), patches), dim=1)
        t = t + interpolate_pos_embed(self.pos_embed, h // p, w // p, self.arch.interpolate_offset,
                                      self.arch.interpolate_antialias).to(t.dtype)
        if self.arch.registers:
            # registers join after the position embedding, as in the official code
            t = torch.cat((t[:, :1], self.register_tokens.expand(b, -1, -1).to(t.dtype), t[:, 1:]), dim=1)
        return t

    def patch_features(self, x: torch.Tensor, layer: int, final_norm: bool) -> torch.Tensor:
        """Patch tokens after block ``layer`` (1-based), optionally through the final LayerNorm.

        Only the first ``layer`` blocks run.

        Args:
            x (Bx3xHxW): ImageNet-normalised images.

        Returns:
            (Bx(H/p*W/p)xD) patch tokens, row-major over the patch grid.
        """
        if not 1 <= layer <= self.arch.depth:
            raise ValueError(f"layer {layer} outside 1..{self.arch.depth}")
        t = self.tokens(x)
        for blk in self.blocks[:layer]:
            t = blk(t)
        if final_norm:
            t = self.norm(t)
        return t[:, 1 + self.arch.registers:]



def onednn_bf16_linear_available() -> bool:
    """Whether oneDNN's fused bf16 linear (``torch.ops.mkldnn._linear_pointwise``) runs here."""
    try:
        return (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
                and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()))
    except (AttributeError, RuntimeError):  # a build without the mkldnn ops
        return False


class _Bf16Linear:
    """``x @ W.T + b`` in bf16 with fp32 accumulation, optionally followed by exact (erf) GELU.

    On the CPU with oneDNN the weight is pre-packed once into oneDNN's blocked layout (AMX/AVX-512
    kernels otherwise re-pack it on every call) and GELU runs in the matmul's epilogue, on the
    fp32 accumulator, instead of as a separate pass over the bf16 output: 2 threads, 2 crops of
    420 px, ViT-B to layer 9: ~6 % faster (interleaved A/B of the forward on this machine). Elsewhere (CUDA, builds without
    oneDNN) it is ``F.linear`` then ``F.gelu``, autocast's order.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, onednn: bool):
        self.weight, self.bias = weight, bias
        self.packed = torch.ops.mkldnn._reorder_linear_weight(weight, None) if onednn else None

    def __call__(self, x: torch.Tensor, gelu: bool = False) -> torch.Tensor:
        if self.packed is not None:
            return torch.ops.mkldnn._linear_pointwise(x, self.packed, self.bias, "gelu" if gelu else "none",
                                                      [], "none" if gelu else "")
        y = F.linear(x, self.weight, self.bias)
        return F.gelu(y) if gelu else y


@dataclass(frozen=True)
class _Bf16Block:
    """One block's weights for :class:`Bf16ViT`: matmul weights in bf16, LayerNorm affines in fp32.

    The layer scales are folded into the output projections (``gamma * W``, ``gamma * b``), so
    the residual update is a single in-place add of the bf16 projection into the fp32 stream.
    """

    norm1: tuple[torch.Tensor, torch.Tensor]
    qkv: _Bf16Linear
    proj: _Bf16Linear
    norm2: tuple[torch.Tensor, torch.Tensor]
    ffn_in: _Bf16Linear
    ffn_out: _Bf16Linear


class Bf16ViT:
    """bf16 inference of the first ``layer`` blocks of a :class:`DinoViT`, weights cast once.

    Numerics are those of bf16 autocast where it matters: every matmul (patch embedding, qkv,
    projections, MLP) takes bf16 operands with fp32 accumulation, attention runs on bf16 q, k, v
    (``scaled_dot_product_attention``; its CPU kernel accumulates in fp32), LayerNorm in fp32,
    SwiGLU in bf16 (as autocast leaves it), GELU in bf16 or -- on the CPU with oneDNN, fused into
    the first MLP matmul (:class:`_Bf16Linear`) -- on its fp32 accumulator, one rounding fewer.
    Unlike autocast, the residual stream stays fp32
    from the start (autocast keeps the embedding in bf16 until the first layer scale promotes it),
    weights are cast once instead of on every call, and q, k, v are made contiguous before
    attention (2 threads, 2 crops: ~1.7x faster than the kernel on the strided view, copy included).

    The weights are a snapshot taken at construction: build a new one after editing the net.
    """

    def __init__(self, net: DinoViT, layer: int):
        if not 1 <= layer <= net.arch.depth:
            raise ValueError(f"layer {layer} outside 1..{net.arch.depth}")
        bf = torch.bfloat16
        self.arch, self.layer = net.arch, layer
        onednn = net.pos_embed.device.type == "cpu" and onednn_bf16_linear_available()
        with torch.no_grad():
            f32 = lambda m: (m.weight.detach().float().clone(), m.bias.detach().float().clone())
            b16 = lambda m, g=None: (m.weight.detach().to(bf).clone() if g is None else (m.weight * g[:, None]).to(bf),
                                     m.bias.detach().to(bf).clone() if g is None else (m.bias * g).to(bf))
            lin = lambda m, g=None: _Bf16Linear(*b16(m, g), onednn)
            self.blocks = []
            for blk in net.blocks[:layer]:
                g1, g2 = blk.ls1.gamma.detach().float(), blk.ls2.gamma.detach().float()
                ffn_in, ffn_out = (blk.mlp.w12, blk.mlp.w3) if self.arch.ffn == "swiglu" else (blk.mlp.fc1, blk.mlp.fc2)
                self.blocks.append(_Bf16Block(f32(blk.norm1), lin(blk.attn.qkv), lin(blk.attn.proj, g1),
                                              f32(blk.norm2), lin(ffn_in), lin(ffn_out, g2)))
            self.patch = b16(net.patch_embed.proj)
            self.cls_token = net.cls_token.detach().float().clone()
            self.pos_embed = net.pos_embed.detach().float().clone()
            self.register_tokens = net.register_tokens.detach().float().clone() if self.arch.registers else None
            self.norm = f32(net.norm)
        self._pos_cache: dict[tuple[int, int], torch.Tensor] = {}

    def _pos(self, gh: int, gw: int) -> torch.Tensor:
        if (gh, gw) not in self._pos_cache:  # the bicubic resampling is the same for every call
            self._pos_cache[(gh, gw)] = interpolate_pos_embed(self.pos_embed, gh, gw, self.arch.interpolate_offset,
                                                              self.arch.interpolate_antialias)
        return self._pos_cache[(gh, gw)]

    def patch_features(self, x: torch.Tensor, final_norm: bool) -> torch.Tensor:
        """Like :meth:`DinoViT.patch_features` (``x (Bx3xHxW)`` normalised, float32) in bf16.

        Returns:
            (Bx(H/p*W/p)xD) float32 patch tokens.
        """
        bf, a = torch.bfloat16, self.arch
        b, _, h, w = x.shape
        p, d = a.patch_size, a.embed_dim
        patches = F.conv2d(x.to(bf), *self.patch, stride=p).flatten(2).transpose(1, 2).float()
        t = torch.cat((self.cls_token.expand(b, -1, -1), patches), dim=1) + self._pos(h // p, w // p)
        if a.registers:
            t = torch.cat((t[:, :1], self.register_tokens.expand(b, -1, -1), t[:, 1:]), dim=1)
        n, heads = t.shape[1], a.heads
        for blk in self.blocks:
            y = F.layer_norm(t, (d,), *blk.norm1, eps=1e-6).to(bf)
            qkv = blk.qkv(y).view(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4).contiguous()
            y = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(b, n, d)
            t.add_(blk.proj(y))
            y = F.layer_norm(t, (d,), *blk.norm2, eps=1e-6).to(bf)
            if a.ffn == "swiglu":
                y1, y2 = blk.ffn_in(y).chunk(2, dim=-1)
                y = F.silu(y1) * y2
            else:
                y = blk.ffn_in(y, gelu=True)
            t.add_(blk.ffn_out(y))
        if final_norm:
            t = F.layer_norm(t, (d,), *self.norm, eps=1e-6)
        return t[:, 1 + a.registers:]
