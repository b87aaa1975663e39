"""DSPv2 inference latency, fp32 beside bf16: per module, per chunk, and from a 1280x720 depth image.

Usage::

    python benchmarks/inference_latency.py [--configs small paper] [--devices cpu cuda] \
        [--precisions fp32 bf16] [--threads 2] [--repeats N] [--out benchmarks/results]

Per config and device (batch 1):

- ``voxelize_ms``: the synthetic 1280x720 head depth (floor + table) -> base frame -> crop ->
  voxels (:func:`dspv2.observation.cloud_voxels` on the CPU, the same for every precision), with
  the compiled kernels when numba is installed (``voxelize_backend``; ``voxelize_numpy_ms`` is
  the numpy path beside it, checked to give the same bits; ``voxelize_first_call_ms`` includes
  compiling or loading the kernels);
- per precision: each module (sparse encoder, vision, Q-former, readout, state, head), ``chunk``
  (``predict_action_chunk`` from prepared tensors) and ``chunk_with_voxelization`` (voxelization
  of the depth image plus the chunk: what a robot pays from a depth frame to actions; RGB arrives
  at the model's image size, resizing full-resolution colour images is not included);
- ``chunk_default_linear`` (CPU): the chunk with torch's default linear (MKL sgemm for fp32)
  instead of oneDNN on prepacked weights (:mod:`dspv2.models.fast_linear`), timed in the same
  round-robin, and ``packed_linear_speedup_chunk`` = its median / the chunk's;
- ``bf16_first_call_ms``: the first bf16 call, which builds the bf16 copy of the network once;
- ``bf16_max_abs_diff``: largest |bf16 - fp32| of the network's normalized action chunk (before
  quaternion standardization, which on a random init can flip a near-zero quaternion's sign).

Chunk timings are round-robin over the precisions (fp32, bf16, fp32, ...) in one process, so load
on a shared machine hits both alike; modules are timed per precision after warm-up. Median and min
are reported. The paper config's DINOv2-base weights cannot be downloaded here, so its backbone is
a random init of the same architecture (ViT-B/14): same arithmetic, same latency.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, sync, synthetic_head_depth, time_ms, write_result  # noqa: E402
from dspv2 import pointcloud_jit  # noqa: E402
from dspv2.models.fast_linear import packed_linear, packed_linear_enabled, set_packed_linear  # noqa: E402
from dspv2.models.vision import VisionEncoderConfig  # noqa: E402
from dspv2.observation import cloud_voxels  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from dspv2.policies.dspv2.configuration_dspv2 import paper_config, small_config  # noqa: E402
from dspv2.policies.precision import network_precision  # noqa: E402


def build(name: str):
    if name != "paper":
        return small_config()
    cfg = paper_config()
    v = cfg.vision
    cfg.vision = VisionEncoderConfig(
        pretrained=None, finetune="lora", hidden_size=768, num_layers=12, num_heads=12, patch_size=14,
        lora_r=v.lora_r, lora_alpha=v.lora_alpha, lora_dropout=v.lora_dropout,
    )  # fmt: skip
    cfg.__post_init__()
    return cfg


def count(module: torch.nn.Module) -> dict[str, float]:
    total = sum(p.numel() for p in module.parameters())
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return {"params_M": round(total / 1e6, 3), "trainable_M": round(trainable / 1e6, 3)}


def summary(times: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(times), "min_ms": min(times), "n": len(times)}


def to_batch(coords: np.ndarray, feats: np.ndarray, images: torch.Tensor, state: torch.Tensor, device):
    batch_col = np.zeros((len(coords), 1), np.int32)
    return {
        "images": images,
        "state": state,
        "voxel_coords": torch.from_numpy(np.concatenate([batch_col, coords], 1)).to(device),
        "voxel_feats": torch.from_numpy(feats).to(device),
    }


@torch.no_grad()
def module_times(policy: DSPv2Policy, obs: dict, precision: str, device, repeats: int) -> dict:
    """Each module of the ``precision`` network on its real inputs (the previous module's outputs)."""
    with network_precision(policy, precision):
        model = policy.model
        state = policy.network_state(policy.normalize("state", obs["state"]), obs)

        def sparse():
            with torch.autocast(device_type=device.type, enabled=False):  # as DSPv2Encoder.encode
                return model.sparse_encoder(obs["voxel_coords"], obs["voxel_feats"], 1)

        vox = sparse()
        img, img_pos = model.vision_encoder(obs["images"])
        fused = model.qformer(vox.tokens, vox.pos, vox.padding_mask, img, img_pos)
        readout, _ = model.readout(fused, vox.pos, vox.padding_mask)
        cond = torch.cat([readout, model.state_encoder(state)], 1)
        times = {
            "sparse_encoder": time_ms(sparse, device, repeats),
            "vision_encoder": time_ms(lambda: model.vision_encoder(obs["images"]), device, repeats),
            "qformer": time_ms(
                lambda: model.qformer(vox.tokens, vox.pos, vox.padding_mask, img, img_pos), device, repeats
            ),
            "readout": time_ms(lambda: model.readout(fused, vox.pos, vox.padding_mask), device, repeats),
            "state_encoder": time_ms(lambda: model.state_encoder(state), device, repeats),
            "dense_head": time_ms(lambda: model.head(cond, None), device, repeats),
        }
        inputs = {
            "tokens": int((~vox.padding_mask).sum()),
            "tokens_before_cap": int(vox.num_tokens.sum()),
            "image_tokens": int(img.shape[1]),
        }
    return {"modules": times, "inputs": inputs}


@torch.no_grad()
def network_chunk(policy: DSPv2Policy, obs: dict, precision: str) -> torch.Tensor:
    """The normalized chunk the network produces (before unnormalization and quaternion fixes)."""
    o = dict(obs)
    o["state"] = policy.normalize("state", o["state"])
    with network_precision(policy, precision):
        return policy.generate_actions(o).float()


def bench(name: str, device: torch.device, precisions: list[str], repeats: int) -> dict:
    cfg = build(name)
    policy = DSPv2Policy(cfg).to(device).eval()
    scene = synthetic_head_depth()
    spec = cfg.observation
    depth_args = (scene["depth"], scene["intrinsics"], scene["T_base_cam"], spec.pointcloud, None)
    t0 = time.perf_counter()
    coords, feats = cloud_voxels(*depth_args)  # the first call compiles the numba kernels (if any)
    voxel_first_ms = 1000 * (time.perf_counter() - t0)
    voxel_time = time_ms(lambda: cloud_voxels(*depth_args), torch.device("cpu"), max(5, repeats), warmup=1)
    voxel_numpy = None
    if pointcloud_jit.available():  # the numpy path beside it (same bits, checked here too)
        os.environ["DSPV2_JIT"] = "0"
        try:
            ref = cloud_voxels(*depth_args)
            if ref[0].tobytes() != coords.tobytes() or ref[1].tobytes() != feats.tobytes():
                raise RuntimeError("compiled and numpy voxelization differ")
            voxel_numpy = time_ms(lambda: cloud_voxels(*depth_args), torch.device("cpu"), max(5, repeats), 1)
        finally:
            os.environ.pop("DSPV2_JIT")
    h, w = spec.image_size
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, len(spec.views), 3, h, w), dtype=torch.uint8, generator=g).to(device)
    state = torch.rand(1, 33, generator=g).to(device)
    obs = to_batch(coords, feats, images, state, device)

    first: dict[str, float] = {}
    for p in precisions:  # first calls (the bf16 one builds the bf16 copy), then warm-up
        sync(device)
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, precision=p)
        sync(device)
        first[p] = 1000 * (time.perf_counter() - t0)
        policy.predict_action_chunk(obs, precision=p)

    def from_depth(p: str) -> None:
        c, f = cloud_voxels(*depth_args)
        policy.predict_action_chunk(to_batch(c, f, images, state, device), precision=p)

    def default_linear_chunk(p: str) -> None:
        with packed_linear(False):
            policy.predict_action_chunk(obs, precision=p)

    compare_linear = device.type == "cpu" and packed_linear_enabled()
    chunk: dict[str, list[float]] = {p: [] for p in precisions}
    full: dict[str, list[float]] = {p: [] for p in precisions}
    default: dict[str, list[float]] = {p: [] for p in precisions}
    for _ in range(repeats):  # round-robin over the precisions (and the CPU's two linear paths)
        for p in precisions:
            timed = [(chunk, lambda p=p: policy.predict_action_chunk(obs, precision=p)), (full, from_depth)]
            if compare_linear:
                timed.append((default, default_linear_chunk))
            for store, fn in timed:
                sync(device)
                t0 = time.perf_counter()
                fn(p)
                sync(device)
                store[p].append(1000 * (time.perf_counter() - t0))

    per_precision = {}
    for p in precisions:
        mods = module_times(policy, obs, p, device, repeats)
        per_precision[p] = {
            **mods["modules"],
            "chunk": summary(chunk[p]),
            "chunk_with_voxelization": summary(full[p]),
            "first_call_ms": first[p],
        }
        if compare_linear:
            per_precision[p]["chunk_default_linear"] = summary(default[p])
            speedup = statistics.median(default[p]) / statistics.median(chunk[p])
            per_precision[p]["packed_linear_speedup_chunk"] = speedup
        inputs = mods["inputs"]
    result = {
        "config": name,
        "device": str(device),
        "inputs": {
            "depth": list(scene["depth"].shape),
            "voxels": int(len(coords)),
            "voxel_size_m": spec.pointcloud.voxel_size,
            **inputs,
            "images": list(images.shape),
            "head_passes": policy.model.head.last_num_passes,
            "chunk": [cfg.chunk_size, 33],
        },
        "voxelize_ms": voxel_time,
        "voxelize_backend": "numba" if pointcloud_jit.available() else "numpy",
        "voxelize_first_call_ms": voxel_first_ms,
        "voxelize_numpy_ms": voxel_numpy,
        "latency": per_precision,
        "params": {
            k: count(getattr(policy.model, k))
            for k in ("sparse_encoder", "vision_encoder", "qformer", "readout", "state_encoder", "head")
        }
        | {"total": count(policy)},
        "note": "backbone = random init of ViT-B/14 (no weight download here)" if name == "paper" else "",
    }
    if "fp32" in precisions and "bf16" in precisions:
        ref, low = network_chunk(policy, obs, "fp32"), network_chunk(policy, obs, "bf16")
        result["bf16_max_abs_diff"] = float((ref - low).abs().max())
        result["bf16_speedup_chunk"] = chunk["fp32"] and statistics.median(chunk["fp32"]) / statistics.median(
            chunk["bf16"]
        )
    for p in precisions:
        print(
            f"{device} {name:5s} {p}: chunk {statistics.median(chunk[p]):8.1f} ms, with voxelization "
            f"{statistics.median(full[p]):8.1f} ms (voxelize {voxel_time['median_ms']:.1f} ms)",
            file=sys.stderr,
        )
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=["small", "paper"], choices=["small", "paper"])
    p.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument(
        "--repeats", type=int, default=0, help="timed runs per measurement (default: 10 paper/CPU, else 30)"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--default-linear",
        action="store_true",
        help="torch's default CPU linear (MKL) instead of oneDNN on prepacked weights (for comparison)",
    )
    p.add_argument("--out", default=None, help="folder (or .json file) to write the result into")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.default_linear:
        set_packed_linear(False)
    info = machine()
    info["linear"] = "default (MKL)" if not packed_linear_enabled() else "packed oneDNN"
    t0 = time.perf_counter()
    runs = []
    for dev in args.devices:
        for name in args.configs:
            repeats = args.repeats or (10 if name == "paper" and dev == "cpu" else 30)
            runs.append(bench(name, torch.device(dev), args.precisions, repeats))
    info["load_average_1min_end"] = machine()["load_average_1min"]
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    write_result(
        {"benchmark": "inference_latency", "machine": info, "batch": 1, "runs": runs},
        "inference_latency",
        args.out,
    )


if __name__ == "__main__":
    main()
