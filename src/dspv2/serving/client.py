"""Robot-side client: numpy + websockets + msgpack only (no torch), so it runs on the robot's computer.

    client = PolicyClient("ws://gpu-box:8000")                # token: DSPV2_TOKEN or token=...
    executor = ChunkExecutor(client, mode="async", control_hz=10)   # or "open_loop", "ensemble"
    executor.reset()
    while True:                                               # at control_hz
        action = executor.act(read_observation())            # (D,) in robot units
        send_to_robot(action)

A policy trained with ``observation.odometry`` (``client.metadata["odometry"]``) also reads
``obs["odometry"]``: the base's x, y (m), yaw (rad) in the frame of its pose when the episode
started (reset the wheel odometry, or subtract the start pose, at ``executor.reset()``).

The executor is :class:`dspv2.execution.ActionScheduler`, the same code ``dspv2 eval --executor``
runs in simulation. ``open_loop`` blocks while it waits for a chunk (the robot holds its last
command), then executes ``n_action_steps`` of it. ``ensemble`` and ``async`` run the inference in a
background thread: ``act()`` waits at most half a control period for a requested chunk and
otherwise goes on with the current one (or the hold action), so the control loop keeps its rate.
The rows whose time passed during inference are dropped, measured from timestamps
(``round(elapsed_s * control_hz)``).

Safety: a chunk holding NaN or inf is never executed. The executor logs a warning, sends the hold
action (the last executed action with the chassis still; before any, the measured state with the
chassis still) and asks again at the next step; ``executor.rejected`` counts such chunks. A server
error (``RuntimeError``, ``ServerBusy``) or a lost connection (``ConnectionError``) is raised from
``act()``: command ``executor.hold_action()`` and decide whether to retry.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

import numpy as np

from dspv2.execution import ActionLayout, ActionScheduler
from dspv2.serving.protocol import TOKEN_ENV, pack, unpack

log = logging.getLogger(__name__)

REPLY_LIMIT = 16 * 2**20  # metadata and action chunks are a few kB


class ServerBusy(RuntimeError):
    """The server's queue is full; the request was not run. Retry later or add a server."""


