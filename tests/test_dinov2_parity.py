"""Parity of our DINOv2 backbones with the official code (PyPI ``dinov2==0.0.1.dev2``).

The official ``DinoVisionTransformer`` is built as torch.hub builds it (img_size=518, patch 14,
init_values=1.0, block_chunks=0), given random weights (every parameter perturbed, so biases,
LayerNorm affines and layer scales are all checked), and saved in the official checkpoint format
(its state dict, like ``dinov2_vitb14_pretrain.pth``). ``load_backbone`` must load that file and
give the official patch features at 420 px (30x30 grid, where the 37x37 position embeddings are
resampled). Only ``dinov2.models`` / ``dinov2.layers`` are imported; they import without xFormers
(the official code falls back to plain attention), so nothing is stubbed.

transformers' path: the same weights converted to ``Dinov2Model`` names load through
``load_backbone(weights=<HF folder>)``; transformers' own interpolation (``size=(30, 30)``)
differs from the official one, which ``load_backbone`` replaces.
"""
from __future__ import annotations

import pytest
import torch

from geo6dpose.config import BackboneConfig
from geo6dpose.features.backbones import BACKBONES, IMAGENET_MEAN, IMAGENET_STD, load_backbone
from geo6dpose.features.vit import DinoViT, ViTArch

vits = pytest.importorskip("dinov2.models.vision_transformer",
                           reason="official DINOv2 reference: pip install --no-deps -r requirements-test.txt")

TOL = 1e-4
SIZE = 420


