"""Auxiliary object-pose head: a training-only signal that makes the observation tokens carry where
the task's objects are.

Not in the paper. On PickAndPlace a policy given the basket's true pose (an MLP on state + pose)
picks 10/10, while DSPv2 trained end to end on the same demonstrations, whose sparse encoder alone can
regress the basket to ~1.5 cm at grasp range, places its hands several centimetres off: the
scene's geometry is lost between the encoder and the actions. Here a few learned queries (one per
tracked object) attend over the condition tokens the Dense Head sees and regress each object's pose
in the robot's base frame (position and yaw), supervised by the simulator's ground truth
(``extras/object_pose_<name>`` of simulated episodes). The head is unused at inference; the policy's
inputs and outputs are unchanged.

Target features per object: position / ``position_scale`` (3) and (cos, sin) of ``yaw_symmetry`` x yaw
(2): a basket looks the same turned by 180 degrees, so its yaw is learned modulo pi with symmetry 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dspv2.geometry import quat_to_yaw

POSE_DIM = 7  # xyz + quaternion xyzw, base frame
FEATURE_DIM = 5  # xyz / scale, cos(k yaw), sin(k yaw)


@dataclass
class ObjectPoseConfig:
    """Which objects' base-frame poses the auxiliary head regresses, and how much that loss weighs.

    Args:
        names: tracked objects (the simulator's body names, e.g. ``["basket"]``); the cache must hold
            their per-frame poses (``dspv2 preprocess`` copies ``extras/object_pose_<name>``).
        weight: weight of the auxiliary loss beside the action loss (0 = off, no head is built).
        yaw_symmetry: the objects' yaw symmetry order (2: the same after a half turn).
        position_scale: metres per unit of the position target.
        as_condition: also hand the Dense Head the objects' pooled tokens as extra condition tokens
            (one per object, between the scene tokens and the state token), so that the head can read
            the supervised estimate directly instead of only sharing the tokens it was read from.
        position_only: objects among ``names`` whose yaw is not regressed (a round goal mat: its yaw
            in the base frame is only the robot's heading in the world, which nothing in view shows).
        visible_only: objects among ``names`` supervised only on frames whose head cloud shows them:
            at least ``visible_min_voxels`` input voxels within ``visible_radius`` m of the object's
            centre. An object out of every camera (PickAndPlace's mat during the whole pick) has a
            pose no frame can tell; regressing it anyway adds a loss no network can lower, whose
            gradient is noise in the tokens the actions are read from.
        visible_radius / visible_min_voxels: what counts as in view (see ``visible_only``).
        detached: objects among ``names`` whose loss trains only this head, not the shared tokens it
            reads: their estimate is pooled a second time from gradient-stopped tokens for the loss.
            The forward values (and, with ``as_condition``, the condition tokens and the gradient the
            action loss sends through them) are unchanged. For an object whose regression competes
            with the actions for the tokens (PickAndPlace's mat cost picks in every recipe that
            supervised it): the head learns to read it from tokens shaped by the actions alone.

    Each object's loss is the mean over its supervised terms (and frames), and the objects' losses
    add: a second object adds its own loss and takes no weight from the first.
    """

    names: tuple[str, ...] = ()
    weight: float = 0.0
    yaw_symmetry: int = 1
    position_scale: float = 0.5
    as_condition: bool = False
    position_only: tuple[str, ...] = ()
    visible_only: tuple[str, ...] = ()
    visible_radius: float = 0.3
    visible_min_voxels: int = 10
    detached: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        self.position_only = tuple(self.position_only)
        self.visible_only = tuple(self.visible_only)
        self.detached = tuple(self.detached)
        for field_name in ("position_only", "visible_only", "detached"):
            unknown = [n for n in getattr(self, field_name) if n not in self.names]
            if unknown:
                raise ValueError(
                    f"object_aux.{field_name} {unknown} are not in object_aux.names {list(self.names)}"
                )
        if not self.visible_radius > 0:
            raise ValueError(f"object_aux.visible_radius must be > 0 (metres), got {self.visible_radius}")
        if self.visible_min_voxels < 1:
            raise ValueError(f"object_aux.visible_min_voxels must be >= 1, got {self.visible_min_voxels}")
        if self.weight < 0:
            raise ValueError(f"object_aux.weight must be >= 0, got {self.weight}")
        if self.weight > 0 and not self.names:
            raise ValueError("object_aux.weight > 0 needs object_aux.names (the objects to regress)")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"object_aux.names has duplicates: {list(self.names)}")
        if self.yaw_symmetry < 1:
            raise ValueError(f"object_aux.yaw_symmetry must be >= 1, got {self.yaw_symmetry}")
        if self.position_scale <= 0:
            raise ValueError(f"object_aux.position_scale must be > 0, got {self.position_scale}")

    @property
    def enabled(self) -> bool:
        return self.weight > 0


def object_pose_features(poses: Tensor, yaw_symmetry: int, position_scale: float) -> Tensor:
    """(..., 7) base-frame poses (xyz, quaternion xyzw) -> (..., 5) regression targets."""
    if poses.shape[-1] != POSE_DIM:
        raise ValueError(
            f"object poses must be (..., {POSE_DIM}) [xyz, qx, qy, qz, qw], got {tuple(poses.shape)}"
        )
    k = yaw_symmetry * quat_to_yaw(poses[..., 3:])
    xyz = poses[..., :3]
    return torch.cat([xyz / position_scale, torch.cos(k)[..., None], torch.sin(k)[..., None]], -1)


def visible_objects(
    voxel_batch: Tensor, voxel_xyz: Tensor, centres: Tensor, radius: float, min_voxels: int
) -> Tensor:
    """Which objects each frame's cloud shows: voxel_batch (M,) sample index, voxel_xyz (M, 3) base
    frame (m), centres (B, n, 3) -> (B, n) bool, True where at least ``min_voxels`` voxels lie within
    ``radius`` of the object's centre."""
    near = (voxel_xyz[:, None, :] - centres[voxel_batch.long()]).norm(dim=-1) < radius  # (M, n)
    counts = centres.new_zeros(centres.shape[:2]).index_add_(0, voxel_batch.long(), near.to(centres.dtype))
    return counts >= min_voxels


class ObjectPoseHead(nn.Module):
    """One learned query per object attends over the condition tokens; an MLP reads out its pose."""

    def __init__(self, dim: int, cfg: ObjectPoseConfig, num_heads: int = 4) -> None:
        super().__init__()
        self.cfg = cfg
        heads = num_heads if dim % num_heads == 0 else 1
        self.queries = nn.Parameter(torch.randn(1, len(cfg.names), dim) * 0.02)
        self.attend = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, FEATURE_DIM))
        # which target terms are supervised: all but the (cos, sin) yaw of ``position_only`` objects
        weight = torch.ones(len(cfg.names), FEATURE_DIM)
        weight[[i for i, n in enumerate(cfg.names) if n in cfg.position_only], 3:] = 0
        self.register_buffer("term_weight", weight, persistent=False)

    def pool(self, tokens: Tensor, padding_mask: Tensor | None) -> Tensor:
        """tokens (B, K, D), padding_mask (B, K) True = padding -> one token per object (B, n, D)."""
        q = self.queries.expand(tokens.shape[0], -1, -1)
        pooled, _ = self.attend(q, tokens, tokens, key_padding_mask=padding_mask, need_weights=False)
        return self.norm(pooled + q)

    def pool_for_loss(self, tokens: Tensor, padding_mask: Tensor | None, pooled: Tensor) -> Tensor:
        """The object tokens the loss reads: ``pooled`` (from :meth:`pool` on the same tokens), with
        the ``detached`` objects' rows pooled again from gradient-stopped tokens (equal values)."""
        if not self.cfg.detached:
            return pooled
        stopped = self.pool(tokens.detach(), padding_mask)
        rows = torch.tensor([n in self.cfg.detached for n in self.cfg.names], device=pooled.device)
        return torch.where(rows[None, :, None], stopped, pooled)

    def read(self, objects: Tensor) -> Tensor:
        """Object tokens (B, n, D) -> target features (B, n, 5)."""
        return self.out(objects)

    def forward(self, tokens: Tensor, padding_mask: Tensor | None) -> Tensor:
        """tokens (B, K, D), padding_mask (B, K) True = padding -> (B, n, 5)."""
        return self.read(self.pool(tokens, padding_mask))

    def loss(
        self, objects: Tensor, poses: Tensor, supervised: Tensor | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """Per object the MSE of its token's read-out against its target features (mean over its
        supervised terms and over the batch), summed over the objects; the position error in cm over
        the supervised (frame, object) pairs for the training log. ``supervised`` (B, n) bool: which
        frames supervise which object (None = all; see ``visible_only``)."""
        want = (objects.shape[0], len(self.cfg.names), POSE_DIM)
        if tuple(poses.shape) != want:
            raise ValueError(
                f"object poses must be {want} (objects {list(self.cfg.names)}), got {tuple(poses.shape)}"
            )
        if supervised is not None and tuple(supervised.shape) != want[:2]:
            raise ValueError(
                f"supervised must be {want[:2]} (frames, objects), got {tuple(supervised.shape)}"
            )
        target = object_pose_features(poses.float(), self.cfg.yaw_symmetry, self.cfg.position_scale)
        pred = self.read(objects)
        frames = torch.ones(want[:2], device=pred.device) if supervised is None else supervised.to(pred.dtype)
        sq = (pred - target) ** 2 * self.term_weight * frames[..., None]  # (B, n, 5)
        loss = (sq.sum((0, 2)) / (self.term_weight.sum(1) * pred.shape[0])).sum()
        err = (pred[..., :3] - target[..., :3]).detach().norm(dim=-1) * self.cfg.position_scale * 100
        n_supervised = frames.sum()
        metrics = {
            "object_loss": float(loss.detach()),
            "object_error_cm": float((err * frames).sum() / n_supervised.clamp(min=1)),
        }
        if self.cfg.visible_only:
            metrics["object_supervised_frac"] = float(n_supervised / frames.numel())
        return loss, metrics
