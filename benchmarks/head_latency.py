"""Network evaluations and latency per action chunk: Dense Head vs diffusion heads vs WB-VIMA's chain.

Usage::

    python benchmarks/head_latency.py [--methods dspv2 dspv2_diffusion dp dp3 wbvima] \
        [--configs small paper] [--devices cpu cuda] [--threads 2] [--out benchmarks/results]

For every method and size (batch 1, random init, one observation as the method consumes it):

- ``head_evals_per_chunk``: sequential evaluations of the action head per chunk -- ceil(log2 T)
  Dense Head passes (DSPv2), K denoiser calls (diffusion heads), parts x K (WB-VIMA) -- counted
  by the heads themselves, not computed from the config;
- ``head_ms``: the head alone, from precomputed condition features;
- ``chunk_ms``: ``predict_action_chunk`` end to end (encoders + head; no preprocessing);
- parameter counts.

Timing is round-robin over the methods of one size (one call of each per round), so the load of a
shared machine spreads over all methods; ``min_ms`` is the least disturbed figure.

The paper configs of dspv2 / dspv2_diffusion use a random init of the DINOv2-base architecture
(ViT-B/14) because weights cannot be downloaded here: same arithmetic, same latency. Point clouds
are random points in the crop box (latency does not depend on their content); DSPv2's voxels come
from a synthetic 1280x720 head depth image (floor + table). Images are random uint8.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, sync, synthetic_head_depth, write_result  # noqa: E402
from dspv2.constants import OBS_IMAGES, OBS_POINTS, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS  # noqa: E402
from dspv2.models.vision import VisionEncoderConfig  # noqa: E402
from dspv2.observation import cloud_voxels  # noqa: E402
from dspv2.policies import Policy, PolicyConfig, make_policy  # noqa: E402

METHODS = ("dspv2", "dspv2_diffusion", "dp", "dp3", "wbvima")


def build_config(method: str, size: str) -> PolicyConfig:
    module = __import__(f"dspv2.policies.{method}.configuration_{method}", fromlist=["paper_config"])
    cfg = (module.paper_config if size == "paper" else module.small_config)()
    if method.startswith("dspv2") and cfg.vision.pretrained is not None:
        v = cfg.vision
        cfg.vision = VisionEncoderConfig(
            pretrained=None, finetune=v.finetune, hidden_size=768, num_layers=12, num_heads=12, patch_size=14,
            lora_r=v.lora_r, lora_alpha=v.lora_alpha, lora_dropout=v.lora_dropout,
        )  # fmt: skip
        cfg.__post_init__()
    return cfg


def make_obs(cfg: PolicyConfig, device: torch.device) -> dict[str, torch.Tensor]:
    """One observation (batch 1), with a time axis when the method takes To > 1 frames."""
    g = torch.Generator().manual_seed(0)
    lead = (1,) if cfg.n_obs_steps == 1 else (1, cfg.n_obs_steps)
    spec = cfg.observation
    obs: dict[str, torch.Tensor] = {OBS_STATE: torch.rand(*lead, cfg.embodiment.dim, generator=g)}
    if spec.views:
        h, w = spec.image_size
        obs[OBS_IMAGES] = torch.randint(
            0, 256, (*lead, len(spec.views), 3, h, w), dtype=torch.uint8, generator=g
        )
    if spec.num_points:
        lo, hi = (torch.tensor(v) for v in (spec.pointcloud.crop_low, spec.pointcloud.crop_high))
        pts = torch.rand(*lead, spec.num_points, spec.point_channels, generator=g)
        pts[..., :3] = lo + pts[..., :3] * (hi - lo)
        obs[OBS_POINTS] = pts
    if spec.use_voxels:
        scene = synthetic_head_depth()
        coords, feats = cloud_voxels(
            scene["depth"], scene["intrinsics"], scene["T_base_cam"], spec.pointcloud, None
        )
        obs[OBS_VOXEL_COORDS] = torch.from_numpy(
            np.concatenate([np.zeros((len(coords), 1), np.int32), coords], 1)
        )
        obs[OBS_VOXEL_FEATS] = torch.from_numpy(feats)
    return {k: v.to(device) for k, v in obs.items()}


def head_counter(policy: Policy) -> tuple[Any, Any]:
    """(callable returning the head evaluations of the latest chunk, the head-only closure factory)."""
    model = policy.model
    if policy.name == "dspv2":
        return (lambda: model.head.last_num_passes), None
    heads = list(model.heads) if policy.name == "wbvima" else [model.head]
    base = [0]

    def evals() -> int:
        return sum(h.num_denoiser_calls for h in heads) - base[0]

    def reset() -> None:
        base[0] = sum(h.num_denoiser_calls for h in heads)

    return evals, reset


def head_only(policy: Policy, obs: dict[str, torch.Tensor]):
    """A closure running only the action head from precomputed encoder outputs."""
    model, name = policy.model, policy.name
    o = dict(obs)
    o[OBS_STATE] = policy.normalize(OBS_STATE, o[OBS_STATE])
    state = policy.network_state(o[OBS_STATE], o)
    if name == "dspv2":
        cond, mask = model.encode(o, state)
        return lambda: model.head(cond, mask)
    if name == "dspv2_diffusion":
        cond = model.condition(o, state)
        return lambda: model.head.sample(cond)
    if name == "dp":
        images = o[OBS_IMAGES] if policy.config.n_obs_steps > 1 else o[OBS_IMAGES][:, None]
        cond = model.encode(images, state if policy.config.n_obs_steps > 1 else state[:, None])
        return lambda: model.head.sample(cond)
    points, st = policy._inputs(o)
    if name == "dp3":
        cond = model.encode(points, st)
        return lambda: model.head.sample(cond)
    ro = model.encode(points, st)[:, -1]
    return lambda: model.decode(ro)


def count(module: torch.nn.Module) -> float:
    return round(sum(p.numel() for p in module.parameters()) / 1e6, 3)


def summarize(times: list[float]) -> dict[str, float]:
    return {
        "median_ms": statistics.median(times),
        "mean_ms": statistics.fmean(times),
        "min_ms": min(times),
        "n": len(times),
    }


@torch.no_grad()
def setup(method: str, size: str, device: torch.device) -> dict[str, Any]:
    """Build one method's policy and inputs, run one chunk and count its head evaluations."""
    cfg = build_config(method, size)
    policy = make_policy(cfg).to(device).eval()
    obs = make_obs(cfg, device)
    evals, reset = head_counter(policy)
    if reset:
        reset()
    policy.predict_action_chunk(obs)
    return {
        "cfg": cfg,
        "policy": policy,
        "obs": obs,
        "evals": evals(),
        "head_fn": head_only(policy, obs),
        "chunk_fn": lambda: policy.predict_action_chunk(obs),
    }


