"""DSPv2 inference latency per module and end to end, and parameter counts, for the paper and small configs.

Usage::

    python benchmarks/inference_latency.py [--configs small paper] [--devices cpu cuda] \
        [--out benchmarks/results]

The paper config's DINOv2-base weights cannot be downloaded here, so its backbone is a random init of
the same architecture (ViT-B/14): same arithmetic, same latency. Input: a synthetic 1280x720 head
depth image (floor + table) voxelized in the base frame, 4 RGB views, batch 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, synthetic_head_depth, time_ms, write_result  # noqa: E402
from dspv2.models.vision import VisionEncoderConfig  # noqa: E402
from dspv2.observation import cloud_voxels  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from dspv2.policies.dspv2.configuration_dspv2 import paper_config, small_config  # noqa: E402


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


@torch.no_grad()
def bench(name: str, device: torch.device, repeats: int) -> dict:
    cfg = build(name)
    policy = DSPv2Policy(cfg).to(device).eval()
    model = policy.model
    scene = synthetic_head_depth()
    spec = cfg.observation
    args = (scene["depth"], scene["intrinsics"], scene["T_base_cam"], spec.pointcloud, None)
    voxel_time = time_ms(lambda: cloud_voxels(*args), torch.device("cpu"), max(3, repeats // 2), warmup=1)
    coords, feats = cloud_voxels(*args)
    h, w = spec.image_size
    batch_col = np.zeros((len(coords), 1), np.int32)
    obs = {
        "images": torch.randint(0, 256, (1, len(spec.views), 3, h, w), dtype=torch.uint8, device=device),
        "state": torch.rand(1, 33, device=device),
        "voxel_coords": torch.from_numpy(np.concatenate([batch_col, coords], 1)).to(device),
        "voxel_feats": torch.from_numpy(feats).to(device),
    }
    state = policy.policy_state(policy.normalizers["state"].normalize(obs["state"]))
    vox = model.sparse_encoder(obs["voxel_coords"], obs["voxel_feats"], 1)
    img, img_pos = model.vision_encoder(obs["images"])
    fused = model.qformer(vox.tokens, vox.pos, vox.padding_mask, img, img_pos)
    readout, _ = model.readout(fused, vox.pos, vox.padding_mask)
    cond = torch.cat([readout, model.state_encoder(state)], 1)
    latency = {
        "voxelize_cpu": voxel_time,
        "sparse_encoder": time_ms(
            lambda: model.sparse_encoder(obs["voxel_coords"], obs["voxel_feats"], 1), device, repeats
        ),
        "vision_encoder": time_ms(lambda: model.vision_encoder(obs["images"]), device, repeats),
        "qformer": time_ms(
            lambda: model.qformer(vox.tokens, vox.pos, vox.padding_mask, img, img_pos), device, repeats
        ),
        "readout": time_ms(lambda: model.readout(fused, vox.pos, vox.padding_mask), device, repeats),
        "state_encoder": time_ms(lambda: model.state_encoder(state), device, repeats),
        "dense_head": time_ms(lambda: model.head(cond, None), device, repeats),
        "network_end_to_end": time_ms(lambda: policy.predict_action_chunk(obs), device, repeats),
    }
    parts = ("sparse_encoder", "vision_encoder", "qformer", "readout", "state_encoder", "head")
    params = {k: count(getattr(model, k)) for k in parts}
    params["total"] = count(policy)
    return {
        "config": name,
        "device": str(device),
        "inputs": {
            "depth": list(scene["depth"].shape),
            "voxels": int(len(coords)),
            "voxel_size_m": spec.pointcloud.voxel_size,
            "tokens": int((~vox.padding_mask).sum()),
            "tokens_before_cap": int(vox.num_tokens.sum()),
            "images": list(obs["images"].shape),
            "image_tokens": int(img.shape[1]),
            "head_passes": model.head.last_num_passes,
            "chunk": [cfg.chunk_size, 33],
        },
        "latency": latency,
        "end_to_end_with_voxelization_ms": latency["network_end_to_end"]["median_ms"]
        + voxel_time["median_ms"],
        "params": params,
        "note": "backbone = random init of ViT-B/14 (no weight download here)" if name == "paper" else "",
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=["small", "paper"])
    p.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    p.add_argument(
        "--repeats", type=int, default=0, help="timed runs per measurement (default: 5 paper/CPU, else 20)"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None, help="folder (or .json file) to write the result into")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    runs = []
    for dev in args.devices:
        for name in args.configs:
            repeats = args.repeats or (5 if name == "paper" and dev == "cpu" else 20)
            runs.append(bench(name, torch.device(dev), repeats))
    write_result(
        {"benchmark": "inference_latency", "machine": machine(), "runs": runs}, "inference_latency", args.out
    )


if __name__ == "__main__":
    main()
