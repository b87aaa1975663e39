"""The policy API every method implements, modelled on LeRobot's ``PreTrainedPolicy``.

- ``forward(batch) -> (loss, metrics)`` for training; ``batch`` is in robot units.
- ``predict_action_chunk(obs) -> (B, T, D)`` in robot units, quaternions normalized (w >= 0);
  inside, the network sees state/action features with a continuous rotation representation.
- ``select_action(obs) -> (B, D)`` pops from an internal queue refilled one chunk at a time.
- ``reset()`` clears the queue at the start of an episode.
- ``precision="fp32" | "bf16"`` (per call, or ``policy.inference_precision`` for every call): bf16
  runs a cached bfloat16 copy of the network (:mod:`dspv2.policies.precision`); fp32 is the reference.
- ``save_pretrained(dir)`` / ``from_pretrained(dir)``: ``config.json`` (the full typed config),
  ``model.safetensors`` and ``normalization.json``; loading is strict.

Normalization lives inside the policy (its statistics are saved with the weights), so a
checkpoint cannot silently be paired with the wrong statistics.
"""

from __future__ import annotations

import abc
import copy
import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from safetensors.torch import load_model, save_model
from torch import nn

from dspv2.configs import ChoiceRegistry, ConfigError, from_dict, to_dict
from dspv2.constants import (
    ACTION,
    CONFIG_NAME,
    NORMALIZATION_NAME,
    OBS_IMAGES,
    OBS_ODOMETRY,
    OBS_POINTS,
    OBS_STATE,
    OBS_VOXEL_COORDS,
    OBS_VOXEL_FEATS,
    WEIGHTS_NAME,
)
from dspv2.embodiment import Embodiment, FeatureLayout, RotationEncoding, get_embodiment
from dspv2.models.fast_linear import pack_linears
from dspv2.normalization import NormalizationStats, Normalizer, NormMode
from dspv2.observation import ObservationSpec
from dspv2.policies.precision import Precision, check_precision, network_precision

# the entries :func:`odometry_features` makes of the base's pose since the episode start
ODOMETRY_FEATURES = ("odometry.x", "odometry.y", "odometry.cos_yaw", "odometry.sin_yaw")


def odometry_features(odometry: torch.Tensor) -> torch.Tensor:
    """(..., 3) x, y (m), yaw (rad) since the episode start -> (..., 4) x, y, cos yaw, sin yaw.

    Continuous in the yaw; the metres are used as they are (a base drives one or two metres in an
    episode of these tasks, the scale of the normalized state), so no statistics are needed for it.
    """
    yaw = odometry[..., 2:3]
    return torch.cat([odometry[..., :2], torch.cos(yaw), torch.sin(yaw)], -1)


