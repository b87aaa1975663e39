"""DSPv2 policy (Su et al. 2025, arXiv 2509.16063), reimplemented from the paper and the reference notes.

Data flow for one observation frame (shapes for the paper config, B = batch)::

    voxels (head depth, base frame) --SparseEncoder--> F_P, Pos_P (B, 300, 512), padding mask
    images (B, 4, 3, 224, 224)      --VisionEncoder--> F_I (B, 1024, 512), Pos_I (1, 1024, 512)
    Q-former: Q = Q_learn + Pos_P attends to F_I + Pos_I;  F_V = Q-former(Q) + F_P   (paper eq. 1-2)
    readout:  DETR encoder (4) + decoder (1, one learned query) -> (B, 1, 512)      (authors' code)
    state (chassis excluded, 30 % masked in training) --MLP--> F_S (B, 1, 512)
    Dense Head on [readout, F_S]: 1 -> 2 -> 4 -> 8 -> 16 latents, 4 bidirectional passes -> (B, 16, 33)

Changes from the authors' code (each deliberate, see docs/dspv2.md): bidirectional Q-former self-
attention with an explicit padding mask instead of causal BERT; deterministic token order; a
learned token for empty clouds; state masking only in training with a learned mask value; fixed
condition-slot positions in the head; plain transformer layers (no unused BERT embeddings).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from dspv2.constants import (
    ACTION,
    ACTION_IS_PAD,
    OBS_IMAGES,
    OBS_OBJECT_POSES,
    OBS_STATE,
    OBS_VOXEL_COORDS,
    OBS_VOXEL_FEATS,
)
from dspv2.models.dense_head import DenseHead
from dspv2.models.object_head import ObjectPoseHead, visible_objects
from dspv2.models.qformer import QFormer
from dspv2.models.readout import build_readout
from dspv2.models.sparse_encoder import SparseEncoder
from dspv2.models.state_encoder import StateEncoder
from dspv2.models.vision import VisionEncoder
from dspv2.normalization import NormalizationStats
from dspv2.policies.base import Policy
from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config

if TYPE_CHECKING:  # transformers takes seconds to import: only when a model is built
    from transformers import Dinov2Config


class DSPv2Encoder(nn.Module):
    """Observation -> condition tokens: sparse 3D + DINOv2 + Q-former fusion + readout + state token.

    Shared by DSPv2 (Dense Head) and DSPv2 with a diffusion head; subclasses add ``self.head``.
    """

    def __init__(
        self,
        cfg: DSPv2Config,
        state_dim: int,
        state_names: list[str] | None = None,
        backbone_config: Dinov2Config | None = None,
    ):
        super().__init__()
        d = cfg.dim_model
        self.cfg = cfg
        self.sparse_encoder = SparseEncoder(cfg.sparse, d)
        self.vision_encoder = VisionEncoder(d, cfg.vision, backbone_config=backbone_config)
        self.qformer = QFormer(d, cfg.qformer)
        self.readout = build_readout(d, cfg.readout)
        self.state_encoder = StateEncoder(state_dim, d, cfg.state_encoder, entry_names=state_names)

    @property
    def num_condition_tokens(self) -> int:
        """Readout tokens + the state token."""
        r = self.cfg.readout
        return (r.num_readout_queries if r.mode == "detr" else self.cfg.sparse.max_tokens) + 1

    def encode(self, obs: dict[str, Any], state: Tensor) -> tuple[Tensor, Tensor | None]:
        """Condition tokens (B, K, D) for the head and their padding mask (None for the DETR readout)."""
        batch_size = state.shape[0]
        with torch.autocast(device_type=state.device.type, enabled=False):  # sparse conv in fp32
            voxels = self.sparse_encoder(
                obs[OBS_VOXEL_COORDS], obs[OBS_VOXEL_FEATS].float(), batch_size=batch_size
            )
        image_feats, image_pos = self.vision_encoder(obs[OBS_IMAGES])
        fused = self.qformer(voxels.tokens, voxels.pos, voxels.padding_mask, image_feats, image_pos)
        readout, readout_mask = self.readout(fused, voxels.pos, voxels.padding_mask)
        state_token = self.state_encoder(state)
        cond = torch.cat([readout, state_token], dim=1)
        if readout_mask is None:
            return cond, None
        no_pad = torch.zeros(batch_size, 1, dtype=torch.bool, device=cond.device)
        return cond, torch.cat([readout_mask, no_pad], dim=1)


class DSPv2Model(DSPv2Encoder):
    """The network alone: normalized observation -> normalized action chunk. No I/O, no units."""

    def __init__(
        self,
        cfg: DSPv2Config,
        state_dim: int,
        action_dim: int,
        state_names: list[str] | None = None,
        backbone_config: Dinov2Config | None = None,
    ):
        super().__init__(cfg, state_dim, state_names, backbone_config)
        aux = cfg.object_aux
        self.object_head = ObjectPoseHead(cfg.dim_model, aux) if aux.enabled else None
        extra = len(aux.names) if aux.enabled and aux.as_condition else 0
        self.head = DenseHead(
            cfg.dim_model,
            action_dim,
            cfg.chunk_size,
            self.num_condition_tokens + extra,
            cfg.head,
            cfg.action_loss_weight_vector(),
        )

    def condition(self, obs: dict[str, Any], state: Tensor) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """The Dense Head's condition tokens and padding mask, and the object tokens the object loss
        reads (None without ``object_aux``; inserted before the state token with
        ``object_aux.as_condition``; gradient-stopped rows for ``object_aux.detached``)."""
        cond, mask = self.encode(obs, state)
        if self.object_head is None:
            return cond, mask, None
        # pooled from the scene tokens the head attends to (the state token, last, carries no scene)
        scene, scene_mask = cond[:, :-1], None if mask is None else mask[:, :-1]
        objects = self.object_head.pool(scene, scene_mask)
        for_loss = self.object_head.pool_for_loss(scene, scene_mask, objects) if self.training else objects
        if not self.cfg.object_aux.as_condition:
            return cond, mask, for_loss
        cond = torch.cat([scene, objects, cond[:, -1:]], 1)
        if mask is not None:
            no_pad = torch.zeros(objects.shape[:2], dtype=torch.bool, device=mask.device)
            mask = torch.cat([mask[:, :-1], no_pad, mask[:, -1:]], 1)
        return cond, mask, for_loss

    def compute_loss(
        self, obs: dict[str, Any], state: Tensor, target: Tensor, action_is_pad: Tensor | None
    ) -> tuple[Tensor, dict[str, float]]:
        if self.object_head is not None and OBS_OBJECT_POSES not in obs:
            raise KeyError(
                f"object_aux is on (objects {list(self.cfg.object_aux.names)}) but the batch has no "
                f"'{OBS_OBJECT_POSES}'; train from a cache built from episodes with extras/object_pose_<name>"
            )
        cond, mask, objects = self.condition(obs, state)
        loss, metrics = self.head.compute_loss(cond, target, action_is_pad, mask)
        if objects is None:
            return loss, metrics
        poses = obs[OBS_OBJECT_POSES]
        aux, aux_metrics = self.object_head.loss(objects, poses, self.supervised_objects(obs, poses))
        return loss + self.cfg.object_aux.weight * aux, {**metrics, **aux_metrics}

    def supervised_objects(self, obs: dict[str, Any], poses: Tensor) -> Tensor | None:
        """(B, n) which frames supervise which object: for ``object_aux.visible_only`` objects the
        frames whose input cloud shows them (:func:`visible_objects`), every frame for the others."""
        aux = self.cfg.object_aux
        if not aux.visible_only:
            return None
        coords, feats = obs[OBS_VOXEL_COORDS], obs[OBS_VOXEL_FEATS]
        centres = poses[..., :3].to(feats.dtype)
        radius, min_voxels = aux.visible_radius, aux.visible_min_voxels
        seen = visible_objects(coords[:, 0], feats[:, :3], centres, radius, min_voxels)
        always = torch.tensor([n not in aux.visible_only for n in aux.names], device=seen.device)
        return seen | always

    def generate(self, obs: dict[str, Any], state: Tensor) -> Tensor:
        cond, mask, _ = self.condition(obs, state)
        return self.head(cond, mask)


class DSPv2Policy(Policy):
    """DSPv2 behind the common policy API (:mod:`dspv2.policies.base`)."""

    name = "dspv2"
    config_class = DSPv2Config
    model_class: type[DSPv2Encoder] = DSPv2Model

    def __init__(
        self, config: DSPv2Config, stats: NormalizationStats | None = None, restore: bool = False
    ) -> None:
        """``restore=True`` (from_pretrained) rebuilds the recorded backbone architecture with random
        weights instead of fetching ``vision.pretrained``: the checkpoint holds the weights."""
        super().__init__(config, stats)
        feats = self.features
        names = self.network_state_names
        config = self.config  # the policy's own copy
        backbone = None
        if restore and config.vision_backbone is not None:
            from transformers import Dinov2Config

            backbone = Dinov2Config(**config.vision_backbone)
        self.model = self.model_class(config, len(names), feats.dim, names, backbone)
        if config.vision.backbone == "dinov2":
            config.vision_backbone = self.model.vision_encoder.backbone.config.to_dict()

    @classmethod
    def build_for_loading(cls, config: DSPv2Config, stats: NormalizationStats) -> DSPv2Policy:
        return cls(config, stats, restore=True)

    def validate_observation(self, batch: dict[str, Any]) -> None:
        cfg = self.config
        imgs = batch[OBS_IMAGES]
        b = batch[OBS_STATE].shape[0]
        want = (b, len(cfg.observation.views), 3, *cfg.observation.image_size)
        if not isinstance(imgs, Tensor) or tuple(imgs.shape) != want:
            got = tuple(imgs.shape) if hasattr(imgs, "shape") else type(imgs).__name__
            raise ValueError(
                f"{self.name}: batch['{OBS_IMAGES}'] must be {want} (views {cfg.observation.views}), "
                f"got {got}"
            )
        coords, feats = batch[OBS_VOXEL_COORDS], batch[OBS_VOXEL_FEATS]
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(
                f"{self.name}: batch['{OBS_VOXEL_COORDS}'] must be (M, 4) [batch, x, y, z], "
                f"got {tuple(coords.shape)}"
            )
        if feats.ndim != 2 or feats.shape[0] != coords.shape[0] or feats.shape[1] != cfg.sparse.in_channels:
            raise ValueError(
                f"{self.name}: batch['{OBS_VOXEL_FEATS}'] must be "
                f"({coords.shape[0]}, {cfg.sparse.in_channels}), got {tuple(feats.shape)}"
            )
        if coords.shape[0] and (int(coords[:, 0].min()) < 0 or int(coords[:, 0].max()) >= b):
            raise ValueError(
                f"{self.name}: voxel batch indices must lie in [0, {b}), got {coords[:, 0].unique().tolist()}"
            )
        if not torch.isfinite(feats).all():
            raise ValueError(f"{self.name}: batch['{OBS_VOXEL_FEATS}'] contains NaN/inf")

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        state = self.network_state(batch[OBS_STATE], batch)
        loss, metrics = self.model.compute_loss(batch, state, batch[ACTION], batch.get(ACTION_IS_PAD))
        return loss, {"loss": float(loss.detach()), **metrics}

    def generate_actions(self, obs: dict[str, Any]) -> Tensor:
        return self.model.generate(obs, self.network_state(obs[OBS_STATE], obs))

    @torch.no_grad()
    def predict_object_poses(self, obs: dict[str, Any]) -> Tensor:
        """(B, K, 4) the auxiliary head's estimate of the tracked objects' base-frame poses:
        x, y, z (m) and yaw (rad, modulo 2 pi / ``yaw_symmetry``; NaN for ``position_only``
        objects). For analysis: what the condition tokens say about the scene. Only for a policy
        trained with ``object_aux``."""
        head = getattr(self.model, "object_head", None)
        if head is None:
            raise ValueError(f"{self.name}: this policy has no object head (trained without object_aux)")
        self.validate_batch(obs, training=False)
        state = self.network_state(self.normalize(OBS_STATE, obs[OBS_STATE]), obs)
        f = head.read(self.model.condition(obs, state)[2]).float()
        aux = self.config.object_aux
        yaw = torch.atan2(f[..., 4], f[..., 3]) / aux.yaw_symmetry
        for i, name in enumerate(aux.names):
            if name in aux.position_only:  # never regressed
                yaw[..., i] = float("nan")
        return torch.cat([f[..., :3] * aux.position_scale, yaw[..., None]], -1)
