"""Perception probe: how well can an encoder locate the task object from one head cloud?

A policy that is not told where the basket is must read it off the point cloud. This benchmark
isolates that part: it trains an encoder plus a small readout to regress the object's pose in the
robot's base frame (x, y and yaw) from one cached frame, and reports the held-out error in
centimetres and degrees, split by the object's distance (the grasp happens at < 1 m). The encoders:

- ``sparse``: the policy's sparse 3D encoder (``dspv2.small_config().sparse`` by default) and one
  learned query attending to its tokens (with their sine-cosine positions);
- ``sparse_geom``: the same with ``token_geometry`` (sub-cell voxel statistics per token);
- ``pointnet``: a shared MLP over ``--points`` voxel centres sampled per frame, max-pooled.

Targets come from the simulator: the object's world pose after ``reset(seed)`` (it stays put until
it is picked up, so only frames before the ``pick`` stage are used) expressed in the robot's base
frame through the cached ``chassis_world``. Every 10th episode is held out.

    python benchmarks/perception_probe.py --cache data/pnp/cache --episodes data/pnp/episodes \\
        --encoders sparse pointnet --steps 1500 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_result  # noqa: E402

DISTANCE_BINS = ((0.0, 1.0), (1.0, 2.0), (2.0, math.inf))  # metres from the base origin


def object_poses(episodes: Path, names: list[str], body: str) -> dict[str, tuple[float, float, float]]:
    """World (x, y, yaw) of ``body`` after each episode's ``reset(seed)`` (seed and task from the file)."""
    from dspv2.sim.env import make_env

    envs: dict[tuple[str, str], Any] = {}
    poses = {}
    for name in names:
        with h5py.File(episodes / f"{name}.hdf5", "r") as f:
            task, variant, seed = str(f.attrs["task"]), str(f.attrs["variant"]), int(f.attrs["seed"])
        key = (task, variant)
        if key not in envs:
            envs[key] = make_env(task, variant or None)
        env = envs[key]
        env.reset(seed=seed)
        T = env.sim.body_pose(body)
        poses[name] = (float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0]))
    for env in envs.values():
        env.close()
    return poses


def load_frames(cache: Path, episodes: Path, names: list[str], body: str, symmetry: int) -> list[dict]:
    """One record per usable frame: voxels, target (x, y, cos(k yaw), sin(k yaw)) in the base frame."""
    poses = object_poses(episodes, names, body)
    frames = []
    for ep_index, name in enumerate(names):
        with (
            h5py.File(cache / "episodes" / f"{name}.h5", "r") as c,
            h5py.File(episodes / f"{name}.hdf5", "r") as e,
        ):
            picked = e["extras/stage_pick"][:]
            chassis = c["chassis_world"][:]
            coords, feats, offsets = c["voxels/coords"][:], c["voxels/feats"][:], c["voxels/offsets"][:]
        ox, oy, oyaw = poses[name]
        for t, (x, y, yaw) in enumerate(chassis):
            lo, hi = offsets[t], offsets[t + 1]
            if picked[t] or hi - lo < 10:
                continue
            dx, dy = ox - x, oy - y
            local = (math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy)
            rel = symmetry * (oyaw - yaw)
            frames.append(
                {
                    "episode": ep_index,
                    "coords": coords[lo:hi],
                    "feats": feats[lo:hi, :3].astype(np.float32),
                    "target": np.array([*local, math.cos(rel), math.sin(rel)], np.float32),
                }
            )
    return frames


class SparseProbe(nn.Module):
    """The policy's sparse encoder + one learned query over its tokens."""

    def __init__(self, sparse_cfg: Any, width: int) -> None:
        super().__init__()
        from dspv2.models.sparse_encoder import SparseEncoder

        self.encoder = SparseEncoder(sparse_cfg, width)
        self.query = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.attn = nn.MultiheadAttention(width, 4, batch_first=True)
        self.out = nn.Sequential(nn.Linear(width, 256), nn.GELU(), nn.Linear(256, 4))

    def forward(self, coords: Tensor, feats: Tensor, batch_size: int) -> Tensor:
        v = self.encoder(coords, feats, batch_size=batch_size)
        q = self.query.expand(batch_size, -1, -1)
        pooled, _ = self.attn(q, v.tokens + v.pos, v.tokens, key_padding_mask=v.padding_mask)
        return self.out(pooled[:, 0])


class PointNetProbe(nn.Module):
    """Shared MLP over ``points`` sampled voxel centres, max-pooled (the PointNet/DP3 recipe)."""

    def __init__(self, points: int) -> None:
        super().__init__()
        self.points = points
        self.mlp = nn.Sequential(
            nn.Linear(3, 64), nn.LayerNorm(64), nn.ReLU(),
            nn.Linear(64, 128), nn.LayerNorm(128), nn.ReLU(),
            nn.Linear(128, 256),
        )  # fmt: skip
        self.out = nn.Sequential(nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 4))

    def forward(self, coords: Tensor, feats: Tensor, batch_size: int) -> Tensor:
        rows = []
        for b in range(batch_size):  # sample with replacement when a frame has fewer voxels
            idx = (coords[:, 0] == b).nonzero()[:, 0]
            pick = (
                torch.randint(len(idx), (self.points,))
                if len(idx) < self.points
                else torch.randperm(len(idx))
            )
            rows.append(feats[idx[pick[: self.points]]])
        h = self.mlp(torch.stack(rows))  # (B, points, 256)
        return self.out(h.max(dim=1).values)


