"""DSPv2 w. Diff Head: the DSPv2 encoder with a diffusion action head (the paper's head ablation).

Data flow (paper config)::

    voxels + images + state --DSPv2 encoder (sparse 3D, DINOv2/LoRA, Q-former, DETR readout,
                              state MLP)--> [readout, F_S] (B, 2, 512)
    flatten                                                  -> FiLM condition (B, 1024)
    ConditionalUnet1D (256-512-1024), epsilon, 16 DDIM steps -> (B, 16, 33)

Choice of denoiser: the paper does not describe its diffusion head. A 1-D temporal UNet with FiLM
conditioning is the natural choice -- it is the head of every diffusion method in the comparison
(DP, DP3, WB-VIMA), so this variant differs from DSPv2 only in the head and from the baselines only
in the encoder. A transformer denoiser cross-attending to the tokens would be the other option; it
would add a second new component to the ablation. The encoder is DSPv2's own
(:class:`DSPv2Encoder`), built from the same sub-configs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_STATE
from dspv2.models.diffusion import DiffusionHead
from dspv2.normalization import NormalizationStats
from dspv2.policies.dspv2.modeling_dspv2 import DSPv2Encoder, DSPv2Policy
from dspv2.policies.dspv2_diffusion.configuration_dspv2_diffusion import DSPv2DiffusionConfig

if TYPE_CHECKING:  # transformers takes seconds to import: only when a model is built
    from transformers import Dinov2Config


class DSPv2DiffusionModel(DSPv2Encoder):
    """DSPv2's encoder (:class:`DSPv2Encoder`) + :class:`DiffusionHead` on the flattened condition tokens."""

    def __init__(
        self,
        cfg: DSPv2DiffusionConfig,
        state_dim: int,
        action_dim: int,
        state_names: list[str] | None = None,
        backbone_config: Dinov2Config | None = None,
    ):
        super().__init__(cfg, state_dim, state_names, backbone_config)
        d = cfg.dim_model
        self.head = DiffusionHead(
            action_dim, cfg.chunk_size, cfg.num_condition_tokens * d, cfg.head.unet, cfg.head.diffusion
        )

    def condition(self, obs: dict[str, Any], state: Tensor) -> Tensor:
        """The FiLM condition (B, K * D): the encoder's [readout, state] tokens, flattened."""
        cond, mask = self.encode(obs, state)
        if mask is not None:  # pragma: no cover - the config admits only the DETR readout
            raise RuntimeError("dspv2_diffusion needs a fixed number of condition tokens (DETR readout)")
        return cond.flatten(1)

    def compute_loss(
        self, obs: dict[str, Any], state: Tensor, target: Tensor, action_is_pad: Tensor | None
    ) -> tuple[Tensor, dict[str, float]]:
        valid = None if action_is_pad is None else ~action_is_pad.bool()
        loss = self.head.compute_loss(target, self.condition(obs, state), valid)
        return loss, {"diffusion_mse": float(loss.detach())}

    def generate(
        self, obs: dict[str, Any], state: Tensor, generator: torch.Generator | None = None
    ) -> Tensor:
        return self.head.sample(self.condition(obs, state), generator)


class DSPv2DiffusionPolicy(DSPv2Policy):
    """DSPv2 w. Diff Head behind the common policy API; inputs are validated as for ``dspv2``.

    ``generator``: a ``torch.Generator`` for reproducible sampling (None = the global torch RNG).
    """

    name = "dspv2_diffusion"
    config_class = DSPv2DiffusionConfig

    model_class = DSPv2DiffusionModel

    def __init__(
        self, config: DSPv2DiffusionConfig, stats: NormalizationStats | None = None, restore: bool = False
    ) -> None:
        super().__init__(config, stats, restore)
        self.generator: torch.Generator | None = None

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        state = self.network_state(batch[OBS_STATE], batch)
        loss, metrics = self.model.compute_loss(batch, state, batch[ACTION], batch.get(ACTION_IS_PAD))
        return loss, {"loss": float(loss.detach()), **metrics}

    def generate_actions(self, obs: dict[str, Any]) -> Tensor:
        return self.model.generate(obs, self.network_state(obs[OBS_STATE], obs), self.generator)
