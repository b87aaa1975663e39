"""The errors a user fixes from the message alone, and how the command line reports them.

``dspv2 <command>`` turns these into one line on stderr and a non-zero exit (``--debug`` shows the
traceback): bad configs, missing or damaged files, folders it may not write, a full disk, a port in
use, a worker process that died. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno

# OSError numbers that describe the user's files, disks or network, not a bug
_USER_ERRNOS = {
    errno.ENOENT,
    errno.EEXIST,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EFBIG,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.EADDRINUSE,
    errno.EADDRNOTAVAIL,
}
# h5py reports OS failures with the cause in the text
_USER_TEXT = ("Permission denied", "Read-only file system", "No space left on device", "Disk quota exceeded")


class UserError(Exception):
    """Base for errors whose message says what to fix (configs, data files, run folders)."""


def user_message(err: BaseException) -> str | None:
    """The one-line message for a user-facing error, or None for a bug (keep the traceback)."""
    from dspv2.configs import ConfigError

    if isinstance(err, (UserError, ConfigError)):
        return str(err)
    if isinstance(err, OSError):
        code = err.errno
        if code == errno.EADDRINUSE:
            return f"address already in use ({err.strerror}); is another server running on that port?"
        if code in _USER_ERRNOS or isinstance(err, (FileNotFoundError, FileExistsError, PermissionError)):
            if err.filename and err.strerror and str(err).startswith("[Errno"):
                return f"{err.strerror}: {err.filename}"
            return str(err)
        if any(t in str(err) for t in _USER_TEXT):
            return str(err).splitlines()[0]
    return None