@dataclass
class OptimizerPreset:
    """A method's default optimizer and schedule (the trainer uses it unless told otherwise).

    The learning rate warms up linearly from 0 over ``warmup_steps``, then (``cosine``) follows a
    half cosine down to ``min_lr_ratio * lr`` at the last step.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    schedule: Literal["cosine", "constant"] = "cosine"
    grad_clip_norm: float | None = None
    min_lr_ratio: float = 0.0

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"optimizer.lr must be > 0, got {self.lr}")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError("optimizer.weight_decay and warmup_steps must be >= 0")
        if not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optimizer.betas must lie in [0, 1), got {self.betas}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"optimizer.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass
class PolicyConfig(ChoiceRegistry):
    """Fields shared by every method. Subclasses register with ``@PolicyConfig.register(name)``.

    Args:
        embodiment: the action/state layout (a preset name in YAML, e.g. ``embodiment: s1``).
        chunk_size: T (Tp), the number of actions predicted per inference.
        n_action_steps: Ta, how many of them ``select_action`` executes before predicting again.
        n_obs_steps: To, observation frames per inference (1 for DSPv2). With To > 1 observation
            tensors carry a time axis after the batch axis, e.g. ``state (B, To, D)``, and the chunk
            starts at the oldest observed frame (Diffusion Policy's convention), so the executed
            slice is ``[To - 1, To - 1 + Ta)``.
        rotation: how a pose's orientation is represented inside the policy (what is normalized and
            regressed): ``rot6d``, the continuous 6-D representation, or ``quat``, the standardized
            quaternion (the authors' choice; discontinuous where w = 0). Inputs and outputs are
            always robot vectors with xyzw quaternions (:class:`~dspv2.embodiment.FeatureLayout`).
        normalization: how state and action are mapped before the network.
        normalization_quantiles: the per-dimension percentiles mapped to the ends of that range
            (authors: 5 / 95; diffusion heads that clip samples to [-1, 1] may prefer 0 / 100).
        image_augmentation: whether the dataset's batch image augmentation applies to this method
            (Diffusion Policy does its own random crop and nothing else).
        observation: which cameras, image size, point cloud settings the method consumes; the same
            spec drives the training cache reader and live inference, and is saved with the weights.
        optimizer: the method's training preset.
        action_positions: ``absolute`` (the paper: each pose component's position in the base
            frame) or ``relative``: the network regresses each position in the chunk minus the
            current state's position of that component; orientations, grippers and chassis deltas
            are unchanged, inputs and outputs stay absolute robot vectors. Zero then means "stay
            where you are", and the normalization range is the motion over one chunk (centimetres)
            instead of the workspace (a metre): openpi's delta actions, UMI's relative trajectories.
    """

    embodiment: Embodiment = field(default_factory=lambda: get_embodiment("s1"))
    chunk_size: int = 16
    n_action_steps: int = 16
    n_obs_steps: int = 1
    rotation: RotationEncoding = "rot6d"
    normalization: NormMode = "min_max_01"
    normalization_quantiles: tuple[float, float] = (5.0, 95.0)
    image_augmentation: bool = True
    observation: ObservationSpec = field(default_factory=ObservationSpec)
    optimizer: OptimizerPreset = field(default_factory=OptimizerPreset)
    action_positions: Literal["absolute", "relative"] = "absolute"

    def __post_init__(self) -> None:
        if self.action_positions not in ("absolute", "relative"):
            raise ValueError(
                f"action_positions must be 'absolute' or 'relative', got {self.action_positions!r}"
            )
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        self.features  # noqa: B018  (validates ``rotation``)
        lo, hi = self.normalization_quantiles
        if not 0 <= lo < hi <= 100:
            raise ValueError(f"normalization_quantiles must satisfy 0 <= lo < hi <= 100, got {(lo, hi)}")
        limit = self.chunk_size - self.first_executed
        if not 1 <= self.n_action_steps <= limit:
            raise ValueError(
                f"n_action_steps must be in [1, chunk_size - (n_obs_steps - 1) = {limit}], "
                f"got {self.n_action_steps}"
            )

    @property
    def first_executed(self) -> int:
        """Index of the current step inside a predicted chunk."""
        return -self.action_start

    @property
    def action_start(self) -> int:
        """Offset of the chunk's first action relative to the current frame (<= 0)."""
        return -(self.n_obs_steps - 1)

    @property
    def action_window(self) -> tuple[int, int]:
        """(start offset, length) of the ``action`` a training sample carries. Default: the chunk.

        A method whose every observation step predicts its own chunk (WB-VIMA) asks for
        ``(-(To - 1), To - 1 + T)`` and slices per step itself.
        """
        return self.action_start, self.chunk_size

    @classmethod
    def choice(cls, name: str) -> type:
        import dspv2.policies  # noqa: F401  (registers the built-in methods before lookup)

        return super().choice(name)

    @property
    def action_dim(self) -> int:
        return self.embodiment.dim

    @property
    def features(self) -> FeatureLayout:
        """The layout of the vectors the network normalizes and regresses (see ``rotation``)."""
        return FeatureLayout(self.embodiment, self.rotation)

    @property
    def input_keys(self) -> tuple[str, ...]:
        """The observation keys the policy consumes (and the dataset must provide)."""
        keys = [OBS_STATE]
        if self.observation.views:
            keys.append(OBS_IMAGES)
        if self.observation.use_voxels:
            keys += [OBS_VOXEL_COORDS, OBS_VOXEL_FEATS]
        if self.observation.num_points:
            keys.append(OBS_POINTS)
        if self.observation.odometry:
            keys.append(OBS_ODOMETRY)
        return tuple(keys)

    @property
    def training_targets(self) -> tuple[str, ...]:
        """Extra keys the dataset provides in training only (auxiliary targets; none by default)."""
        return ()


class Policy(nn.Module, abc.ABC):
    """Base class: normalization, queueing, validation, save/load. Subclasses implement the network.

    Subclasses set ``name`` and ``config_class`` and implement ``compute_loss(batch)`` and
    ``generate_actions(obs)`` on *normalized* data; this class handles the units.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    _registry: ClassVar[dict[str, type[Policy]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.name:
            Policy._registry[cls.name] = cls

    def __init__(self, config: PolicyConfig, stats: NormalizationStats | None = None) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config)}")
        config = copy.deepcopy(config)  # the policy owns its config (it may record facts into it)
        self.config = config
        self.embodiment = config.embodiment
        self.features = config.features  # the network's side of state and action
        dim = self.features.dim
        if stats is None:
            stats = NormalizationStats.identity({OBS_STATE: dim, ACTION: dim})
        for key in (OBS_STATE, ACTION):
            if key not in stats.features:
                raise KeyError(f"normalization statistics lack {key!r}; have {sorted(stats.features)}")
            if stats.features[key].dim != dim:
                raise ValueError(
                    f"normalization statistics for {key!r} have {stats.features[key].dim} dims, but "
                    f"embodiment {self.embodiment.name!r} with rotation={config.rotation!r} has {dim} "
                    "feature dims (statistics are computed on FeatureLayout.encode(vectors))"
                )
        self.stats = stats
        self.normalizers = nn.ModuleDict(
            {k: Normalizer(stats.features[k], config.normalization) for k in (OBS_STATE, ACTION)}
        )
        self._state_index = torch.tensor(self.features.state_indices(), dtype=torch.long)
        self._queue: deque[torch.Tensor] = deque()
        self._obs_history: deque[dict[str, Any]] = deque(maxlen=config.n_obs_steps)
        self._inference_precision = "fp32"
        self._linears_packed = False

    # ------------------------------------------------------------------ subclass hooks
    @abc.abstractmethod
    def compute_loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss on a batch whose ``state`` and ``action`` are already normalized."""

    @abc.abstractmethod
    def generate_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        """Normalized action chunk (B, T, D) from an observation whose state is normalized."""

    # ------------------------------------------------------------------ API
    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        return torch.device("cpu")

    def policy_state(self, state_normalized: torch.Tensor) -> torch.Tensor:
        """The entries of the normalized state features the network sees (the chassis is excluded);
        :meth:`network_state` adds the odometry where the policy reads it."""
        return state_normalized.index_select(-1, self._state_index.to(state_normalized.device))

    @property
    def network_state_names(self) -> list[str]:
        """Names of the entries of :meth:`network_state`, in order."""
        names = self.features.entry_names()
        odometry = list(ODOMETRY_FEATURES) if self.config.observation.odometry else []
        return [names[i] for i in self._state_index.tolist()] + odometry

    def network_state(self, state_normalized: torch.Tensor, obs: dict[str, Any]) -> torch.Tensor:
        """The state vector the network reads (..., S): :meth:`policy_state`, then, with
        ``observation.odometry``, the :func:`odometry_features` of ``obs['odometry']``."""
        state = self.policy_state(state_normalized)
        if not self.config.observation.odometry:
            return state
        return torch.cat([state, odometry_features(obs[OBS_ODOMETRY]).to(state)], -1)

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        self.validate_batch(batch, training=True)
        batch = dict(batch)
        state = batch[OBS_STATE]
        batch[OBS_STATE] = self.normalize(OBS_STATE, state)
        batch[ACTION] = self.normalize(ACTION, batch[ACTION], state=state)
        return self.compute_loss(batch)

    def _current_state_features(self, state: torch.Tensor | None) -> torch.Tensor:
        """Features (..., F) of the current frame's state: what relative action positions refer to."""
        if state is None:
            raise ValueError(
                f"{self.name}: action_positions='relative' needs the current state (robot vector) to "
                "turn actions into network targets and back; pass state="
            )
        state = torch.as_tensor(state)
        if self.config.n_obs_steps > 1:
            state = state[..., -1, :]  # (B, To, D): the newest frame
        return self.features.encode(state.double())

    def normalize(self, key: str, vec: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Robot vectors (..., D) -> normalized features (..., F) (encoded in float64, then float32).

        Actions (..., T, D) need the current ``state`` (..., D) when ``action_positions='relative'``.
        """
        feats = self.features.encode(vec.double())
        if key == ACTION and self.config.action_positions == "relative":
            feats = self.features.relative_to(feats, self._current_state_features(state))
        return self.normalizers[key].normalize(feats.float())

    def unnormalize_actions(self, actions: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized action features (..., T, F) -> robot vectors (..., T, D), standardized.

        ``state`` (..., D): the observation's robot state, needed when ``action_positions='relative'``.
        """
        feats = self.normalizers[ACTION].unnormalize(actions.float()).double()
        if self.config.action_positions == "relative":
            current = self._current_state_features(state).to(feats.device)
            feats = self.features.relative_to(feats, current, inverse=True)
        return self.features.decode(feats)

    @property
    def inference_precision(self) -> str:
        """Precision of ``predict_action_chunk`` / ``select_action`` calls that do not name one."""
        return self._inference_precision

    @inference_precision.setter
    def inference_precision(self, value: Precision) -> None:
        self._inference_precision = check_precision(value)

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, Any], precision: Precision | None = None) -> torch.Tensor:
        """(B, T, D) actions in robot units with standardized quaternions and wrapped yaw.

        ``precision``: ``fp32`` or ``bf16`` (default: ``inference_precision``); normalization and the
        returned actions are fp32 either way.
        """
        feats = self.predict_action_features(obs, precision)
        return self.unnormalize_actions(feats, obs[OBS_STATE]).float()

    @torch.no_grad()
    def predict_action_features(
        self, obs: dict[str, Any], precision: Precision | None = None
    ) -> torch.Tensor:
        """(B, T, F) normalized action features, what the network regresses (the training loss's space;
        :meth:`unnormalize_actions` turns them into robot actions)."""
        self.validate_batch(obs, training=False)
        if not self._linears_packed:  # the CPU's fast inference GEMMs for every linear layer, once
            pack_linears(self)
            self._linears_packed = True
        obs = dict(obs)
        obs[OBS_STATE] = self.normalize(OBS_STATE, obs[OBS_STATE])
        with network_precision(self, precision or self.inference_precision):
            actions = self.generate_actions(obs).float()
        expected = (obs[OBS_STATE].shape[0], self.config.chunk_size, self.features.dim)
        if tuple(actions.shape) != expected:
            raise RuntimeError(f"{self.name}: generated actions {tuple(actions.shape)}, expected {expected}")
        return actions

    @torch.no_grad()
    def select_action(self, obs: dict[str, Any], precision: Precision | None = None) -> torch.Tensor:
        """One action (B, D) per call; a new chunk is predicted when the queue runs dry."""
        self.eval()
        obs = self.observe(obs)
        if not self._queue:
            k = self.config.first_executed
            # (without a precision, call as before: overrides of predict_action_chunk(obs) keep working)
            chunk = (
                self.predict_action_chunk(obs)
                if precision is None
                else self.predict_action_chunk(obs, precision)
            )
            chunk = chunk[:, k : k + self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()

    def observe(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Add one single-frame observation to the history and return the stacked To frames.

        The first frame of an episode is repeated to fill the history (the dataset's convention).
        For To = 1 the observation is returned as it is.
        """
        if self.config.n_obs_steps == 1:
            return obs
        keys = [k for k in self.config.input_keys if k in obs]
        frame = {k: obs[k] for k in keys}
        if not self._obs_history:
            self._obs_history.extend([frame] * self.config.n_obs_steps)
        else:
            self._obs_history.append(frame)
        return self.stack_frames(list(self._obs_history))

    def stack_frames(self, frames: list[dict[str, Any]]) -> dict[str, Any]:
        """Single-frame batches (oldest first) -> one batch with a time axis after the batch axis."""
        if len(frames) != self.config.n_obs_steps:
            raise ValueError(
                f"{self.name}: needs {self.config.n_obs_steps} observation frames, got {len(frames)}"
            )
        keys = [k for k in self.config.input_keys if k in frames[0]]
        return {k: torch.stack([f[k] for f in frames], 1) for k in keys}

    def reset(self) -> None:
        self._queue.clear()
        self._obs_history.clear()

    def optim_param_groups(self) -> list[dict[str, Any]]:
        """Trainable parameters for the optimizer (subclasses may split groups)."""
        return [{"params": [p for p in self.parameters() if p.requires_grad]}]

    # ------------------------------------------------------------------ validation
    def validate_batch(self, batch: dict[str, Any], training: bool) -> None:
        """Clear errors for missing keys, wrong shapes and NaNs, naming the key and expected shape."""
        if not isinstance(batch, dict):
            raise TypeError(f"{self.name}: batch must be a dict of tensors, got {type(batch).__name__}")
        needed = list(self.config.input_keys) + ([ACTION] if training else [])
        missing = [k for k in needed if k not in batch]
        if missing:
            raise KeyError(f"{self.name}: batch is missing {missing}; this policy consumes {needed}")
        state = batch[OBS_STATE]
        dim, to = self.embodiment.dim, self.config.n_obs_steps
        want = (dim,) if to == 1 else (to, dim)
        if (
            not isinstance(state, torch.Tensor)
            or tuple(state.shape[1:]) != want
            or state.ndim != len(want) + 1
        ):
            shape = tuple(state.shape) if hasattr(state, "shape") else type(state).__name__
            raise ValueError(
                f"{self.name}: batch['{OBS_STATE}'] must be (B, {', '.join(map(str, want))}), got {shape}"
            )
        bad = ~torch.isfinite(state)
        if bad.any():
            idx = torch.nonzero(bad)
            rows, cols = idx[:, 0], idx[:, -1]
            names = self.embodiment.component_names
            comps = sorted(
                {
                    n
                    for n, s in self.embodiment.slices().items()
                    for c in cols.tolist()
                    if s.start <= c < s.stop
                }
            )
            raise ValueError(
                f"{self.name}: batch['{OBS_STATE}'] has NaN/inf at samples {sorted(set(rows.tolist()))[:8]}, "
                f"components {comps} (of {names})"
            )
        if self.config.observation.odometry:
            odometry = batch[OBS_ODOMETRY]
            want = (3,) if to == 1 else (to, 3)
            if not isinstance(odometry, torch.Tensor) or tuple(odometry.shape) != (state.shape[0], *want):
                shape = tuple(odometry.shape) if hasattr(odometry, "shape") else type(odometry).__name__
                raise ValueError(
                    f"{self.name}: batch['{OBS_ODOMETRY}'] must be ({state.shape[0]}, "
                    f"{', '.join(map(str, want))}) x, y, yaw since the episode start, got {shape}"
                )
            if not torch.isfinite(odometry).all():
                raise ValueError(f"{self.name}: batch['{OBS_ODOMETRY}'] contains NaN/inf")
        if training:
            action = batch[ACTION]
            b, t = state.shape[0], self.config.action_window[1]
            if not isinstance(action, torch.Tensor) or tuple(action.shape) != (b, t, dim):
                shape = tuple(action.shape) if hasattr(action, "shape") else type(action).__name__
                raise ValueError(f"{self.name}: batch['{ACTION}'] must be ({b}, {t}, {dim}), got {shape}")
            if not torch.isfinite(action).all():
                raise ValueError(f"{self.name}: batch['{ACTION}'] contains NaN/inf")
        self.validate_observation(batch)

    def validate_observation(self, batch: dict[str, Any]) -> None:
        """Method-specific checks (image shapes, point counts, ...)."""

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write config.json, model.safetensors and normalization.json into ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        cfg = to_dict(self.config)
        tmp = directory / (CONFIG_NAME + ".tmp")
        tmp.write_text(json.dumps(cfg, indent=2))
        tmp.replace(directory / CONFIG_NAME)
        self.stats.save(directory / NORMALIZATION_NAME)
        tmp_weights = directory / (WEIGHTS_NAME + ".tmp")
        save_model(self, str(tmp_weights))
        tmp_weights.replace(directory / WEIGHTS_NAME)
        return directory

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        device: str | torch.device | None = None,
        strict: bool = True,
        precision: Precision = "fp32",
    ) -> Policy:
        """Rebuild the policy from its folder; the concrete class comes from the config's ``type``.

        ``precision`` becomes the policy's ``inference_precision`` (the weights load in fp32).
        """
        check_precision(precision)
        directory = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME, NORMALIZATION_NAME):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory}: missing {name} (not a pretrained policy folder)")
        try:
            data = json.loads((directory / CONFIG_NAME).read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{directory / CONFIG_NAME}: not valid JSON: {err}") from err
        config = from_dict(PolicyConfig, data, where=str(directory / CONFIG_NAME))
        policy_cls = get_policy_class(config.type_name)
        if cls is not Policy and not issubclass(policy_cls, cls):
            raise TypeError(f"{directory} holds a {policy_cls.__name__}, not a {cls.__name__}")
        stats = NormalizationStats.load(directory / NORMALIZATION_NAME)
        policy = policy_cls.build_for_loading(config, stats)
        missing, unexpected = load_model(policy, str(directory / WEIGHTS_NAME), strict=strict)
        if strict and (missing or unexpected):  # pragma: no cover - load_model raises itself
            raise RuntimeError(f"{directory}: missing keys {missing}, unexpected keys {unexpected}")
        if device is not None:
            policy.to(device)
        policy.eval()
        policy.inference_precision = precision
        return policy

    @classmethod
    def build_for_loading(cls, config: PolicyConfig, stats: NormalizationStats) -> Policy:
        """Construct without fetching pretrained backbone weights (they come from the checkpoint)."""
        return cls(config, stats)


def get_policy_class(name: str) -> type[Policy]:
    """Policy class by method name (``dspv2``, ``dspv2_diffusion``, ``dp``, ``dp3``, ``wbvima``)."""
    import dspv2.policies  # noqa: F401  (registers the built-in methods)

    if name not in Policy._registry:
        raise KeyError(f"unknown policy {name!r}; available: {sorted(Policy._registry)}")
    return Policy._registry[name]


def make_policy(config: PolicyConfig, stats: NormalizationStats | None = None) -> Policy:
    return get_policy_class(config.type_name)(config, stats)
