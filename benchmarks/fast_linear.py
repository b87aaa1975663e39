"""Linear layers at a policy's batch-1 shapes: torch's default CPU path (MKL) beside oneDNN on a
prepacked weight (:mod:`dspv2.models.fast_linear`), fp32 and bf16.

Usage::

    python benchmarks/fast_linear.py [--threads 2] [--repeats 15] [--out benchmarks/results]

For each (rows, in -> out) shape, 24 distinct weights are cycled so that the weights come from
memory as they do in a network (one pass reads each layer's weight once), not from a cache that
holds one matrix. Reported per shape and dtype: median ms of the 24 products, GFLOP/s, and the
largest |difference| of the packed output from ``F.linear``'s relative to the output's largest
magnitude. Rows: 4 and 18 (the Dense Head's passes at T=16), 65 (the small config's condition
tokens), 300 (the paper config's voxel queries), 1029 (a DINOv2-base view: 1024 patches + CLS + 4).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402
from dspv2.models.fast_linear import PACK_ROWS_HINT  # noqa: E402

SHAPES = [(4, 512, 2048), (18, 512, 2048), (18, 2048, 512), (65, 512, 2048), (300, 512, 2048),
          (300, 512, 512), (1029, 768, 3072)]  # fmt: skip
COPIES = 24


def median_s(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


@torch.no_grad()
def bench(rows: int, d_in: int, d_out: int, dtype: torch.dtype, repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(d_out, d_in, generator=g).to(dtype) / d_in**0.5 for _ in range(COPIES)]
    bias = torch.randn(d_out, generator=g).to(dtype)
    x = torch.randn(1, rows, d_in, generator=g).to(dtype)
    packed = [torch.ops.mkldnn._reorder_linear_weight(w, PACK_ROWS_HINT) for w in weights]
    plain_s = median_s(lambda: [F.linear(x, w, bias) for w in weights], repeats)
    packed_s = median_s(
        lambda: [torch.ops.mkldnn._linear_pointwise(x, p, bias, "none", [], "") for p in packed], repeats
    )
    ref = F.linear(x, weights[0], bias).float()
    got = torch.ops.mkldnn._linear_pointwise(x, packed[0], bias, "none", [], "").float()
    flop = 2 * rows * d_in * d_out * COPIES
    return {
        "rows": rows,
        "in": d_in,
        "out": d_out,
        "dtype": str(dtype).replace("torch.", ""),
        "default_ms": 1000 * plain_s,
        "packed_ms": 1000 * packed_s,
        "default_gflops": flop / plain_s / 1e9,
        "packed_gflops": flop / packed_s / 1e9,
        "speedup": plain_s / packed_s,
        "max_rel_diff": float((got - ref).abs().max() / ref.abs().max()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--out", default=None, help="folder (or .json file) to write the result into")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    info = machine()
    t0 = time.perf_counter()
    runs = []
    for name in args.dtypes:
        dtype = torch.float32 if name == "fp32" else torch.bfloat16
        for shape in SHAPES:
            runs.append(bench(*shape, dtype, args.repeats))
            r = runs[-1]
            print(
                f"{name} {shape}: default {r['default_gflops']:6.0f} GFLOP/s  "
                f"packed {r['packed_gflops']:6.0f}  x{r['speedup']:.2f}  rel diff {r['max_rel_diff']:.1e}",
                file=sys.stderr,
            )
    info["load_average_1min_end"] = machine()["load_average_1min"]
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    result = {
        "benchmark": "fast_linear",
        "machine": info,
        "libraries": [
            line.strip(" -")
            for line in torch.__config__.show().splitlines()
            if "Math Kernel" in line or "MKL-DNN" in line
        ],
        "default": "F.linear (torch's CPU path: MKL sgemm for fp32, oneDNN for bf16)",
        "packed": "torch.ops.mkldnn._linear_pointwise on a weight reordered once "
        f"(rows hint {PACK_ROWS_HINT})",
        "weights_cycled": COPIES,
        "runs": runs,
    }
    write_result(result, "fast_linear", args.out)


if __name__ == "__main__":
    main()
