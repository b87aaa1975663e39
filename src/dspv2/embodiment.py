"""Embodiments: the robot's action/state vector layout and its cameras, as data.

An :class:`Embodiment` is an ordered list of :class:`Component` s and a list of
:class:`CameraSpec` s. The action and the state share one vector layout:

- ``se2_delta`` (3): chassis Δx, Δy, Δyaw per control step in the previous step's chassis frame;
- ``pose`` (7): xyz (m) + unit quaternion (x, y, z, w) relative to the chassis/base frame;
- ``scalar`` (1): e.g. a gripper opening in [0, 1], 1 = open.

Presets live in :data:`PRESETS`; the default ``s1`` follows the Astribot S1 layout the DSPv2
authors use (33 dims). A custom robot is a YAML block with the same fields.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dspv2 import geometry

ComponentKind = Literal["se2_delta", "pose", "scalar"]
KIND_DIMS: dict[str, int] = {"se2_delta": 3, "pose": 7, "scalar": 1}
# Outer bounds of a legal state or command when a component sets no ``limit``: a pose within 3 m of
# the base, a chassis step of at most 0.5 m / 0.5 rad per control step (5 m/s at 10 Hz).
DEFAULT_LIMITS: dict[str, float] = {"pose": 3.0, "se2_delta": 0.5}


@dataclass(frozen=True)
class Component:
    """One part of the action/state vector.

    Args:
        name: unique component name, e.g. ``left_arm``.
        kind: ``se2_delta``, ``pose`` or ``scalar``.
        low/high: optional physical range of a scalar (e.g. gripper 0..1), used for clipping commands.
        limit: the largest legal magnitude of a pose's position (metres from the base) or of each
            chassis step coordinate (dx, dy in metres, dyaw in radians, per control step); the policy
            server refuses states and commands beyond it. None = :data:`DEFAULT_LIMITS` of the kind.
    """

    name: str
    kind: ComponentKind
    low: float | None = None
    high: float | None = None
    limit: float | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"component name {self.name!r} must be a non-empty identifier")
        if self.kind not in KIND_DIMS:
            raise ValueError(f"component {self.name!r}: kind {self.kind!r} not in {sorted(KIND_DIMS)}")
        if (self.low is None) != (self.high is None):
            raise ValueError(f"component {self.name!r}: give both low and high or neither")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"component {self.name!r}: low {self.low} must be < high {self.high}")
        if self.limit is not None and not (np.isfinite(self.limit) and self.limit > 0):
            raise ValueError(f"component {self.name!r}: limit must be a finite number > 0, got {self.limit}")

    @property
    def max_magnitude(self) -> float | None:
        """:attr:`limit`, or the kind's default (None for scalars: they have low/high)."""
        return self.limit if self.limit is not None else DEFAULT_LIMITS.get(self.kind)

    @property
    def dim(self) -> int:
        return KIND_DIMS[self.kind]


@dataclass(frozen=True)
class CameraSpec:
    """A camera of the robot. Intrinsics are those of the native resolution (``width`` x ``height``).

    Per-frame extrinsics ``T_base_cam`` (OpenCV: +z forward, +y down) are data, not config.
    """

    name: str
    width: int = 0
    height: int = 0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    has_depth: bool = False

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("camera name must be non-empty")
        if self.width < 0 or self.height < 0:
            raise ValueError(f"camera {self.name!r}: negative image size {self.width}x{self.height}")

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)