def _perturb(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if name.endswith(("gamma", "norm1.weight", "norm2.weight", "norm.weight")):
                p.copy_(1.0 + 0.1 * noise)
            elif name in ("cls_token", "mask_token") or name.endswith("bias"):
                p.copy_(0.02 * noise)
    return model.eval()


def _official(builder, seed: int, **kw) -> torch.nn.Module:
    torch.manual_seed(seed)
    return _perturb(builder(patch_size=14, img_size=518, init_values=1.0, block_chunks=0, **kw), seed)


def _normalise(x: torch.Tensor) -> torch.Tensor:
    return (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)


def _official_references(model, x: torch.Tensor) -> dict:
    """Patch tokens of one official forward: pre-norm after blocks[8], blocks[9] and the last block,
    FoundPose's norm(blocks[9]) and forward_features' x_norm_patchtokens."""
    hooked = {}
    handles = [model.blocks[i].register_forward_hook(lambda m, a, out, i=i: hooked.__setitem__(i, out))
               for i in (8, 9)]
    with torch.inference_mode():
        out = model.forward_features(_normalise(x))
        refs = {(9, False): hooked[8][:, 1:], (12, False): out["x_prenorm"][:, 1:],
                (10, True): model.norm(hooked[9])[:, 1:], (12, True): out["x_norm_patchtokens"]}
    for h in handles:
        h.remove()
    return refs


@pytest.fixture(scope="module")
def image() -> torch.Tensor:
    # smooth random image: realistic low-frequency content plus pixel noise, in [0, 1]
    gen = torch.Generator().manual_seed(0)
    low = torch.nn.functional.interpolate(torch.rand(1, 3, 15, 15, generator=gen), size=(SIZE, SIZE),
                                          mode="bicubic", align_corners=False)
    return (0.8 * low + 0.2 * torch.rand(1, 3, SIZE, SIZE, generator=gen)).clamp(0, 1)


ALL_OUTPUTS = [(9, False), (12, False), (10, True), (12, True)]


@pytest.mark.parametrize("name,builder,outputs", [("dinov2_vits14", "vit_small", ALL_OUTPUTS),
                                                  ("dinov2_vitb14", "vit_base", [(9, False), (12, False)])])
def test_official_checkpoint_gives_official_features(name, builder, outputs, image, tmp_path):
    """Layers 9 and 12 (1-based, pre-norm); for ViT-S also FoundPose's layer=10+norm
    (= official blocks[9] + norm) and layer=12+norm (= forward_features' x_norm_patchtokens)."""
    model = _official(getattr(vits, builder), seed=1)
    ckpt = tmp_path / f"{name}_pretrain.pth"
    torch.save(model.state_dict(), ckpt)
    refs = _official_references(model, image)
    assert refs[(9, False)].shape == (1, 900, BACKBONES[name].embed_dim)
    for layer, final_norm in outputs:
        ref = refs[(layer, final_norm)]
        bb = load_backbone(BackboneConfig(name=name, weights=str(ckpt), layer=layer, final_norm=final_norm))
        assert bb.weights_label == f"official checkpoint {ckpt}"
        ours = bb.extract(image)
        assert ours.shape == (1, 30, 30, ref.shape[-1]) and ours.dtype == torch.float32
        diff = (ours.reshape(ref.shape) - ref).abs().max().item()
        assert diff < TOL, f"{name} layer={layer} final_norm={final_norm}: max |diff| {diff:.2e}"


def test_layer_semantics_are_not_trivially_equal(image):
    # guards the test above: the four references differ, so a wrong layer index cannot pass
    refs = _official_references(_official(vits.vit_small, seed=2), image)
    values = list(refs.values())
    for i in range(len(values)):
        for j in range(i + 1, len(values)):
            assert (values[i] - values[j]).abs().max() > 1e-2


def test_official_interpolation_matters():
    # the known trap: resampling 37x37 -> 30x30 with size=(30, 30) instead of the official
    # scale_factor=30.1/37 gives other embeddings; our ViT uses the official one
    model = _official(vits.vit_small, seed=3)
    x = torch.zeros(1, 901, 384)
    official = model.interpolate_pos_encoding(x, SIZE, SIZE)
    ours = DinoViT(BACKBONES["dinov2_vits14"].vit_arch())
    ours.load_state_dict(model.state_dict())
    with torch.no_grad():
        tokens = ours.tokens(torch.zeros(1, 3, SIZE, SIZE))
        patch_bias = model.patch_embed.proj.bias
        ours_pos = tokens - torch.cat([ours.cls_token, patch_bias.expand(1, 900, -1)], dim=1)
    assert (ours_pos - official).abs().max() < 1e-6
    hf_style = torch.nn.functional.interpolate(
        model.pos_embed[:, 1:].reshape(1, 37, 37, 384).permute(0, 3, 1, 2), size=(30, 30), mode="bicubic",
        align_corners=False).permute(0, 2, 3, 1).reshape(1, 900, 384)
    assert (hf_style - official[:, 1:]).abs().max() > 1e-3


def _official_to_hf(sd: dict, depth: int) -> dict:
    """Official DINOv2 state dict -> transformers 5 ``Dinov2Model`` / ``Dinov2WithRegistersModel``."""
    hf = {"embeddings.cls_token": sd["cls_token"], "embeddings.mask_token": sd["mask_token"],
          "embeddings.position_embeddings": sd["pos_embed"],
          "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
          "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
          "layernorm.weight": sd["norm.weight"], "layernorm.bias": sd["norm.bias"]}
    if "register_tokens" in sd:
        hf["embeddings.register_tokens"] = sd["register_tokens"]
    for i in range(depth):
        a, b = f"blocks.{i}.", f"encoder.layer.{i}."
        for qkv, w in zip("qkv", sd[a + "attn.qkv.weight"].chunk(3)):
            hf[b + f"attention.{qkv}_proj.weight"] = w
        for qkv, w in zip("qkv", sd[a + "attn.qkv.bias"].chunk(3)):
            hf[b + f"attention.{qkv}_proj.bias"] = w
        pairs = {"attn.proj": "attention.o_proj", "norm1": "norm1", "norm2": "norm2", "mlp.fc1": "mlp.fc1",
                 "mlp.fc2": "mlp.fc2"}
        for src, dst in pairs.items():
            hf[b + dst + ".weight"], hf[b + dst + ".bias"] = sd[a + src + ".weight"], sd[a + src + ".bias"]
        hf[b + "layer_scale1.lambda1"], hf[b + "layer_scale2.lambda1"] = sd[a + "ls1.gamma"], sd[a + "ls2.gamma"]
    return hf


def _save_hf(sd: dict, folder, registers: int):
    from transformers import (Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig,
                              Dinov2WithRegistersModel)

    kw = dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, image_size=518, patch_size=14,
              layerscale_value=1.0)
    with torch.device("meta"):  # every parameter comes from sd
        model = (Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=registers, **kw))
                 if registers else Dinov2Model(Dinov2Config(**kw)))
    model.load_state_dict(_official_to_hf(sd, 12), strict=True, assign=True)
    model.save_pretrained(folder)
    return model.eval()


