"""3D Diffusion Policy (Ze et al., RSS 2024), reimplemented from the reference notes (baselines §2).

Data flow (paper config, To = 2)::

    points (B, To, 1024, 3) metres -> [-1, 1] by the crop box
        -> per point: Linear-LN-ReLU 3->64->128->256 -> max over points -> Linear(256, 64) + LN
    state (B, To, 30) (chassis dropped) -> Linear(30, 64) -> ReLU -> Linear(64, 64)
    concat per step (128), flattened over To                               -> global cond (B, 256)
    ConditionalUnet1D (512-1024-2048), sample prediction, 10 DDIM steps     -> (B, 16, 33)

Differences from the original code: points are scaled by the crop box instead of fitted dataset
min/max; the chassis entries of the state are dropped; the loss ignores steps past the episode end.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_POINTS, OBS_STATE
from dspv2.models.diffusion import DiffusionHead
from dspv2.normalization import NormalizationStats
from dspv2.policies.base import Policy
from dspv2.policies.common import check_input, obs_dims
from dspv2.policies.dp3.configuration_dp3 import DP3Config


class CropBoxScaler(nn.Module):
    """xyz (..., 3) in metres -> [-1, 1] inside the crop box; other channels pass through."""

    def __init__(self, low: tuple[float, ...], high: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("low", torch.tensor(low, dtype=torch.float32), persistent=False)
        self.register_buffer("high", torch.tensor(high, dtype=torch.float32), persistent=False)

    def forward(self, points: Tensor) -> Tensor:
        xyz = (points[..., :3] - self.low) / (self.high - self.low) * 2.0 - 1.0
        return torch.cat([xyz, points[..., 3:]], dim=-1)


class DP3Encoder(nn.Module):
    """points (B, N, 3) -> (B, encoder_dim): LayerNorm PointNet without T-nets, max pooling."""

    def __init__(self, in_channels: int, widths: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for w in widths:
            layers += [nn.Linear(prev, w), nn.LayerNorm(w), nn.ReLU()]
            prev = w
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: Tensor) -> Tensor:
        return self.proj(self.mlp(points).amax(dim=-2))


class DP3Model(nn.Module):
    """Normalized observation -> normalized action chunk. No I/O, no units."""

    def __init__(self, cfg: DP3Config, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        pc = cfg.observation.pointcloud
        self.scale = (
            CropBoxScaler(pc.crop_low, pc.crop_high) if cfg.point_normalization == "crop_box" else None
        )
        self.point_encoder = DP3Encoder(3, cfg.point_channels, cfg.encoder_dim)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim, cfg.state_hidden), nn.ReLU(), nn.Linear(cfg.state_hidden, cfg.state_dim_out)
        )
        self.obs_dim = cfg.encoder_dim + cfg.state_dim_out
        self.head = DiffusionHead(
            action_dim, cfg.chunk_size, cfg.n_obs_steps * self.obs_dim, cfg.unet, cfg.diffusion
        )

    def encode(self, points: Tensor, state: Tensor) -> Tensor:
        """points (B, To, N, C >= 3), state (B, To, Ds) normalized -> global condition (B, To * obs_dim)."""
        xyz = points[..., :3].float()
        if self.scale is not None:
            xyz = self.scale(xyz)
        feats = torch.cat([self.point_encoder(xyz), self.state_mlp(state)], dim=-1)  # (B, To, obs_dim)
        return feats.flatten(1)

    def compute_loss(self, points: Tensor, state: Tensor, action: Tensor, valid: Tensor | None) -> Tensor:
        return self.head.compute_loss(action, self.encode(points, state), valid)

    def generate(self, points: Tensor, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return self.head.sample(self.encode(points, state), generator)


class DP3Policy(Policy):
    """DP3 behind the common policy API. ``generator`` as in :class:`~dspv2.policies.dp.DPPolicy`."""

    name = "dp3"
    config_class = DP3Config

    def __init__(self, config: DP3Config, stats: NormalizationStats | None = None) -> None:
        super().__init__(config, stats)
        self.model = DP3Model(config, len(self.network_state_names), self.features.dim)
        self.generator: torch.Generator | None = None

    def _inputs(self, obs: dict[str, Any]) -> tuple[Tensor, Tensor]:
        points, state = obs[OBS_POINTS], self.network_state(obs[OBS_STATE], obs)
        if self.config.n_obs_steps == 1:
            points, state = points[:, None], state[:, None]
        return points, state

    def validate_observation(self, batch: dict[str, Any]) -> None:
        cfg = self.config
        b = batch[OBS_STATE].shape[0]
        dims = [*obs_dims(b, cfg.n_obs_steps), ("N", cfg.observation.num_points), ("C", 3)]
        check_input(self.name, OBS_POINTS, batch[OBS_POINTS], dims, " (xyz in the base frame, metres)")

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        pad = batch.get(ACTION_IS_PAD)
        valid = None if pad is None else ~pad.bool()
        loss = self.model.compute_loss(*self._inputs(batch), batch[ACTION], valid)
        return loss, {"loss": float(loss.detach())}

    def generate_actions(self, obs: dict[str, Any]) -> Tensor:
        return self.model.generate(*self._inputs(obs), self.generator)
