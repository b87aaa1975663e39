"""3D Diffusion Policy (Ze et al. 2024): typed config with the reference defaults (baselines §2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.normalization import NormMode
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import OptimizerPreset, PolicyConfig


def _dp3_observation() -> ObservationSpec:
    # head-camera cloud in the base frame, DSPv2's crop box, FPS to 1024 xyz points (DP3 real-robot
    # count; reference §2.1 [decision]); no images, no voxels
    return ObservationSpec(
        views=[],
        pointcloud=PointCloudConfig(),
        use_voxels=False,
        num_points=1024,
        point_sampling="fps",
        voxel_colors=False,
    )


def _dp3_optimizer() -> OptimizerPreset:
    return OptimizerPreset(lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6, warmup_steps=500)


def _dp3_unet() -> UNetConfig:
    # DP3's default head (255 M); Simple-DP3 is down_dims (128, 256, 384), blocks_per_level 1, mid_blocks 1
    return UNetConfig(down_dims=(512, 1024, 2048))


def _dp3_diffusion() -> DiffusionConfig:
    # DP3 regresses the clean chunk ("sample" prediction) and samples with 10 DDIM steps
    return DiffusionConfig(prediction_type="sample", sampler="ddim", num_inference_steps=10)


@PolicyConfig.register("dp3")
@dataclass
class DP3Config(PolicyConfig):
    """DP3: To frames of an xyz point cloud + state -> a chunk of Tp actions by DDIM denoising.

    Inputs: ``points (B, To, N, 3)`` in the base frame (metres) and ``state (B, To, D)`` (chassis
    entries dropped). Output ``(B, Tp, D)``; the chunk starts at the oldest observed frame.

    Args:
        point_normalization: ``crop_box`` maps xyz to [-1, 1] with the observation's crop box (DP3
            maps points with the dataset's per-channel min/max; after cropping both are the box up
            to the empty margins); ``none`` feeds metres.
        point_channels: widths of the shared per-point MLP (3 -> 64 -> 128 -> 256, LayerNorm + ReLU).
        encoder_dim: the point feature after max pooling and Linear + LayerNorm (64).
        state_hidden / state_dim_out: the state MLP (D -> 64 -> ReLU -> 64).
        unet: the denoiser (DP3 default 512-1024-2048, k 5, 8 groups, dsed 128, FiLM in every block).
        diffusion: 100 training steps, cosine schedule, sample prediction, DDIM 10 steps.

    Training recipe: EMA on (``ema.enabled=true ema.decay=0.9999``), batch 128.
    """

    recommended_ema_decay: ClassVar[float | None] = 0.9999

    n_obs_steps: int = 2
    chunk_size: int = 16  # DP3 repo's current Tp; its paper's sim runs used 4 / 2 / 3
    n_action_steps: int = 8
    normalization: NormMode = "min_max_11"
    normalization_quantiles: tuple[float, float] = (0.0, 100.0)
    observation: ObservationSpec = field(default_factory=_dp3_observation)
    point_normalization: Literal["crop_box", "none"] = "crop_box"
    point_channels: tuple[int, ...] = (64, 128, 256)
    encoder_dim: int = 64
    state_hidden: int = 64
    state_dim_out: int = 64
    unet: UNetConfig = field(default_factory=_dp3_unet)
    diffusion: DiffusionConfig = field(default_factory=_dp3_diffusion)
    optimizer: OptimizerPreset = field(default_factory=_dp3_optimizer)

    def __post_init__(self) -> None:
        super().__post_init__()
        obs = self.observation
        if obs.views or obs.use_voxels or not obs.num_points:
            raise ValueError(
                "dp3 consumes only points: set observation.views=[], use_voxels=false and num_points"
            )
        if obs.voxel_colors:
            raise ValueError("dp3 uses xyz only (observation.voxel_colors=false)")
        self.point_channels = tuple(int(c) for c in self.point_channels)
        if not self.point_channels or min(self.point_channels) < 1:
            raise ValueError(f"dp3: point_channels must be positive widths, got {self.point_channels}")
        if min(self.encoder_dim, self.state_hidden, self.state_dim_out) < 1:
            raise ValueError("dp3: encoder_dim, state_hidden and state_dim_out must be >= 1")
        if self.normalization != "min_max_11" and self.diffusion.clip_sample:
            raise ValueError("dp3: diffusion.clip_sample clamps to [-1, 1]; use normalization=min_max_11")
        self.unet.check_horizon(self.chunk_size)


def paper_config(**overrides) -> DP3Config:
    """DP3 default: 1024 FPS points, full UNet (255 M), sample prediction, DDIM 10."""
    return DP3Config(**overrides)


def small_config(**overrides) -> DP3Config:
    """Reference §4 DP3-smoke: 512 FPS points, unchanged encoder, Simple-DP3 UNet (128-256-384, 1 block)."""
    obs = _dp3_observation()
    obs.num_points = 512
    defaults = dict(
        observation=obs,
        unet=UNetConfig(down_dims=(128, 256, 384), blocks_per_level=1, mid_blocks=1),
    )
    defaults.update(overrides)
    return DP3Config(**defaults)
