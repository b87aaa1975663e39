"""Multi-view 2D encoder: DINOv2 (Hugging Face ``transformers``) + projection + learned view/patch positions.

Paper §"Observation Encoding": a DINOv2-base backbone fine-tuned with LoRA encodes the n views into
patch features F_I, to which learnable positional embeddings Pos_I are added. We return F_I and Pos_I
separately because the Q-former uses F_I + Pos_I as its keys and values.

- ``pretrained`` is a hub id or a local folder loaded with ``Dinov2Model.from_pretrained``; ``None``
  builds a randomly initialised backbone of the configured size (tests, CPU configs). To restore a
  saved policy without the hub, pass the saved ``backbone.config`` as ``backbone_config``: the same
  architecture (including the 518-px position table of the released checkpoints) is built with random
  weights, ready for a strict ``load_state_dict``.
- Fine-tuning: ``lora`` (peft adapters on the attention and MLP projections; the rest of the backbone
  frozen), ``full`` or ``frozen``. The backbone and the adapters stay in float32.
- ImageNet mean/std normalization happens here, so callers pass images in [0, 1] (or uint8).
- Pos_I has one learned vector per (view, patch), shape (1, V·L, D), initialised N(0, pos_init_std²)
  (the authors used N(0, 1)); it therefore encodes both the view identity and the patch location,
  and fixes the image size and the number of views the encoder accepts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
from torch import Tensor, nn

from dspv2.configs import ConfigError

if TYPE_CHECKING:  # transformers takes seconds to import: only when a backbone is built
    from transformers import Dinov2Config, Dinov2Model

BackboneKind = Literal["dinov2", "conv"]
FinetuneMode = Literal["lora", "full", "frozen"]
FINETUNE_MODES: tuple[str, ...] = ("lora", "full", "frozen")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class VisionEncoderConfig:
    """2D encoder settings. The backbone-size fields are used only when ``pretrained`` is None.

    ``backbone="conv"`` replaces DINOv2 by a small convolutional patch encoder (:class:`ConvPatchEncoder`)
    with the same output layout, one token per ``patch_size`` cell: without pretrained weights a ViT
    trained from scratch on a few thousand frames learns slowly, while convolutions bring locality
    for free. ``conv_channels`` are its stage widths (each stage halves the resolution).
    """

    backbone: BackboneKind = "dinov2"
    conv_channels: tuple[int, ...] = (32, 64, 128)
    pretrained: str | None = "facebook/dinov2-base"
    finetune: FinetuneMode = "lora"
    num_views: int = 4
    image_size: tuple[int, int] = (224, 224)  # (H, W) the encoder accepts
    # random-init backbone (pretrained=None); defaults are ViT-B/14 = DINOv2-base
    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    mlp_ratio: int = 4
    patch_size: int = 14
    # LoRA (finetune="lora"); paper/authors: r 16, alpha 16, rsLoRA (scale alpha/sqrt(r) = 4), dropout 0.1
    lora_r: int = 16
    lora_alpha: float = 16.0
    lora_dropout: float = 0.1
    lora_use_rslora: bool = True
    # None = the backbone's attention projections (q/k/v/o_proj) and MLP projections (fc1/fc2, or
    # gate/up/down_proj for SwiGLU backbones). The patch-embedding conv is not adapted.
    lora_target_modules: tuple[str, ...] | None = None
    pos_init_std: float = 1.0

    def __post_init__(self) -> None:
        if self.pretrained is not None and not str(self.pretrained).strip():
            raise ValueError("pretrained must be a hub id, a local folder, or None (random init)")
        if self.backbone not in ("dinov2", "conv"):
            raise ValueError(f"backbone must be 'dinov2' or 'conv', got {self.backbone!r}")
        self.conv_channels = tuple(int(c) for c in self.conv_channels)
        if self.backbone == "conv":
            if not self.conv_channels or min(self.conv_channels) < 1:
                raise ValueError(f"conv_channels must be positive widths, got {self.conv_channels}")
            if self.pretrained is not None or self.finetune == "lora":
                raise ValueError("backbone='conv' trains from scratch: set pretrained=null and finetune=full")
        if self.finetune not in FINETUNE_MODES:
            raise ValueError(f"finetune must be one of {list(FINETUNE_MODES)}, got {self.finetune!r}")
        if self.num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {self.num_views}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {self.image_size}")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        for name in ("hidden_size", "num_layers", "num_heads", "mlp_ratio", "patch_size", "lora_r"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.pretrained is None:  # with a pretrained backbone the sizes come from its config
            if self.hidden_size % self.num_heads != 0:
                raise ValueError(f"num_heads={self.num_heads} must divide hidden_size={self.hidden_size}")
            check_patch_divisibility(self.image_size, self.patch_size)
        if not self.lora_alpha > 0:
            raise ValueError(f"lora_alpha must be > 0, got {self.lora_alpha}")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"lora_dropout must be in [0, 1), got {self.lora_dropout}")
        if self.lora_target_modules is not None:
            self.lora_target_modules = tuple(self.lora_target_modules)
            if not self.lora_target_modules:
                raise ValueError("lora_target_modules must be None (default targets) or a non-empty list")
        if not self.pos_init_std >= 0:
            raise ValueError(f"pos_init_std must be >= 0, got {self.pos_init_std}")


def check_patch_divisibility(image_size: tuple[int, int], patch_size: int) -> None:
    H, W = image_size
    if H % patch_size or W % patch_size:
        raise ValueError(f"image_size={image_size} must be divisible by the patch size {patch_size}")


def build_backbone(cfg: VisionEncoderConfig, backbone_config: Dinov2Config | None = None) -> Dinov2Model:
    """Load ``cfg.pretrained`` (hub id or folder) in fp32, or build a random DINOv2 of the configured size.

    ``backbone_config`` builds exactly that architecture with random weights instead (no download);
    used when restoring a policy checkpoint whose state dict already holds the backbone weights.
    """
    from transformers import Dinov2Config, Dinov2Model

    if backbone_config is not None:
        return Dinov2Model(backbone_config)
    if cfg.pretrained is not None:
        return load_pretrained_backbone(str(cfg.pretrained))
    config = Dinov2Config(
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_ratio,
        patch_size=cfg.patch_size,
        image_size=max(cfg.image_size),
    )
    return Dinov2Model(config)


class ConvPatchEncoder(nn.Module):
    """images (N, 3, H, W) -> (N, L, C) patch tokens, L = (H / p) * (W / p), like a ViT's last layer.

    Stages of [3x3 stride-2 conv, GroupNorm, GELU, 3x3 conv, GroupNorm, GELU] halve the resolution
    each; an adaptive average pool then gives one token per ``patch`` cell. It has no prefix tokens.
    """

    def __init__(self, channels: tuple[int, ...], image_size: tuple[int, int], patch: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            groups = 8 if c % 8 == 0 else 1
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(groups, c),
                nn.GELU(),
                nn.Conv2d(c, c, 3, padding=1, bias=False),
                nn.GroupNorm(groups, c),
                nn.GELU(),
            ]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.grid = (image_size[0] // patch, image_size[1] // patch)
        self.hidden_size = c_in

    def forward(self, x: Tensor) -> Tensor:
        y = nn.functional.adaptive_avg_pool2d(self.net(x), self.grid)
        return y.flatten(2).transpose(1, 2)


def load_pretrained_backbone(name: str) -> Dinov2Model:
    """``Dinov2Model.from_pretrained(name)`` in fp32; a hub id that cannot be fetched (offline, no
    cached copy) is one ConfigError saying how to point ``vision.pretrained`` at a local copy."""
    from pathlib import Path

    from transformers import Dinov2Model

    try:
        # transformers 5 defaults to the checkpoint's dtype; we keep the backbone in fp32.
        return Dinov2Model.from_pretrained(name, dtype=torch.float32)
    except OSError as err:
        if Path(name).exists():
            raise ConfigError(f"vision.pretrained: {name} is not a DINOv2 model folder ({err})") from err
        raise ConfigError(
            f"vision.pretrained: cannot load {name!r} from the Hugging Face hub (offline, or not in the "
            f"local cache). Download it on a connected machine (`hf download {name} --local-dir DIR`) "
            f"and set vision.pretrained=DIR, or vision.pretrained=null for a random backbone"
        ) from err


def default_lora_targets(backbone_config: Dinov2Config) -> tuple[str, ...]:
    mlp = ("gate_proj", "up_proj", "down_proj") if backbone_config.use_swiglu_ffn else ("fc1", "fc2")
    return ("q_proj", "k_proj", "v_proj", "o_proj", *mlp)


class VisionEncoder(nn.Module):
    """images (B, V, 3, H, W) → features F_I (B, V·L, D) and Pos_I (1, V·L, D), L = (H/p)·(W/p)."""

    def __init__(
        self,
        dim_model: int,
        cfg: VisionEncoderConfig | None = None,
        backbone_config: Dinov2Config | None = None,
    ) -> None:
        super().__init__()
        cfg = cfg or VisionEncoderConfig()
        self.cfg = cfg
        self.dim_model = dim_model
        H, W = cfg.image_size
        if cfg.backbone == "conv":
            self.backbone = ConvPatchEncoder(cfg.conv_channels, cfg.image_size, cfg.patch_size)
            self.patch_size, self.num_prefix_tokens = cfg.patch_size, 0
            hidden = self.backbone.hidden_size
        else:
            self.backbone = build_backbone(cfg, backbone_config)
            bcfg = self.backbone.config
            self.patch_size = int(bcfg.patch_size)
            # CLS (+ registers) come before the patches
            self.num_prefix_tokens = 1 + int(getattr(bcfg, "num_register_tokens", 0) or 0)
            hidden = int(bcfg.hidden_size)
        check_patch_divisibility(cfg.image_size, self.patch_size)
        self.num_patches = (H // self.patch_size) * (W // self.patch_size)  # L per view

        if cfg.backbone == "dinov2" and self.backbone.embeddings.mask_token is not None:
            # used only by DINOv2's masked-image pretraining; it never gets a gradient
            self.backbone.embeddings.mask_token.requires_grad_(False)
        if cfg.finetune == "frozen":
            self.backbone.requires_grad_(False)
        elif cfg.finetune == "lora":
            self._add_lora(cfg)

        self.proj = nn.Identity() if hidden == dim_model else nn.Linear(hidden, dim_model)
        self.pos = nn.Parameter(
            torch.randn(1, cfg.num_views * self.num_patches, dim_model) * cfg.pos_init_std
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _add_lora(self, cfg: VisionEncoderConfig) -> None:
        from peft import LoraConfig, inject_adapter_in_model

        targets = cfg.lora_target_modules or default_lora_targets(self.backbone.config)
        lora = LoraConfig(
            r=cfg.lora_r,
            lora_alpha=cfg.lora_alpha,
            lora_dropout=cfg.lora_dropout,
            use_rslora=cfg.lora_use_rslora,
            bias="none",
            target_modules=list(targets),
        )
        self.backbone = inject_adapter_in_model(lora, self.backbone)
        for name, p in self.backbone.named_parameters():
            p.requires_grad_("lora_" in name)
            if "lora_" in name:
                p.data = p.data.float()

    @property
    def num_tokens(self) -> int:
        """V·L, the number of image tokens per sample."""
        return self.cfg.num_views * self.num_patches

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """images (B, V, 3, H, W) float in [0, 1] or uint8 → (F_I (B, V·L, D), Pos_I (1, V·L, D))."""
        V = self.cfg.num_views
        H, W = self.cfg.image_size
        if images.dim() != 5 or tuple(images.shape[1:]) != (V, 3, H, W):
            raise ValueError(
                f"images: expected shape (B, {V}, 3, {H}, {W}) (batch, views, RGB, height, width), "
                f"got {tuple(images.shape)}"
            )
        B = images.shape[0]
        x = images.reshape(B * V, 3, H, W)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        x = (x - self.mean) / self.std

        with torch.set_grad_enabled(torch.is_grad_enabled() and self.cfg.finetune != "frozen"):
            if self.cfg.backbone == "conv":
                hidden = self.backbone(x)  # (B·V, L, hidden)
            else:
                hidden = self.backbone(pixel_values=x).last_hidden_state  # (B·V, prefix + L, hidden)
        if hidden.shape[1] != self.num_prefix_tokens + self.num_patches:
            raise RuntimeError(
                f"backbone returned {hidden.shape[1]} tokens, expected {self.num_prefix_tokens} prefix + "
                f"{self.num_patches} patches"
            )
        patches = hidden[:, self.num_prefix_tokens :]  # drop CLS and any register tokens
        feats = self.proj(patches).reshape(B, V * self.num_patches, self.dim_model)
        return feats, self.pos
