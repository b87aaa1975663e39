"""Sparse encoder speed: synthetic 5 mm scenes, spconv vs pure-torch backend. Prints JSON.

    python benchmarks/sparse_encoder.py [--threads 2] [--repeats 5] [--dim 512] > result.json

Scenes are points sampled on the surfaces of a small room as the head camera sees it (floor,
back wall, a table, boxes on it), inside the default crop box, voxelized at 5 mm with
:func:`dspv2.pointcloud.voxelize`. Timings are per call, batch 1, after warm-up: ``infer`` = eval
mode under ``torch.no_grad`` (the robot's latency; on a CPU this runs the gather-GEMM inference
kernels whatever the backend), ``infer_backend_kernels`` = the same with those kernels switched off
(spconv's own CPU path for the spconv backend), ``infer_bf16`` = the bf16 inference copy
(:mod:`dspv2.policies.precision`; input layer fp32), ``train_fwd`` / ``train_fwd_bwd`` = training
mode forward, and forward + backward of a scalar loss. We report the median and the minimum
over the repeats: other jobs may share the CPU, and the minimum is the least disturbed run.
Also times :func:`dspv2.pointcloud.process_depth_to_voxels` on a synthetic 1280x720 depth image.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time

import numpy as np
import torch

from dspv2.models.sparse.layers import SPCONV_AVAILABLE
from dspv2.models.sparse_encoder import SparseEncoder, SparseEncoderConfig
from dspv2.pointcloud import PointCloudConfig, collate_voxels, process_depth_to_voxels, voxelize
from dspv2.policies.precision import low_precision_copy


def room_scene(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points in metres on a floor, a back wall, a table top and a few boxes."""
    rng = np.random.default_rng(seed)
    parts = {"floor": 0.35, "wall": 0.25, "table": 0.25, "boxes": 0.15}
    counts = {k: int(v * n) for k, v in parts.items()}
    counts["floor"] += n - sum(counts.values())
    floor = np.stack(
        [
            rng.uniform(0.3, 2.0, counts["floor"]),
            rng.uniform(-0.8, 0.8, counts["floor"]),
            np.zeros(counts["floor"]),
        ],
        1,
    )
    wall = np.stack(
        [
            np.full(counts["wall"], 1.95),
            rng.uniform(-0.8, 0.8, counts["wall"]),
            rng.uniform(0.0, 1.5, counts["wall"]),
        ],
        1,
    )
    table = np.stack(
        [
            rng.uniform(0.5, 1.2, counts["table"]),
            rng.uniform(-0.5, 0.5, counts["table"]),
            np.full(counts["table"], 0.75),
        ],
        1,
    )
    centres = rng.uniform([0.6, -0.4, 0.8], [1.1, 0.4, 0.85], (8, 3))
    boxes = centres[rng.integers(0, 8, counts["boxes"])] + rng.uniform(-0.05, 0.05, (counts["boxes"], 3))
    pts = np.concatenate([floor, wall, table, boxes])
    return pts + rng.normal(0, 0.001, pts.shape)  # sensor noise


def _time(fn, repeats: int, warmup: int = 2) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return {"median_ms": round(statistics.median(times), 1), "min_ms": round(min(times), 1)}


def bench_encoder(backend: str, points: int, dim: int, repeats: int) -> dict:
    coords, feats = voxelize(room_scene(points), 0.005)
    batch = collate_voxels([(coords, feats)])
    torch.manual_seed(0)
    enc = SparseEncoder(SparseEncoderConfig(backend=backend), dim)

    def infer(model=enc):
        model.eval()
        with torch.no_grad():
            return model(batch.coords, batch.feats, 1)

    def infer_backend_kernels():
        enc.cpu_inference_kernels = False
        try:
            return infer()
        finally:
            enc.cpu_inference_kernels = True

    bf16 = low_precision_copy(enc, torch.bfloat16)

    def train_fwd():
        enc.train()
        return enc(batch.coords, batch.feats, 1)

    def train_fwd_bwd():
        enc.zero_grad(set_to_none=True)
        out = train_fwd()
        (out.tokens.square().mean() + 0 * out.pos.sum()).backward()

    tokens = int(infer().num_tokens[0])
    return {
        "backend": backend,
        "points": points,
        "voxels": len(coords),
        "tokens": tokens,
        "dim_model": dim,
        "params_M": round(sum(p.numel() for p in enc.parameters()) / 1e6, 2),
        "infer": _time(infer, repeats),
        "infer_backend_kernels": _time(infer_backend_kernels, repeats),
        "infer_bf16": _time(lambda: infer(bf16), repeats),
        "train_fwd": _time(train_fwd, repeats),
        "train_fwd_bwd": _time(train_fwd_bwd, repeats),
    }


def bench_preprocess(repeats: int) -> dict:
    """Depth (1280x720 uint16 mm, a floor and a wall seen from 1.3 m up) -> voxels, default config."""
    h, w, fx, fy, cx, cy = 720, 1280, 748.0, 748.0, 640.0, 360.0
    pitch = np.deg2rad(35.0)
    # camera: +z forward tilted down by `pitch`, +y down; base: x forward, z up
    R = np.array([[0, -np.sin(pitch), np.cos(pitch)], [-1, 0, 0], [0, -np.cos(pitch), -np.sin(pitch)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.0, 0.0, 1.3)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1) @ R.T  # base-frame directions
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(rays[..., 2] < 0, -1.3 / rays[..., 2], np.inf)
        t_wall = np.where(rays[..., 0] > 0, 1.9 / rays[..., 0], np.inf)
    t = np.minimum(t_floor, t_wall)  # distance along the ray; depth = t (ray z-component is 1)
    depth = np.where(np.isfinite(t) & (t < 3.0), np.round(t * 1000), 0).astype(np.uint16)
    cfg = PointCloudConfig()
    coords, _ = process_depth_to_voxels(depth, (fx, fy, cx, cy), T, cfg)
    return {
        "image": [h, w],
        "valid_pixels": int((depth > 0).sum()),
        "voxels": len(coords),
        **_time(lambda: process_depth_to_voxels(depth, (fx, fy, cx, cy), T, cfg), repeats, warmup=1),
    }


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    if SPCONV_AVAILABLE:
        import spconv

        info["spconv"] = spconv.__version__
    return info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dim", type=int, default=512)
    parser.add_argument("--points", type=int, nargs="+", default=[20_000, 50_000])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    backends = (["spconv"] if SPCONV_AVAILABLE else []) + ["torch"]
    results = [bench_encoder(b, n, args.dim, args.repeats) for n in args.points for b in backends]
    report = {
        "benchmark": "sparse_encoder",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "note": "CPU shared with other jobs; compare min_ms across backends, medians are noisier",
        "encoder": results,
        "preprocess_depth_to_voxels": bench_preprocess(args.repeats),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
