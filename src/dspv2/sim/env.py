"""Gymnasium environments ``dspv2/<Task>-v0``: the simulated S1 commanded by the 33-d action.

Usage::

    import gymnasium as gym
    import dspv2.sim  # registers the environments

    env = gym.make("dspv2/PickAndPlace-v0", variant="light", image_size=128)  # 128 x 72 images
    obs, info = env.reset(seed=0)
    expert = env.unwrapped.make_expert()
    expert.reset(obs)
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    print(info["stages"], info["success"])

Observation (exactly this layout; the evaluation and collection code rely on it)::

    {"rgb": {cam: uint8 (H, W, 3)},          # cameras head, left_wrist, right_wrist, torso; 16:9
     "depth": {"head": float32 (H, W)},      # metres along the optical axis, 0 = invalid
     "intrinsics": {cam: float64 (4,)},      # fx, fy, cx, cy at (H, W)
     "T_base_cam": {cam: float64 (4, 4)},    # OpenCV camera frame -> base frame, this frame
     "state": float64 (33,),                 # embodiment vector (chassis = measured delta into t)
     "chassis_world": float64 (3,),          # x, y, yaw of the base in the world
     "odometry": float64 (3,)}               # x, y, yaw of the base in its pose at reset's frame

With ``render=False`` there are no ``rgb`` / ``depth`` entries (everything else is unchanged).
Reward: sparse, the fraction of the task's stages achieved so far. ``terminated``: all stages
done (unless ``EnvConfig.end_on_success`` is off) or an unrecoverable failure (``info["failure"]``
says which); ``truncated``: ``max_steps``.
``info = {"stages": {name: bool}, "success": bool, "failure": str | None, "step": int}``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dspv2 import geometry
from dspv2.configs import ConfigError, from_dict, to_dict
from dspv2.sim import cameras as C
from dspv2.sim import robot as R
from dspv2.sim.controller import ControllerConfig
from dspv2.sim.mjcf import SceneBuilder
from dspv2.sim.simulation import SimConfig, Simulation
from dspv2.sim.tasks import get_task, task_names

ENV_ID = "dspv2/{task}-v0"


@dataclass
class EnvConfig:
    """Settings of a simulated task environment.

    Args:
        image_size: width in pixels of every camera image; the height follows the real sensors'
            16:9 aspect ratio (128 -> 128 x 72; see :func:`dspv2.sim.robot.image_shape`).
        control_hz: action rate.
        physics_dt: physics timestep (must divide the control period).
        max_steps: episode length in control steps (None = the task's default).
        render: render camera images (off = state-only rollouts, ~10x faster).
        cameras: cameras to render, in observation order.
        depth_max: head depth beyond this (m) is reported as 0.
        settle_time: seconds of physics after reset so objects come to rest before step 0.
        end_on_success: an episode ends (``terminated``) as soon as every stage is done. False: it
            goes on until a failure or ``max_steps`` (the stages stay done), so that a collector can
            record the expert's motion to its end (the release and withdrawal after a place).
        controller: whole-body controller settings.
    """

    image_size: int = 128
    control_hz: float = 10.0
    physics_dt: float = 0.002
    max_steps: int | None = None
    render: bool = True
    cameras: tuple[str, ...] = R.CAMERAS
    depth_max: float = 10.0
    settle_time: float = 0.4
    end_on_success: bool = True
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        unknown = [c for c in self.cameras if c not in R.CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; cameras: {list(R.CAMERAS)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        SimConfig(self.control_hz, self.physics_dt)  # validates the substep ratio

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the camera images."""
        return R.image_shape(self.image_size)


def _apply_overrides(config: EnvConfig | None, overrides: dict[str, Any]) -> EnvConfig:
    config = config or EnvConfig()
    if not overrides:
        return config
    known = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"unknown environment option(s) {unknown}; options: {sorted(known)}")
    data = to_dict(config)
    data.update(to_dict(overrides))
    return from_dict(EnvConfig, data)