def timed(fn: Any, device: torch.device) -> float:
    sync(device)
    t = time.perf_counter()
    fn()
    sync(device)
    return 1000 * (time.perf_counter() - t)


@torch.no_grad()
def bench_size(methods: list[str], size: str, device: torch.device, repeats: int, warmup: int) -> list[dict]:
    """All methods of one size, timed round-robin (one call of each per round), so that the load of
    a shared machine spreads evenly over the methods instead of favouring whichever ran at a quiet time."""
    built = {m: setup(m, size, device) for m in methods}
    head_t: dict[str, list[float]] = {m: [] for m in methods}
    chunk_t: dict[str, list[float]] = {m: [] for m in methods}
    for r in range(warmup + repeats):
        for m in methods:
            h, c = timed(built[m]["head_fn"], device), timed(built[m]["chunk_fn"], device)
            if r >= warmup:
                head_t[m].append(h)
                chunk_t[m].append(c)
    runs = []
    for m in methods:
        b, cfg, policy = built[m], built[m]["cfg"], built[m]["policy"]
        head, chunk = summarize(head_t[m]), summarize(chunk_t[m])
        heads = policy.model.heads if m == "wbvima" else policy.model.head
        kind = {
            "dspv2": "dense head: ceil(log2 T) bidirectional passes",
            "wbvima": "per-part diffusion chain: parts x K sequential denoiser calls",
        }.get(m, "diffusion head: K sequential denoiser calls")
        runs.append(
            {
                "method": m,
                "config": size,
                "device": str(device),
                "head": kind,
                "chunk": [cfg.chunk_size, cfg.embodiment.dim],
                "n_obs_steps": cfg.n_obs_steps,
                "head_evals_per_chunk": b["evals"],
                "sequential_network_evals_per_chunk": b["evals"] + 1,  # + one encoder pass
                "head_ms": head,
                "head_ms_per_eval": head["min_ms"] / max(1, b["evals"]),
                "chunk_ms": chunk,
                "encoder_ms_min": max(0.0, chunk["min_ms"] - head["min_ms"]),
                "params_M": {"total": count(policy), "head": count(heads)},
            }
        )
        print(
            f"{device} {size:5s} {m:16s} evals {b['evals']:3d}  head {head['min_ms']:9.1f} ms  "
            f"chunk {chunk['min_ms']:9.1f} ms (min of {repeats})",
            file=sys.stderr,
        )
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--configs", nargs="+", default=["small", "paper"], choices=["small", "paper"])
    p.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    p.add_argument("--repeats", type=int, default=0, help="timed rounds (default: 3 paper on CPU, else 10)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None, help="folder (or .json file) to write the result into")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    info = machine()
    t0 = time.perf_counter()
    runs = []
    for dev in args.devices:
        for size in args.configs:
            cpu_paper = size == "paper" and dev == "cpu"
            repeats = args.repeats or (3 if cpu_paper else 10)
            runs += bench_size(args.methods, size, torch.device(dev), repeats, warmup=1 if cpu_paper else 2)
    info["load_average_1min_end"] = machine()["load_average_1min"]
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    result = {
        "benchmark": "head_latency",
        "machine": info,
        "batch": 1,
        "timing": "round-robin over the methods of one size; min is the least load-disturbed figure",
        "runs": runs,
    }
    write_result(result, "head_latency", args.out)


if __name__ == "__main__":
    main()
