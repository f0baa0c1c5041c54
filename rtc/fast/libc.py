"""Opening and closing POSIX named semaphores from Python as raw ``sem_t *`` pointers (ctypes).

The compiled loops hold these pointers as int64 values and post and wait on them through libc
symbols (`rtc.fast.prims`); opening by name and closing stay in Python, outside the hot path.
glibc keeps one mapping per semaphore file and process, so a pointer opened here and the
posix_ipc handle of the same name share it (sem_close only drops a reference).
"""

from __future__ import annotations

import ctypes
import os

__all__ = ["sem_open_ptr", "sem_close_ptr"]

_libc = ctypes.CDLL("libc.so.6", use_errno=True)

_sem_open = _libc.sem_open
_sem_open.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_uint, ctypes.c_uint]
_sem_open.restype = ctypes.c_void_p

_sem_close = _libc.sem_close
_sem_close.argtypes = [ctypes.c_void_p]
_sem_close.restype = ctypes.c_int


def sem_open_ptr(name: str) -> int:
    """Open an existing POSIX named semaphore; return its ``sem_t *`` as an int.

    Raises
    ------
    FileNotFoundError
        If no semaphore of that name exists (e.g. its reader just went away).
    """
    ptr = _sem_open(name.encode("ascii"), 0, 0, 0)
    if not ptr:  # SEM_FAILED is (sem_t *) 0 in glibc
        err = ctypes.get_errno()
        raise FileNotFoundError(err, f"sem_open({name!r}): {os.strerror(err)}")
    return int(ptr)


def sem_close_ptr(ptr: int) -> None:
    """Close a semaphore opened with `sem_open_ptr` (does not unlink it)."""
    if ptr:
        _sem_close(ptr)