class SimEnv(gym.Env):
    """One simulated task (see the module docstring). Construct through ``gym.make`` or directly.

    Args:
        task: registered task name, e.g. ``"PickAndPlace"``.
        variant: generalization variant (None = the original setup).
        config: :class:`EnvConfig`; keyword overrides of its fields are accepted too.
        render_mode: ``"rgb_array"`` makes :meth:`render` return the tiled camera images.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str,
        variant: str | None = None,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        self.config = cfg = _apply_overrides(config, overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.task = get_task(task)(variant)
        self.variant = variant
        self.max_steps = cfg.max_steps or self.task.max_steps
        self.metadata = {**self.metadata, "render_fps": cfg.control_hz}

        scene = SceneBuilder(
            f"dspv2_{task}", timestep=cfg.physics_dt, offscreen_size=max(256, cfg.image_size)
        )  # (the offscreen buffer is square; the images use its lower-left H x W corner)
        scene.set_lighting(self.task.lighting(), self.task.light_variation)
        scene.add_room()
        R.add_robot(scene)
        self.task.build(scene)
        scene.add_overview_camera()
        self.sim = Simulation(scene, SimConfig(cfg.control_hz, cfg.physics_dt, controller=cfg.controller))
        self.task.bind(self.sim)
        self.embodiment = self.sim.controller.emb

        self.cameras = tuple(cfg.cameras)
        self.depth_cameras = tuple(c for c in ("head",) if c in self.cameras)
        self._renderer: C.CameraRenderer | None = None
        h, w = cfg.image_shape
        self._intrinsics = {c: C.intrinsics(self.sim.model, c, w, h) for c in self.cameras}
        self.observation_space = self._make_observation_space()
        self.action_space = self._make_action_space()
        self._needs_reset = True
        self._last_obs: dict[str, Any] | None = None
        self._seed: int | None = None
        self._start_world = np.zeros(3)  # set by reset()

    # ------------------------------------------------------------------------------- spaces
    def _make_observation_space(self) -> spaces.Dict:
        h, w = self.config.image_shape
        big = np.inf
        parts: dict[str, spaces.Space] = {}
        if self.config.render:
            parts["rgb"] = spaces.Dict({c: spaces.Box(0, 255, (h, w, 3), np.uint8) for c in self.cameras})
            parts["depth"] = spaces.Dict(
                {c: spaces.Box(0.0, big, (h, w), np.float32) for c in self.depth_cameras}
            )
        parts["intrinsics"] = spaces.Dict({c: spaces.Box(0.0, big, (4,), np.float64) for c in self.cameras})
        parts["T_base_cam"] = spaces.Dict(
            {c: spaces.Box(-big, big, (4, 4), np.float64) for c in self.cameras}
        )
        parts["state"] = spaces.Box(-big, big, (self.embodiment.dim,), np.float64)
        parts["chassis_world"] = spaces.Box(-big, big, (3,), np.float64)
        parts["odometry"] = spaces.Box(-big, big, (3,), np.float64)
        return spaces.Dict(parts)

    def _make_action_space(self) -> spaces.Box:
        """Bounds: chassis = the controller's per-step speed limits; poses = within 3 m; grippers 0..1.

        Out-of-range values are clipped by the controller (like a real robot's limits), not rejected;
        wrong shapes and non-finite values raise.
        """
        low = np.full(self.embodiment.dim, -3.0)
        high = np.full(self.embodiment.dim, 3.0)
        for c in self.embodiment.components:
            s = self.embodiment.slice(c.name)
            if c.kind == "se2_delta":
                lim = np.asarray(self.config.controller.chassis_max_speed) / self.config.control_hz
                low[s], high[s] = -lim, lim
            elif c.kind == "pose":
                low[s.start + 3 : s.stop], high[s.start + 3 : s.stop] = -1.0, 1.0
            else:
                low[s], high[s] = c.low, c.high
        return spaces.Box(low, high, dtype=np.float64)

    # ------------------------------------------------------------------------------- API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Randomize the scene from ``seed`` (same seed -> identical state and observations)."""
        super().reset(seed=seed)
        self._seed = seed
        self.sim.reset_data()
        self.task.reset(self.sim, self.np_random)
        self.task.reset_lighting(self.sim, self.np_random)
        self.sim.finish_reset(self.config.settle_time)
        self._stages = dict.fromkeys(self.task.stages, False)
        self._failure: str | None = None
        self._needs_reset = False
        self._start_world = self.sim.base_world()  # what wheel odometry is reset to at an episode start
        obs = self._observe()
        return obs, self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        self.sim.step(action)
        status = self.task.evaluate(self.sim)
        missing = set(self.task.stages) - set(status.stages)
        if missing:
            raise RuntimeError(f"task {self.task.name} evaluate() did not report stages {sorted(missing)}")
        for name in self.task.stages:
            self._stages[name] = self._stages[name] or bool(status.stages[name])
        if status.failure and self._failure is None:
            self._failure = status.failure
        success = all(self._stages.values())
        reward = sum(self._stages.values()) / len(self._stages)
        terminated = (success and self.config.end_on_success) or self._failure is not None
        truncated = not terminated and self.sim.step_count >= self.max_steps
        if terminated or truncated:
            self._needs_reset = True
        return self._observe(), float(reward), terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        obs = self._last_obs if self._last_obs is not None else self._observe()
        if "rgb" not in obs:
            rgb, _ = self._get_renderer().render(self.sim.data)
            obs = {**obs, "rgb": rgb}
        return C.tile_frame(obs["rgb"], list(self.cameras))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def make_expert(self, rng: np.random.Generator | int | None = None, **kwargs: Any):
        """The task's scripted expert bound to this environment (call ``expert.reset(obs)``)."""
        if not isinstance(rng, np.random.Generator):
            rng = np.random.default_rng(rng if rng is not None else self._seed)
        return self.task.make_expert(self, rng, **kwargs)

    # ------------------------------------------------------------------------------- internals
    @property
    def stages(self) -> dict[str, bool]:
        return dict(self._stages)

    def _info(self) -> dict[str, Any]:
        return {
            "stages": dict(self._stages),
            "success": all(self._stages.values()),
            "failure": self._failure,
            "step": self.sim.step_count,
        }

    def _get_renderer(self) -> C.CameraRenderer:
        if self._renderer is None:
            h, w = self.config.image_shape
            self._renderer = C.CameraRenderer(
                self.sim.model, self.cameras, w, h, self.depth_cameras, depth_max=self.config.depth_max
            )
        return self._renderer

    def _observe(self) -> dict[str, Any]:
        sim = self.sim
        obs: dict[str, Any] = {}
        if self.config.render:
            obs["rgb"], obs["depth"] = self._get_renderer().render(sim.data)
        obs["intrinsics"] = {c: k.copy() for c, k in self._intrinsics.items()}
        obs["T_base_cam"] = C.T_base_cams(sim.model, sim.data, self.cameras, sim.T_world_base())
        obs["state"] = sim.controller.read_state()
        obs["chassis_world"] = sim.base_world()
        obs["odometry"] = geometry.se2_delta(self._start_world, obs["chassis_world"])
        self._last_obs = obs
        return obs


def register_envs() -> list[str]:
    """Register ``dspv2/<Task>-v0`` for every discovered task (idempotent); returns the ids."""
    ids = []
    for name in task_names():
        env_id = ENV_ID.format(task=name)
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="dspv2.sim.env:SimEnv", kwargs={"task": name})
        ids.append(env_id)
    return ids


def make_env(task: str, variant: str | None = None, **overrides: Any) -> SimEnv:
    """Direct construction without gymnasium's wrappers (what the collector and tests use)."""
    return SimEnv(task, variant, **overrides)
