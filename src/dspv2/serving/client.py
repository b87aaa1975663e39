"""Robot-side client: numpy + websockets + msgpack only (no torch), so it runs on the robot's computer.

    client = PolicyClient("ws://gpu-box:8000")
    executor = ChunkExecutor(client, mode="open_loop")      # or "ensemble"
    executor.reset()
    while True:
        action = executor.act(read_observation())            # (D,) in robot units
        send_to_robot(action)

``open_loop`` executes ``n_action_steps`` actions of each chunk and then asks again (the authors'
scheme); ``ensemble`` asks every step and averages the overlapping predictions of the current step
with exponential weights (ACT's temporal ensembling), then re-normalizes quaternions.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from dspv2.serving.protocol import pack, unpack


class PolicyClient:
    """One websocket connection to ``dspv2 serve``; ``metadata`` arrives on connect."""

    def __init__(self, uri: str, timeout: float = 30.0) -> None:
        from websockets.sync.client import connect

        self._conn = connect(uri, open_timeout=timeout, max_size=2**27)
        self._ws = self._conn.__enter__()
        first = unpack(self._ws.recv(timeout=timeout))
        self.metadata: dict[str, Any] = first["metadata"]
        self.timeout = timeout

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        """One observation -> the action chunk (T, D); raises RuntimeError with the server's message."""
        self._ws.send(pack(obs))
        reply = unpack(self._ws.recv(timeout=self.timeout))
        if "error" in reply:
            raise RuntimeError(f"policy server: {reply['error']}")
        self.last_timing = reply.get("timing", {})
        return np.asarray(reply["actions"])

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _quaternion_slices(embodiment: dict[str, Any]) -> list[slice]:
    out, start = [], 0
    dims = {"se2_delta": 3, "pose": 7, "scalar": 1}
    for comp in embodiment["components"]:
        d = dims[comp["kind"]]
        if comp["kind"] == "pose":
            out.append(slice(start + 3, start + 7))
        start += d
    return out


class ChunkExecutor:
    """Turns chunks into one action per control step (open loop or temporal ensembling)."""

    def __init__(self, client: PolicyClient, mode: str = "open_loop", decay: float = 0.01) -> None:
        if mode not in ("open_loop", "ensemble"):
            raise ValueError(f"mode must be 'open_loop' or 'ensemble', got {mode!r}")
        self.client, self.mode, self.decay = client, mode, decay
        meta = client.metadata
        self.first = int(meta.get("first_executed", 0))
        self.steps = int(meta["n_action_steps"])
        self.n_obs = int(meta.get("n_obs_steps", 1))
        self.horizon = int(meta["chunk_size"]) - self.first
        self.quats = _quaternion_slices(meta["embodiment"])
        self.reset()

    def reset(self) -> None:
        self.queue: deque[np.ndarray] = deque()
        self.chunks: deque[tuple[int, np.ndarray]] = deque()
        self.history: deque[dict[str, Any]] = deque(maxlen=self.n_obs)
        self.t = 0

    def _infer(self) -> np.ndarray:
        if self.n_obs == 1:
            return self.client.infer(self.history[-1])[self.first :]
        return self.client.infer({"history": list(self.history)})[self.first :]

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The action for this control step; every observation enters the history (To > 1)."""
        if not self.history:
            self.history.extend([obs] * self.n_obs)  # episode start: repeat the first frame
        else:
            self.history.append(obs)
        if self.mode == "open_loop":
            if not self.queue:
                self.queue.extend(self._infer()[: self.steps])
            action = self.queue.popleft()
        else:
            self.chunks.append((self.t, self._infer()))
            while self.t - self.chunks[0][0] >= self.horizon:
                self.chunks.popleft()
            preds = np.stack([c[self.t - t0] for t0, c in self.chunks])
            w = np.exp(-self.decay * np.arange(len(preds)))
            action = (preds * (w / w.sum())[:, None]).sum(0)
            for s in self.quats:
                q = action[s]
                q = q / max(np.linalg.norm(q), 1e-12)
                action[s] = q if q[3] >= 0 else -q
        self.t += 1
        return action
