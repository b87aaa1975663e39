"""DSPv2's typed config. Defaults reproduce the paper (and the authors' code where the paper is silent)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dspv2.constants import OBS_OBJECT_POSES
from dspv2.models.dense_head import DenseHeadConfig
from dspv2.models.object_head import ObjectPoseConfig
from dspv2.models.qformer import QFormerConfig
from dspv2.models.readout import ReadoutConfig
from dspv2.models.sparse_encoder import SparseEncoderConfig
from dspv2.models.state_encoder import StateEncoderConfig
from dspv2.models.vision import VisionEncoderConfig
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import OptimizerPreset, PolicyConfig


def _paper_optimizer() -> OptimizerPreset:
    # authors: AdamW lr 3e-4, betas (0.95, 0.999), wd 1e-6, 2000 linear warm-up steps, cosine to 0
    return OptimizerPreset(lr=3e-4, betas=(0.95, 0.999), weight_decay=1e-6, warmup_steps=2000)


@PolicyConfig.register("dspv2")
@dataclass
class DSPv2Config(PolicyConfig):
    """DSPv2: one observation frame -> a whole-body action chunk of T = 16 steps.

    Inputs: ``images (B, V, 3, H, W)`` of the ``observation.views``, the head-camera voxels in the
    base frame (``voxel_coords`` / ``voxel_feats``), and ``state (B, D)`` (the chassis entries are
    not shown to the network). Output: ``(B, T, D)`` actions.

    Args:
        dim_model: the width shared by every module (paper: 512).
        vision: DINOv2 backbone and fine-tuning; ``image_size`` and ``num_views`` follow ``observation``.
        sparse: the sparse 3D encoder; ``max_tokens`` voxel tokens per sample (paper: 300).
        qformer: the 3D-queries-2D fusion (``num_queries`` follows ``sparse.max_tokens``).
        readout: ``detr`` (authors: one pooled token) or ``all_tokens`` (the head attends to all).
        state_encoder: 30 % masking in training, MLP to one token.
        head: the Dense Head (coarse-to-fine, ceil(log2 T) passes).
        object_aux: an auxiliary training loss (not in the paper; off by default): regress the tracked
            objects' base-frame poses from the condition tokens (:mod:`dspv2.models.object_head`).
        action_loss_weights: per-entry weights of the action MSE (not in the paper, which weighs every
            entry 1; empty by default), keyed by component (``chassis``) or feature entry
            (``chassis.dyaw``, :meth:`~dspv2.embodiment.FeatureLayout.entry_names`). The chassis entries
            are deltas that the robot integrates, so their errors compound where a pose's do not.
        vision_backbone: the DINOv2 architecture (``Dinov2Config.to_dict()``), recorded when the policy
            is first built so that a saved checkpoint is rebuilt offline, without the hub.
    """

    dim_model: int = 512
    vision: VisionEncoderConfig = field(default_factory=VisionEncoderConfig)
    sparse: SparseEncoderConfig = field(default_factory=SparseEncoderConfig)
    qformer: QFormerConfig = field(default_factory=QFormerConfig)
    readout: ReadoutConfig = field(default_factory=ReadoutConfig)
    state_encoder: StateEncoderConfig = field(default_factory=StateEncoderConfig)
    head: DenseHeadConfig = field(default_factory=DenseHeadConfig)
    optimizer: OptimizerPreset = field(default_factory=_paper_optimizer)
    object_aux: ObjectPoseConfig = field(default_factory=ObjectPoseConfig)
    action_loss_weights: dict[str, float] = field(default_factory=dict)
    vision_backbone: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        obs = self.observation
        if not obs.use_voxels or obs.pointcloud is None:
            raise ValueError("dspv2: observation.use_voxels must be true with a pointcloud config")
        if not obs.views:
            raise ValueError("dspv2: observation.views must name at least one RGB camera")
        if self.n_obs_steps != 1:
            raise ValueError(
                f"dspv2 uses one observation frame; n_obs_steps must be 1, got {self.n_obs_steps}"
            )
        if self.dim_model < 8:
            raise ValueError(f"dim_model must be >= 8, got {self.dim_model}")
        # one source of truth: sizes that must agree are derived, not repeated
        self.vision.image_size = tuple(obs.image_size)
        self.vision.num_views = len(obs.views)
        self.qformer.num_queries = self.sparse.max_tokens
        self.sparse.voxel_size = obs.pointcloud.voxel_size
        expected_channels = 6 if obs.voxel_colors else 3
        if self.sparse.in_channels != expected_channels:
            raise ValueError(
                f"sparse.in_channels={self.sparse.in_channels} but voxel features have {expected_channels} "
                f"channels (observation.voxel_colors={obs.voxel_colors})"
            )
        for name in ("qformer", "readout", "head"):
            getattr(self, name).check_dim(self.dim_model)
        if self.chunk_size < 2:
            raise ValueError("dspv2: chunk_size must be >= 2 (the Dense Head needs at least one pass)")
        try:
            self.action_loss_weight_vector()
        except (KeyError, ValueError) as err:
            raise ValueError(f"dspv2: action_loss_weights: {err}") from None

    def action_loss_weight_vector(self) -> list[float] | None:
        """One MSE weight per action feature entry, or None when ``action_loss_weights`` is empty."""
        if not self.action_loss_weights:
            return None
        return self.features.entry_weights(self.action_loss_weights)

    @property
    def training_targets(self) -> tuple[str, ...]:
        return (OBS_OBJECT_POSES,) if self.object_aux.enabled else ()


def paper_config(**overrides) -> DSPv2Config:
    """The paper's model: ViT-B/14 DINOv2 (LoRA) at 224 px, 4 views, width 512, 300 tokens, T = 16, 5 mm."""
    return DSPv2Config(**overrides)


