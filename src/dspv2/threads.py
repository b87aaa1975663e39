"""How many intra-op threads torch uses for ``train``, ``eval``, ``serve`` and ``quickstart``.

torch's default is one thread per core. On a machine that is busy with other work (shared
servers, the simulator's own workers, a data loader) that default collapses: the threads of one
operation wait for each other at every barrier, and whenever one is descheduled the others spin.
Measured on a shared 2-core Xeon (``benchmarks/threads.py``, see the README), a small-config
training step was several times slower with 2 threads than with 1, while on an idle machine the
second thread gains little for the small models a CPU can train. So on CPU the default is
:data:`CPU_DEFAULT_THREADS` threads; ``--threads N`` sets another count (e.g. the cores of an idle
workstation for a large model). On CUDA the CPU threads only feed the GPU and torch's default is
kept.
"""

from __future__ import annotations

import argparse

CPU_DEFAULT_THREADS = 1


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help=f"torch intra-op threads (default: {CPU_DEFAULT_THREADS} on CPU, which cannot collapse on a "
        "busy machine; torch's default on CUDA)",
    )


def configure_threads(threads: int | None, device: str = "cpu") -> int:
    """Set torch's intra-op thread count (``threads``, or the default for ``device``); returns it."""
    import torch

    if threads is not None and threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    on_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if threads is None:
        if on_cuda:
            return torch.get_num_threads()
        threads = CPU_DEFAULT_THREADS
    torch.set_num_threads(threads)
    return threads
