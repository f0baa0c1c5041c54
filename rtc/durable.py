"""Files and folders that survive a crash: exclusive temporary files, fsync, atomic rename and swap.

A writer killed at any moment (SIGKILL, a power cut after the fsyncs) leaves either the old or the
new content under the final name, never a half-written file or a mix of two folders::

    write_atomic(path, data)        # tmp (O_CREAT|O_EXCL|O_NOFOLLOW) -> write -> fsync -> rename -> fsync dir
    fd = create_exclusive(path)     # a new file only: refuses an existing file or a symlink planted there
    swap_dir(staging, target)       # staging becomes target in one step (renameat2 RENAME_EXCHANGE)

Linux only (renameat2, 3.15+; ext4, xfs, btrfs and tmpfs support RENAME_EXCHANGE).
"""

from __future__ import annotations

import ctypes
import errno
import os
import secrets
from pathlib import Path

__all__ = ["fsync_dir", "create_exclusive", "write_atomic", "swap_dir", "tmp_name"]

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
_libc = ctypes.CDLL(None, use_errno=True)


def fsync_dir(path: str | Path) -> None:
    """fsync a folder, so that the names created, renamed or removed in it are on disk."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def create_exclusive(path: str | Path, mode: int = 0o644) -> int:
    """Open a file that must not exist yet, for writing; refuse an existing file or symlink."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)


def tmp_name(path: str | Path, what: str = "tmp") -> Path:
    """A hidden name beside `path` for its temporary version: ``.NAME.{what}-{pid}-{random}``."""
    p = Path(path)
    return p.with_name(f".{p.name}.{what}-{os.getpid()}-{secrets.token_hex(4)}")


def _write_all(fd: int, data) -> None:
    view = memoryview(data).cast("B")
    while view:
        n = os.write(fd, view)
        view = view[n:]


def write_atomic(path: str | Path, data: bytes | str, mode: int = 0o644) -> None:
    """Replace `path` by `data` atomically and durably (the old content or the new, never half)."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    tmp = tmp_name(path)
    fd = create_exclusive(tmp, mode)
    try:
        _write_all(fd, data)
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def swap_dir(staging: str | Path, target: str | Path) -> Path | None:
    """Put folder `staging` in place of `target` in one step; return where the old `target` now is.

    If `target` does not exist, `staging` is renamed to it (None is returned). If it does, the two
    are exchanged atomically (``renameat2(RENAME_EXCHANGE)``): `target` holds the new content, and
    the returned path (`staging`'s old name) holds the old one, for the caller to remove. The
    parent folder is fsynced either way.
    """
    staging, target = Path(staging), Path(target)
    try:
        os.rename(staging, target)  # target missing (or an empty folder): a plain rename
        fsync_dir(target.parent)
        return None
    except OSError as exc:
        if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
            raise
    if _libc.renameat2(_AT_FDCWD, os.fsencode(staging), _AT_FDCWD, os.fsencode(target), _RENAME_EXCHANGE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"cannot swap {staging} and {target}: {os.strerror(err)}")
    fsync_dir(target.parent)
    return staging