def test_transformers_path_loads_converted_weights(image, tmp_path):
    model = _official(vits.vit_small, seed=4)
    hf_model = _save_hf(model.state_dict(), tmp_path / "hf", registers=0)
    refs = _official_references(model, image)

    bb = load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(tmp_path / "hf"), layer=9))
    assert bb.weights_label.startswith("transformers Dinov2Model")
    diff = (bb.extract(image).reshape(1, 900, -1) - refs[(9, False)]).abs().max().item()
    assert diff < TOL, f"HF path with the official interpolation: {diff:.2e}"

    # transformers as shipped (same converted weights): its size=(30, 30) interpolation moves the
    # layer-9 features at 420 px, which is why load_backbone replaces it
    del hf_model.encoder.layer[9:]
    with torch.inference_mode():
        shipped = hf_model(pixel_values=_normalise(image), output_hidden_states=True).hidden_states[9][:, 1:]
    shipped_diff = (shipped - refs[(9, False)]).abs().max().item()
    assert shipped_diff > 100 * TOL, f"unpatched transformers unexpectedly matches ({shipped_diff:.2e})"


def test_registers_compact_vit_matches_transformers(image, tmp_path):
    # PyPI dinov2 0.0.1.dev2 predates registers; torch.hub's _reg models resample with size=(30, 30)
    # and antialias, as transformers' Dinov2WithRegistersModel does: compare with that
    torch.manual_seed(5)
    ours = DinoViT(BACKBONES["dinov2_vits14_reg"].vit_arch())
    ours.init_random(5)
    sd = _perturb(ours, 5).state_dict()
    ckpt = tmp_path / "dinov2_vits14_reg_pretrain.pth"
    torch.save(sd, ckpt)
    hf_model = _save_hf(sd, tmp_path / "hf_reg", registers=4)
    with torch.inference_mode():
        ref = hf_model(pixel_values=_normalise(image)).last_hidden_state[:, 5:]
    for weights in (str(ckpt), str(tmp_path / "hf_reg")):
        bb = load_backbone(BackboneConfig(name="dinov2_vits14_reg", weights=weights, layer=12, final_norm=True))
        diff = (bb.extract(image).reshape(1, 900, -1) - ref).abs().max().item()
        assert diff < TOL, f"{weights}: {diff:.2e}"


def _tiny_swiglu_pair():
    """ViT-G's fused SwiGLU FFN on a tiny official model (ViT-G itself is too big to run here):
    (official, ours with the same weights, input, official patch tokens)."""
    torch.manual_seed(6)
    official = _perturb(vits.DinoVisionTransformer(img_size=518, patch_size=14, embed_dim=64, depth=2, num_heads=2,
                                                   init_values=1.0, block_chunks=0, ffn_layer="swiglufused"), 6)
    ours = DinoViT(ViTArch(64, 2, 2, ffn="swiglu"))
    ours.load_state_dict(official.state_dict(), strict=True)
    x = torch.randn(1, 3, 280, 280)
    with torch.inference_mode():
        ref = official.forward_features(x)["x_norm_patchtokens"]
    return official, ours, x, ref


def test_swiglu_block_matches_official():
    _, ours, x, ref = _tiny_swiglu_pair()
    with torch.inference_mode():
        assert (ours.patch_features(x, 2, True) - ref).abs().max() < TOL


@pytest.mark.parametrize("name,builder", [("dinov2_vits14", "vit_small"), ("dinov2_vitb14", "vit_base"),
                                          ("dinov2_vitl14", "vit_large"), ("dinov2_vitg14", "vit_giant2")])
def test_registry_architectures_match_official_parameter_shapes(name, builder, monkeypatch):
    spec = BACKBONES[name]
    # built on the meta device (ViT-G is 1.1 B parameters); the official __init__ calls .item() on
    # its drop-path linspace, which meta tensors refuse, so that one call stays on the CPU
    real_linspace = torch.linspace
    monkeypatch.setattr(torch, "linspace", lambda *a, **k: real_linspace(*a, **{**k, "device": "cpu"}))
    with torch.device("meta"):
        official = getattr(vits, builder)(patch_size=14, img_size=518, init_values=1.0, block_chunks=0,
                                          ffn_layer="swiglufused" if spec.ffn == "swiglu" else "mlp")
        ours = DinoViT(spec.vit_arch())
    assert {k: v.shape for k, v in ours.state_dict().items()} == \
        {k: v.shape for k, v in official.state_dict().items()}
    # heads do not show in parameter shapes
    assert (official.num_heads, official.n_blocks, official.embed_dim) == (spec.heads, spec.depth, spec.embed_dim)
    assert ours.blocks[0].attn.heads == official.blocks[0].attn.num_heads


