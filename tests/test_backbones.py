"""Backbone registry, weight loading errors, extraction contract, DINOv3 via transformers, the
weight-free classical backbone and the ``features`` command. Parity with the official DINOv2
code is in test_dinov2_parity.py."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from geo6dpose.config import BackboneConfig
from geo6dpose.errors import ConfigError, DataError, Geo6DError, WeightsError
from geo6dpose.features import classical
from geo6dpose.features.backbones import (BACKBONES, default_weights_path, features_command, image_features,
                                          load_backbone)
from geo6dpose.features.vit import DinoViT


@pytest.fixture(scope="module")
def vits_ckpt(tmp_path_factory):
    """A random ViT-S/14 in the official checkpoint format."""
    net = DinoViT(BACKBONES["dinov2_vits14"].vit_arch())
    net.init_random(7)
    path = tmp_path_factory.mktemp("w") / "dinov2_vits14_pretrain.pth"
    torch.save(net.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def vits(vits_ckpt):
    return load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(vits_ckpt), layer=9))


def _textured(seed: int, size: int = 420) -> np.ndarray:
    """RGB uint8 test image: random blobs and edges at several scales, as a real scene has."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for cells in (6, 20, 60):
        img += cv2.resize(rng.random((cells, cells, 3), dtype=np.float32), (size, size),
                          interpolation=cv2.INTER_CUBIC)
    return np.clip(img / 3 * 255, 0, 255).astype(np.uint8)


# --- registry ------------------------------------------------------------------------------

def test_registry_names_and_records():
    expected = {f"dinov2_vit{s}14{r}" for s in "sblg" for r in ("", "_reg")} | {"dinov3_vits16", "dinov3_vitb16"}
    assert expected | {"classical"} == set(BACKBONES)
    b = BACKBONES["dinov2_vitb14"]
    assert (b.family, b.embed_dim, b.depth, b.heads, b.patch_size, b.registers, b.ffn) == \
        ("dinov2", 768, 12, 12, 14, 0, "mlp")
    assert b.url == "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth"
    assert b.hf_id == "facebook/dinov2-base"
    g = BACKBONES["dinov2_vitg14_reg"]
    assert (g.embed_dim, g.depth, g.heads, g.registers, g.ffn) == (1536, 40, 24, 4, "swiglu")
    assert g.url.endswith("dinov2_vitg14/dinov2_vitg14_reg4_pretrain.pth")
    assert g.hf_id == "facebook/dinov2-with-registers-giant"
    v3 = BACKBONES["dinov3_vits16"]
    assert (v3.family, v3.patch_size, v3.registers, v3.hf_id) == \
        ("dinov3", 16, 4, "facebook/dinov3-vits16-pretrain-lvd1689m")


def test_default_weights_location(monkeypatch, tmp_path):
    monkeypatch.setenv("GEO6D_WEIGHTS", str(tmp_path))
    assert default_weights_path("dinov2_vitb14") == tmp_path / "dinov2_vitb14_pretrain.pth"
    assert default_weights_path("dinov3_vits16") == tmp_path / "dinov3_vits16"
    monkeypatch.delenv("GEO6D_WEIGHTS")
    assert str(default_weights_path("dinov2_vits14")).endswith(".cache/geo6dpose/weights/dinov2_vits14_pretrain.pth")


# --- errors ----------------------------------------------------------------------------------

def test_unknown_backbone_lists_known_names():
    with pytest.raises(ConfigError) as e:
        load_backbone(BackboneConfig(name="dinov2_vitb16"))
    assert "dinov2_vitb16" in str(e.value) and "dinov2_vitb14" in str(e.value) and "classical" in str(e.value)


@pytest.mark.parametrize("layer", [0, 13])
def test_layer_out_of_range(layer):
    with pytest.raises(ConfigError, match=r"1\.\.12"):
        load_backbone(BackboneConfig(name="dinov2_vits14", layer=layer, random_init=True))


def test_classical_takes_no_weights(vits_ckpt):
    with pytest.raises(ConfigError, match="weight-free"):
        load_backbone(BackboneConfig(name="classical", weights=str(vits_ckpt)))