def small_config(**overrides) -> DSPv2Config:
    """A CPU-sized DSPv2 that trains in minutes on 2 cores: a tiny random-init ViT at 84 px, width 128,
    2 cm voxels in three sparse stages, 64 tokens, shallow fusion and head.

    Measured on PickAndPlace (100 demos, 3000 steps; ``benchmarks/learning_curve.py``, docs/dspv2.md
    "The CPU configuration"), three choices differ from the paper's model:

    - ``readout.mode = "all_tokens"``: the head attends to every fused voxel token. With the authors'
      one-query DETR readout the trained policy's actions did not change when the scene did (the
      basket 1.7, 1.9 or 2.0 m away, all images black: the same chunk to 3 decimals), so it drove a
      fixed distance and grasped the air (0/20 pick).
    - ``state_encoder.dropout_prob = 0.5`` and no per-entry masking: the whole state is hidden in half
      the samples, so the policy cannot rely on proprioception alone.
    - ``normalization_quantiles = (0, 100)``: with 5/95 % quantiles the rare grasp-time orientations
      normalize to |z| of ~30.
    """
    obs = ObservationSpec(
        views=["head", "left_wrist", "right_wrist", "torso"],
        image_size=(84, 84),
        pointcloud=PointCloudConfig(voxel_size=0.02),
    )
    defaults = dict(
        dim_model=128,
        observation=obs,
        normalization_quantiles=(0.0, 100.0),
        vision=VisionEncoderConfig(
            pretrained=None, finetune="full", hidden_size=96, num_layers=3, num_heads=3, patch_size=14
        ),
        # 2 cm voxels, stride 2 per stage: the same 32 cm token cells as 1 cm with four stages, from
        # ~40 % of the voxels (84 px head depth has ~2 cm pixels at the table)
        sparse=SparseEncoderConfig(stem_channels=16, planes=(16, 32, 64), blocks=(1, 1, 1), max_tokens=64),
        qformer=QFormerConfig(num_layers=1, num_heads=4),
        readout=ReadoutConfig(mode="all_tokens", num_layers=0, num_heads=4),
        state_encoder=StateEncoderConfig(mask_prob=0.0, dropout_prob=0.5),
        head=DenseHeadConfig(num_layers=2, num_heads=4),
        optimizer=OptimizerPreset(lr=1e-3, betas=(0.95, 0.999), weight_decay=1e-6, warmup_steps=100),
    )
    defaults.update(overrides)
    return DSPv2Config(**defaults)
