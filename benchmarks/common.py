"""Shared helpers for the benchmarks: machine description, timing, a synthetic head-camera scene."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch


def machine() -> dict[str, Any]:
    """What the numbers were measured on (load average included: these machines are shared)."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": date.today().isoformat(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: int = 2) -> dict[str, float]:
    """Median / mean / min wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync(device)
        times.append(1000 * (time.perf_counter() - t))
    return {
        "median_ms": statistics.median(times),
        "mean_ms": statistics.fmean(times),
        "min_ms": min(times),
        "n": repeats,
    }


def synthetic_head_depth(width: int = 1280, height: int = 720, seed: int = 0) -> dict[str, np.ndarray]:
    """Depth (uint16 mm) of a floor and a table seen by a head camera 1.6 m up, pitched 40 deg down.

    Returns depth, intrinsics (the S1 head camera's, scaled to the size) and T_base_cam (OpenCV).
    """
    rng = np.random.default_rng(seed)
    s = width / 1280
    fx, fy, cx, cy = 748.029 * s, 747.688 * s, 633.376 * s, 355.198 * s
    pitch = np.deg2rad(40)
    r_base_cv = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking along base +x
    c, sn = np.cos(pitch), np.sin(pitch)
    r_pitch = np.array([[1, 0, 0], [0, c, sn], [0, -sn, c]])  # about the camera x axis, tilting +z down
    T = np.eye(4)
    T[:3, :3] = r_base_cv @ r_pitch
    T[:3, 3] = [0.05, 0.0, 1.6]
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(u.shape)], -1).reshape(-1, 3)
    dirs = rays @ T[:3, :3].T
    origin = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = -origin[2] / dirs[:, 2]
        depth = np.where(t_floor > 0, t_floor, np.inf)
        t_table = (0.75 - origin[2]) / dirs[:, 2]  # table top z = 0.75 over x 0.8..1.4, y -0.5..0.5
        hit = origin + t_table[:, None] * dirs
        on_table = (t_table > 0) & (hit[:, 0] > 0.8) & (hit[:, 0] < 1.4) & (np.abs(hit[:, 1]) < 0.5)
        depth = np.where(on_table & (t_table < depth), t_table, depth)
        z = depth + rng.normal(0, 0.002, depth.shape)  # camera-frame z (ray z component is 1)
        mm = np.where(np.isfinite(z) & (z < 5.0), np.round(z * 1000), 0)
    return {
        "depth": mm.astype(np.uint16).reshape(height, width),
        "intrinsics": np.array([fx, fy, cx, cy]),
        "T_base_cam": T,
    }


def write_result(result: dict[str, Any], name: str, out: str | None) -> None:
    """Print the JSON; with ``out`` also write it (a folder gets ``<name>_<date>.json``)."""
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        path = Path(out)
        if path.suffix != ".json":
            path = path / f"{name}_{result['machine']['date']}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