def make_batch(frames: list[dict], mean: np.ndarray, std: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    coords, feats = [], []
    for b, f in enumerate(frames):
        c = torch.from_numpy(f["coords"].astype(np.int64))
        coords.append(torch.cat([torch.full((len(c), 1), b), c], 1))
        feats.append(torch.from_numpy(f["feats"]))
    target = torch.from_numpy((np.stack([f["target"] for f in frames]) - mean) / std)
    return torch.cat(coords), torch.cat(feats), target


def errors(model: nn.Module, frames: list[dict], mean: np.ndarray, std: np.ndarray, symmetry: int) -> dict:
    model.eval()
    pos, ang, dist = [], [], []
    with torch.no_grad():
        for i in range(0, len(frames), 64):
            chunk = frames[i : i + 64]
            coords, feats, _ = make_batch(chunk, mean, std)
            pred = model(coords, feats, len(chunk)).numpy() * std + mean
            true = np.stack([f["target"] for f in chunk])
            pos.append(100 * np.linalg.norm(pred[:, :2] - true[:, :2], axis=1))
            diff = np.arctan2(pred[:, 3], pred[:, 2]) - np.arctan2(true[:, 3], true[:, 2])
            ang.append(np.degrees(np.abs(np.angle(np.exp(1j * diff)))) / symmetry)
            dist.append(np.linalg.norm(true[:, :2], axis=1))
    model.train()
    pos, ang, dist = np.concatenate(pos), np.concatenate(ang), np.concatenate(dist)

    def summary(sel: np.ndarray) -> dict[str, float | int]:
        if not sel.any():
            return {"frames": 0}
        return {
            "frames": int(sel.sum()),
            "pos_cm_p50": float(np.median(pos[sel])),
            "pos_cm_p90": float(np.percentile(pos[sel], 90)),
            "yaw_deg_p50": float(np.median(ang[sel])),
            "yaw_deg_p90": float(np.percentile(ang[sel], 90)),
        }

    out = {"all": summary(np.ones_like(pos, dtype=bool))}
    for lo, hi in DISTANCE_BINS:
        out[f"{lo:g}-{hi:g} m"] = summary((dist >= lo) & (dist < hi))
    return out


def train_probe(name: str, args: argparse.Namespace, train: list[dict], val: list[dict]) -> dict[str, Any]:
    from dspv2.policies.dspv2.configuration_dspv2 import small_config

    torch.manual_seed(args.seed)
    cfg = small_config()
    if name == "pointnet":
        model: nn.Module = PointNetProbe(args.points)
    else:
        cfg.sparse.token_geometry = name == "sparse_geom"
        model = SparseProbe(cfg.sparse, cfg.dim_model)
    targets = np.stack([f["target"] for f in train])
    mean, std = targets.mean(0), targets.std(0) + 1e-6
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-6)
    warmup = min(100, args.steps // 10)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * s / args.steps))
    )
    rng = np.random.default_rng(args.seed)
    history = []
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        coords, feats, target = make_batch(
            [train[k] for k in rng.integers(0, len(train), args.batch_size)], mean, std
        )
        loss = nn.functional.mse_loss(model(coords, feats, args.batch_size), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % args.eval_every == 0 or step == args.steps:
            row = {"step": step, "train_loss": loss.item(), "minutes": (time.perf_counter() - t0) / 60}
            row["held_out"] = errors(model, val, mean, std, args.symmetry)
            history.append(row)
            print(json.dumps({"encoder": name, **row}), file=sys.stderr, flush=True)
    return {
        "encoder": name,
        "parameters": sum(p.numel() for p in model.parameters()),
        "train_minutes": history[-1]["minutes"],
        "held_out": history[-1]["held_out"],
        "history": history,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", required=True)
    p.add_argument("--episodes", required=True, help="the source episodes (seeds, task and stages)")
    p.add_argument("--demos", type=int, default=None, help="first N episodes of the cache (default all)")
    p.add_argument("--body", default="basket", help="the object's MuJoCo body")
    p.add_argument(
        "--symmetry", type=int, default=2, help="yaw symmetry order (a basket looks the same turned 180 deg)"
    )
    p.add_argument(
        "--encoders", nargs="+", default=["sparse", "pointnet"], choices=["sparse", "sparse_geom", "pointnet"]
    )
    p.add_argument("--points", type=int, default=512, help="pointnet: voxel centres per frame")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cache, episodes = Path(args.cache), Path(args.episodes)
    names = list(json.loads((cache / "meta.json").read_text())["episodes"])
    names = sorted(names)[: args.demos] if args.demos else sorted(names)
    frames = load_frames(cache, episodes, names, args.body, args.symmetry)
    held_out = set(range(0, len(names), 10))
    train = [f for f in frames if f["episode"] not in held_out]
    val = [f for f in frames if f["episode"] in held_out]
    runs = [train_probe(name, args, train, val) for name in args.encoders]
    result = {
        "benchmark": "perception_probe",
        "machine": machine(),
        "cache": str(cache),
        "episodes": len(names),
        "frames": {"train": len(train), "held_out": len(val)},
        "settings": {k: v for k, v in vars(args).items() if k not in ("cache", "episodes", "out")},
        "runs": runs,
    }
    write_result(result, "perception_probe", args.out)


if __name__ == "__main__":
    main()
