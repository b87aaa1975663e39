"""Exponential moving average of a policy's weights (diffusion_policy / LeRobot style warm-up)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps ``averaged`` = EMA of ``model``'s parameters; buffers are copied as they are.

    decay_t = min(max_decay, (1 + t) / (10 + t)): short runs are not dominated by the random init.
    """

    def __init__(self, model: nn.Module, max_decay: float = 0.999) -> None:
        if not 0.0 < max_decay < 1.0:
            raise ValueError(f"ema.decay must be in (0, 1), got {max_decay}")
        self.max_decay = max_decay
        self.averaged = copy.deepcopy(model).eval()
        for p in self.averaged.parameters():
            p.requires_grad_(False)
        self.num_updates = 0

    def decay(self) -> float:
        t = self.num_updates
        return min(self.max_decay, (1 + t) / (10 + t))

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
