"""Our Dense Head, Q-former and DETR readout beside the authors' (rebuilt in authors_modules.py).

Usage::

    python benchmarks/module_speed.py [--threads 2] [--repeats 30] [--devices cpu cuda] \
        [--dtype fp32] [--out benchmarks/results]

Width 512, batch 1, the paper's depths (Dense Head 4 layers, T = 16, 33-d actions, condition =
readout + state token; Q-former 2 layers, 300 queries, 1024 image tokens = 4 DINOv2-base views;
readout 4 encoder + 1 decoder layers over 300 tokens), eval mode, no autograd. Two token cases:
``full`` (all 300 voxel slots hold a token) and ``scene`` (the number of tokens the sparse encoder
makes of the benchmarks' synthetic 1280x720 head depth at 5 mm, the rest padding; the authors'
modules process all 300 slots either way, as their code does). The weights are random: speed does
not depend on them.

Timing is round-robin (ours, theirs, ours, ...) in one process, so load on a shared machine hits
all alike; we report median and min per module and ``ratio_vs_authors`` = ours / authors'
(medians). ``authors`` uses the plain-PyTorch BERT of authors_modules.py, checked against
``transformers.BertModel`` with the same weights (``bert_matches_transformers``: max |difference|);
``authors_transformers`` runs ``transformers.BertModel`` itself, as the authors' code does.
``ours_default_linear`` (CPU) is ours with torch's default linear (MKL sgemm) instead of oneDNN on
prepacked weights (:mod:`dspv2.models.fast_linear`): what the module design alone gains.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from authors_modules import (  # noqa: E402
    AuthorsDenseHead,
    AuthorsDETRReadout,
    AuthorsQFormer,
    check_against_transformers,
)
from common import machine, sync, write_result  # noqa: E402
from dspv2.models.dense_head import DenseHead, DenseHeadConfig  # noqa: E402
from dspv2.models.fast_linear import packed_linear, packed_linear_enabled  # noqa: E402
from dspv2.models.positional import SinCosPositionEmbedding3D  # noqa: E402
from dspv2.models.qformer import QFormer, QFormerConfig  # noqa: E402
from dspv2.models.readout import DETRReadout, ReadoutConfig  # noqa: E402

D, TOKENS, IMAGE_TOKENS, HORIZON, ACTION_DIM = 512, 300, 1024, 16, 33
SCENE_TOKENS = 160  # tokens of the synthetic head depth at 5 mm (see inference_latency.py)


def voxel_inputs(valid: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """Tokens, sine-cosine positions and padding mask as the sparse encoder hands them over."""
    g = torch.Generator().manual_seed(0)
    tokens = torch.zeros(1, TOKENS, D)
    tokens[:, :valid] = torch.randn(1, valid, D, generator=g)
    cells = torch.randint(-12, 12, (1, TOKENS, 3), generator=g) * 32
    pos = SinCosPositionEmbedding3D(D)(cells.float())
    pos[:, valid:] = 0
    mask = torch.arange(TOKENS)[None] >= valid
    return tokens.to(device, dtype), pos.to(device, dtype), mask.to(device)


def build(device: torch.device, dtype: torch.dtype, valid: int) -> dict[str, tuple]:
    """Per module: (ours, {authors' variants}, inputs of ours, inputs of theirs)."""
    g = torch.Generator().manual_seed(1)
    tokens, pos, mask = voxel_inputs(valid, device, dtype)
    image = torch.randn(1, IMAGE_TOKENS, D, generator=g).to(device, dtype)
    image_pos = torch.randn(1, IMAGE_TOKENS, D, generator=g).to(device, dtype)
    cond = torch.randn(1, 2, D, generator=g).to(device, dtype)
    ours_mask = None if valid == TOKENS else mask

    def prep(m: torch.nn.Module) -> torch.nn.Module:
        return m.to(device, dtype).eval()

    return {
        "dense_head": (
            prep(DenseHead(D, ACTION_DIM, HORIZON, 2, DenseHeadConfig())),
            {
                "authors": prep(AuthorsDenseHead(D, ACTION_DIM, HORIZON)),
                "authors_transformers": prep(
                    AuthorsDenseHead(D, ACTION_DIM, HORIZON, transformers_bert=True)
                ),
            },
            (cond, None),
            (cond,),
        ),
        "qformer": (
            prep(QFormer(D, QFormerConfig(num_layers=2, num_queries=TOKENS))),
            {
                "authors": prep(AuthorsQFormer(D, TOKENS)),
                "authors_transformers": prep(AuthorsQFormer(D, TOKENS, transformers_bert=True)),
            },
            (tokens, pos, ours_mask, image, image_pos),
            (tokens, pos, image, image_pos),
        ),
        "readout": (
            prep(DETRReadout(D, ReadoutConfig())),
            {"authors": prep(AuthorsDETRReadout(D))},
            (tokens, pos, ours_mask),
            (tokens, pos, mask if valid < TOKENS else None),
        ),
    }


class DefaultLinears(torch.nn.Module):
    """Ours with torch's default CPU linear (MKL) instead of the packed oneDNN path."""

    def __init__(self, module: torch.nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, *args):
        with packed_linear(False):
            return self.module(*args)


def summary(times: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(times), "min_ms": min(times), "n": len(times)}


@torch.no_grad()
def bench(
    device: torch.device, dtype: torch.dtype, valid: int, repeats: int, warmup: int, clock=time.perf_counter
) -> list[dict]:
    runs = []
    for name, (ours, theirs, a, b) in build(device, dtype, valid).items():
        contenders = {"ours": (ours, a), **{k: (m, b) for k, m in theirs.items()}}
        if device.type == "cpu" and packed_linear_enabled():
            contenders["ours_default_linear"] = (DefaultLinears(ours), a)
        t: dict[str, list[float]] = {k: [] for k in contenders}
        for r in range(warmup + repeats):
            for who, (fn, args) in contenders.items():
                sync(device)
                t0 = clock()
                fn(*args)
                sync(device)
                if r >= warmup:
                    t[who].append(1000 * (clock() - t0))
        times = {k: summary(v) for k, v in t.items()}
        o = times["ours"]
        runs.append(
            {
                "module": name,
                "device": str(device),
                "dtype": str(dtype).replace("torch.", ""),
                "tokens": "full" if valid == TOKENS else "scene",
                "valid_tokens": valid,
                **times,
                **{f"ratio_vs_{k}": o["median_ms"] / v["median_ms"] for k, v in times.items() if k != "ours"},
                "ratio_min_vs_authors": o["min_ms"] / times["authors"]["min_ms"],
                "params_M": {
                    k: round(sum(p.numel() for p in m.parameters()) / 1e6, 3)
                    for k, (m, _) in contenders.items()
                },
            }
        )
        ratios = "  ".join(f"{k} {v:.2f}" for k, v in runs[-1].items() if k.startswith("ratio_vs_"))
        print(
            f"{device} {name:10s} {runs[-1]['tokens']:5s} ours {o['median_ms']:7.2f} ms  authors "
            f"{times['authors']['median_ms']:7.2f} ms  {ratios}",
            file=sys.stderr,
        )
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    p.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--clock",
        choices=["wall", "process"],
        default="wall",
        help="process = this process's CPU time: steadier on a loaded machine (only with --threads 1)",
    )
    p.add_argument("--out", default=None, help="folder (or .json file) to write the result into")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    torch.manual_seed(0)
    info = machine()
    dtype = torch.float32 if args.dtype == "fp32" else torch.bfloat16
    t0 = time.perf_counter()
    runs = []
    for dev in args.devices:
        for valid in (TOKENS, SCENE_TOKENS):
            runs += bench(torch.device(dev), dtype, valid, args.repeats, args.warmup, clock)
    info["load_average_1min_end"] = machine()["load_average_1min"]
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    result = {
        "benchmark": "module_speed",
        "machine": info,
        "batch": 1,
        "width": D,
        "authors_modules": "rebuilt from the reference notes (benchmarks/authors_modules.py), not their code",
        "bert_matches_transformers": check_against_transformers(),
        "timing": "round-robin ours/authors in one process; ratio = ours / authors (medians)",
        "ours_default_linear": "ours with torch's default CPU linear (MKL) instead of the packed oneDNN one",
        "clock": args.clock,
        "runs": runs,
    }
    write_result(result, "module_speed", args.out)


if __name__ == "__main__":
    main()
