"""VisionEncoder on a tiny random DINOv2 (hidden 32, 2 layers, patch 14, 28x42 images, 2 views)."""

from __future__ import annotations

import pytest
import torch
from transformers import Dinov2Config, Dinov2Model

from dspv2.configs import from_dict, to_dict
from dspv2.models.vision import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    VisionEncoder,
    VisionEncoderConfig,
    default_lora_targets,
)

pytestmark = pytest.mark.usefixtures("single_thread")  # tiny tensors: one thread is faster


D = 24
V = 2
H, W = 28, 42  # 2 x 3 patches of 14 px
L = (H // 14) * (W // 14)


def tiny_cfg(**kw) -> VisionEncoderConfig:
    base = {
        "pretrained": None,
        "num_views": V,
        "image_size": (H, W),
        "hidden_size": 32,
        "num_layers": 2,
        "num_heads": 2,
        "mlp_ratio": 2,
        "patch_size": 14,
        "lora_r": 4,
    }
    base.update(kw)
    return VisionEncoderConfig(**base)


def images(b: int = 2) -> torch.Tensor:
    return torch.rand(b, V, 3, H, W)


@pytest.mark.parametrize("finetune", ["lora", "full", "frozen"])
def test_shapes(finetune):
    enc = VisionEncoder(D, tiny_cfg(finetune=finetune))
    feats, pos = enc(images(3))
    assert feats.shape == (3, V * L, D) and pos.shape == (1, V * L, D)
    assert enc.num_tokens == V * L
    assert torch.isfinite(feats).all()


def test_identity_projection_when_widths_match():
    enc = VisionEncoder(32, tiny_cfg())
    assert isinstance(enc.proj, torch.nn.Identity)
    assert isinstance(VisionEncoder(D, tiny_cfg()).proj, torch.nn.Linear)


def backbone_grads(enc: VisionEncoder) -> dict[str, bool]:
    enc.zero_grad(set_to_none=True)
    feats, pos = enc(images())
    (feats + pos).square().mean().backward()
    assert enc.pos.grad is not None and enc.proj.weight.grad is not None  # always trained
    return {n: p.grad is not None for n, p in enc.backbone.named_parameters()}


def test_frozen_backbone_gets_no_gradients():
    enc = VisionEncoder(D, tiny_cfg(finetune="frozen"))
    grads = backbone_grads(enc)
    assert not any(grads.values())
    assert not any(p.requires_grad for p in enc.backbone.parameters())


def test_lora_trains_only_the_adapters():
    enc = VisionEncoder(D, tiny_cfg(finetune="lora"))
    grads = backbone_grads(enc)
    lora = {n for n in grads if "lora_" in n}
    assert lora and all(grads[n] for n in lora)
    assert not any(g for n, g in grads.items() if n not in lora)
    # B starts at zero (LoRA is the identity at init), so B is what receives a gradient first
    params = dict(enc.backbone.named_parameters())
    assert any(params[n].grad.abs().sum() > 0 for n in lora if "lora_B" in n)
    assert all(params[n].dtype == torch.float32 for n in lora)
    # adapters sit on the attention and MLP projections of every layer, with rsLoRA scaling alpha/sqrt(r)
    adapted = {n.split(".lora_")[0] for n in lora}
    for i in range(2):
        for name in ("attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj"):
            assert f"encoder.layer.{i}.{name}" in adapted
        assert f"encoder.layer.{i}.mlp.fc1" in adapted and f"encoder.layer.{i}.mlp.fc2" in adapted
    q = enc.backbone.encoder.layer[0].attention.q_proj
    assert q.scaling["default"] == pytest.approx(16.0 / 4**0.5)


def test_full_finetuning_trains_everything_but_the_mask_token():
    grads = backbone_grads(VisionEncoder(D, tiny_cfg(finetune="full")))
    assert {n for n, g in grads.items() if not g} == {"embeddings.mask_token"}


def test_default_lora_targets():
    assert default_lora_targets(Dinov2Config()) == ("q_proj", "k_proj", "v_proj", "o_proj", "fc1", "fc2")
    swiglu = default_lora_targets(Dinov2Config(use_swiglu_ffn=True))
    assert swiglu[-3:] == ("gate_proj", "up_proj", "down_proj")


def test_from_pretrained_local_folder_normalization_and_uint8(tmp_path):
    ref = Dinov2Model(
        Dinov2Config(
            hidden_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            mlp_ratio=2,
            patch_size=14,
            image_size=56,
        )
    ).eval()
    ref.half().save_pretrained(tmp_path)  # saved in fp16: the encoder must still load it in fp32
    ref.float()
    enc = VisionEncoder(D, tiny_cfg(pretrained=str(tmp_path), finetune="frozen", hidden_size=999)).eval()
    assert enc.backbone.config.hidden_size == 32  # the checkpoint's size wins over the random-init fields
    assert all(p.dtype == torch.float32 for p in enc.backbone.parameters())
    ref_sd = ref.state_dict()
    for name, value in enc.backbone.state_dict().items():
        torch.testing.assert_close(value, ref_sd[name].half().float(), msg=name)

    x8 = torch.randint(0, 256, (2, V, 3, H, W), dtype=torch.uint8)
    x = x8.float() / 255
    feats, _ = enc(x)
    torch.testing.assert_close(enc(x8)[0], feats)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        ref.load_state_dict(enc.backbone.state_dict())
        hidden = ref(pixel_values=(x.reshape(-1, 3, H, W) - mean) / std).last_hidden_state
    expected = enc.proj(hidden[:, 1:]).reshape(2, V * L, D)  # CLS dropped, views concatenated in order
    torch.testing.assert_close(feats, expected, atol=1e-5, rtol=1e-4)


def test_lora_on_a_pretrained_folder(tmp_path):
    Dinov2Model(
        Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, patch_size=14)
    ).save_pretrained(tmp_path)
    enc = VisionEncoder(D, tiny_cfg(pretrained=str(tmp_path), finetune="lora"))
    assert any("lora_" in n for n, p in enc.backbone.named_parameters() if p.requires_grad)
    assert enc(images())[0].shape == (2, V * L, D)


