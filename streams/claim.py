"""The writer claim: one writer per stream at a time, held as an open-file-description lock.

The claim is a write lock (``fcntl(F_OFD_SETLK)``, Linux open-file-description locks) on the 8
bytes of ``writer_pid`` in the segment file. The kernel drops it when the holder closes the file
or dies, so a dead writer's claim is free at once and nothing has to be cleaned up. It does not
interact with the ``flock`` of the reader-slot table (Linux keeps the two kinds apart), and it
is taken only when a writer starts (never in the frame path).
"""

from __future__ import annotations

import errno
import fcntl
import struct

from . import layout as L

__all__ = ["try_lock", "unlock", "is_locked"]

# struct flock on Linux x86-64: short l_type, short l_whence, off_t l_start, off_t l_len, pid_t l_pid
_FLOCK = struct.Struct("hhqqi4x")
_RANGE = (L.OFF_WRITER_PID, 8)


def _lock(fd: int, cmd: int, kind: int) -> bytes:
    return fcntl.fcntl(fd, cmd, _FLOCK.pack(kind, 0, _RANGE[0], _RANGE[1], 0))


def try_lock(fd: int) -> bool:
    """Take the claim on segment ``fd``; False (at once) if another open file holds it."""
    try:
        _lock(fd, fcntl.F_OFD_SETLK, fcntl.F_WRLCK)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def unlock(fd: int) -> None:
    """Release the claim held through ``fd`` (closing ``fd`` releases it too)."""
    _lock(fd, fcntl.F_OFD_SETLK, fcntl.F_UNLCK)


def is_locked(fd: int) -> bool:
    """True if an open file other than ``fd`` holds the claim of this segment."""
    kind = _FLOCK.unpack(_lock(fd, fcntl.F_OFD_GETLK, fcntl.F_WRLCK))[0]
    return kind != fcntl.F_UNLCK