# --- the bf16 path (geo6dpose.features.vit.Bf16ViT) against the official fp32 features --------

# measured min per-patch cosine: 0.99997 here (bf16 autocast: 0.99997; random ViT-B: 0.99998); the
# margin allows for the larger activations of trained weights, which were not available to measure
BF16_MIN_COS = 0.999


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1]), dim=-1)


def _check_bf16(bb, image, ref) -> None:
    fp32 = bb.extract(image)
    assert bb._forward_bf16 is not None  # the compact ViT takes the bf16 path, not autocast
    bf16 = bb.extract(image, dtype=torch.bfloat16)
    assert bf16.dtype == torch.float32 and bf16.shape == fp32.shape
    cos = _cos(bf16, ref)
    assert cos.min() > BF16_MIN_COS, f"{bb}: min cos {cos.min():.5f}"
    assert (bf16 - fp32).abs().max() > 0  # it really ran in bf16
    assert torch.equal(bb.extract(image), fp32)  # the fp32 path is untouched by the bf16 weight copy


def test_bf16_path_stays_close_to_official_fp32(image, tmp_path):
    model = _official(vits.vit_small, seed=2)
    ckpt = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(model.state_dict(), ckpt)
    refs = _official_references(model, image)
    for layer, final_norm in [(9, False), (12, True)]:
        _check_bf16(load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(ckpt), layer=layer,
                                                 final_norm=final_norm)), image, refs[(layer, final_norm)])


def test_bf16_path_with_registers(image, tmp_path):
    # the official PyPI code predates registers; the fp32 path is checked against transformers above
    net = DinoViT(BACKBONES["dinov2_vits14_reg"].vit_arch())
    net.init_random(5)
    ckpt = tmp_path / "dinov2_vits14_reg_pretrain.pth"
    torch.save(_perturb(net, 5).state_dict(), ckpt)
    bb = load_backbone(BackboneConfig(name="dinov2_vits14_reg", weights=str(ckpt), layer=12, final_norm=True))
    _check_bf16(bb, image, bb.extract(image))


def test_bf16_swiglu_block_stays_close_to_official():
    from geo6dpose.features.vit import Bf16ViT

    _, ours, x, ref = _tiny_swiglu_pair()
    with torch.inference_mode():
        assert _cos(Bf16ViT(ours, 2).patch_features(x, True), ref).min() > BF16_MIN_COS


def test_bf16_onednn_and_plain_linears_agree(image, tmp_path, monkeypatch):
    """The oneDNN path (pre-packed weights, GELU fused into the first MLP matmul) and the plain
    ``F.linear`` + ``F.gelu`` path (CUDA, builds without oneDNN) both stay close to the official
    fp32 features, and to each other."""
    from geo6dpose.features import vit

    model = _official(vits.vit_small, seed=3)
    ckpt = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(model.state_dict(), ckpt)
    ref = _official_references(model, image)[(9, False)]
    cfg = BackboneConfig(name="dinov2_vits14", weights=str(ckpt), layer=9)
    out = {}
    for onednn in (True, False):
        if not onednn:
            monkeypatch.setattr(vit, "onednn_bf16_linear_available", lambda: False)
        elif not vit.onednn_bf16_linear_available():
            continue  # a torch build without oneDNN bf16: only the plain path exists
        ours = DinoViT(BACKBONES["dinov2_vits14"].vit_arch())
        ours.load_state_dict(model.state_dict())
        assert all((lin.packed is not None) == onednn for blk in vit.Bf16ViT(ours, 9).blocks
                   for lin in (blk.qkv, blk.proj, blk.ffn_in, blk.ffn_out))
        out[onednn] = load_backbone(cfg).extract(image, dtype=torch.bfloat16)
        assert _cos(out[onednn], ref).min() > BF16_MIN_COS
    if len(out) == 2:
        assert _cos(out[True], out[False]).min() > 0.9999
        assert not torch.equal(out[True], out[False])  # two different kernels really ran


# ---- read-out convention: (layer=k+1, final_norm=True) == official norm(blocks[k]) ----------------
# Two checks per block k. (1) Bit-identical: the read-out convention alone (which block, the
# final norm, dropping cls and registers), on the same modules: a forward hook on blocks[k] of
# the network built from the checkpoint, then its norm, against load_backbone's output.
# (2) Against the official code's own blocks and norm: equal up to float rounding (measured
# max |diff| ~1.4e-6 at blocks[0]), because our attention is torch's fused
# scaled_dot_product_attention where the official Attention computes softmax(q k^T) v by hand.

READOUT_BLOCKS = (0, 8, 9, 11)  # first, the paper's "layer 9", FoundPose's blocks[9], last
READOUT_TOL = 1e-5
READOUT_SIZE = 224  # 16x16 patches: the convention does not depend on the size, CI time does


@pytest.fixture(scope="module")
def small_image(image) -> torch.Tensor:
    return image[:, :, :READOUT_SIZE, :READOUT_SIZE].contiguous()


def _hooked_norm_outputs(blocks, norm, x_tokens: torch.Tensor, n_prefix: int) -> dict[int, torch.Tensor]:
    """``blocks`` run in sequence on ``x_tokens``; a forward hook on each ``blocks[k]``
    (k in READOUT_BLOCKS) takes its output, then ``norm``; patch tokens after ``n_prefix``."""
    hooked = {}
    handles = [blocks[k].register_forward_hook(lambda m, a, out, k=k: hooked.__setitem__(k, out))
               for k in READOUT_BLOCKS]
    with torch.inference_mode():
        t = x_tokens
        for blk in blocks:
            t = blk(t)
        refs = {k: norm(hooked[k])[:, n_prefix:] for k in READOUT_BLOCKS}
    for h in handles:
        h.remove()
    return refs


def _check_readouts(name: str, ckpt, image, official_refs: dict, n_prefix: int) -> None:
    sd = torch.load(ckpt, weights_only=True)
    same = DinoViT(BACKBONES[name].vit_arch())
    same.load_state_dict(sd)
    with torch.inference_mode():
        x = same.tokens(_normalise(image))
    exact_refs = _hooked_norm_outputs(same.blocks, same.norm, x, n_prefix)
    for k in READOUT_BLOCKS:
        bb = load_backbone(BackboneConfig(name=name, weights=str(ckpt), layer=k + 1, final_norm=True,
                                          image_size=READOUT_SIZE))
        ours = bb.extract(image).reshape(exact_refs[k].shape)
        assert torch.equal(ours, exact_refs[k]), f"{name} blocks[{k}]: read-out differs from hook + norm"
        diff = (ours - official_refs[k]).abs().max().item()
        assert diff < READOUT_TOL, f"{name} blocks[{k}] vs official modules: max |diff| {diff:.2e}"
    # not trivially equal: the read-outs of neighbouring blocks differ
    assert (official_refs[8] - official_refs[9]).abs().max() > 1e-2


def test_layer_plus_one_with_final_norm_is_official_blocks_k_then_norm(small_image, tmp_path):
    """Without registers: the whole official model (its own tokens, blocks and norm), hooked on
    blocks[k]; ours loads the same official checkpoint."""
    image = small_image
    official = _official(vits.vit_small, seed=7)
    ckpt = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(official.state_dict(), ckpt)
    with torch.inference_mode():
        x = official.prepare_tokens_with_masks(_normalise(image))
    _check_readouts("dinov2_vits14", ckpt, image, _hooked_norm_outputs(official.blocks, official.norm, x, 1), 1)


def test_readout_with_registers_is_official_blocks_k_then_norm(small_image, tmp_path):
    """With 4 registers (PyPI dinov2 predates them, so the official *blocks and norm* run on our
    [cls, 4 registers, patches] tokens, which test_registers_compact_vit_matches_transformers
    checks): the read-out skips cls and the registers and applies the final norm after blocks[k]."""
    image = small_image
    torch.manual_seed(8)
    net = DinoViT(BACKBONES["dinov2_vits14_reg"].vit_arch())
    net.init_random(8)
    sd = _perturb(net, 8).state_dict()
    ckpt = tmp_path / "dinov2_vits14_reg_pretrain.pth"
    torch.save(sd, ckpt)
    official = vits.vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0).eval()
    official.load_state_dict({k: v for k, v in sd.items() if k != "register_tokens"}, strict=True)
    with torch.inference_mode():
        x = net.tokens(_normalise(image))
    assert x.shape[1] == 1 + 4 + (READOUT_SIZE // 14) ** 2
    refs = _hooked_norm_outputs(official.blocks, official.norm, x, 1 + 4)
    _check_readouts("dinov2_vits14_reg", ckpt, image, refs, 1 + 4)