def test_restore_without_the_pretrained_folder(tmp_path):
    Dinov2Model(
        Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, patch_size=14, image_size=70)
    ).save_pretrained(tmp_path / "dino")
    enc = VisionEncoder(D, tiny_cfg(pretrained=str(tmp_path / "dino"), finetune="lora")).eval()
    saved_config, state = enc.backbone.config.to_dict(), enc.state_dict()
    for f in (tmp_path / "dino").iterdir():
        f.unlink()
    cfg = tiny_cfg(pretrained=str(tmp_path / "dino"), finetune="lora")
    restored = VisionEncoder(D, cfg, backbone_config=Dinov2Config.from_dict(saved_config)).eval()
    restored.load_state_dict(state, strict=True)  # same keys and shapes, incl. the 5x5 position table
    x = images()
    torch.testing.assert_close(restored(x)[0], enc(x)[0])


def test_bad_inputs_name_the_expected_shape():
    enc = VisionEncoder(D, tiny_cfg())
    expected = rf"expected shape \(B, {V}, 3, {H}, {W}\)"
    with pytest.raises(ValueError, match=expected):
        enc(torch.rand(2, V + 1, 3, H, W))
    with pytest.raises(ValueError, match=expected):
        enc(torch.rand(2, V, 3, H + 14, W))
    with pytest.raises(ValueError, match=expected):
        enc(torch.rand(V, 3, H, W))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"image_size": (30, 42)}, "image_size"),
        ({"finetune": "partial"}, "finetune"),
        ({"num_views": 0}, "num_views"),
        ({"num_heads": 5}, "num_heads"),
        ({"lora_dropout": -0.1}, "lora_dropout"),
        ({"lora_target_modules": ()}, "lora_target_modules"),
        ({"pretrained": " "}, "pretrained"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        tiny_cfg(**kwargs)


def test_pretrained_patch_size_is_checked_against_the_image_size(tmp_path):
    Dinov2Model(
        Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, patch_size=16)
    ).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="patch size 16"):
        VisionEncoder(D, tiny_cfg(pretrained=str(tmp_path)))


def test_config_round_trip_and_paper_defaults():
    cfg = VisionEncoderConfig()
    assert (cfg.pretrained, cfg.finetune, cfg.num_views, cfg.image_size) == (
        "facebook/dinov2-base",
        "lora",
        4,
        (224, 224),
    )
    assert (cfg.lora_r, cfg.lora_alpha, cfg.lora_dropout, cfg.lora_use_rslora) == (16, 16.0, 0.1, True)
    assert from_dict(VisionEncoderConfig, to_dict(cfg)) == cfg
    assert from_dict(VisionEncoderConfig, {"image_size": [112, 112], "pretrained": None}).image_size == (
        112,
        112,
    )


def test_conv_patch_encoder_gives_the_vit_token_layout():
    from dspv2.models.vision import VisionEncoder, VisionEncoderConfig

    cfg = VisionEncoderConfig(
        backbone="conv", pretrained=None, finetune="full", num_views=2, image_size=(28, 42), patch_size=14
    )
    enc = VisionEncoder(16, cfg)
    imgs = torch.rand(3, 2, 3, 28, 42)
    feats, pos = enc(imgs)
    assert feats.shape == (3, 2 * 2 * 3, 16) and pos.shape == (1, 12, 16)
    # one token per 14 px cell: changing the top-left cell of view 0 changes token 0 most
    other = imgs.clone()
    other[:, 0, :, :14, :14] = 1.0 - other[:, 0, :, :14, :14]
    delta = (enc(other)[0] - feats).abs().sum(-1)[0]
    assert int(delta.argmax()) == 0 and float(delta[6:].abs().max()) == 0.0  # view 1 untouched
    feats.square().mean().backward()
    assert all(p.grad is not None for p in enc.backbone.parameters())
    with pytest.raises(ValueError, match="trains from scratch"):
        VisionEncoderConfig(backbone="conv")
