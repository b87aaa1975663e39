"""``dspv2 bench serve``: latency of a served checkpoint, measured the way a robot client sees it.

Starts ``dspv2 serve`` on loopback in its own process, then sends N observations from one client
and from several at once (each client its own process, as robots would be), and reports per
request, as p50 / p95 / p99 in milliseconds:

- ``round_trip``: the client's send -> reply (what the control loop waits for);
- ``server``: message received -> reply ready, of which ``decode`` (msgpack and the input checks),
  ``queue`` (waiting for the one inference slot), ``preprocess`` (resizing, voxelization) and
  ``policy`` (the network);
- ``network``: ``round_trip - server`` (transport and msgpack both ways on loopback);
- ``client_pack``: packing the observation before sending.

Frames are a simulator observation at the policy's training size (``--frames sim``) or the same
scene resampled to the embodiment's native camera sizes (``--frames native``: a 1280x720 head with
depth and 640x360 wrists on the S1). The JSON goes to ``--out`` (a folder gets
``serve_latency_<date>.json``).

    dspv2 bench serve --checkpoint runs/pick_and_place --requests 200 --clients 1 4 --frames native
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("round_trip", "server", "decode", "queue", "preprocess", "policy", "network", "client_pack")


def start_server(
    checkpoint: str | Path, extra: list[str] | None = None, log_path: Path | None = None, timeout: float = 180
) -> tuple[subprocess.Popen, int, Path]:
    """``dspv2 serve --port 0`` in a subprocess; returns it, its port and its log file."""
    log_path = log_path or Path(tempfile.mkstemp(prefix="dspv2-serve-", suffix=".log")[1])
    cmd = [sys.executable, "-m", "dspv2.cli", "serve", "--checkpoint", str(checkpoint), "--port", "0"]
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([*cmd, *(extra or [])], stdout=log_file, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = re.search(r" on ws://[^:\s]+:(\d+)", log_path.read_text())
        if found:
            return proc, int(found.group(1)), log_path
        if proc.poll() is not None:
            raise RuntimeError(f"dspv2 serve exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}")
        time.sleep(0.1)
    proc.kill()
    raise TimeoutError(f"dspv2 serve did not listen within {timeout:.0f} s (log: {log_path})")


def stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def resample_frames(obs: dict[str, Any], sizes: dict[str, tuple[int, int]]) -> dict[str, Any]:
    """The observation with each camera resampled (nearest) to ``sizes[cam] = (H, W)``, intrinsics
    scaled with it (pixel centres), so the geometry of the scene is unchanged."""
    out = {k: v for k, v in obs.items() if not isinstance(v, dict)}
    for key in ("rgb", "depth", "intrinsics", "T_base_cam"):
        out[key] = dict(obs.get(key, {}))
    for cam, (h, w) in sizes.items():
        if cam not in out["rgb"]:
            continue
        h0, w0 = np.asarray(out["rgb"][cam]).shape[:2]
        rows = np.minimum(((np.arange(h) + 0.5) * h0 / h).astype(int), h0 - 1)
        cols = np.minimum(((np.arange(w) + 0.5) * w0 / w).astype(int), w0 - 1)
        out["rgb"][cam] = np.ascontiguousarray(np.asarray(out["rgb"][cam])[rows][:, cols])
        if cam in out["depth"]:
            out["depth"][cam] = np.ascontiguousarray(np.asarray(out["depth"][cam])[rows][:, cols])
        if cam in out["intrinsics"]:
            fx, fy, cx, cy = np.asarray(out["intrinsics"][cam], dtype=np.float64)
            sx, sy = w / w0, h / h0
            out["intrinsics"][cam] = np.array(
                [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5]
            )
    return out


def _client(
    uri: str, obs: dict[str, Any], requests: int, warmup: int, start_at: float
) -> list[dict[str, float]]:
    """One client process: ``warmup`` unrecorded requests, wait for the common start, then ``requests``."""
    from dspv2.serving.client import PolicyClient
    from dspv2.serving.protocol import pack

    with PolicyClient(uri, timeout=300) as client:
        trimmed = client.trim(obs)
        for _ in range(warmup):
            client.infer(trimmed)
        time.sleep(max(0.0, start_at - time.time()))
        out = []
        for _ in range(requests):
            tic = time.perf_counter()
            pack(trimmed)
            pack_ms = 1000 * (time.perf_counter() - tic)
            client.infer(trimmed)
            t = client.last_timing
            out.append(
                {
                    "round_trip": t["round_trip_ms"],
                    "server": t["server_ms"],
                    "decode": t["decode_ms"],
                    "queue": t["queue_ms"],
                    "preprocess": t["preprocess_ms"],
                    "policy": t["policy_ms"],
                    "network": t["round_trip_ms"] - t["server_ms"],
                    "client_pack": pack_ms,
                }
            )
    return out


def percentiles(samples: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {
        m: {f"p{q}": round(float(np.percentile([s[m] for s in samples], q)), 2) for q in (50, 95, 99)}
        for m in METRICS
    }


def _machine() -> dict[str, Any]:
    cpu = platform.processor()
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        )
    return {
        "date": date.today().isoformat(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def observation(
    task: str, size: int, frames: str, embodiment: dict[str, Any], seed: int = 0
) -> dict[str, Any]:
    """A simulator observation at ``size``; ``native``: resampled to the embodiment's camera sizes."""
    from dspv2.sim.env import make_env

    env = make_env(task, image_size=size)
    obs, _ = env.reset(seed=seed)
    env.close()
    if frames == "sim":
        return obs
    native = {c["name"]: (c["height"], c["width"]) for c in embodiment.get("cameras", []) if c["width"]}
    return resample_frames(obs, native)


