"""WB-VIMA (Whole-Body VIsuoMotor Attention, BRS, Jiang et al. 2025), from the reference notes (§3).

Data flow (paper config, To = 2, width 256)::

    points (B, To, 4096, 6): xyz -> [-1, 1] by the crop box, rgb in [0, 1]
        -> per point Linear(6, 256)-GELU-Linear(256, 256)-GELU-Linear(256, 256) -> max  pcd_t (B, To, 256)
    state (B, To, 30) -> Linear-ReLU x 3 (output activation on)                      prop_t (B, To, 256)
    tokens [prop_0, pcd_0, RO_0, prop_1, pcd_1, RO_1], RO_t = zeros, position ids 0, 0, 1, 2, 2, 3
    GPT (2 post-LN layers, 8 heads, GeGLU MLP 1024): causal, and no token attends to a read-out token
    read-out outputs                                                                ro_t (B, To, 256)
    autoregressive whole-body decoding, one ConditionalUnet1D (64-128) per part, 16 DDIM steps each:
        base  (3)   <- ro
        torso (14)  <- ro, base chunk (8 x 3)          (torso pose + head pose on the S1)
        arms  (16)  <- ro, base and torso chunks (8 x 17)
    -> 3 x 16 = 48 sequential denoiser calls per chunk

Training: every observation step predicts its own chunk (starting at that step); parts get
independent noise and timesteps; downstream parts are conditioned on the ground-truth clean actions
of the upstream parts (teacher forcing); all parts are trained jointly. Differences from brs-algo:
part dimensions come from the embodiment's component names; grippers stay continuous; the loss
ignores steps past the episode end; point padding does not arise (the loader samples N points).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_POINTS, OBS_STATE
from dspv2.models.diffusion import DiffusionHead, hold_padded
from dspv2.normalization import NormalizationStats
from dspv2.policies.base import Policy
from dspv2.policies.common import check_input, obs_dims
from dspv2.policies.dp3.modeling_dp3 import CropBoxScaler
from dspv2.policies.wbvima.configuration_wbvima import WBVIMAConfig


def _orthogonal_init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)


class PointNetTokenizer(nn.Module):
    """points (..., N, 6) -> (..., D): per-point MLP with GELU, no normalization, max over points."""

    def __init__(self, in_channels: int, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_channels, dim), nn.GELU(), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim)
        )
        _orthogonal_init(self)

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(points).amax(dim=-2)


class ProprioTokenizer(nn.Module):
    """state (..., Ds) -> (..., D): three Linear + ReLU layers (the output activation is on)."""

    def __init__(self, in_dim: int, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU()
        )
        _orthogonal_init(self)

    def forward(self, state: Tensor) -> Tensor:
        return self.mlp(state)


class GPTBlock(nn.Module):
    """Post-LN block: x = LN(x + Attn(x, mask)); x = LN(x + GeGLU-MLP(x)). mask (L, L) True = may attend."""

    def __init__(self, dim: int, num_heads: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.attn_out = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.fc_gate = nn.Linear(dim, 2 * hidden)  # GeGLU: GELU(W1 x) * (Wg x)
        self.fc_out = nn.Linear(hidden, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        B, L, D = x.shape
        H = self.num_heads
        q, k, v = self.qkv(x).view(B, L, 3, H, D // H).permute(2, 0, 3, 1, 4)  # each (B, H, L, Dh)
        att = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        x = self.norm1(x + self.resid_drop(self.attn_out(att.transpose(1, 2).reshape(B, L, D))))
        a, g = self.fc_gate(x).chunk(2, dim=-1)
        return self.norm2(x + self.resid_drop(self.fc_out(F.gelu(a) * g)))


class VisuomotorTransformer(nn.Module):
    """Tokens (B, To, 2, D) [prop, pcd] per step -> read-out outputs (B, To, D).

    Sequence [prop_0, pcd_0, RO_0, ...]; RO tokens are zeros whose identity comes only from their
    position ids (2t + 1; observation tokens share 2t). Attention is causal and no query may attend
    to any read-out key, so RO_t summarizes the observations of steps <= t.
    """

    def __init__(
        self, dim: int, num_layers: int, num_heads: int, mlp_ratio: int, dropout: float, max_pos: int
    ):
        super().__init__()
        self.pos = nn.Embedding(max_pos, dim)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(
            GPTBlock(dim, num_heads, mlp_ratio * dim, dropout) for _ in range(num_layers)
        )
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear):
                nn.init.zeros_(m.bias)

    @staticmethod
    def layout(n_steps: int, device: torch.device | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Position ids (3 To,), read-out flags (3 To,) and the attention mask (3 To, 3 To), True = attend."""
        step = torch.arange(n_steps, device=device).repeat_interleave(3)
        slot = torch.arange(3, device=device).repeat(n_steps)  # 0 prop, 1 pcd, 2 read-out
        is_readout = slot == 2
        pos_ids = 2 * step + is_readout.long()
        L = 3 * n_steps
        causal = torch.ones(L, L, dtype=torch.bool, device=device).tril()
        return pos_ids, is_readout, causal & ~is_readout[None, :]

    def forward(self, obs_tokens: Tensor) -> Tensor:
        B, To, _, D = obs_tokens.shape
        readout = obs_tokens.new_zeros(B, To, 1, D)
        x = torch.cat([obs_tokens, readout], dim=2).reshape(B, 3 * To, D)
        pos_ids, is_readout, mask = self.layout(To, x.device)
        x = self.drop(x + self.pos(pos_ids))
        for blk in self.blocks:
            x = blk(x, mask)
        return x[:, is_readout]  # (B, To, D)