@dataclass(frozen=True)
class Embodiment:
    """Ordered components (the vector layout) and cameras (``views`` order = policy input order)."""

    name: str
    components: tuple[Component, ...]
    cameras: tuple[CameraSpec, ...] = ()
    depth_camera: str | None = None

    def __post_init__(self) -> None:
        names = [c.name for c in self.components]
        if not names:
            raise ValueError(f"embodiment {self.name!r} has no components")
        if len(set(names)) != len(names):
            raise ValueError(f"embodiment {self.name!r}: duplicate component names {names}")
        cams = [c.name for c in self.cameras]
        if len(set(cams)) != len(cams):
            raise ValueError(f"embodiment {self.name!r}: duplicate camera names {cams}")
        if self.depth_camera is not None and self.depth_camera not in cams:
            raise ValueError(f"embodiment {self.name!r}: depth_camera {self.depth_camera!r} not in {cams}")
        bases = [c.name for c in self.components if c.kind == "se2_delta"]
        if len(bases) > 1:
            raise ValueError(
                f"embodiment {self.name!r}: at most one se2_delta (chassis) component, got {bases}"
            )

    @classmethod
    def from_config_str(cls, name: str) -> Embodiment:
        """Lets a config say ``embodiment: s1`` instead of spelling out the layout."""
        return get_embodiment(name)

    @property
    def chassis(self) -> str | None:
        """Name of the mobile base component (the one se2_delta), or None for a fixed base."""
        return next((c.name for c in self.components if c.kind == "se2_delta"), None)

    # -- layout -------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return sum(c.dim for c in self.components)

    @property
    def component_names(self) -> list[str]:
        return [c.name for c in self.components]

    @property
    def view_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise KeyError(f"embodiment {self.name!r} has no component {name!r}; has {self.component_names}")

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for c in self.components:
            out[c.name] = slice(start, start + c.dim)
            start += c.dim
        return out

    def slice(self, name: str) -> slice:
        self.component(name)
        return self.slices()[name]

    def split(self, vec: Any) -> dict[str, Any]:
        """``(..., D)`` -> ``{component: (..., dim)}`` views."""
        self.check_vector(vec)
        return {name: vec[..., s] for name, s in self.slices().items()}

    def join(self, parts: dict[str, Any]) -> Any:
        """Inverse of :meth:`split`; every component must be present."""
        missing = [n for n in self.component_names if n not in parts]
        if missing:
            raise KeyError(f"embodiment {self.name!r}: missing components {missing}")
        arrs = [parts[n] for n in self.component_names]
        if geometry._is_torch(arrs[0]):
            import torch

            return torch.cat(arrs, -1)
        return np.concatenate([np.asarray(a) for a in arrs], -1)

    def indices(self, kinds: tuple[str, ...] | None = None, exclude: tuple[str, ...] = ()) -> list[int]:
        """Flat vector indices of components of the given kinds, minus excluded components."""
        idx = []
        for c in self.components:
            if (kinds is None or c.kind in kinds) and c.name not in exclude:
                idx.extend(range(self.slice(c.name).start, self.slice(c.name).stop))
        return idx

    def quaternion_slices(self) -> list[slice]:
        return [
            slice(s.start + 3, s.start + 7)
            for n, s in self.slices().items()
            if self.component(n).kind == "pose"
        ]

    def state_indices(self) -> list[int]:
        """Entries the policy sees as state: everything but the chassis (the paper excludes it)."""
        return self.indices(exclude=(self.chassis,) if self.chassis else ())

    def check_vector(self, vec: Any, what: str = "vector") -> None:
        shape = tuple(vec.shape)
        if not shape or shape[-1] != self.dim:
            raise ValueError(
                f"{what}: expected last dimension {self.dim} ({self.name} layout), got shape {shape}"
            )

    def check_values(
        self, vec: Any, what: str = "action", quaternion_tol: float | None = None, scalar_tol: float = 1e-6
    ) -> None:
        """Raise ValueError naming the entry when ``vec (..., D)`` is non-finite or beyond the limits.

        Checks: every entry finite; pose positions within the component's limit of the base; chassis
        steps within its limit; bounded scalars within ``[low - tol, high + tol]`` (``scalar_tol`` is a
        fraction of the range); with ``quaternion_tol``, quaternions unit-norm within it.
        """
        arr = np.asarray(vec, dtype=np.float64)
        self.check_vector(arr, what)
        rows = arr.reshape(-1, self.dim)

        def where(row: int, s: slice) -> str:
            index = f"{row}, " if arr.ndim > 1 else ""
            return f"{what}[{index}{s.start}:{s.stop}]"

        with np.errstate(over="ignore", invalid="ignore"):  # 1e300 is refused, not warned about
            for c in self.components:
                s = self.slice(c.name)
                part = rows[:, s]
                bad = np.flatnonzero(~np.isfinite(part).all(1))
                if bad.size:
                    raise ValueError(
                        f"{where(int(bad[0]), s)} ({c.name}) is not finite: {part[bad[0]].tolist()}"
                    )
                limit = c.max_magnitude
                if c.kind == "pose":
                    dist = np.linalg.norm(part[:, :3], axis=1)
                    bad = np.flatnonzero(dist > limit)
                    if bad.size:
                        r = int(bad[0])
                        raise ValueError(
                            f"{where(r, s)} ({c.name} position) is {dist[r]:.3g} m from the base, beyond the "
                            f"embodiment's limit of {limit:g} m"
                        )
                    if quaternion_tol is not None:
                        norm = np.linalg.norm(part[:, 3:7], axis=1)
                        bad = np.flatnonzero(np.abs(norm - 1) > quaternion_tol)
                        if bad.size:
                            r = int(bad[0])
                            raise ValueError(
                                f"{where(r, s)} ({c.name} quaternion) has norm {norm[r]:.4g}, not 1 "
                                f"(tolerance {quaternion_tol:g})"
                            )
                elif c.kind == "se2_delta":
                    bad = np.flatnonzero(np.abs(part).max(1) > limit)
                    if bad.size:
                        r = int(bad[0])
                        raise ValueError(
                            f"{where(r, s)} ({c.name} step dx, dy, dyaw) is {part[r].round(4).tolist()}, "
                            f"beyond the embodiment's limit of {limit:g} (m, m, rad) per control step"
                        )
                elif c.low is not None and c.high is not None:
                    tol = scalar_tol * (c.high - c.low)
                    bad = np.flatnonzero((part[:, 0] < c.low - tol) | (part[:, 0] > c.high + tol))
                    if bad.size:
                        r = int(bad[0])
                        raise ValueError(
                            f"{where(r, s)} ({c.name}) is {part[r, 0]:.4g}, outside [{c.low}, {c.high}]"
                        )

    # -- conventions --------------------------------------------------------------------------
    def standardize(self, vec: Any) -> Any:
        """Normalize + sign-canonicalize every quaternion, wrap chassis yaw, clip bounded scalars."""
        self.check_vector(vec)
        out = vec.clone() if geometry._is_torch(vec) else np.array(vec, dtype=np.float64, copy=True)
        slices = self.quaternion_slices()
        if slices:  # every quaternion in one batched call (per-element arithmetic: the same bits)
            idx = np.concatenate([np.arange(s.start, s.stop) for s in slices])
            if geometry._is_torch(out):
                idx = geometry.torch.as_tensor(idx, device=out.device)
            q = out[..., idx].reshape(*out.shape[:-1], len(slices), 4)
            out[..., idx] = geometry.quat_standardize(q).reshape(*out.shape[:-1], 4 * len(slices))
        for c in self.components:
            s = self.slice(c.name)
            if c.kind == "se2_delta":
                out[..., s.start + 2] = geometry.wrap_angle(out[..., s.start + 2])
            elif c.kind == "scalar" and c.low is not None:
                out[..., s] = out[..., s].clip(c.low, c.high)
        return out

    def to_dict(self) -> dict[str, Any]:
        from dspv2.configs import to_dict

        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Embodiment:
        from dspv2.configs import from_dict

        return from_dict(cls, data)