def bench(args: argparse.Namespace) -> dict[str, Any]:
    from dspv2.serving.client import PolicyClient

    extra = ["--max-queue", str(max(args.clients)), *(["--device", args.device] if args.device else [])]
    proc, port, log_path = start_server(args.checkpoint, extra + list(args.serve_args or []))
    uri = f"ws://127.0.0.1:{port}"
    try:
        with PolicyClient(uri, timeout=300) as probe:
            meta = probe.metadata
        size = int(meta["image_size"][0])
        obs = observation(args.task, size, args.frames, meta["embodiment"])
        sizes = {
            cam: list(np.asarray(img).shape[:2]) for cam, img in obs["rgb"].items() if cam in meta["views"]
        }
        results: dict[str, Any] = {}
        ctx = multiprocessing.get_context("spawn")
        for n in args.clients:
            start_at = time.time() + 5.0 + 2.0 * n  # after every client's warm-up
            with ctx.Pool(n) as pool:
                jobs = [
                    pool.apply_async(_client, (uri, obs, args.requests, args.warmup, start_at))
                    for _ in range(n)
                ]
                samples = [s for job in jobs for s in job.get(timeout=3600)]
            results[str(n)] = {"requests": len(samples), "ms": percentiles(samples)}
            print(
                f"{n} client(s): round trip p50 {results[str(n)]['ms']['round_trip']['p50']:.1f} ms",
                file=sys.stderr,
            )
    finally:
        stop_server(proc)
    return {
        "benchmark": "serve_latency",
        "machine": _machine(),
        "checkpoint": str(Path(args.checkpoint).resolve()),
        "policy": meta["policy"],
        "frames": args.frames,
        "camera_sizes_hw": sizes,
        "server": {"args": extra + list(args.serve_args or []), "log": str(log_path)},
        "requests_per_client": args.requests,
        "results": results,
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 bench serve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="pretrained folder, checkpoint folder or run folder")
    p.add_argument("--requests", type=int, default=100, help="recorded requests per client")
    p.add_argument("--warmup", type=int, default=5, help="unrecorded requests per client first")
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4], help="concurrent clients, one run each")
    p.add_argument("--frames", choices=["sim", "native"], default="sim", help="camera sizes (see above)")
    p.add_argument("--task", default="PickAndPlace", help="simulator scene the observation comes from")
    p.add_argument("--device", help="the server's device (default: its own)")
    p.add_argument("--out", default="benchmarks/results", help="folder or .json file")
    p.add_argument("serve_args", nargs="*", help="more `dspv2 serve` options, after --")
    args = p.parse_args(argv)
    if args.requests < 1 or min(args.clients) < 1 or args.warmup < 0:
        p.error("--requests and --clients must be >= 1, --warmup >= 0")
    result = bench(args)
    text = json.dumps(result, indent=2)
    print(text)
    out = Path(args.out)
    if out.suffix != ".json":
        out = out / f"serve_latency_{result['machine']['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    print(f"written: {out}", file=sys.stderr)
    return 0
