"""Exponential moving average of a policy's weights (diffusion_policy / LeRobot style warm-up)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps ``averaged`` = EMA of ``model``'s parameters; buffers are copied as they are.

    Diffusion Policy's warm-up: decay_t = clip(1 - (1 + t) ** -power, 0, max_decay) (power 0.75:
    ~0.999 after 10k steps), so short runs are not dominated by the random initialisation.
    """

    def __init__(self, model: nn.Module, max_decay: float = 0.999, power: float = 0.75) -> None:
        if not 0.0 < max_decay < 1.0:
            raise ValueError(f"ema.decay must be in (0, 1), got {max_decay}")
        if power <= 0:
            raise ValueError(f"ema.power must be > 0, got {power}")
        self.max_decay, self.power = max_decay, power
        self.averaged = copy.deepcopy(model).eval()
        for p in self.averaged.parameters():
            p.requires_grad_(False)
        self.num_updates = 0

    def decay(self) -> float:
        t = self.num_updates
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + t) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for avg, p in zip(self.averaged.parameters(), model.parameters(), strict=True):
            if p.requires_grad:
                avg.lerp_(p.detach().to(avg.dtype), 1.0 - d)
            else:
                avg.copy_(p.detach())
        for avg_b, b in zip(self.averaged.buffers(), model.buffers(), strict=True):
            avg_b.copy_(b)
        self.num_updates += 1

    def state_dict(self) -> dict:
        return {"num_updates": self.num_updates, "averaged": self.averaged.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.num_updates = int(state["num_updates"])
        self.averaged.load_state_dict(state["averaged"], strict=True)
