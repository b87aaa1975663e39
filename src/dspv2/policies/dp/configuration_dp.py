"""Diffusion Policy (Chi et al. 2023), CNN variant: typed config with the reference defaults.

Defaults follow the DP real-robot "hybrid" configuration adapted to the DSPv2 data (baselines
reference §1); every deviation is noted where the field is defined.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.models.resnet import Pooling
from dspv2.normalization import NormMode
from dspv2.observation import ObservationSpec
from dspv2.policies.base import OptimizerPreset, PolicyConfig

DEFAULT_VIEWS = ["head", "left_wrist", "right_wrist", "torso"]


def _dp_observation() -> ObservationSpec:
    # Astribot frames are 1280x720: resized to 180x320 (keeps 16:9) and randomly cropped to 162x288
    # (90 %, DP's crop ratio) -- reference §1.2 [decision]. Image-only: no point cloud.
    return ObservationSpec(
        views=list(DEFAULT_VIEWS), image_size=(180, 320), pointcloud=None, use_voxels=False, num_points=None
    )


def _dp_optimizer() -> OptimizerPreset:
    # DP & DP3: AdamW 1e-4, betas (0.95, 0.999), wd 1e-6, 500 warm-up steps, cosine to 0, no clipping
    return OptimizerPreset(lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6, warmup_steps=500)


@PolicyConfig.register("dp")
@dataclass
class DPConfig(PolicyConfig):
    """Diffusion Policy: To frames of V RGB views + state -> a chunk of Tp actions by DDIM denoising.

    Inputs: ``images (B, To, V, 3, H, W)`` (uint8 or float in [0, 1]) and ``state (B, To, D)``
    (chassis entries dropped). Output: ``(B, Tp, D)``; the chunk starts at the oldest observed
    frame, so ``select_action`` executes indices [To - 1, To - 1 + Ta).

    Args:
        crop_shape: (h, w) random crop in training, centre crop at inference (None = no crop).
        pooling: ``spatial_softmax`` (DP paper / robomimic, 64-d per view) or ``avg`` (DP's
            "image" variant: global average pooling, 512-d per view).
        num_keypoints: spatial-softmax keypoints (32 -> 64 numbers).
        image_feature_dim: per-view feature after the spatial softmax (64; ``avg`` keeps all 512).
        share_image_encoder: one ResNet for all views (False: one per camera, as DP).
        unet: the denoiser (DP real-robot hybrid: 256, 512, 1024, k 5, 8 groups, dsed 128).
        diffusion: 100 DDPM training steps, cosine schedule, epsilon target, DDIM sampling with
            16 steps (the DP real-robot eval script's override of its config's 8).

    Training recipe: EMA on (``ema.enabled=true ema.decay=0.9999``: the trainer's EMA uses DP's
    power-0.75 warm-up, see :attr:`recommended_ema_decay`), no image augmentation besides the crop
    (``image_augmentation=False`` switches the dataset's batch augmentation off); batch 64.
    """

    recommended_ema_decay: ClassVar[float | None] = 0.9999

    # --- input / output structure (DP: To 2, Tp 16, Ta 8)
    n_obs_steps: int = 2
    chunk_size: int = 16
    n_action_steps: int = 8
    # DP maps state and action to [-1, 1] with the full dataset min/max ("limits"); with clip_sample
    # percentile bounds would clip the tails at sampling time (reference §0.1).
    normalization: NormMode = "min_max_11"
    normalization_quantiles: tuple[float, float] = (0.0, 100.0)
    image_augmentation: bool = False  # DP's only image augmentation is its random crop
    observation: ObservationSpec = field(default_factory=_dp_observation)
    # --- architecture
    crop_shape: tuple[int, int] | None = (162, 288)
    pooling: Pooling = "spatial_softmax"
    num_keypoints: int = 32
    image_feature_dim: int = 64
    share_image_encoder: bool = False
    unet: UNetConfig = field(default_factory=UNetConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    # --- training preset
    optimizer: OptimizerPreset = field(default_factory=_dp_optimizer)

    def __post_init__(self) -> None:
        super().__post_init__()
        obs = self.observation
        if not obs.views:
            raise ValueError("dp: observation.views must name at least one RGB camera")
        if obs.use_voxels or obs.num_points:
            raise ValueError("dp is image-only: set observation.use_voxels=false and num_points=null")
        if self.crop_shape is not None:
            self.crop_shape = (int(self.crop_shape[0]), int(self.crop_shape[1]))
            h, w = self.crop_shape
            H, W = obs.image_size
            if not (1 <= h <= H and 1 <= w <= W):
                raise ValueError(
                    f"dp: crop_shape {self.crop_shape} must fit inside observation.image_size {(H, W)}"
                )
        if self.pooling not in ("spatial_softmax", "avg"):
            raise ValueError(f"dp: pooling must be spatial_softmax or avg, got {self.pooling!r}")
        if self.pooling == "spatial_softmax" and min(self.crop) <= 32:
            # ResNet-18 downsamples by 32: a 1-pixel feature map puts every keypoint at the same place
            raise ValueError(
                f"dp: spatial-softmax pooling needs crops larger than 32 px (got {self.crop}): the ResNet "
                "feature map would be 1x1 and the keypoints constant; use larger images or pooling=avg"
            )
        if self.num_keypoints < 1 or self.image_feature_dim < 1:
            raise ValueError("dp: num_keypoints and image_feature_dim must be >= 1")
        if self.normalization != "min_max_11" and self.diffusion.clip_sample:
            raise ValueError("dp: diffusion.clip_sample clamps to [-1, 1]; use normalization=min_max_11")
        self.unet.check_horizon(self.chunk_size)

    @property
    def crop(self) -> tuple[int, int]:
        return self.crop_shape if self.crop_shape is not None else tuple(self.observation.image_size)


def paper_config(**overrides) -> DPConfig:
    """DP as the reference configures it for the DSPv2 robot: 4 views 180x320 -> 162x288, UNet 71 M."""
    return DPConfig(**overrides)


def small_config(**overrides) -> DPConfig:
    """Reference §4 DP-smoke: same encoder, 84x84 -> 76x76 crops (DP's sim size), UNet 64-128-256, dsed 64."""
    defaults = dict(
        observation=ObservationSpec(
            views=list(DEFAULT_VIEWS), image_size=(84, 84), pointcloud=None, use_voxels=False, num_points=None
        ),
        crop_shape=(76, 76),
        unet=UNetConfig(down_dims=(64, 128, 256), diffusion_step_embed_dim=64),
    )
    defaults.update(overrides)
    return DPConfig(**defaults)