class PolicyClient:
    """One websocket connection to ``dspv2 serve``; ``metadata`` arrives on connect.

    Args:
        uri: ``ws://host:port``.
        timeout: seconds to wait for the connection and for each reply.
        token: the server's shared token (default: the ``DSPV2_TOKEN`` environment variable).
    """

    def __init__(self, uri: str, timeout: float = 30.0, token: str | None = None) -> None:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        token = token if token is not None else os.environ.get(TOKEN_ENV)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            self._conn = connect(
                uri, open_timeout=timeout, max_size=REPLY_LIMIT, additional_headers=headers, compression=None
            )
        except InvalidStatus as err:
            status = err.response.status_code
            hint = f" (wrong or missing token: pass token= or set {TOKEN_ENV})" if status == 401 else ""
            raise ConnectionRefusedError(
                f"policy server {uri} refused the connection: HTTP {status}{hint}"
            ) from None
        self._ws = self._conn.__enter__()
        first = unpack(self._ws.recv(timeout=timeout))
        self.metadata: dict[str, Any] = first["metadata"]
        self.timeout = timeout
        self.last_timing: dict[str, float] = {}
        self._lock = threading.Lock()  # one request at a time on the connection, whichever thread asks

    def trim(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Only what the policy reads (its views, its depth camera, the state, the odometry): less to send."""
        if "views" not in self.metadata:  # a server that does not say: send everything
            return obs
        if "history" in obs:
            return {"history": [self.trim(o) for o in obs["history"]]}
        views = list(self.metadata["views"])
        depth = self.metadata.get("depth_camera")
        cams = set(views) | ({depth} if depth else set())
        out: dict[str, Any] = {k: v for k, v in obs.items() if k in ("state", "odometry")}
        for key in ("rgb", "intrinsics", "T_base_cam"):
            if isinstance(obs.get(key), dict):
                out[key] = {c: v for c, v in obs[key].items() if c in cams}
        if depth and isinstance(obs.get("depth"), dict):
            out["depth"] = {c: v for c, v in obs["depth"].items() if c == depth}
        return out

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        """One observation -> the action chunk (T, D); raises RuntimeError with the server's message."""
        from websockets.exceptions import ConnectionClosed

        data = pack(self.trim(obs))
        limit = self.metadata.get("max_message_bytes")
        if limit and len(data) > limit:
            raise ValueError(
                f"observation is {len(data)} bytes, the server accepts at most {limit}: "
                "are the images larger than the cameras the policy was trained for?"
            )
        with self._lock:
            tic = time.perf_counter()
            try:
                self._ws.send(data)
                reply = unpack(self._ws.recv(timeout=self.timeout))
            except ConnectionClosed as err:
                raise ConnectionError(f"policy server closed the connection: {err}") from err
            round_trip = time.perf_counter() - tic
        if "error" in reply:
            if reply.get("busy"):
                raise ServerBusy(f"policy server: {reply['error']}")
            raise RuntimeError(f"policy server: {reply['error']}")
        self.last_timing = {**reply.get("timing", {}), "round_trip_ms": 1000 * round_trip}
        return np.asarray(reply["actions"])

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class ChunkExecutor:
    """Turns the server's chunks into one action per control step (see the module docstring).

    Args:
        client: a :class:`PolicyClient` (or anything with ``metadata`` and ``infer(obs)``).
        mode: ``open_loop``, ``ensemble`` or ``async``.
        decay: temporal-ensembling weight decay.
        control_hz: the rate ``act()`` is called at; converts measured latency into steps.
        request_at: ``async``: ask for the next chunk when this many actions remain (None = the
            measured latency in steps plus ``blend_steps``).
        blend_steps: ``async``: steps over which the old chunk is blended into the new one.
        n_action_steps: ``open_loop``: actions executed per chunk (default: the policy's).
    """

    def __init__(
        self,
        client: Any,
        mode: str = "open_loop",
        decay: float = 0.01,
        control_hz: float = 10.0,
        request_at: int | None = None,
        blend_steps: int = 3,
        n_action_steps: int | None = None,
    ) -> None:
        if control_hz <= 0:
            raise ValueError(f"control_hz must be > 0, got {control_hz}")
        meta = client.metadata
        self.client, self.mode, self.control_hz = client, mode, float(control_hz)
        self.first = int(meta.get("first_executed", 0))
        self.n_obs = int(meta.get("n_obs_steps", 1))
        self.scheduler = ActionScheduler(
            ActionLayout.from_embodiment(meta["embodiment"]),
            horizon=int(meta["chunk_size"]) - self.first,
            n_action_steps=n_action_steps or int(meta["n_action_steps"]),
            mode=mode,  # type: ignore[arg-type]
            ensemble_decay=decay,
            request_at=request_at,
            blend_steps=blend_steps,
        )
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dspv2-infer")
        self.pending: tuple[Future, int, float] | None = None  # (reply, step, time of the request)
        self.reset()

    @property
    def rejected(self) -> int:
        """Chunks refused because they held NaN / inf."""
        return self.scheduler.rejected

    def reset(self) -> None:
        """A new episode. A request still in flight finishes, and its chunk is dropped."""
        self.scheduler.reset()
        self.history: deque[dict[str, Any]] = deque(maxlen=self.n_obs)
        self.pending = None
        self._state: Any = None

    def hold_action(self) -> np.ndarray:
        """The action that holds the robot (last executed action, chassis still)."""
        return self.scheduler.hold_action(self._state)

    def _collect(self, now: float, wait: float) -> None:
        if self.pending is None:
            return
        future, step, asked = self.pending
        try:
            chunk = future.result(timeout=wait)
        except FutureTimeout:
            if self.mode == "open_loop":
                self.pending = None
                raise TimeoutError(f"no action chunk from the policy server within {wait:.1f} s") from None
            return
        finally:
            if future.done():
                self.pending = None
        elapsed = round((now - asked) * self.control_hz)
        observed = max(0, self.scheduler.t - elapsed) if self.mode != "open_loop" else step
        if not self.scheduler.receive(np.asarray(chunk)[self.first :], observed):
            log.warning("refused an action chunk holding NaN/inf: holding the robot and asking again")

    def act(self, obs: dict[str, Any], now: float | None = None) -> np.ndarray:
        """The action for this control step; ``now`` (seconds, monotonic) defaults to the clock."""
        now = time.monotonic() if now is None else now
        if not self.history:
            self.history.extend([obs] * self.n_obs)  # episode start: repeat the first frame
        else:
            self.history.append(obs)
        self._state = obs.get("state")
        self._collect(now, wait=0)
        sched = self.scheduler
        if self.pending is None and sched.wants_chunk():
            message = self.history[-1] if self.n_obs == 1 else {"history": list(self.history)}
            self.pending = (self._pool.submit(self.client.infer, message), sched.t, now)
            timeout = getattr(self.client, "timeout", 30.0)
            self._collect(now, wait=timeout if self.mode == "open_loop" else 0.5 / self.control_hz)
        return sched.next_action(self._state)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
