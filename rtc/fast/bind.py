"""Python half of a compiled loop: numpy views of streams and blocks, and the writers' semaphore tables.

The views are int64, so that the compiled code never mixes unsigned and signed integers (numba
turns uint64 + int64 into float64); every header word of a stream or block stays below 2**63.
They are made with ``np.frombuffer`` on the segment's mmap, so they are independent of the
memoryviews the streams and params packages hold; `release` them before closing the blocks.
"""

from __future__ import annotations

import numpy as np

import streams
from rtc.fast.libc import sem_close_ptr, sem_open_ptr
from rtc.params import status as _status
from streams import layout as L

__all__ = ["header", "payload", "status_views", "param_header", "SemTable"]

MAX_SEMS = L.SLOT_COUNT


def header(s: streams.Stream) -> np.ndarray:
    """int64 view of a stream's 4096-byte header (index with `rtc.fast.prims` word constants)."""
    return np.frombuffer(s._m.mm, np.int64, L.HEADER_BYTES // 8, 0)


def payload(s: streams.Stream) -> np.ndarray:
    """Flat view of a stream's payload (its own dtype)."""
    return s.data.reshape(-1)


def status_views(st) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(header words, iteration-time ring, tick-time ring, extras) of a StatusBlock, as numpy views."""
    mm = st._mm
    schema_len = int(np.frombuffer(mm, np.uint32, 1, 12)[0])
    off = _status.HEADER + schema_len
    n = len(st.extra)
    q = np.frombuffer(mm, np.int64, _status.HEADER // 8, 0)
    ex = np.frombuffer(mm, np.float64, n, off)
    ri = np.frombuffer(mm, np.int64, _status.RING, off + 8 * n)
    rt = np.frombuffer(mm, np.int64, _status.RING, off + 8 * (n + _status.RING))
    return q, ri, rt, ex


def param_header(pb) -> np.ndarray:
    """int64 view of a ParamBlock's header; word 6 is its version (bumped by every set)."""
    return np.frombuffer(pb._mm, np.int64, 8, 0)


PARAM_VERSION = 6


class SemTable:
    """The ``sem_t *`` of every active reader of one output stream, for `rtc.fast.prims.write_frame`.

    ``ptrs[:n]`` are the pointers; ``version`` the ``slots_version`` they were read at. Call
    `refresh` when the header's slots_version moved (the compiled loop returns to say so).
    """

    def __init__(self, s: streams.Stream):
        self.stream = s
        self.ptrs = np.zeros(MAX_SEMS, np.int64)
        self.n = 0
        self.version = -1
        self._open: dict[tuple[int, int], int] = {}  # (slot, gen) -> sem_t *

    def refresh(self) -> None:
        """Re-read the slot table: open semaphores of new readers, close those of gone ones."""
        s = self.stream
        self.version = s._h[L.WORD_SLOTS_VERSION]
        keep: dict[tuple[int, int], int] = {}
        for info in s.readers():
            key = (info.slot, info.gen)
            ptr = self._open.pop(key, None)
            if ptr is None:
                try:
                    ptr = sem_open_ptr(info.sem_name)
                except FileNotFoundError:
                    continue  # the reader went away between registering and now
            keep[key] = ptr
        for ptr in self._open.values():
            sem_close_ptr(ptr)
        self._open = keep
        self.ptrs[:] = 0
        vals = list(keep.values())
        self.ptrs[:len(vals)] = vals
        self.n = len(vals)

    def close(self) -> None:
        """Close every semaphore pointer (readers own and unlink them)."""
        for ptr in self._open.values():
            sem_close_ptr(ptr)
        self._open = {}
        self.ptrs[:] = 0
        self.n = 0