class WBVIMAModel(nn.Module):
    """Normalized observation -> normalized whole-body chunk, decoded part by part. No I/O, no units.

    ``part_indices[k]`` are the flat action-vector indices of part k (from the component names).
    """

    def __init__(self, cfg: WBVIMAConfig, state_dim: int, part_indices: list[list[int]], action_dim: int):
        super().__init__()
        self.cfg = cfg
        self.action_dim = action_dim
        self.part_names = [p.name for p in cfg.parts]
        for k, idx in enumerate(part_indices):
            self.register_buffer(f"part_index_{k}", torch.tensor(idx, dtype=torch.long), persistent=False)
        pc = cfg.observation.pointcloud
        self.scale = (
            CropBoxScaler(pc.crop_low, pc.crop_high) if cfg.point_normalization == "crop_box" else None
        )
        d = cfg.dim_model
        self.point_tokenizer = PointNetTokenizer(cfg.observation.point_channels, d)
        self.proprio_tokenizer = ProprioTokenizer(state_dim, d)
        self.transformer = VisuomotorTransformer(
            d, cfg.num_layers, cfg.num_heads, cfg.mlp_ratio, cfg.dropout, cfg.max_positions
        )
        T = cfg.chunk_size
        heads, upstream = [], 0
        for idx in part_indices:
            heads.append(DiffusionHead(len(idx), T, d + upstream * T, cfg.unet, cfg.diffusion))
            upstream += len(idx)
        self.heads = nn.ModuleList(heads)

    def part_index(self, k: int) -> Tensor:
        return getattr(self, f"part_index_{k}")

    @property
    def num_denoiser_calls(self) -> int:
        return sum(h.num_denoiser_calls for h in self.heads)

    def encode(self, points: Tensor, state: Tensor) -> Tensor:
        """points (B, To, N, 6), state (B, To, Ds) normalized -> read-out vectors (B, To, D)."""
        points = points.float()
        if self.scale is not None:
            points = self.scale(points)
        tokens = torch.stack([self.proprio_tokenizer(state), self.point_tokenizer(points)], dim=2)
        return self.transformer(tokens)

    def compute_loss(
        self, points: Tensor, state: Tensor, action: Tensor, valid: Tensor | None
    ) -> tuple[Tensor, dict[str, float]]:
        """action (B, To - 1 + T, D), valid (B, To - 1 + T): step o is supervised on [o, o + T)."""
        ro = self.encode(points, state)  # (B, To, D)
        B, To, D = ro.shape
        T = self.cfg.chunk_size
        chunks = torch.stack([action[:, o : o + T] for o in range(To)], dim=1).flatten(0, 1)  # (B To, T, A)
        ok = None
        if valid is not None:
            ok = torch.stack([valid[:, o : o + T] for o in range(To)], dim=1).flatten(0, 1)
            chunks = hold_padded(chunks, ok)
        cond = ro.reshape(B * To, D)
        losses, metrics = [], {}
        for k, head in enumerate(self.heads):
            target = chunks.index_select(-1, self.part_index(k))
            loss = head.compute_loss(target, cond, ok, reduction=self.cfg.loss_reduction)
            losses.append(loss)
            metrics[f"loss_{self.part_names[k]}"] = float(loss.detach())
            cond = torch.cat([cond, target.flatten(1)], dim=-1)  # teacher forcing: clean upstream actions
        total = torch.stack(losses).sum()
        return total, {"loss": float(total.detach()), **metrics}

    @torch.no_grad()
    def decode(
        self, ro: Tensor, generator: torch.Generator | None = None, given: dict[str, Tensor] | None = None
    ) -> Tensor:
        """ro (B, D) -> (B, T, A), part after part; ``given`` maps part names to fixed chunks (B, T, dims)
        used instead of sampling that part (for inspection and tests of the conditioning chain)."""
        given = given or {}
        unknown = sorted(set(given) - set(self.part_names))
        if unknown:
            raise KeyError(f"wbvima: unknown parts {unknown}; parts are {self.part_names}")
        B = ro.shape[0]
        out = ro.new_zeros(B, self.cfg.chunk_size, self.action_dim)
        cond = ro
        for k, head in enumerate(self.heads):
            name = self.part_names[k]
            part = given[name].to(ro) if name in given else head.sample(cond, generator)
            out[..., self.part_index(k)] = part
            cond = torch.cat([cond, part.flatten(1)], dim=-1)
        return out

    def generate(self, points: Tensor, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """The newest observation step's chunk (B, T, A)."""
        return self.decode(self.encode(points, state)[:, -1], generator)


class WBVIMAPolicy(Policy):
    """WB-VIMA behind the common policy API. ``generator`` as in :class:`~dspv2.policies.dp.DPPolicy`."""

    name = "wbvima"
    config_class = WBVIMAConfig

    def __init__(self, config: WBVIMAConfig, stats: NormalizationStats | None = None) -> None:
        super().__init__(config, stats)
        feats = self.features
        parts = [
            [i for c in p.components for i in range(feats.slice(c).start, feats.slice(c).stop)]
            for p in config.parts
        ]
        self._state_index = (
            torch.arange(feats.dim, dtype=torch.long) if config.proprio_chassis else self._state_index
        )
        self.model = WBVIMAModel(config, len(self.network_state_names), parts, feats.dim)
        self.generator: torch.Generator | None = None

    def _inputs(self, obs: dict[str, Any]) -> tuple[Tensor, Tensor]:
        points, state = obs[OBS_POINTS], self.network_state(obs[OBS_STATE], obs)
        if self.config.n_obs_steps == 1:
            points, state = points[:, None], state[:, None]
        return points, state

    def validate_observation(self, batch: dict[str, Any]) -> None:
        cfg = self.config
        b = batch[OBS_STATE].shape[0]
        dims = [*obs_dims(b, cfg.n_obs_steps), ("N", cfg.observation.num_points), ("C", 6)]
        check_input(self.name, OBS_POINTS, batch[OBS_POINTS], dims, " (xyz metres + rgb in [0, 1])")

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        pad = batch.get(ACTION_IS_PAD)
        valid = None if pad is None else ~pad.bool()
        return self.model.compute_loss(*self._inputs(batch), batch[ACTION], valid)

    def generate_actions(self, obs: dict[str, Any]) -> Tensor:
        return self.model.generate(*self._inputs(obs), self.generator)

    def optim_param_groups(self) -> list[dict[str, Any]]:
        """BRS: weight decay only on the transformer's >= 2-D weights (attention, MLP, position table);
        biases, LayerNorms, the tokenizers and every diffusion head are not decayed. The decayed group
        takes the optimizer's weight decay (the preset's 0.1)."""
        decay_ids = {id(p) for p in self.model.transformer.parameters() if p.ndim >= 2}
        params = [p for p in self.parameters() if p.requires_grad]
        decay = [p for p in params if id(p) in decay_ids]
        no_decay = [p for p in params if id(p) not in decay_ids]
        return [{"params": decay}, {"params": no_decay, "weight_decay": 0.0}]
