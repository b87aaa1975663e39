"""WB-VIMA (BRS, Jiang et al. 2025): typed config with the reference defaults (baselines §3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.normalization import NormMode
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import OptimizerPreset, PolicyConfig


@dataclass
class BodyPart:
    """One stage of the autoregressive decoding: a name and the embodiment components it holds."""

    name: str
    components: list[str]

    def __post_init__(self) -> None:
        if not self.name or not self.components:
            raise ValueError(f"body part needs a name and at least one component, got {self!r}")


def _default_parts() -> list[BodyPart]:
    # WB-VIMA: mobile base -> torso -> arms. On the S1 the head is downstream of the torso and upstream
    # of nothing, so it joins the torso stage (reference §3.4 [decision]): 3 -> 7 + 7 -> 7 + 1 + 7 + 1.
    return [
        BodyPart("base", ["chassis"]),
        BodyPart("torso", ["torso", "head"]),
        BodyPart("arms", ["left_arm", "left_gripper", "right_arm", "right_gripper"]),
    ]


def _wbvima_observation() -> ObservationSpec:
    # head-camera coloured cloud in the base frame (xyz + rgb in [0, 1]), DSPv2's crop box, 4096
    # uniformly random points -- what DSPv2's own preprocessor fed its 3D baselines (reference §3.1)
    return ObservationSpec(
        views=[],
        pointcloud=PointCloudConfig(),
        use_voxels=False,
        num_points=4096,
        point_sampling="random",
        voxel_colors=True,
    )


def _wbvima_optimizer() -> OptimizerPreset:
    # AdamW 7e-4, weight decay 0.1 on the transformer's >= 2-D weights only (see optim_param_groups),
    # 1000 warm-up steps, cosine, gradient clip 1.0. BRS decays to 5e-6 (= lr / 140) at the end;
    # its warm-up starts at 5e-6, ours at 0. Betas: PyTorch's defaults.
    return OptimizerPreset(
        lr=7e-4,
        betas=(0.9, 0.999),
        weight_decay=0.1,
        warmup_steps=1000,
        grad_clip_norm=1.0,
        min_lr_ratio=5e-6 / 7e-4,
    )


def _wbvima_unet() -> UNetConfig:
    return UNetConfig(down_dims=(64, 128), kernel_size=5, n_groups=8, diffusion_step_embed_dim=128)


@PolicyConfig.register("wbvima")
@dataclass
class WBVIMAConfig(PolicyConfig):
    """WB-VIMA: coloured point cloud + proprioception -> causal transformer with read-out tokens ->
    one diffusion head per body part, decoded in order (base, torso + head, arms), each conditioned
    on the read-out and on the earlier parts' actions.

    Inputs: ``points (B, To, N, 6)`` (xyz metres in the base frame + rgb in [0, 1]) and
    ``state (B, To, D)``. Output ``(B, Tp, D)``: the chunk of the newest observation step, starting
    at the current frame, so ``select_action`` executes indices [0, Ta). In training every
    observation step predicts its own chunk: ``action`` carries To - 1 + Tp steps from frame
    t - (To - 1) and step o is supervised on ``action[:, o : o + Tp]``.

    Args:
        parts: the decoding order; every embodiment component must be in exactly one part.
        proprio_chassis: feed the state's chassis entries (the current step's base motion, like
            BRS's odometry velocity) into the proprioception token; False = hide them (DSPv2 data).
        dim_model / num_layers / num_heads / dropout: the GPT trunk (256, 2, 8, 0.1; post-LN, GeGLU
            MLP of ``mlp_ratio`` x width).
        max_positions: rows of the learned position table (512; ids 2t for observation tokens, 2t+1
            for the read-out token of step t).
        unet / diffusion: each part's head (64-128, k 5, dsed 128; epsilon, DDIM 16 steps).
        loss_reduction: ``sum_dims`` (BRS: MSE summed over dims and horizon, mean over samples and
            observation steps; the 16-d arms dominate) or ``mean``.

    Training recipe: no EMA (BRS has none), batch 256.
    """

    recommended_ema_decay: ClassVar[float | None] = None

    n_obs_steps: int = 2
    chunk_size: int = 8  # WB-VIMA: Ta = Tp = 8 per observation step
    n_action_steps: int = 8
    # BRS maps fixed physical limits to [-1, 1]; here the data's full min/max (clip_sample clamps to [-1, 1])
    normalization: NormMode = "min_max_11"
    normalization_quantiles: tuple[float, float] = (0.0, 100.0)
    observation: ObservationSpec = field(default_factory=_wbvima_observation)
    parts: list[BodyPart] = field(default_factory=_default_parts)
    proprio_chassis: bool = False
    point_normalization: Literal["crop_box", "none"] = "crop_box"
    dim_model: int = 256
    num_layers: int = 2
    num_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    max_positions: int = 512
    unet: UNetConfig = field(default_factory=_wbvima_unet)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    loss_reduction: Literal["sum_dims", "mean"] = "sum_dims"
    optimizer: OptimizerPreset = field(default_factory=_wbvima_optimizer)

    @property
    def action_start(self) -> int:
        """The executed chunk is the newest step's, which starts at the current frame."""
        return 0

    @property
    def action_window(self) -> tuple[int, int]:
        """Every observation step's chunk: frames t - (To - 1) .. t + Tp - 1."""
        return -(self.n_obs_steps - 1), self.n_obs_steps - 1 + self.chunk_size

    def __post_init__(self) -> None:
        super().__post_init__()
        obs = self.observation
        if obs.views or obs.use_voxels or not obs.num_points:
            raise ValueError(
                "wbvima consumes only points: set observation.views=[], use_voxels=false and num_points"
            )
        if not obs.voxel_colors:
            raise ValueError("wbvima uses coloured points (xyz + rgb): set observation.voxel_colors=true")
        names = self.embodiment.component_names
        seen: dict[str, str] = {}
        for part in self.parts:
            for comp in part.components:
                if comp not in names:
                    raise ValueError(f"wbvima: part {part.name!r} names {comp!r}, not a component of {names}")
                if comp in seen:
                    raise ValueError(
                        f"wbvima: component {comp!r} is in parts {seen[comp]!r} and {part.name!r}"
                    )
                seen[comp] = part.name
        missing = [n for n in names if n not in seen]
        if missing:
            raise ValueError(f"wbvima: components {missing} are in no part; parts must cover {names}")
        if len({p.name for p in self.parts}) != len(self.parts):
            raise ValueError(f"wbvima: duplicate part names {[p.name for p in self.parts]}")
        if self.dim_model < 1 or self.dim_model % self.num_heads:
            raise ValueError(f"wbvima: num_heads={self.num_heads} must divide dim_model={self.dim_model}")
        if self.num_layers < 1 or self.mlp_ratio < 1:
            raise ValueError("wbvima: num_layers and mlp_ratio must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"wbvima: dropout must be in [0, 1), got {self.dropout}")
        if self.max_positions < 2 * self.n_obs_steps:
            raise ValueError(f"wbvima: max_positions must be >= 2 * n_obs_steps = {2 * self.n_obs_steps}")
        if self.normalization != "min_max_11" and self.diffusion.clip_sample:
            raise ValueError("wbvima: diffusion.clip_sample clamps to [-1, 1]; use normalization=min_max_11")
        self.unet.check_horizon(self.chunk_size)

    @property
    def num_parts(self) -> int:
        return len(self.parts)


def paper_config(**overrides) -> WBVIMAConfig:
    """WB-VIMA as in brs-algo adapted to the S1: 4096 coloured points, 2-layer GPT, 3 x 16 DDIM steps."""
    return WBVIMAConfig(**overrides)


def small_config(**overrides) -> WBVIMAConfig:
    """Reference §4 WB-VIMA-smoke: 1024 random points, unchanged tokenisers, trunk and heads."""
    obs = _wbvima_observation()
    obs.num_points = 1024
    defaults = dict(observation=obs)
    defaults.update(overrides)
    return WBVIMAConfig(**defaults)
