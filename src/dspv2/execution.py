"""Chunk execution: which action to send at each control step, given action chunks (numpy only).

One implementation serves the robot client (:mod:`dspv2.serving.client`) and simulator evaluation
(:mod:`dspv2.evaluation.rollout`), so what is measured in simulation is what runs on the robot.
The module needs numpy only (no torch), because it runs on the robot's computer.

Three modes (``ActionScheduler(mode=...)``):

- ``open_loop`` (synchronous): ask for a chunk, execute ``n_action_steps`` of it, ask again. The
  robot holds while it waits, so a chunk starts where the robot stopped; it stops at every seam
  for the inference latency.
- ``ensemble`` (ACT's temporal ensembling): ask whenever no request is in flight; each executed
  action is the weighted mean ``exp(-decay * i)`` (i = 0 for the oldest) of every received
  prediction for the current step. With zero latency that is "ask every step". ACT's positive
  decay favours the oldest predictions (smooth); a negative one favours the newest (reactive).
- ``async``: ask for the next chunk while the current one executes, when ``request_at`` actions
  remain; when it arrives, skip the rows whose time passed during inference and blend from the old
  chunk into the new one over ``blend_steps`` steps, so there is no jump at the seam.

Time is counted in control steps. A chunk is received together with the step of the observation it
was computed from; its row 0 is the action for that step. ``ensemble`` and ``async`` compensate the
latency (the rows for steps that already passed are dropped); ``open_loop`` does not need to, the
robot did not move while it waited. When no chunk covers the current step (the first inference of
an episode, a chunk that ran out, a refused chunk) the scheduler returns the *hold* action: the last
executed action with the chassis still, or the measured state before anything was executed.

Quaternions ``(x, y, z, w)`` are averaged sign-aligned: q and -q are the same rotation and a
policy may emit either near w = 0, so every quaternion is flipped into the hemisphere of a
reference (the newest prediction) before averaging, then renormalized and canonicalized (w >= 0).

A chunk containing NaN or inf is never executed: :meth:`ActionScheduler.receive` refuses it
(``rejected`` counts them), the robot holds and the next step asks again.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Mode = Literal["open_loop", "ensemble", "async"]
MODES: tuple[str, ...] = ("open_loop", "ensemble", "async")
MAX_ENSEMBLE_DECAY = 5.0  # |k|: beyond it exp(k * 15) makes one prediction all of the weight


def check_ensemble_decay(decay: float) -> float:
    """``decay`` if it is a usable ensembling weight decay (finite, |k| <= 5), else a ValueError."""
    if not math.isfinite(decay) or abs(decay) > MAX_ENSEMBLE_DECAY:
        raise ValueError(
            f"ensemble_decay must be a finite number in [-{MAX_ENSEMBLE_DECAY:g}, {MAX_ENSEMBLE_DECAY:g}] "
            f"(< 0 favours the newest predictions), got {decay}"
        )
    return float(decay)


_KIND_DIMS = {"se2_delta": 3, "pose": 7, "scalar": 1}


class UnsafeActionError(RuntimeError):
    """No finite action to send (not even a hold target): the caller must stop the robot itself."""


# ----------------------------------------------------------------------------- quaternions (numpy)
# dspv2.geometry has the same operations for numpy and torch, but importing it imports torch when
# torch is installed; the robot client must stay torch-free, so the two needed here live here.


def align_quaternions(q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip every quaternion of ``q (..., 4)`` whose dot product with ``reference (4,)`` is negative."""
    dot = (q * reference).sum(-1, keepdims=True)
    return np.where(dot < 0, -q, q)


def standardize_quaternions(q: np.ndarray) -> np.ndarray:
    """Unit norm and w >= 0 (a zero quaternion becomes the identity)."""
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    identity = np.zeros_like(q)
    identity[..., 3] = 1.0
    q = np.where(norm > 1e-12, q / np.maximum(norm, 1e-12), identity)
    return np.where(q[..., 3:4] < 0, -q, q)


