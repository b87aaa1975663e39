"""Diffusion Policy (Chi et al., RSS 2023), CNN-based variant, reimplemented from the reference notes.

Data flow for one inference (paper config, B = batch, To = 2, V = 4)::

    images (B, To, V, 3, 180, 320) -> [0, 1] -> crop 162x288 (random in training, centre at test)
        -> [-1, 1] -> per-view ResNet-18 (GroupNorm) + spatial softmax -> (B, To, V, 64)
    state (B, To, 30) (chassis dropped) concatenated raw                 -> (B, To, 286)
    flattened over To                                                    -> global cond (B, 572)
    ConditionalUnet1D (256-512-1024, FiLM), 16 DDIM steps, epsilon       -> (B, 16, 33)

Differences from the original code: the chassis entries of the state are dropped instead of being
fed as zeros (DSPv2's convention; the 3 constant inputs carry no information), so the condition is
572-d instead of 578-d; the loss ignores steps past the episode end (DP trains on the repeated last
frame); crops are drawn independently for every image of every frame, as robomimic's randomizer.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_IMAGES, OBS_STATE
from dspv2.models.diffusion import DiffusionHead
from dspv2.models.resnet import ResNet18Encoder
from dspv2.normalization import NormalizationStats
from dspv2.policies.base import Policy
from dspv2.policies.common import check_input, obs_dims
from dspv2.policies.dp.configuration_dp import DPConfig


def crop_images(x: Tensor, size: tuple[int, int], random: bool) -> Tensor:
    """x (N, C, H, W) -> (N, C, h, w): an independent random crop per image, or the centre crop."""
    N, C, H, W = x.shape
    h, w = size
    if (h, w) == (H, W):
        return x
    if not random:
        top, left = (H - h) // 2, (W - w) // 2
        return x[:, :, top : top + h, left : left + w]
    top = torch.randint(0, H - h + 1, (N,), device=x.device)
    left = torch.randint(0, W - w + 1, (N,), device=x.device)
    rows = (top[:, None] + torch.arange(h, device=x.device))[:, :, None]  # (N, h, 1)
    cols = (left[:, None] + torch.arange(w, device=x.device))[:, None, :]  # (N, 1, w)
    n = torch.arange(N, device=x.device)[:, None, None]
    return x.permute(0, 2, 3, 1)[n, rows, cols].permute(0, 3, 1, 2)  # (N, C, h, w)


class DPModel(nn.Module):
    """Normalized observation -> normalized action chunk. No I/O, no units."""

    def __init__(self, cfg: DPConfig, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        views = len(cfg.observation.views)
        n_encoders = 1 if cfg.share_image_encoder else views
        self.image_encoders = nn.ModuleList(
            ResNet18Encoder(cfg.image_feature_dim, cfg.pooling, cfg.num_keypoints) for _ in range(n_encoders)
        )
        feat = self.image_encoders[0].out_dim
        self.obs_dim = views * feat + state_dim
        self.head = DiffusionHead(
            action_dim, cfg.chunk_size, cfg.n_obs_steps * self.obs_dim, cfg.unet, cfg.diffusion
        )

    def encode(self, images: Tensor, state: Tensor) -> Tensor:
        """images (B, To, V, 3, H, W), state (B, To, Ds) normalized -> global condition (B, To * obs_dim)."""
        B, To, V = images.shape[:3]
        x = images.reshape(B * To * V, *images.shape[3:])
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        x = crop_images(x, self.cfg.crop, random=self.training) * 2.0 - 1.0
        x = x.reshape(B * To, V, *x.shape[1:])
        if len(self.image_encoders) == 1:
            feats = self.image_encoders[0](x.flatten(0, 1)).reshape(B * To, V, -1)
        else:
            feats = torch.stack([enc(x[:, v]) for v, enc in enumerate(self.image_encoders)], dim=1)
        obs = torch.cat([feats.reshape(B, To, -1), state], dim=-1)  # (B, To, obs_dim)
        return obs.flatten(1)

    def compute_loss(self, images: Tensor, state: Tensor, action: Tensor, valid: Tensor | None) -> Tensor:
        return self.head.compute_loss(action, self.encode(images, state), valid)

    def generate(self, images: Tensor, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return self.head.sample(self.encode(images, state), generator)


class DPPolicy(Policy):
    """Diffusion Policy behind the common policy API (:mod:`dspv2.policies.base`).

    ``generator``: set a ``torch.Generator`` to make sampling reproducible independently of the
    global seed (None = the global torch RNG).
    """

    name = "dp"
    config_class = DPConfig

    def __init__(self, config: DPConfig, stats: NormalizationStats | None = None) -> None:
        super().__init__(config, stats)
        self.model = DPModel(config, len(self.network_state_names), self.features.dim)
        self.generator: torch.Generator | None = None

    def _obs_state(self, obs: dict[str, Any]) -> Tensor:
        state = self.network_state(obs[OBS_STATE], obs)
        return state if self.config.n_obs_steps > 1 else state[:, None]

    def _obs_images(self, obs: dict[str, Any]) -> Tensor:
        images = obs[OBS_IMAGES]
        return images if self.config.n_obs_steps > 1 else images[:, None]

    def validate_observation(self, batch: dict[str, Any]) -> None:
        cfg = self.config
        b = batch[OBS_STATE].shape[0]
        H, W = cfg.observation.image_size
        dims = [*obs_dims(b, cfg.n_obs_steps), ("V", len(cfg.observation.views)), ("", 3), ("H", H), ("W", W)]
        check_input(self.name, OBS_IMAGES, batch[OBS_IMAGES], dims, f" (views {cfg.observation.views})")

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        pad = batch.get(ACTION_IS_PAD)
        valid = None if pad is None else ~pad.bool()
        loss = self.model.compute_loss(self._obs_images(batch), self._obs_state(batch), batch[ACTION], valid)
        return loss, {"loss": float(loss.detach())}

    def generate_actions(self, obs: dict[str, Any]) -> Tensor:
        return self.model.generate(self._obs_images(obs), self._obs_state(obs), self.generator)
