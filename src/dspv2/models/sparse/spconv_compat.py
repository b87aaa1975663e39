"""Compatibility fixes for spconv 2.3.x on CPU (applied on import of the sparse encoder).

spconv 2.3.8's CPU path ("native" algorithm: gather rows -> GEMM per kernel offset -> scatter-add,
in ``spconv/pytorch/ops.py::indice_conv`` and ``indice_conv_backward``) has two upstream bugs:

1. ``indice_conv_backward`` calls ``get_current_stream()`` (``torch.cuda.current_stream()``)
   unconditionally, so any backward pass crashes on a CPU-only torch with "Torch not compiled
   with CUDA enabled" (spconv issue #366 and relatives).
2. Its C++ CPU kernels ``SpconvOps.gather_cpu`` / ``SpconvOps.scatter_add_cpu`` give **silently
   wrong sums** when torch runs more than one intra-op thread (measured: errors of ~12 on outputs
   of magnitude ~34, in the forward pass and in input gradients). With one thread they are right.

The fix, installed by :func:`apply`:

1. ``get_current_stream`` returns 0 (spconv's "no stream") when CUDA is not available; with CUDA
   it is the original function. spconv modules bound the name at import (``from ... import
   get_current_stream``), so every loaded ``spconv.*`` module holding the original is rebound too.
2. ``spconv.pytorch.ops.SpconvOps`` is replaced by a thin proxy that forwards every attribute to
   the real class except ``gather_cpu`` / ``scatter_add_cpu``, which are redone with
   ``torch.index_select`` / ``Tensor.index_add_`` on zero-copy torch views of spconv's tensorview
   buffers (``torch.from_numpy(tv_tensor.numpy_view())`` shares the memory). In our tests the
   wrong sums come from ``scatter_add_cpu`` (the race is timing dependent: it shows up in most,
   not all, runs); ``gather_cpu`` is replaced too, as a precaution that costs nothing measurable.

Both changes touch only CPU code paths: on CUDA, spconv uses its GPU kernels (implicit GEMM by
default), which never call the two CPU functions, and the stream getter is unchanged. :func:`apply`
is idempotent. ``tests/test_sparse_encoder.py`` compares spconv against an independent pure-torch
implementation and dense ``conv3d`` at 2 threads, forward and backward, which is what shows the
patch is needed and sufficient; if a future spconv renames these functions, :func:`apply` raises
instead of silently doing nothing.
"""

from __future__ import annotations

import sys
from typing import Any

import torch

_MARK = "_dspv2_compat_applied"


def _torch_view(t: Any) -> torch.Tensor:
    """Zero-copy torch view of a CPU cumm ``tv.Tensor``."""
    return torch.from_numpy(t.numpy_view())


class _SpconvOpsCompat:
    """Proxy for ``SpconvOps``: thread-safe CPU gather / scatter-add, everything else forwarded."""

    def __init__(self, base: Any) -> None:
        self._base = base

    def __getattr__(self, name: str) -> Any:
        return getattr(self._base, name)

    def gather_cpu(self, out: Any, inp: Any, inds: Any) -> None:
        """``out[:n] = inp[inds]`` with n = len(inds)."""
        idx = _torch_view(inds).long()
        n = idx.shape[0]
        if n:
            dst = _torch_view(out)
            dst[:n].copy_(torch.index_select(_torch_view(inp), 0, idx))

    def scatter_add_cpu(self, out: Any, inp: Any, inds: Any) -> None:
        """``out[inds] += inp[:n]`` with n = len(inds)."""
        idx = _torch_view(inds).long()
        n = idx.shape[0]
        if n:
            dst = _torch_view(out)
            dst.index_add_(0, idx, _torch_view(inp)[:n])


def is_applied() -> bool:
    """True once :func:`apply` has patched the loaded spconv."""
    ops = sys.modules.get("spconv.pytorch.ops")
    return ops is not None and getattr(ops, _MARK, False)


def apply() -> bool:
    """Install the two CPU fixes into the installed spconv (idempotent).

    Returns True if spconv is importable (patched now or before), False if it is not installed.
    Raises RuntimeError if spconv's internals no longer look as expected.
    """
    try:
        import spconv.pytorch  # noqa: F401
        import spconv.pytorch.cppcore as cppcore
        import spconv.pytorch.ops as ops
    except ImportError:
        return False
    if getattr(ops, _MARK, False):
        return True
    original = getattr(cppcore, "get_current_stream", None)
    if original is None or not hasattr(ops, "SpconvOps"):
        raise RuntimeError(
            "spconv internals changed (cppcore.get_current_stream / ops.SpconvOps missing); "
            "dspv2.models.sparse.spconv_compat needs updating for this spconv version"
        )
    base = ops.SpconvOps
    if not (hasattr(base, "gather_cpu") and hasattr(base, "scatter_add_cpu")):
        raise RuntimeError("spconv SpconvOps has no gather_cpu / scatter_add_cpu; update spconv_compat")

    def get_current_stream() -> int:
        """spconv's stream getter, returning 0 (no stream) when CUDA is unavailable."""
        if not torch.cuda.is_available():
            return 0
        return original()

    get_current_stream.__wrapped__ = original  # type: ignore[attr-defined]
    for name, module in list(sys.modules.items()):
        in_spconv = name == "spconv" or name.startswith("spconv.")
        if in_spconv and getattr(module, "get_current_stream", None) is original:
            module.get_current_stream = get_current_stream
    ops.SpconvOps = _SpconvOpsCompat(base)
    _silence_fx_tracing_notice()
    setattr(ops, _MARK, True)
    return True


def _silence_fx_tracing_notice() -> None:
    """spconv's ``SparseConvTensor`` is an fx-proxyable class: constructing one asks
    ``torch.fx.is_fx_tracing()``, which in torch 2.13 logs a deprecation notice ("is_fx_tracing will
    return true for both fx.symbolic_trace and torch.export ...") on first use, i.e. at every start of
    training, evaluation or serving. The notice is for authors of tracing code, not for users; it is
    printed once per process (``lru_cache``), so it is spent here with its logger muted."""
    try:
        from torch.fx import _symbolic_trace
    except ImportError:  # pragma: no cover
        return
    notice = getattr(_symbolic_trace, "is_fx_tracing_warning", None)
    logger = getattr(_symbolic_trace, "log", None)
    if notice is None or logger is None:
        return
    disabled, logger.disabled = logger.disabled, True
    try:
        notice()
    finally:
        logger.disabled = disabled
