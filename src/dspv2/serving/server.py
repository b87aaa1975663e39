"""``dspv2 serve``: serve a checkpoint over websocket + msgpack.

On connect the server sends the policy's metadata (method, embodiment layout, cameras, image size,
chunk size, control hints). Each message from the client is one raw observation (the simulator's
layout: ``rgb``, ``depth``, ``intrinsics``, ``T_base_cam``, ``state``) — or, for methods that look
at To > 1 frames (``n_obs_steps`` in the metadata), ``{"history": [To observations, oldest
first]}`` (the client keeps the history, so the server holds no per-robot state); the reply is
``{"actions": (T, D) float32 in robot units, "timing": {...}}`` or ``{"error": "..."}`` — a bad
observation never takes the server down. ``GET /healthz`` answers 200 for load balancers and
watchdogs.

    dspv2 serve --checkpoint runs/pick_and_place --port 8000
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http
import logging
import time
from pathlib import Path
from typing import Any

from dspv2.serving.protocol import pack, unpack
from dspv2.threads import add_threads_argument, configure_threads

log = logging.getLogger(__name__)


class PolicyRuntime:
    """A loaded policy plus its observation processor: raw observation -> action chunk."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu") -> None:
        import torch

        from dspv2.configs import to_dict
        from dspv2.evaluation.rollout import resolve_checkpoint
        from dspv2.observation import ObservationProcessor
        from dspv2.policies.base import Policy

        self.torch = torch
        self.path = resolve_checkpoint(checkpoint)
        self.policy = Policy.from_pretrained(self.path, device=device)
        cfg = self.policy.config
        self.processor = ObservationProcessor(cfg.observation, device)
        self.metadata = {
            "policy": self.policy.name,
            "checkpoint": str(self.path),
            "embodiment": to_dict(self.policy.embodiment),
            "views": list(cfg.observation.views),
            "image_size": list(cfg.observation.image_size),
            "depth_camera": cfg.observation.depth_camera if cfg.observation.needs_depth else None,
            "chunk_size": cfg.chunk_size,
            "n_action_steps": cfg.n_action_steps,
            "n_obs_steps": cfg.n_obs_steps,
            "first_executed": cfg.first_executed,
        }

    def infer(self, message: dict[str, Any]) -> dict[str, Any]:
        """One observation, or ``{"history": [obs_{t-To+1}, ..., obs_t]}`` for methods with To > 1."""
        t0 = time.perf_counter()
        to = self.policy.config.n_obs_steps
        if "history" in message:
            frames = message["history"]
            if not isinstance(frames, list) or len(frames) != to:
                raise ValueError(f"'history' must be a list of {to} observations (oldest first)")
            batch = self.policy.stack_frames([self.processor(f) for f in frames])
        elif to > 1:
            raise ValueError(
                f"{self.policy.name} looks at {to} frames: send {{'history': [{to} observations]}}"
            )
        else:
            batch = self.processor(message)
        t1 = time.perf_counter()
        chunk = self.policy.predict_action_chunk(batch)[0]
        actions = chunk.float().cpu().numpy()
        t2 = time.perf_counter()
        return {
            "actions": actions,
            "timing": {"preprocess_ms": 1000 * (t1 - t0), "policy_ms": 1000 * (t2 - t1)},
        }


def _closed_quietly(handler: Any) -> Any:
    """A client that goes away (network drop, killed process) is one log line, not a traceback."""
    from websockets.exceptions import ConnectionClosed

    async def run(websocket: Any) -> None:
        try:
            await handler(websocket)
        except ConnectionClosed as err:
            log.info("client %s disconnected (%s)", getattr(websocket, "remote_address", "?"), err)

    return run


def _health(connection: Any, request: Any) -> Any:
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "ok\n")
    return None


async def serve(runtime: PolicyRuntime, host: str = "0.0.0.0", port: int = 8000, ready: Any = None) -> None:
    """Run until cancelled. ``ready`` (a threading.Event) is set once the port is listening."""
    from websockets.asyncio.server import serve as ws_serve

    lock = asyncio.Lock()  # one inference at a time; clients queue

    async def handler(websocket: Any) -> None:
        await websocket.send(pack({"metadata": runtime.metadata}))
        async for message in websocket:
            try:
                obs = unpack(message)
                if not isinstance(obs, dict):
                    raise TypeError(f"an observation must be a mapping, got {type(obs).__name__}")
                async with lock:
                    reply = await asyncio.to_thread(runtime.infer, obs)
            except Exception as err:  # report to the client, keep serving
                log.warning("bad request: %s", err)
                reply = {"error": f"{type(err).__name__}: {err}"}
            await websocket.send(pack(reply))

    async with ws_serve(
        _closed_quietly(handler), host, port, process_request=_health, max_size=2**27
    ) as server:
        if ready is not None:
            ready.port = server.sockets[0].getsockname()[1]
            ready.set()
        await server.serve_forever()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dspv2 serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="pretrained folder, checkpoint folder or run folder")
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    add_threads_argument(p)
    args = p.parse_args(argv)
    args.device = args.device or ("cuda" if _cuda() else "cpu")  # after parsing: --help needs no torch
    configure_threads(args.threads, args.device)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    runtime = PolicyRuntime(args.checkpoint, args.device)
    log.info("serving %s (%s) on ws://%s:%d", runtime.metadata["policy"], runtime.path, args.host, args.port)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve(runtime, args.host, args.port))
    return 0


def _cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())
