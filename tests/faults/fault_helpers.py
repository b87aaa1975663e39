"""What the fault tests share: the command line in a subprocess, a small disk, finding workers."""

from __future__ import annotations

import contextlib
import functools
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import dspv2

SRC = Path(dspv2.__file__).resolve().parents[1]  # the dspv2 being tested, also in subprocesses
TESTS = Path(__file__).resolve().parents[1]


def env(**extra: str) -> dict[str, str]:
    """The subprocess environment: this checkout's dspv2 and the tests' helpers importable."""
    path = os.pathsep.join([str(SRC), str(TESTS), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", **extra}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "dspv2.cli", *args]


def run(cmd: list[str], timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """Run to completion; a hang fails the test (the fault being tested is often a hang). The limit
    leaves room for a loaded 2-core machine: a real hang never finishes."""
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env(), **kw)
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"{shlex.join(cmd)} did not finish within {timeout:.0f} s (hung)\n{err.stderr}")


def last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Non-zero exit, no traceback, and the error line names every needle; returns that line."""
    assert proc.returncode not in (0, -11, 139), (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    line = next((ln for ln in reversed(proc.stderr.splitlines()) if ln.startswith("dspv2 ")), "")
    assert line, proc.stderr[-2000:]
    for needle in needles:
        assert needle in line, (needle, line)
    return line


@functools.cache
def small_disks_available() -> bool:
    """A private tmpfs of a given size needs a mount namespace (unshare, as root or with user ns)."""
    if not sys.platform.startswith("linux") or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /tmp && true"],
        capture_output=True,
        timeout=30,
    )
    return probe.returncode == 0


def on_small_disk(mountpoint: Path, size_kib: int, cmd: list[str], timeout: float = 300, readonly=False):
    """Run ``cmd`` with a private ``size_kib`` tmpfs (or a read-only one) mounted at ``mountpoint``.

    The mount lives in the command's own mount namespace: it vanishes with the command, and what
    was written there is listed (name, size) on the last stdout line as ``LISTING ...``.
    """
    if not small_disks_available():
        pytest.skip("needs a private mount namespace (unshare -rm) for a small or read-only disk")
    mountpoint.mkdir(parents=True, exist_ok=True)
    opts = f"size={size_kib}k" + (",ro" if readonly else "")
    script = (
        f"mount -t tmpfs -o {opts} tmpfs {shlex.quote(str(mountpoint))} && "
        f"{shlex.join(cmd)}; rc=$?; echo; echo LISTING $(cd {shlex.quote(str(mountpoint))} && "
        "find . -type f -printf '%p:%s ' 2>/dev/null); exit $rc"
    )
    return run(["unshare", "-rm", "sh", "-c", script], timeout=timeout)


def listing(proc: subprocess.CompletedProcess) -> dict[str, int]:
    line = next(ln for ln in reversed(proc.stdout.splitlines()) if ln.startswith("LISTING"))
    items = (part.rsplit(":", 1) for part in line.split()[1:])
    return {name.removeprefix("./"): int(size) for name, size in items}


def children(pid: int) -> list[int]:
    """Direct child processes of ``pid`` (Linux /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def worker_pids(pid: int) -> list[int]:
    """The spawned worker processes of ``pid`` (not its multiprocessing resource tracker)."""
    return [c for c in children(pid) if "spawn_main" in cmdline(c)]


def wait_for(predicate, timeout: float, what: str, period: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited
