"""Worker processes that cannot hang their parent or outlive it.

``multiprocessing.Pool`` waits forever for the result of a worker that was killed (the kernel's
out-of-memory killer, a segfault in a native library). :func:`parallel_map` runs the same jobs on
a :class:`~concurrent.futures.ProcessPoolExecutor`, which notices a dead worker, and turns that into
:class:`WorkerDied`; results that finished before are delivered first, so the caller keeps them.
A job that raises :class:`~dspv2.safe_io.DiskFullError` stops the whole map at once: the jobs not
yet started are cancelled instead of each failing on the full disk in turn.

Every worker dies with its parent (Linux: ``PR_SET_PDEATHSIG``; elsewhere a watchdog thread that
polls the parent's pid), so a killed command never leaves workers writing into its output folder
while the user starts it again.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from dspv2.errors import UserError

T = TypeVar("T")
R = TypeVar("R")


class WorkerDied(UserError, RuntimeError):
    """A worker process ended without returning (killed by a signal, out of memory, crashed)."""


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` does (call first thing in a worker)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:  # pragma: no cover
            _start_watchdog(parent_pid)
    else:  # pragma: no cover - not exercised on the Linux CI
        _start_watchdog(parent_pid)
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)


def _start_watchdog(parent_pid: int, period_s: float = 1.0) -> None:
    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="dspv2-parent-watchdog", daemon=True).start()


def _init_worker(parent_pid: int, initializer: Callable[..., Any] | None, initargs: tuple[Any, ...]) -> None:
    die_with_parent(parent_pid)
    from tqdm import tqdm

    # tqdm's default lock is a multiprocessing semaphore: a worker killed while holding its
    # registration makes the resource tracker warn of a "leaked semaphore". Bars in a worker
    # only need a thread lock.
    tqdm.set_lock(threading.RLock())
    if initializer is not None:
        initializer(*initargs)


def parallel_map(
    fn: Callable[[T], R],
    items: Iterable[T],
    workers: int,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple[Any, ...] = (),
    what: str = "job",
) -> Iterator[tuple[T, R]]:
    """Yield ``(item, fn(item))`` in completion order from ``workers`` spawned processes.

    ``fn`` and ``initializer`` must be module-level functions. Raises :class:`WorkerDied` when a
    worker process dies (after yielding every result that finished before), and re-raises the
    first exception a job raises (a :class:`DiskFullError` first cancels the jobs not yet started).
    """
    items = list(items)
    ctx = multiprocessing.get_context("spawn")  # safe with torch/h5py/MuJoCo state in the parent
    pool = ProcessPoolExecutor(
        max_workers=max(1, min(workers, len(items))),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(os.getpid(), initializer, initargs),
    )
    futures: dict[Future, T] = {}
    try:
        futures = {pool.submit(fn, item): item for item in items}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            broken = None
            for fut in done:
                try:
                    result = fut.result()
                except BrokenProcessPool as err:
                    broken = err
                    continue
                yield futures[fut], result
            if broken is not None:
                unfinished = [futures[f] for f in futures if not (f.done() and f.exception() is None)]
                raise WorkerDied(
                    f"a worker process died without finishing its {what} (killed, e.g. by the "
                    f"out-of-memory killer, or crashed); {len(futures) - len(unfinished)} of "
                    f"{len(futures)} {what}s had finished and are kept; the same command resumes"
                ) from None
    except BaseException:  # a job's error (a full disk among them), Ctrl-C, or the caller stopped
        pool.shutdown(wait=True, cancel_futures=True)
        del pool, futures  # free the queues' semaphores now, not at exit (a "leaked semaphore" warning)
        raise
    else:
        pool.shutdown(wait=True)
