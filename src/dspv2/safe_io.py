"""Files that are either complete or absent: temporary names, disk-full errors, stale-temporary cleanup.

Every writer in dspv2 builds its output under a hidden temporary name in the destination folder and
renames it into place, so a reader never sees half a file. This module holds what they share:

- :func:`temp_path` names the temporary after the writing host and process, so that a later run
  can tell a temporary of a dead writer (left by a kill) from one a live process is writing;
- :func:`remove_stale_temporaries` deletes the former at start-up and leaves the latter alone;
- :class:`DiskFullError` is what a full disk (or quota) becomes: one message naming the file,
  raised at the first such error so that nothing keeps writing into a full disk;
- :func:`ensure_free_space` is called by the HDF5 writers before each large write. HDF5 cannot
  recover from a write that fails for lack of space: the file can no longer be closed and the
  interpreter crashes (a segfault) when it exits. So the writers stop *before* the disk is full,
  while HDF5 can still close the file, and leave :data:`SPACE_RESERVE` bytes free;
- :func:`writing_h5` opens an HDF5 file for writing and, if anything fails, closes it and removes
  it, so no temporary outlives a failed write.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

SPACE_RESERVE = 8 << 20  # bytes the HDF5 writers leave free (chunk caches and metadata flushed at close)
_DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_DISK_FULL_TEXT = ("No space left on device", "Disk quota exceeded", "errno = 28", "File too large")

# .<name>.<host>-<pid>-<random>.tmp ; hosts are reduced to [A-Za-z0-9-]
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<host>[A-Za-z0-9-]+)-(?P<pid>\d+)-[0-9a-f]{8}\.tmp$")
_LEGACY_TEMP_RE = re.compile(r"^\..+\.[0-9a-f]{8,12}\.tmp$")  # before writers named their process
FOREIGN_TEMP_AGE_S = 24 * 3600  # a temporary of another host is only removed when this old


class DiskFullError(OSError):
    """The disk (or the user's quota) is full. ``path`` is the file that could not be written."""

    def __init__(self, path: str | os.PathLike, detail: str = "") -> None:
        self.path = Path(path)
        self.detail = detail
        message = f"disk full while writing {self.path}"
        if detail:
            message += f" ({detail})"
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return self.strerror

    def __reduce__(self) -> tuple[Any, ...]:  # survives the trip from a worker process
        return (DiskFullError, (str(self.path), self.detail))


def is_disk_full(err: BaseException) -> bool:
    """True for ENOSPC / EDQUOT / EFBIG, also as h5py reports them (errno inside the message)."""
    if isinstance(err, DiskFullError):
        return True
    if isinstance(err, OSError) and err.errno in _DISK_FULL_ERRNOS:
        return True
    return isinstance(err, (OSError, RuntimeError)) and any(t in str(err) for t in _DISK_FULL_TEXT)


def disk_full(path: str | os.PathLike, err: BaseException) -> DiskFullError:
    """The DiskFullError for ``err`` raised while writing ``path`` (one line of the cause kept)."""
    if isinstance(err, DiskFullError):
        return DiskFullError(path, err.detail)
    text = str(err)
    reason = next((t for t in _DISK_FULL_TEXT[:2] if t in text), os.strerror(errno.ENOSPC))
    return DiskFullError(path, reason)


def ensure_free_space(target: str | os.PathLike, nbytes: int) -> None:
    """Raise DiskFullError naming ``target`` unless ``nbytes`` (+ the reserve) fit in its folder."""
    target = Path(target)
    try:
        st = os.statvfs(target.parent)
    except (OSError, AttributeError):  # no statvfs (Windows) or the folder vanished: let the write say
        return
    free = st.f_bavail * st.f_frsize
    if free < nbytes + SPACE_RESERVE:
        raise DiskFullError(
            target, f"{free / 2**20:.1f} MiB free, about {(nbytes + SPACE_RESERVE) / 2**20:.1f} MiB needed"
        )


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"


def temp_path(target: str | os.PathLike) -> Path:
    """A hidden temporary next to ``target`` that names this host and process."""
    target = Path(target)
    return target.parent / f".{target.name}.{_host()}-{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete temporaries in ``folder`` whose writer is gone; returns what was removed.

    A temporary of this host is stale when its process no longer exists; one of another host
    (a shared filesystem) when it is older than a day; one written by an older dspv2 (no process
    in its name) always. Temporaries of live writers (a parallel collector) are left alone.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    host, now = _host(), time.time()
    for path in folder.iterdir():
        name = path.name
        if not (name.startswith(".") and name.endswith(".tmp")):
            continue
        m = _TEMP_RE.match(name)
        if m is not None:
            if m["host"] == host:
                stale = not _alive(int(m["pid"]))
            else:
                stale = now - _mtime(path) > FOREIGN_TEMP_AGE_S
        else:
            stale = bool(_LEGACY_TEMP_RE.match(name))
        if stale:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed.append(path)
    return removed


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return time.time()


def discard(tmp: Path) -> None:
    """Remove a temporary file, first freeing its blocks (unlink alone frees nothing while it is
    open). A temporary already hard-linked into place is only unlinked, never truncated."""
    with contextlib.suppress(OSError):
        if os.stat(tmp).st_nlink == 1:
            os.truncate(tmp, 0)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()


@contextlib.contextmanager
def writing_h5(tmp: Path, target: Path) -> Iterator[Any]:
    """``h5py.File(tmp, "w")`` that is closed on success and closed *and removed* on any failure.

    A full disk becomes :class:`DiskFullError` naming ``target``. The caller moves ``tmp`` into
    place after the block.
    """
    import h5py

    try:
        f = h5py.File(tmp, "w")
    except OSError as err:
        discard(tmp)
        raise disk_full(target, err) if is_disk_full(err) else err from None
    try:
        yield f
        f.close()
    except BaseException as err:
        discard(tmp)  # frees the space, so that HDF5 can flush and close what it holds
        with contextlib.suppress(Exception):
            f.close()
        discard(tmp)
        if is_disk_full(err):
            raise disk_full(target, err) from None
        raise


def check_disk_full(path: str | os.PathLike, err: BaseException) -> None:
    """Re-raise ``err`` as DiskFullError naming ``path`` if it is one (for ``except OSError`` blocks)."""
    if is_disk_full(err):
        raise disk_full(path, err) from None
