"""``dspv2 serve``: serve a checkpoint over websocket + msgpack, for a robot's client.

On connect the server sends the policy's metadata (method, embodiment layout, cameras, image size,
chunk size, the largest message it accepts). Each message from the client is one raw observation
(the simulator's layout: ``rgb``, ``depth``, ``intrinsics``, ``T_base_cam``, ``state``, and
``odometry`` for policies that read it, ``metadata["odometry"]``) — or, for
methods that look at To > 1 frames (``n_obs_steps`` in the metadata), ``{"history": [To
observations, oldest first]}`` (the client keeps the history, so the server holds no per-robot
state). The reply is ``{"actions": (T, D) float32 in robot units, "timing": {...}}`` or
``{"error": "..."}`` (plus ``"busy": true`` when the queue is full). A bad message never takes the
server down, and no reply ever carries a NaN: inputs are checked (finite, shapes, dtypes, frame
sizes against the intrinsics and the cameras) and so are the actions (finite, within the
embodiment's limits); a failed check is an error naming the field. ``GET /healthz`` answers 200.

One inference runs at a time; requests from several clients wait in arrival order. At most
``--max-queue`` requests are admitted (running plus waiting); beyond that the server answers
"busy" at once instead of letting the queue and everyone's latency grow.

    dspv2 serve --checkpoint runs/pick_and_place                      # 127.0.0.1:8000
    DSPV2_TOKEN=secret dspv2 serve --checkpoint runs/pick_and_place --host 0.0.0.0
    dspv2 serve --checkpoint runs/pick_and_place --precision bf16     # CPUs with AMX, CUDA
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hmac
import http
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from dspv2.serving.protocol import TOKEN_ENV, pack, unpack
from dspv2.threads import add_threads_argument, configure_threads

log = logging.getLogger(__name__)

DEFAULT_MAX_QUEUE = 4
MESSAGE_OVERHEAD = 64 * 2**10  # msgpack keys, state, intrinsics and transforms of one frame


class PolicyRuntime:
    """A loaded policy plus its observation processor: raw observation -> checked action chunk.

    Args:
        checkpoint: pretrained folder, checkpoint folder or run folder.
        device: ``cpu`` or ``cuda``.
        max_camera_resolution: (width, height) of the largest frame accepted from any camera;
            default: each camera's native size in the embodiment (1920x1080 when unknown), at least
            the size the policy was trained on.
        precision: ``fp32`` (reference) or ``bf16`` inference (:mod:`dspv2.policies.precision`).
    """

    def __init__(
        self,
        checkpoint: str | Path,
        device: str = "cpu",
        max_camera_resolution: tuple[int, int] | None = None,
        precision: str = "fp32",
    ) -> None:
        import torch

        from dspv2.configs import to_dict
        from dspv2.evaluation.rollout import resolve_checkpoint
        from dspv2.observation import ObservationProcessor, legal_image_sizes
        from dspv2.policies.base import Policy

        self.torch = torch
        self.path = resolve_checkpoint(checkpoint)
        self.policy = Policy.from_pretrained(self.path, device=device, precision=precision)
        cfg = self.policy.config
        spec = cfg.observation
        sizes = legal_image_sizes(spec, self.policy.embodiment)
        if max_camera_resolution is not None:
            w, h = max_camera_resolution
            sizes = {view: (int(h), int(w)) for view in sizes}
        self.max_image_size = sizes
        self.processor = ObservationProcessor(
            spec, device, embodiment=self.policy.embodiment, max_image_size=sizes
        )
        self.max_message_bytes = largest_message_bytes(spec, sizes, cfg.n_obs_steps)
        if spec.needs_depth:  # compile the voxelization kernels now, not on the robot's first request
            from dspv2 import pointcloud_jit

            pointcloud_jit.warm_up()
        self.metadata = {
            "policy": self.policy.name,
            "checkpoint": str(self.path),
            "embodiment": to_dict(self.policy.embodiment),
            "views": list(spec.views),
            "image_size": list(spec.image_size),
            "depth_camera": spec.depth_camera if spec.needs_depth else None,
            "odometry": spec.odometry,  # the client sends the base's pose since the episode start
            "chunk_size": cfg.chunk_size,
            "n_action_steps": cfg.n_action_steps,
            "n_obs_steps": cfg.n_obs_steps,
            "first_executed": cfg.first_executed,
            "max_message_bytes": self.max_message_bytes,
            "max_image_size": {view: list(hw) for view, hw in sizes.items()},
            "precision": precision,
        }

    def frames(self, message: Any) -> list[tuple[str, dict[str, Any]]]:
        """The observation frames of a message, each with its place in the message (for errors)."""
        from dspv2.observation import ObservationError

        to = self.policy.config.n_obs_steps
        if not isinstance(message, dict):
            raise ObservationError("message", f"must be a mapping, got {type(message).__name__}")
        if "history" in message:
            history = message["history"]
            if not isinstance(history, list) or len(history) != to:
                raise ObservationError("history", f"must be a list of {to} observations (oldest first)")
            return [(f"history[{i}].", frame) for i, frame in enumerate(history)]
        if to > 1:
            raise ObservationError(
                "message", f"{self.policy.name} looks at {to} frames: send {{'history': [{to} observations]}}"
            )
        return [("", message)]

    def check(self, message: Any) -> None:
        """Refuse a message the policy cannot use (cheap: no image processing)."""
        from dspv2.observation import check_raw_observation

        spec, emb = self.policy.config.observation, self.policy.embodiment
        for where, frame in self.frames(message):
            check_raw_observation(frame, spec, emb, self.max_image_size, where)

    def infer(self, message: dict[str, Any]) -> dict[str, Any]:
        """One observation, or ``{"history": [obs_{t-To+1}, ..., obs_t]}`` for methods with To > 1."""
        t0 = time.perf_counter()
        frames = [frame for _, frame in self.frames(message)]
        if len(frames) > 1:
            batch = self.policy.stack_frames([self.processor(f) for f in frames])
        else:
            batch = self.processor(frames[0])
        t1 = time.perf_counter()
        chunk = self.policy.predict_action_chunk(batch)[0]
        actions = chunk.float().cpu().numpy()
        t2 = time.perf_counter()
        self.policy.embodiment.check_values(actions, "actions")
        return {
            "actions": actions,
            "timing": {"preprocess_ms": 1000 * (t1 - t0), "policy_ms": 1000 * (t2 - t1)},
        }


def largest_message_bytes(spec: Any, sizes: dict[str, tuple[int, int]], n_obs_steps: int) -> int:
    """The size of the policy's largest legal message: every camera it reads at its largest legal
    frame (rgb uint8, depth at 8 bytes a pixel), To frames, plus room for the small entries."""
    per_frame = MESSAGE_OVERHEAD
    for view, (h, w) in sizes.items():
        per_frame += h * w * 3 + (h * w * 8 if spec.needs_depth and view == spec.depth_camera else 0)
    return n_obs_steps * per_frame + MESSAGE_OVERHEAD


def _peer(connection: Any) -> str:
    address = getattr(connection, "remote_address", None)
    return f"{address[0]}:{address[1]}" if address else "client"


def _request_handler(token: str | None) -> Any:
    """``/healthz`` for watchdogs; with a token, refuse connections lacking ``Authorization: Bearer``."""
    expected = f"Bearer {token}".encode() if token else None

    def process_request(connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        if expected is not None:
            given = request.headers.get("Authorization", "").encode()
            if not hmac.compare_digest(given, expected):
                log.warning("%s: refused: missing or wrong token", _peer(connection))
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        return None

    return process_request


async def serve(
    runtime: PolicyRuntime,
    host: str = "127.0.0.1",
    port: int = 8000,
    ready: Any = None,
    token: str | None = None,
    max_queue: int = DEFAULT_MAX_QUEUE,
) -> None:
    """Run until cancelled. ``ready`` (a threading.Event) is set once the port is listening."""
    from websockets.asyncio.server import serve as ws_serve
    from websockets.exceptions import ConnectionClosed

    if max_queue < 1:
        raise ValueError(f"max_queue must be >= 1, got {max_queue}")
    lock = asyncio.Lock()  # one inference at a time; waiters are served in arrival order
    admitted = 0  # requests running or waiting for the lock

    async def respond(message: Any, peer: str) -> dict[str, Any]:
        nonlocal admitted
        received = time.perf_counter()
        try:
            if isinstance(message, str):
                raise TypeError("send binary msgpack frames, not text")
            obs = unpack(message)
            runtime.check(obs)
            decoded = time.perf_counter()
        except Exception as err:  # a bad message: answer it, keep serving
            log.warning("%s: bad request: %s", peer, err)
            return {"error": f"{type(err).__name__}: {err}"}
        if admitted >= max_queue:
            log.warning("%s: busy, %d requests admitted (--max-queue %d)", peer, admitted, max_queue)
            return {
                "error": f"busy: {admitted} requests already queued (max {max_queue}); retry later",
                "busy": True,
            }
        admitted += 1
        try:
            async with lock:
                started = time.perf_counter()
                reply = await asyncio.to_thread(runtime.infer, obs)
        except Exception as err:  # e.g. actions beyond the embodiment's limits
            log.warning("%s: refused: %s", peer, err)
            return {"error": f"{type(err).__name__}: {err}"}
        finally:
            admitted -= 1
        reply["timing"]["decode_ms"] = 1000 * (decoded - received)  # msgpack and the input checks
        reply["timing"]["queue_ms"] = 1000 * (started - decoded)  # waiting for the inference slot
        reply["timing"]["server_ms"] = 1000 * (time.perf_counter() - received)
        return reply

    async def handler(websocket: Any) -> None:
        peer = _peer(websocket)
        log.info("%s: connected", peer)
        try:
            await websocket.send(pack({"metadata": runtime.metadata}))
            async for message in websocket:
                await websocket.send(pack(await respond(message, peer)))
        except ConnectionClosed as err:  # a client that goes away is not an error: no traceback
            codes = [frame.code for frame in (err.sent, err.rcvd) if frame is not None]
            if 1009 in codes:
                log.warning("%s: closed: message larger than %d bytes", peer, runtime.max_message_bytes)
            else:
                log.info("%s: disconnected (%s)", peer, codes[0] if codes else "no close frame")
            return
        log.info("%s: disconnected", peer)

    async with ws_serve(
        handler,
        host,
        port,
        process_request=_request_handler(token),
        max_size=runtime.max_message_bytes,
        compression=None,  # images barely compress; deflate would cost latency on both ends
    ) as server:
        bound = server.sockets[0].getsockname()
        log.info(
            "serving %s (%s) on ws://%s:%d", runtime.metadata["policy"], runtime.path, bound[0], bound[1]
        )
        if ready is not None:
            ready.port = bound[1]
            ready.set()
        await server.serve_forever()


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x720, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"expected a positive WIDTHxHEIGHT, got {text!r}")
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dspv2 serve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="pretrained folder, checkpoint folder or run folder")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8000, help="0 = any free port (logged)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--token", default=os.environ.get(TOKEN_ENV), help=f"shared token (default: ${TOKEN_ENV})")
    p.add_argument("--max-queue", type=int, default=DEFAULT_MAX_QUEUE, help="requests admitted at once")
    p.add_argument(
        "--max-camera-resolution", type=_resolution, help="WIDTHxHEIGHT of the largest frame accepted"
    )
    p.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="inference precision")
    add_threads_argument(p)
    return p


def main(argv: list[str]) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.max_queue < 1:
        p.error(f"--max-queue must be >= 1, got {args.max_queue}")
    device = args.device or ("cuda" if _cuda() else "cpu")
    configure_threads(args.threads, device)
    runtime = PolicyRuntime(
        args.checkpoint,
        device=device,
        max_camera_resolution=args.max_camera_resolution,
        precision=args.precision,
    )
    if not args.token and args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning(
            "listening on %s without a token: anyone who reaches the port can drive the robot", args.host
        )
    try:
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(serve(runtime, args.host, args.port, token=args.token, max_queue=args.max_queue))
    except OSError as err:  # e.g. the port is in use
        print(
            f"dspv2 serve: cannot listen on {args.host}:{args.port}: {err.strerror or err}", file=sys.stderr
        )
        return 2
    return 0


def _cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())