def test_image_size_not_multiple_of_patch():
    with pytest.raises(ConfigError, match="multiple of 14"):
        load_backbone(BackboneConfig(name="classical", image_size=400))


def test_missing_default_weights_names_the_fetch_command(monkeypatch, tmp_path):
    monkeypatch.setenv("GEO6D_WEIGHTS", str(tmp_path))
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vitb14"))
    msg = str(e.value)
    assert "make weights BACKBONE=dinov2_vitb14" in msg and str(tmp_path / "dinov2_vitb14_pretrain.pth") in msg


def test_bad_weights_path(tmp_path):
    missing = tmp_path / "nope" / "dinov2_vits14_pretrain.pth"
    with pytest.raises(WeightsError, match="weights file not found") as e:
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(missing)))
    assert str(missing) in str(e.value) and "make weights BACKBONE=dinov2_vits14" in str(e.value)


def test_garbage_checkpoint(tmp_path):
    bad = tmp_path / "x.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="not a readable torch checkpoint"):
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(bad)))


def test_wrong_checkpoint_shape_names_first_key_and_shapes(vits_ckpt):
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vitb14", weights=str(vits_ckpt)))
    msg = str(e.value)
    assert "'cls_token'" in msg and "(1, 1, 384)" in msg and "(1, 1, 768)" in msg
    assert "looks like dinov2_vits14" in msg


def test_checkpoint_without_registers(vits_ckpt):
    with pytest.raises(WeightsError, match="missing key 'register_tokens'"):
        load_backbone(BackboneConfig(name="dinov2_vits14_reg", weights=str(vits_ckpt)))


def test_dinov3_official_pth_is_refused(vits_ckpt):
    with pytest.raises(WeightsError, match="facebook/dinov3-vits16-pretrain-lvd1689m"):
        load_backbone(BackboneConfig(name="dinov3_vits16", weights=str(vits_ckpt)))


def test_hub_id_not_in_local_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsError, match="local HF cache") as e:
        load_backbone(BackboneConfig(name="dinov2_vitb14", weights="facebook/dinov2-base"))
    assert "make weights BACKBONE=dinov2_vitb14" in str(e.value)


def test_hf_folder_of_another_architecture(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(Dinov2Config(hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128,
                             image_size=518, patch_size=14)).save_pretrained(tmp_path)
    with pytest.raises(WeightsError, match="does not fit dinov2_vits14"):
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(tmp_path)))


def test_errors_are_one_line_geo6d_errors(tmp_path):
    for cfg in (BackboneConfig(name="resnet50"), BackboneConfig(name="dinov2_vits14", weights=str(tmp_path / "w.pth"))):
        with pytest.raises(Geo6DError) as e:
            load_backbone(cfg)
        assert "\n" not in str(e.value)


# --- extraction contract --------------------------------------------------------------------

def test_extract_contract(vits, device):
    assert (vits.input_size, vits.grid, vits.patch_size, vits.feature_dim) == (420, 30, 14, 384)
    assert vits.weights_label.startswith("official checkpoint")
    imgs = torch.from_numpy(np.stack([_textured(0), _textured(1)])).permute(0, 3, 1, 2).float() / 255
    imgs = imgs.to(device)
    batch = vits.extract(imgs)
    assert batch.shape == (2, 30, 30, 384) and batch.dtype == torch.float32
    assert batch.device.type == torch.device(device).type
    # batched inference equals one image at a time
    single = vits.extract(imgs[1:])
    assert torch.allclose(batch[1:], single, atol=1e-4)
    # bf16 autocast stays close to fp32 (cosine per patch)
    bf16 = vits.extract(imgs, dtype=torch.bfloat16)
    assert bf16.dtype == torch.float32
    cos = torch.nn.functional.cosine_similarity(bf16, batch, dim=-1)
    assert cos.min() > 0.98
    # different images give different features
    assert (batch[0] - batch[1]).abs().max() > 0.1


@pytest.mark.parametrize("bad", [torch.rand(3, 420, 420), torch.rand(1, 3, 416, 416),
                                 torch.randint(0, 255, (1, 3, 420, 420), dtype=torch.uint8)])
