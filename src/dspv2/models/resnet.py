"""ResNet-18 with GroupNorm and a spatial-softmax keypoint pool: Diffusion Policy's image encoder.

Written from the reference notes (baselines §1.1/§1.3), trained from scratch, no torchvision:

    image (B, 3, H, W) in [-1, 1]
    stem:   Conv 7x7/2 (64) -> GroupNorm -> ReLU -> MaxPool 3x3/2
    stages: 2 basic blocks each at 64, 128 (/2), 256 (/2), 512 (/2)        -> (B, 512, H/32, W/32)
    pool:   spatial softmax: Conv 1x1 512 -> K keypoint maps, softmax over pixels, expected (x, y)
            in [-1, 1] -> (B, 2K) -> Linear(2K, out)                        -> (B, out)
            (or global average pooling -> the 512 channels as they are, DP's "image" variant)

Every normalization is GroupNorm with channels / 16 groups (DP replaces ResNet's BatchNorm the same
way, so that EMA and small batches behave).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

Pooling = Literal["spatial_softmax", "avg"]


def group_norm(channels: int, per_group: int = 16) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // per_group), channels)


class BasicBlock(nn.Module):
    """Two 3x3 convs with GroupNorm; a strided 1x1 conv + GroupNorm on the skip when the shape changes."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm1 = group_norm(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.norm2 = group_norm(out_ch)
        self.skip = (
            nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), group_norm(out_ch))
            if stride != 1 or in_ch != out_ch
            else nn.Identity()
        )

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.skip(x))


class ResNet18Trunk(nn.Module):
    """(B, 3, H, W) -> (B, 512, ceil(H/32), ceil(W/32)); 11.2 M parameters."""

    out_channels = 512

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
            group_norm(64),
            nn.ReLU(),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages, in_ch = [], 64
        for out_ch, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages.append(nn.Sequential(BasicBlock(in_ch, out_ch, stride), BasicBlock(out_ch, out_ch)))
            in_ch = out_ch
        self.stages = nn.Sequential(*stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return self.stages(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, h, w) -> K expected keypoint coordinates (B, K, 2) in [-1, 1] (temperature 1)."""

    def __init__(self, in_channels: int, num_keypoints: int = 32) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)
        self.num_keypoints = num_keypoints

    def forward(self, x: Tensor) -> Tensor:
        B, _, h, w = x.shape
        attn = self.keypoints(x).flatten(2).softmax(dim=-1)  # (B, K, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=attn.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (h*w, 2) as (x, y)
        return attn @ grid


class ResNet18Encoder(nn.Module):
    """One camera's encoder: image (B, 3, H, W) in [-1, 1] -> feature (B, out_dim) (512 for ``avg``)."""

    def __init__(
        self, out_dim: int = 64, pooling: Pooling = "spatial_softmax", num_keypoints: int = 32
    ) -> None:
        super().__init__()
        self.trunk = ResNet18Trunk()
        self.pooling = pooling
        if pooling == "spatial_softmax":
            self.pool = SpatialSoftmax(ResNet18Trunk.out_channels, num_keypoints)
            self.proj = nn.Linear(2 * num_keypoints, out_dim)
            self.out_dim = out_dim
        elif pooling == "avg":
            self.pool = nn.AdaptiveAvgPool2d(1)
            self.proj = nn.Identity()
            self.out_dim = ResNet18Trunk.out_channels
        else:
            raise ValueError(f"pooling must be spatial_softmax or avg, got {pooling!r}")

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(self.pool(self.trunk(x)).flatten(1))