# ----------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class ActionLayout:
    """Where the quaternions and the chassis step sit in the action vector.

    Built from an embodiment (the :class:`dspv2.embodiment.Embodiment` or its dict, as the policy
    server sends it in its metadata), so this module needs neither torch nor the embodiment module.
    """

    dim: int
    components: tuple[tuple[str, str, int, int], ...]  # (name, kind, start, stop)

    @classmethod
    def from_embodiment(cls, embodiment: Any) -> ActionLayout:
        comps = embodiment["components"] if isinstance(embodiment, Mapping) else embodiment.components
        out, start = [], 0
        for c in comps:
            name, kind = (c["name"], c["kind"]) if isinstance(c, Mapping) else (c.name, c.kind)
            if kind not in _KIND_DIMS:
                raise ValueError(f"embodiment component {name!r}: unknown kind {kind!r}")
            out.append((name, kind, start, start + _KIND_DIMS[kind]))
            start += _KIND_DIMS[kind]
        return cls(dim=start, components=tuple(out))

    @property
    def quaternions(self) -> list[slice]:
        return [slice(a + 3, b) for _, kind, a, b in self.components if kind == "pose"]

    @property
    def chassis(self) -> slice | None:
        return next((slice(a, b) for _, kind, a, b in self.components if kind == "se2_delta"), None)


def mean_action(actions: np.ndarray, weights: np.ndarray, layout: ActionLayout) -> np.ndarray:
    """Weighted mean of ``actions (N, D)`` with sign-aligned quaternions (the newest row as reference)."""
    actions = np.array(actions, dtype=np.float64)
    for s in layout.quaternions:
        actions[:, s] = align_quaternions(actions[:, s], actions[-1, s])
    w = np.asarray(weights, dtype=np.float64)
    out = (actions * (w / w.sum())[:, None]).sum(0)
    for s in layout.quaternions:
        out[s] = standardize_quaternions(out[s])
    return out


# ----------------------------------------------------------------------------- the scheduler