def test_extract_rejects_bad_input(vits, bad):
    with pytest.raises(DataError, match="Bx3x420x420"):
        vits.extract(bad)


def test_extract_rejects_bad_dtype(vits):
    with pytest.raises(ConfigError, match="bfloat16"):
        vits.extract(torch.rand(1, 3, 420, 420), dtype=torch.float16)


def test_random_init_is_seeded_and_labelled():
    cfg = BackboneConfig(name="dinov2_vits14", layer=2, random_init=True)
    a, b = load_backbone(cfg), load_backbone(cfg)
    assert a.weights_label == "random init (timing only)"
    x = torch.rand(1, 3, 420, 420, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.extract(x), b.extract(x))


def test_image_features_resizes_with_inter_area(vits):
    img = _textured(2, size=700)
    expected = vits.extract(torch.from_numpy(cv2.resize(img, (420, 420), interpolation=cv2.INTER_AREA))
                            .permute(2, 0, 1)[None].float() / 255)[0].numpy()
    got = image_features(img, vits)
    assert got.shape == (30, 30, 384) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5)
    with pytest.raises(DataError):
        image_features(img[..., 0], vits)


# --- DINOv3 through transformers --------------------------------------------------------------

@pytest.fixture(scope="module")
def dinov3_folder(tmp_path_factory):
    """A random DINOv3 ViT-S/16 saved in HF format (what the hub snapshot looks like)."""
    from geo6dpose.features.backbones import _random_dinov3

    net = _random_dinov3(BACKBONES["dinov3_vits16"])
    folder = tmp_path_factory.mktemp("dinov3") / "dinov3_vits16"
    net.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def dinov3_reference(dinov3_folder):
    """Oracle: the untruncated transformers model on the 480 px resize of a 420 px crop."""
    from transformers import DINOv3ViTModel

    x = torch.from_numpy(_textured(3)).permute(2, 0, 1)[None].float() / 255
    full = DINOv3ViTModel.from_pretrained(dinov3_folder, local_files_only=True).eval()
    x480 = torch.nn.functional.interpolate(x, size=(480, 480), mode="bilinear", align_corners=False)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.inference_mode():
        return x, full(pixel_values=(x480 - mean) / std, output_hidden_states=True)


@pytest.mark.parametrize("layer,final_norm", [(9, False), (12, True)])
def test_dinov3_geometry_and_layers(dinov3_folder, dinov3_reference, layer, final_norm):
    bb = load_backbone(BackboneConfig(name="dinov3_vits16", weights=str(dinov3_folder), layer=layer,
                                      final_norm=final_norm))
    assert (bb.input_size, bb.grid, bb.patch_size, bb.network_size) == (420, 30, 14, 480)
    assert bb.weights_label.startswith("transformers DINOv3ViTModel")
    x, out = dinov3_reference
    ours = bb.extract(x)
    assert ours.shape == (1, 30, 30, 384)
    # hidden_states[L] is the output of block L; 1 cls + 4 register tokens come first
    ref = (out.last_hidden_state if final_norm else out.hidden_states[layer])[:, 5:]
    assert (ours.reshape(ref.shape) - ref).abs().max() < 1e-4


def test_dinov3_random_init_runs():
    bb = load_backbone(BackboneConfig(name="dinov3_vits16", layer=1, random_init=True))
    assert bb.weights_label == "random init (timing only)"
    assert bb.extract(torch.rand(1, 3, 420, 420)).shape == (1, 30, 30, 384)


# --- classical --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def classical_bb():
    return load_backbone(BackboneConfig(name="classical"))


def _nn_accuracy(fa: np.ndarray, fb: np.ndarray, shift: tuple[int, int]) -> float:
    """Fraction of patches (i, j) of ``fa`` whose nearest neighbour in ``fb`` is (i - di, j - dj)."""
    g, d = fa.shape[0], fa.shape[-1]
    nn = (fa.reshape(-1, d) @ fb.reshape(-1, d).T).argmax(1).reshape(g, g)
    di, dj = shift
    hits = [nn[i, j] == (i - di) * g + (j - dj) for i in range(g) for j in range(g)
            if 0 <= i - di < g and 0 <= j - dj < g]
    return float(np.mean(hits))


