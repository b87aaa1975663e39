"""Inference precision: fp32 (the reference) or bf16, for any policy.

``bf16`` runs the network from a **bfloat16 copy** of its weights under ``torch.autocast``. The copy
is made once and reused, and it is rebuilt when any fp32 weight or buffer changes (an optimizer step,
``load_state_dict``, ``.to(device)``), so a policy that keeps training never predicts from stale
weights. The fp32 weights stay untouched: fp32 remains the reference, and training sees none of this.

Why a copy and not autocast alone: autocast re-casts every weight on every call, which for the paper
model (about 140 M parameters) costs about as much as the bf16 matrix products save on a CPU.

The copy is also prepared for inference: LoRA adapters are merged into their base weights (one GEMM
per projection instead of three), and a module can keep parts of itself in fp32 by defining
``inference_fp32_modules(dtype, device) -> list[nn.Module]`` (the sparse encoder keeps its input
layer, which reads xyz in metres, and everything that only spconv would run: spconv 2.3 has no bf16).

On a CPU with AMX (Sapphire Rapids and later) bf16 matrix products run several times faster than
fp32; on CUDA, bf16 uses the tensor cores. A CPU without AMX or AVX512-BF16 emulates bf16: on a
2-core AVX2 AMD EPYC a 1024^2 matrix product ran 85x slower in bf16 than in fp32 (0.9 vs 79
GFLOP/s), so asking for bf16 there warns once (:func:`cpu_has_fast_bf16`). On a 2-core EPYC with
AVX512-BF16 but no AMX (CPU family 26) the paper-size DSPv2 ran 2.5x faster in bf16 (702 vs 1788 ms
per chunk, quiet), while the small configuration, whose matrices are too small to gain, did not
(``benchmarks/results/inference_latency_2026-12-24_epyc_avx512bf16_quiet.json``). With the linear
layers and sparse convolutions on oneDNN's packed path (:mod:`dspv2.models.fast_linear`, both
precisions) the same machine measured 1203 ms (fp32) and 756 ms (bf16) in one round-robin with the
default path's 2038 and 806 ms.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import itertools
import warnings
from collections.abc import Iterator
from typing import Any, Literal

import torch
from torch import nn

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")
DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}


def check_precision(value: Any) -> str:
    if value not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {value!r}")
    return value


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU has bf16 matrix instructions (AMX tiles or AVX512-BF16) that torch uses
    (probed once per process: it is asked on every bf16 inference call)."""
    probes = (
        getattr(torch.cpu, "_is_amx_tile_supported", None),
        getattr(torch.cpu, "_is_avx512_bf16_supported", None),
    )
    return any(bool(probe()) for probe in probes if probe is not None)


@functools.cache
def _warn_slow_cpu_bf16() -> None:
    warnings.warn(
        "bf16 inference on a CPU without AMX or AVX512-BF16: torch emulates bf16 here, which is much "
        "slower than fp32 (85x for matrix products on a 2-core AVX2 EPYC); use precision='fp32' "
        "on this machine",
        RuntimeWarning,
        stacklevel=3,
    )


def weights_signature(model: nn.Module) -> tuple[int | tuple[int, int], ...]:
    """Storage and version counter of every parameter and buffer: changes whenever any of them does
    (and after :func:`~dspv2.models.fast_linear.mark_weights_changed`, for a fused optimizer step)."""
    from dspv2.models.fast_linear import weights_generation

    versions = tuple((t.data_ptr(), t._version) for t in itertools.chain(model.parameters(), model.buffers()))
    return (weights_generation(),) + versions


def merge_adapters(model: nn.Module) -> None:
    """Fold LoRA (peft) adapters into their base layers, in place: the forward then skips them."""
    for module in model.modules():
        is_lora = hasattr(module, "lora_A") and callable(getattr(module, "merge", None))
        if is_lora and not getattr(module, "merged", False):
            module.merge()


def low_precision_copy(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """An eval-mode copy of ``model`` in ``dtype``, adapters merged, fp32 where modules ask for it."""
    net = copy.deepcopy(model).eval().requires_grad_(False)
    merge_adapters(net)  # in fp32, before the cast
    tensor = next(itertools.chain(net.parameters(), net.buffers()), None)
    device = tensor.device if tensor is not None else torch.device("cpu")
    keep: set[int] = set()
    for module in net.modules():
        hook = getattr(module, "inference_fp32_modules", None)
        if hook is not None:
            keep.update(id(m) for m in hook(dtype, device))

    def cast(module: nn.Module) -> None:
        if id(module) in keep:
            return
        for name, p in module._parameters.items():
            if p is not None and p.is_floating_point():
                module._parameters[name] = nn.Parameter(p.detach().to(dtype), requires_grad=False)
        for name, b in module._buffers.items():
            if b is not None and b.is_floating_point():
                module._buffers[name] = b.to(dtype)
        for child in module.children():
            cast(child)

    cast(net)
    return net


class InferenceCopies:
    """The low-precision copy of one network (at most one dtype at a time), rebuilt when stale.

    Not a module: it never appears in ``state_dict`` or ``parameters()``; deep copies and pickles of
    the owner start without it.
    """

    def __init__(self) -> None:
        self.network: nn.Module | None = None
        self.key: tuple | None = None

    def __deepcopy__(self, memo: dict) -> InferenceCopies:
        return InferenceCopies()

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self.__init__()

    def get(self, model: nn.Module, dtype: torch.dtype) -> nn.Module:
        key = (dtype, weights_signature(model))
        if self.network is None or self.key != key:
            self.network = None  # free the stale copy before building the new one
            self.network = low_precision_copy(model, dtype)
            self.key = key
        return self.network


@contextlib.contextmanager
def network_precision(owner: nn.Module, precision: str, attribute: str = "model") -> Iterator[None]:
    """Within the block ``owner.<attribute>`` is the ``precision`` network, under autocast.

    ``fp32`` changes nothing. Not thread-safe per owner: run one inference at a time on a policy.
    """
    precision = check_precision(precision)
    if precision == "fp32":
        yield
        return
    fp32 = owner._modules[attribute]
    tensor = next(itertools.chain(fp32.parameters(), fp32.buffers()), None)
    device = tensor.device if tensor is not None else torch.device("cpu")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"precision {precision!r} runs on CPU or CUDA, not on {device.type}")
    if device.type == "cpu" and not cpu_has_fast_bf16():
        _warn_slow_cpu_bf16()
    copies = owner.__dict__.setdefault("_inference_copies", InferenceCopies())
    dtype = DTYPES[precision]
    owner._modules[attribute] = copies.get(fp32, dtype)
    try:
        with torch.autocast(device_type=device.type, dtype=dtype):
            yield
    finally:
        owner._modules[attribute] = fp32