RotationEncoding = Literal["rot6d", "quat"]
ROTATION_DIMS: dict[str, int] = {"rot6d": 6, "quat": 4}


@dataclass(frozen=True)
class FeatureLayout:
    """The vector a policy normalizes and regresses, derived from an embodiment's layout.

    Quaternions stay the representation in files, on the wire and at the robot, but they are a poor
    regression target: q and -q are one rotation, so any sign convention (w >= 0 here) jumps where
    w crosses 0, and two nearly equal orientations can differ by 2 in every component (their mean is
    then a rotation 180 degrees away). With ``rotation="rot6d"`` each pose's quaternion is replaced by
    the first two columns of its rotation matrix, which is continuous (Zhou et al., CVPR 2019);
    ``"quat"`` keeps the standardized quaternion (the authors' choice). Chassis deltas and scalars
    are unchanged. ``encode`` maps robot vectors (..., D) to features (..., F); ``decode`` maps back
    to robot vectors with unit, sign-canonical quaternions.
    """

    embodiment: Embodiment
    rotation: RotationEncoding = "rot6d"

    def __post_init__(self) -> None:
        if self.rotation not in ROTATION_DIMS:
            raise ValueError(f"rotation encoding {self.rotation!r} not in {sorted(ROTATION_DIMS)}")

    def component_dim(self, comp: Component) -> int:
        return 3 + ROTATION_DIMS[self.rotation] if comp.kind == "pose" else comp.dim

    @property
    def dim(self) -> int:
        return sum(self.component_dim(c) for c in self.embodiment.components)

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for c in self.embodiment.components:
            out[c.name] = slice(start, start + self.component_dim(c))
            start += self.component_dim(c)
        return out

    def slice(self, name: str) -> slice:
        self.embodiment.component(name)
        return self.slices()[name]

    def position_indices(self) -> list[int]:
        """Feature entries holding a pose component's position (x, y, z in the base frame)."""
        return [
            i
            for c, s in zip(self.embodiment.components, self.slices().values())
            if c.kind == "pose"
            for i in range(s.start, s.start + 3)
        ]

    def relative_to(self, action_feats: Any, state_feats: Any, inverse: bool = False) -> Any:
        """Action features (..., T, F) with each pose position taken relative to the state's (..., F).

        Only positions move: orientations, grippers and the chassis deltas are returned as they are.
        ``inverse=True`` adds the state's positions back (relative -> absolute).
        """
        mask = np.zeros(self.dim)
        mask[self.position_indices()] = 1.0
        if geometry._is_torch(state_feats):
            import torch

            mask = torch.as_tensor(mask, dtype=state_feats.dtype, device=state_feats.device)
        offset = (state_feats * mask)[..., None, :]
        return action_feats + offset if inverse else action_feats - offset

    def state_indices(self) -> list[int]:
        """Feature entries the policy sees as state: everything but the chassis."""
        skip = self.embodiment.chassis
        return [i for n, s in self.slices().items() if n != skip for i in range(s.start, s.stop)]

    def entry_names(self) -> list[str]:
        """One readable name per feature entry, e.g. ``left_arm.y`` or ``head.r6d[4]``."""
        names = []
        for c in self.embodiment.components:
            if c.kind == "pose":
                rot = "q" if self.rotation == "quat" else "r6d"
                names += [f"{c.name}.{a}" for a in "xyz"]
                names += [f"{c.name}.{rot}[{i}]" for i in range(ROTATION_DIMS[self.rotation])]
            elif c.kind == "se2_delta":
                names += [f"{c.name}.{a}" for a in ("dx", "dy", "dyaw")]
            else:
                names.append(c.name)
        return names

    def entry_weights(self, weights: Mapping[str, float]) -> list[float]:
        """One weight per feature entry from ``{name: weight}``; unnamed entries weigh 1.

        A name is a component (``chassis``: all its entries) or one entry (``chassis.dyaw``, see
        :meth:`entry_names`); an entry's own weight wins over its component's.
        """
        names = self.entry_names()
        slices = self.slices()
        out = [1.0] * len(names)
        for key, value in sorted(weights.items(), key=lambda kv: kv[0] not in slices):  # components first
            if key not in slices and key not in names:
                raise KeyError(
                    f"weight for {key!r}: not a component {sorted(slices)} nor an entry of "
                    f"embodiment {self.embodiment.name!r} (entries: {names})"
                )
            value = float(value)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"weight for {key!r} must be finite and >= 0, got {value}")
            if key in slices:
                out[slices[key]] = [value] * (slices[key].stop - slices[key].start)
            else:
                out[names.index(key)] = value
        return out

    def encode(self, vec: Any) -> Any:
        """Robot vectors (..., D) -> features (..., F)."""
        emb = self.embodiment
        emb.check_vector(vec)
        vec = vec if geometry._is_torch(vec) else np.asarray(vec, dtype=np.float64)
        parts = [vec[..., emb.slice(c.name)] for c in emb.components]
        poses = [i for i, c in enumerate(emb.components) if c.kind == "pose"]
        if poses:  # every pose's rotation in one batched conversion (per-element: the same numbers)
            q = geometry.quat_standardize(geometry._stack([parts[i][..., 3:7] for i in poses], axis=-2))
            rot = q if self.rotation == "quat" else geometry.matrix_to_rot6d(geometry.quat_to_matrix(q))
            for j, i in enumerate(poses):
                parts[i] = geometry._cat([parts[i][..., :3], rot[..., j, :]])
        return geometry._cat(parts)

    def decode(self, feat: Any) -> Any:
        """Features (..., F) -> robot vectors (..., D), standardized (:meth:`Embodiment.standardize`)."""
        shape = tuple(feat.shape)
        if not shape or shape[-1] != self.dim:
            raise ValueError(
                f"features: expected last dimension {self.dim} ({self.embodiment.name} layout, "
                f"rotation {self.rotation}), got shape {shape}"
            )
        feat = feat if geometry._is_torch(feat) else np.asarray(feat, dtype=np.float64)
        pairs = list(zip(self.embodiment.components, self.slices().values()))
        parts = [feat[..., s] for _, s in pairs]
        poses = [i for i, (c, _) in enumerate(pairs) if c.kind == "pose"]
        if poses and self.rotation == "rot6d":
            # every pose's 6-D rotation in one conversion (per-element arithmetic: the same numbers
            # as one call per pose, without four times the small-op overhead at inference)
            rot6d = geometry._stack([parts[i][..., 3:9] for i in poses], axis=-2)  # (..., P, 6)
            quats = geometry.matrix_to_quat(geometry.rot6d_to_matrix(rot6d))  # (..., P, 4)
            for j, i in enumerate(poses):
                parts[i] = geometry._cat([parts[i][..., :3], quats[..., j, :]])
        return self.embodiment.standardize(geometry._cat(parts))