def _classical_matching(bb, img: np.ndarray, y0: int, x0: int) -> None:
    crop = lambda dy, dx: np.ascontiguousarray(img[y0 + dy:y0 + dy + 420, x0 + dx:x0 + dx + 420])
    f = image_features(crop(0, 0), bb)
    assert f.shape == (30, 30, classical.FEATURE_DIM) and f.dtype == np.float32
    np.testing.assert_array_equal(f, image_features(crop(0, 0), bb))  # deterministic
    assert _nn_accuracy(f, f, (0, 0)) > 0.95
    # the crop moved by one patch (14 px) right / down: patch (i, j) is now at (i, j - 1) / (i - 1, j)
    for dy, dx in ((0, 14), (14, 0)):
        acc = _nn_accuracy(f, image_features(crop(dy, dx), bb), (dy // 14, dx // 14))
        assert acc > 0.5, f"shift ({dy}, {dx}): NN accuracy {acc:.2f} (chance 1/900)"


def test_classical_matches_shifted_synthetic(classical_bb):
    assert classical_bb.weights_label == "weight-free (classical SIFT+colour), not DINOv2"
    _classical_matching(classical_bb, _textured(4, size=460), 10, 10)


def test_classical_matches_shifted_real_image(classical_bb, bop_root):
    img = cv2.imread(str(bop_root / "lmo" / "test" / "000002" / "rgb" / "000003.png"))[:, :, ::-1]
    _classical_matching(classical_bb, img, 30, 100)


def test_classical_descriptor_blocks():
    img = _textured(5)
    f = classical.classical_features(img, 30)
    np.testing.assert_allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)  # textured: 3 unit blocks / sqrt 3
    flat = classical.classical_features(np.full((420, 420, 3), 200, np.uint8), 30)
    assert np.abs(flat[..., :2 * classical.SIFT_DIM]).max() == 0  # no gradient, no SIFT
    np.testing.assert_allclose(np.linalg.norm(flat, axis=-1), 1 / np.sqrt(3), atol=1e-5)


# --- features command -------------------------------------------------------------------------

def test_features_command_writes_float32_grid(vits_ckpt, tmp_path):
    png = tmp_path / "crop.png"
    cv2.imwrite(str(png), _textured(6)[:, :, ::-1])
    out = features_command("dinov2_vits14", str(vits_ckpt), 9, png, tmp_path / "out" / "f.npy")
    arr = np.load(out)
    assert arr.shape == (30, 30, 384) and arr.dtype == np.float32
    bb = load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(vits_ckpt), layer=9))
    np.testing.assert_allclose(arr, image_features(_textured(6), bb), atol=1e-5)
    assert sorted(p.name for p in out.parent.iterdir()) == ["f.npy"]  # no temp file left
    classical_out = features_command("classical", None, 9, png, tmp_path / "c.npy")
    assert np.load(classical_out).shape == (30, 30, classical.FEATURE_DIM)


def test_features_command_bad_image(tmp_path):
    with pytest.raises(DataError, match="file not found"):
        features_command("classical", None, 9, tmp_path / "missing.png", tmp_path / "f.npy")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"junk")
    with pytest.raises(DataError, match="not a readable image"):
        features_command("classical", None, 9, junk, tmp_path / "f.npy")
    assert not (tmp_path / "f.npy").exists()


def test_bf16_micro_batches_do_not_change_features(vits, monkeypatch):
    """The bf16 path runs in micro-batches of BF16_MICRO_BATCH crops: the split must not matter."""
    import geo6dpose.features.backbones as backbones

    imgs = torch.from_numpy(np.stack([_textured(i) for i in range(3)])).permute(0, 3, 1, 2).float() / 255
    out = {}
    for mb in (1, 2):  # 3 crops: one pass of 1+1+1 against 2+1
        monkeypatch.setattr(backbones, "BF16_MICRO_BATCH", mb)
        out[mb] = vits.extract(imgs, dtype=torch.bfloat16)
    cos = torch.nn.functional.cosine_similarity(out[1], out[2], dim=-1)
    assert cos.min() > 0.9999, cos.min()
    assert out[2].shape == (3, 30, 30, 384)