class ActionScheduler:
    """Decides when to ask for a chunk and which action to send at each control step.

    Args:
        layout: the action vector layout (:meth:`ActionLayout.from_embodiment`).
        horizon: rows of a chunk from the observed step on (``chunk_size - first_executed``).
        n_action_steps: rows ``open_loop`` executes per chunk (default: all).
        mode: ``open_loop``, ``ensemble`` or ``async`` (see the module docstring).
        ensemble_decay: ACT's weight decay k in ``exp(-k * i)``, i = 0 for the oldest prediction;
            k > 0 favours old predictions, k < 0 the newest ones, 0 weighs them all equally.
        request_at: ``async`` asks for the next chunk when this many actions remain; None = the
            measured latency (the largest of the last 8, in steps) plus ``blend_steps``.
        blend_steps: ``async`` blends linearly from the old chunk into the new one over this many steps.

    Per control step the driver calls :meth:`wants_chunk` (and, if so, requests a chunk from the
    current observation), :meth:`receive` for every chunk that arrived, then :meth:`next_action`.
    """

    def __init__(
        self,
        layout: ActionLayout,
        horizon: int,
        n_action_steps: int | None = None,
        mode: Mode = "ensemble",
        ensemble_decay: float = 0.01,
        request_at: int | None = None,
        blend_steps: int = 3,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        n_action_steps = horizon if n_action_steps is None else int(n_action_steps)
        if not 1 <= n_action_steps <= horizon:
            raise ValueError(f"n_action_steps must be in [1, horizon = {horizon}], got {n_action_steps}")
        if request_at is not None and request_at < 1:
            raise ValueError(
                f"request_at must be >= 1 (actions left when the next chunk is asked for), got {request_at}"
            )
        if blend_steps < 0:
            raise ValueError(f"blend_steps must be >= 0, got {blend_steps}")
        check_ensemble_decay(ensemble_decay)
        self.layout, self.horizon, self.n_action_steps = layout, int(horizon), n_action_steps
        self.mode, self.decay, self.request_at, self.blend_steps = (
            mode,
            ensemble_decay,
            request_at,
            blend_steps,
        )
        self.reset()

    def reset(self) -> None:
        """A new episode: no chunk, step 0."""
        self.t = 0
        self.chunks: deque[tuple[int, np.ndarray]] = deque()  # (start step, rows), oldest first
        self.previous: tuple[int, np.ndarray] | None = None  # async: the chunk being blended out
        self.switch_step = 0
        self.last_action: np.ndarray | None = None
        self.latencies: deque[int] = deque(maxlen=8)
        self.rejected = 0  # chunks refused because they held NaN / inf
        self.holds = 0  # steps that sent the hold action
        self.seam = False  # whether the last action was at (or blending across) a chunk seam
        self.held = False  # whether the last action was the hold action
        self._fresh = False

    # -- requests ----------------------------------------------------------------------------
    def remaining(self) -> int:
        """Actions of the current plan left from the current step on (0 without a plan)."""
        if not self.chunks:
            return 0
        start, rows = self.chunks[-1]
        usable = self.n_action_steps if self.mode == "open_loop" else len(rows)
        return max(0, start + usable - self.t)

    @property
    def latency_steps(self) -> int:
        """The largest measured latency of the last 8 chunks, in control steps."""
        return max(self.latencies, default=0)

    def request_threshold(self) -> int:
        if self.request_at is not None:
            return self.request_at
        return max(1, self.latency_steps + self.blend_steps)

    def wants_chunk(self) -> bool:
        """Whether to ask for a chunk now (the driver asks only when none is in flight)."""
        if self.mode == "ensemble":
            return True
        if self.mode == "open_loop":
            return self.remaining() == 0
        return self.remaining() <= self.request_threshold()

    def receive(self, chunk: Any, obs_step: int) -> bool:
        """A chunk ``(T, D)`` computed from the observation of step ``obs_step`` (row 0 = that step).

        Returns False, and keeps the chunk out of execution, if it holds a NaN or inf.
        """
        rows = np.array(chunk, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.layout.dim or len(rows) == 0:
            raise ValueError(f"an action chunk must be (T, {self.layout.dim}), got {rows.shape}")
        if obs_step > self.t:
            raise ValueError(f"chunk from step {obs_step} received at step {self.t}: from the future")
        if not np.isfinite(rows).all():
            self.rejected += 1
            return False
        rows = rows[: self.horizon]
        if self.mode == "open_loop":  # the robot held while it waited: the chunk starts now
            self.chunks = deque([(self.t, rows)])
            self._fresh = True
            return True
        self.latencies.append(self.t - obs_step)
        if obs_step + len(rows) <= self.t:  # every row is already in the past: nothing to use
            return True
        self._fresh = True
        if self.mode == "ensemble":
            self.chunks.append((obs_step, rows))
            return True
        current = self.chunks[-1] if self.chunks else None
        self.previous = current if current is not None and self._row(current, self.t) is not None else None
        self.chunks = deque([(obs_step, rows)])
        self.switch_step = self.t
        return True

    # -- actions -----------------------------------------------------------------------------
    @staticmethod
    def _row(chunk: tuple[int, np.ndarray], t: int) -> np.ndarray | None:
        start, rows = chunk
        return rows[t - start] if 0 <= t - start < len(rows) else None

    def _planned(self, t: int) -> np.ndarray | None:
        if self.mode == "open_loop":
            if not self.chunks or not 0 <= t - self.chunks[-1][0] < self.n_action_steps:
                return None
            self.seam = t == self.chunks[-1][0]
            return self.chunks[-1][1][t - self.chunks[-1][0]]
        if self.mode == "ensemble":
            while self.chunks and self._row(self.chunks[0], t) is None and self.chunks[0][0] < t:
                self.chunks.popleft()
            preds = [r for r in (self._row(c, t) for c in self.chunks) if r is not None]
            if not preds:
                return None
            self.seam = self._fresh
            return mean_action(np.stack(preds), np.exp(-self.decay * np.arange(len(preds))), self.layout)
        new = self._row(self.chunks[-1], t) if self.chunks else None
        if new is None:
            return None
        k = t - self.switch_step
        self.seam = self._fresh or (self.previous is not None and k < self.blend_steps)
        old = self._row(self.previous, t) if self.previous is not None else None
        if old is None or k >= self.blend_steps:
            return new
        w_new = (k + 1) / (self.blend_steps + 1)
        return mean_action(np.stack([old, new]), np.array([1 - w_new, w_new]), self.layout)

    def hold_action(self, state: Any = None) -> np.ndarray:
        """The last executed action with the chassis still (before any: the measured ``state``)."""
        base = self.last_action if self.last_action is not None else state
        if base is None:
            raise UnsafeActionError("nothing to hold: no action executed yet and no robot state given")
        hold = np.array(base, dtype=np.float64)
        if hold.shape != (self.layout.dim,) or not np.isfinite(hold).all():
            raise UnsafeActionError(f"cannot hold the robot: the state is not a finite ({self.layout.dim},)")
        if self.layout.chassis is not None:
            hold[self.layout.chassis] = 0.0
        for s in self.layout.quaternions:
            hold[s] = standardize_quaternions(hold[s])
        return hold

    def next_action(self, state: Any = None) -> np.ndarray:
        """The action for the current step (the hold action when no chunk covers it); advances a step."""
        self.seam = False
        action = self._planned(self.t)
        self.held = action is None or not np.isfinite(action).all()
        if self.held:
            action = self.hold_action(state)
            self.holds += 1
        else:
            action = np.array(action, dtype=np.float64)
            self.last_action = action
        self._fresh = False
        self.t += 1
        return action


# ----------------------------------------------------------------------------- simulated latency


class SimulatedLatency:
    """Drives a scheduler with an inference that takes ``latency_steps`` control steps (simulation).

    A chunk requested at step t (from the observation of step t) is delivered at step
    t + latency_steps; one request is in flight at a time, as with a real server.
    """

    def __init__(self, scheduler: ActionScheduler, latency_steps: int) -> None:
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
        self.scheduler, self.latency_steps = scheduler, int(latency_steps)
        self.pending: tuple[int, int, np.ndarray] | None = None  # (deliver at, observed at, chunk)
        self.requests = 0

    def reset(self) -> None:
        self.scheduler.reset()
        self.pending = None
        self.requests = 0

    def _deliver(self) -> None:
        if self.pending is not None and self.pending[0] <= self.scheduler.t:
            _, observed, chunk = self.pending
            self.pending = None
            self.scheduler.receive(chunk, observed)

    def step(self, infer: Callable[[], Any], state: Any = None) -> np.ndarray:
        """One control step; ``infer()`` computes a chunk from the current observation when asked."""
        sched = self.scheduler
        self._deliver()
        if self.pending is None and sched.wants_chunk():
            self.pending = (sched.t + self.latency_steps, sched.t, np.asarray(infer()))
            self.requests += 1
            self._deliver()
        return sched.next_action(state)


def latency_steps(latency_ms: float, control_hz: float) -> int:
    """Inference latency in whole control steps (rounded: below half a period counts as none)."""
    if latency_ms < 0 or control_hz <= 0:
        raise ValueError(f"latency_ms must be >= 0 and control_hz > 0, got {latency_ms}, {control_hz}")
    return int(np.floor(latency_ms * control_hz / 1000.0 + 0.5))


# ----------------------------------------------------------------------------- seams


def action_jumps(actions: Any, layout: ActionLayout) -> dict[str, dict[str, np.ndarray]]:
    """Per component, how much each executed action differs from the one before: ``(N - 1,)`` arrays.

    Poses: ``cm`` (position) and ``deg`` (rotation angle); the chassis step: ``cm`` (dx, dy) and
    ``deg`` (dyaw); scalars: ``value``.
    """
    a = np.asarray(actions, dtype=np.float64)
    d = np.diff(a, axis=0)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, kind, start, stop in layout.components:
        if kind == "pose":
            q = standardize_quaternions(a[:, start + 3 : stop])
            dot = np.abs((q[1:] * q[:-1]).sum(-1))
            out[name] = {
                "cm": 100 * np.linalg.norm(d[:, start : start + 3], axis=1),
                "deg": np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0))),
            }
        elif kind == "se2_delta":
            dyaw = np.mod(d[:, start + 2] + np.pi, 2 * np.pi) - np.pi
            out[name] = {
                "cm": 100 * np.linalg.norm(d[:, start : start + 2], axis=1),
                "deg": np.degrees(np.abs(dyaw)),
            }
        else:
            out[name] = {"value": np.abs(d[:, start])}
    return out


def seam_jumps(actions: Any, seams: Any, layout: ActionLayout) -> dict[str, dict[str, dict[str, float]]]:
    """The largest jump per component into a seam step (``seam``) and between other steps (``within``).

    ``seams[i]`` flags step i as the first step of a new chunk (or inside a blend); the jump into
    step i is ``actions[i] - actions[i - 1]``. A kind of step that never happened gives no entry.
    """
    flags = np.asarray(seams, dtype=bool)[1:]
    out: dict[str, dict[str, dict[str, float]]] = {"seam": {}, "within": {}}
    if len(flags) == 0:
        return out
    for name, units in action_jumps(actions, layout).items():
        for key, mask in (("seam", flags), ("within", ~flags)):
            if mask.any():
                out[key][name] = {unit: float(v[mask].max()) for unit, v in units.items()}
    return out