def _s1() -> Embodiment:
    return Embodiment(
        name="s1",
        components=(
            Component("chassis", "se2_delta"),
            Component("torso", "pose"),
            Component("left_arm", "pose"),
            Component("left_gripper", "scalar", 0.0, 1.0),
            Component("right_arm", "pose"),
            Component("right_gripper", "scalar", 0.0, 1.0),
            Component("head", "pose"),
        ),
        # Native sizes/intrinsics of the real S1 cameras; the simulator reports its own per episode.
        cameras=(
            CameraSpec("head", 1280, 720, 748.029, 747.688, 633.376, 355.198, has_depth=True),
            CameraSpec("left_wrist", 640, 360),
            CameraSpec("right_wrist", 640, 360),
            CameraSpec("torso", 1280, 720),
        ),
        depth_camera="head",
    )


def _r1() -> Embodiment:
    """Galaxea R1 layout (BRS / WB-VIMA): chassis, torso, two 6-DoF arms with grippers, no head pose."""
    return Embodiment(
        name="r1",
        components=(
            Component("chassis", "se2_delta"),
            Component("torso", "pose"),
            Component("left_arm", "pose"),
            Component("left_gripper", "scalar", 0.0, 1.0),
            Component("right_arm", "pose"),
            Component("right_gripper", "scalar", 0.0, 1.0),
        ),
        cameras=(CameraSpec("head", has_depth=True), CameraSpec("left_wrist"), CameraSpec("right_wrist")),
        depth_camera="head",
    )


PRESETS = {"s1": _s1, "r1": _r1}


def get_embodiment(name: str) -> Embodiment:
    if name not in PRESETS:
        raise KeyError(f"unknown embodiment preset {name!r}; presets: {sorted(PRESETS)}")
    return PRESETS[name]()
