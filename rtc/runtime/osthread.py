"""Naming a thread in the OS, so its CPU can be told from its process's other threads from outside."""

from __future__ import annotations

import ctypes

__all__ = ["name_os_thread"]

_PR_SET_NAME = 15


def name_os_thread(name: str) -> None:
    """Give the calling thread its name in the OS too (``/proc/PID/task/TID/comm``, 15 characters),
    so `bench.dashboard` can read each thread's CPU apart; Linux only, a no-op elsewhere."""
    try:
        ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass
