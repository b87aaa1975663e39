"""Linear layers for CPU inference: oneDNN matrix products on prepacked weights.

PyTorch runs an fp32 ``nn.Linear`` on the CPU through MKL's sgemm (tuned for Intel CPUs). On an
AMD EPYC with AVX-512 (CPU family 26, 2 cores) its products of the shapes a
policy has at batch 1 (a few to a thousand rows, 512-3072 wide) reached 18-145 GFLOP/s, where
oneDNN's on a weight reordered once into its blocked layout reached 68-339 GFLOP/s
(`benchmarks/results/fast_linear_2026-12-24_epyc_avx512.json`). So, without autograd on the CPU, the
layers here run ``torch.ops.mkldnn._linear_pointwise`` on a cached packed copy of the weight (the op
torch.compile's CPU backend emits for frozen linears), optionally with the GELU fused into it. Same
product, same fp32 arithmetic; only the order of the sums differs (outputs agree to float rounding,
~1e-6 relative). Training, CUDA, and dtypes other than fp32/bf16 take ``F.linear`` as before.

The packed copy is cached on the module (not in its state, not copied with it) and rebuilt when the
source weight changes (storage or version counter), like the stacked q/k/v weights. It costs the
weight's memory once more. A fused optimizer step (``AdamW(fused=True)`` on the CPU) changes the
weights without bumping their version counters, so every optimizer step in the process calls
:func:`mark_weights_changed` (a global optimizer hook registered here); without it an inference
between steps (the held-out loss) reads the weights of an earlier step.
:func:`set_packed_linear` (or ``DSPV2_PACKED_LINEAR=0`` in the environment) turns the path off
process-wide (benchmarks compare both; a build without oneDNN never takes it).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.optim.optimizer import register_optimizer_step_post_hook

# oneDNN picks its blocked weight layout for an expected number of rows: one for a few hundred rows
# ran as fast or faster than the hints 1 and 18 at every row count measured (4, 18, 300).
PACK_ROWS_HINT = 300
PACKED_DTYPES = (torch.float32, torch.bfloat16)
# below this many multiply-adds a oneDNN call's fixed cost (~30 us here) outweighs its faster kernel:
# 4 x 128 -> 512 ran at 0.87x and 18 x 128 -> 128 at 0.54x of MKL's speed, 4 x 256 -> 1024 at 4x
MIN_PACKED_MACS = 1 << 19
# oneDNN's post-op per activation: (attr, scalars, algorithm); "none" is GELU's exact (erf) form
ACTIVATIONS = {"none": ("none", [], ""), "gelu": ("gelu", [], "none"), "relu": ("relu", [], "")}


def _available() -> bool:
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


# DSPV2_PACKED_LINEAR=0 starts a process on torch's default path (to reproduce results from before it)
_state = {"enabled": _available() and os.environ.get("DSPV2_PACKED_LINEAR", "1") != "0", "generation": 0}


def mark_weights_changed() -> None:
    """Invalidate every cached inference copy of a weight in this process (one counter, O(1)): for
    updates the version counters miss, such as a fused optimizer step."""
    _state["generation"] += 1


# every optimizer's step, the trainer's or a user's own loop: fused steps leave the versions as they were
register_optimizer_step_post_hook(lambda *_: mark_weights_changed())


def weights_generation() -> int:
    """How many times :func:`mark_weights_changed` was called (part of every cache key)."""
    return _state["generation"]


def packed_linear_enabled() -> bool:
    return _state["enabled"]


def set_packed_linear(enabled: bool) -> None:
    """Use (True) or bypass (False) the packed path in this process (True needs a oneDNN build)."""
    if enabled and not _available():
        raise RuntimeError("this PyTorch build has no oneDNN (mkldnn) linear: the packed path is unavailable")
    _state["enabled"] = bool(enabled)


@contextmanager
def packed_linear(enabled: bool) -> Iterator[None]:
    """The packed path on or off inside the block (benchmarks, tests)."""
    before = _state["enabled"]
    set_packed_linear(enabled)
    try:
        yield
    finally:
        _state["enabled"] = before


class _WeightCache(dict):
    """Inference copies of weights; not part of the state, not copied with the module."""

    def __deepcopy__(self, memo: dict) -> _WeightCache:
        return _WeightCache()

    def __reduce__(self):
        return (_WeightCache, ())


def _cache(owner: nn.Module) -> _WeightCache:
    cache = owner.__dict__.get("_inference_weights")
    if cache is None:
        cache = owner.__dict__["_inference_weights"] = _WeightCache()
    return cache


def stacked_weights(
    owner: nn.Module, name: str, linears: tuple[nn.Linear, ...], packed: bool = False
) -> tuple[Tensor, Tensor | None]:
    """The weights and biases of ``linears`` stacked along their outputs, for one GEMM (one linear:
    its own weight, not a copy); ``packed=True``: the weight in oneDNN's layout.

    Cached on ``owner`` under ``name`` and rebuilt when any of the source parameters changes
    (storage or version counter) or after an optimizer step (:func:`mark_weights_changed`).
    """
    key = (_state["generation"],) + tuple(
        (lin.weight.data_ptr(), lin.weight._version, lin.weight.dtype)
        + (() if lin.bias is None else (lin.bias.data_ptr(), lin.bias._version))
        for lin in linears
    )
    if packed:
        name += ":packed"  # both kept: a benchmark may alternate the paths
    cache = _cache(owner)
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        if len(linears) == 1:
            weight, bias = linears[0].weight.detach(), linears[0].bias
        else:
            weight = torch.cat([lin.weight.detach() for lin in linears])
            biases = [lin.bias for lin in linears]
            has_bias = all(b is not None for b in biases)
            bias = torch.cat(biases).detach() if has_bias else None  # type: ignore[arg-type]
        if packed:
            weight = torch.ops.mkldnn._reorder_linear_weight(weight, PACK_ROWS_HINT)
        hit = cache[name] = (key, weight, None if bias is None else bias.detach())
    return hit[1], hit[2]


def packed_matrix(owner: nn.Module, name: str, weight: Tensor) -> Tensor:
    """``weight`` viewed as (its first dim, the rest flattened), in oneDNN's layout for
    :func:`linear_packed` (a sparse convolution's (C_out, k, k, k, C_in) kernel, say); cached on
    ``owner`` under ``name`` and rebuilt when the weight changes."""
    key = (_state["generation"], weight.data_ptr(), weight._version, weight.dtype)
    cache = _cache(owner)
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        flat = weight.detach().reshape(weight.shape[0], -1)
        hit = cache[name] = (key, torch.ops.mkldnn._reorder_linear_weight(flat, PACK_ROWS_HINT))
    return hit[1]


def linear_packed(x: Tensor, packed: Tensor, bias: Tensor | None = None) -> Tensor:
    """``x @ W^T (+ bias)`` for ``packed`` from :func:`packed_matrix` (no autograd; CPU)."""
    return _linear_pointwise()(x, packed, bias, "none", [], "")


def can_pack(x: Tensor, weight: Tensor, outputs: int | None = None) -> bool:
    """Whether this call takes the packed path: enabled, no autograd, CPU, fp32/bf16 alike, and a
    product of at least ``MIN_PACKED_MACS`` (``outputs``: the stacked weight's rows, if stacked)."""
    return (
        _state["enabled"]
        and not torch.is_grad_enabled()
        and x.device.type == "cpu"
        and x.dtype == weight.dtype
        and x.dtype in PACKED_DTYPES
        and x.dim() >= 2
        and x.numel() * (outputs or weight.shape[0]) >= MIN_PACKED_MACS
    )


def fused_linear(
    owner: nn.Module, name: str, linears: tuple[nn.Linear, ...], x: Tensor, activation: str = "none"
) -> Tensor:
    """Inference (no autograd): ``activation(x @ [W_1; W_2; ...]^T + [b_1; b_2; ...])``, one GEMM for
    linears that read the same input; packed with the activation fused when :func:`can_pack`."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    if torch.is_grad_enabled():
        raise RuntimeError("fused_linear is the inference path: call it without autograd")
    if can_pack(x, linears[0].weight, sum(lin.out_features for lin in linears)):
        weight, bias = stacked_weights(owner, name, linears, packed=True)
        attr, scalars, algorithm = ACTIVATIONS[activation]
        return _linear_pointwise()(x, weight, bias, attr, scalars, algorithm)
    out = F.linear(x, *stacked_weights(owner, name, linears))
    if activation == "gelu":
        return F.gelu(out)
    return F.relu(out) if activation == "relu" else out


@functools.cache
def _linear_pointwise():
    """The op's overload, resolved once (``torch.ops`` attribute lookups cost microseconds a call)."""
    return torch.ops.mkldnn._linear_pointwise.default


class PackedLinear(nn.Linear):
    """``nn.Linear`` with the packed inference path; the same parameters and state dict."""

    def forward(self, x: Tensor) -> Tensor:
        if not can_pack(x, self.weight, self.out_features):
            return F.linear(x, self.weight, self.bias)
        return linear_packed(x, packed_matrix(self, "weight:packed", self.weight), self.bias)


def pack_linears(module: nn.Module) -> int:
    """Give every plain ``nn.Linear`` inside ``module`` the packed inference path, in place (its
    class becomes :class:`PackedLinear`; parameters, hooks and state dict stay). Returns how many.
    Subclasses of ``nn.Linear`` (LoRA wrappers, quantized layers) keep their own forward."""
    n = 0
    for m in module.modules():
        if type(m) is nn.Linear:
            m.__class__ = PackedLinear
            n += 1
    return n
