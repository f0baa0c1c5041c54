"""The bundles a compiled loop takes: numpy views of streams and blocks, grouped in named tuples.

A compiled loop takes a handful of bundles instead of dozens of positional arrays:

- `Drv`: what the generic driver (`rtc.fast.driver.Runner`) owns: the control array, scratch
  buffers, the input's semaphore, the parameter block's header, the status block's views;
- `In`: one input stream (header, payload, the process's copy of the latest frame);
- `Out`: one output stream (header, payload, the semaphores of its readers and their count);
- a process's own work bundle (its buffers, parameter values, kernel arrays), declared in its
  module beside its per-frame function.

Every view is int64 where it is a header (numba would turn uint64 + int64 into float64, and
every header word stays below 2**63) and is made with ``np.frombuffer`` on the segment's mmap
through the owners' public methods (`streams.Stream.header_words`, `rtc.params.StatusBlock.views`,
`rtc.params.ParamBlock.header_words`); drop the bundles before closing the segments.

`stand_in` bundles have the same numba types as the real ones and touch no shared memory: the
warm-up compiles the loops with them (`rtc.fast.warm`), so a process and its warm-up build
their bundles with the same builder.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

import streams
from rtc.fast.libc import sem_close_ptr, sem_open_ptr
from rtc.params import status as _status
from rtc.params.block import HEADER as _PARAM_HEADER
from streams import isio_fast as _IF
from streams import layout as L

__all__ = ["Drv", "In", "Out", "IsioIn", "IsioOut", "SemTable", "slots", "fill_slots", "new_drv", "link_in",
           "link_out", "link_isio_in", "link_isio_out", "stand_in_drv", "stand_in_in", "stand_in_out",
           "stand_in_isio", "MAX_SEMS", "SIGSET_WORDS"]

MAX_SEMS = L.SLOT_COUNT
SIGSET_WORDS = 16  # glibc sigset_t: 1024 bits


class Drv(NamedTuple):
    """The driver's side of a compiled loop (see `rtc.fast.core` for the ``ctl`` words)."""

    ctl: np.ndarray       # int64[CTL_SIZE]: state kept across calls, versions, stamps
    ts: np.ndarray        # int64[2]: scratch timespec
    sigset: np.ndarray    # int64[SIGSET_WORDS]: scratch sigset_t
    sem: np.ndarray       # int64[1]: sem_t * of the input reader (0: no input, camsim)
    par: np.ndarray       # int64 header words of the parameter block (WORD_VERSION)
    q: np.ndarray         # int64 header words of the status block
    ring_i: np.ndarray    # int64[RING] iteration times
    ring_t: np.ndarray    # int64[RING] tick times
    ex: np.ndarray        # float64 status extras, addressed with the process's `slots` of them


class In(NamedTuple):
    """One input stream and the process's copy of its latest frame (flat)."""

    hdr: np.ndarray
    pay: np.ndarray
    buf: np.ndarray


class Out(NamedTuple):
    """One output stream and the semaphores its writes post (``sems[:nsems[0]]``)."""

    hdr: np.ndarray
    pay: np.ndarray
    sems: np.ndarray      # int64[MAX_SEMS] sem_t * of the active readers
    nsems: np.ndarray     # int64[1]


class IsioIn(NamedTuple):
    """An ImageStreamIO input (a camera, the DM; `streams.isio`) and the process's copy of its latest frame."""

    v: _IF.IsioView
    buf: np.ndarray


class IsioOut(NamedTuple):
    """An ImageStreamIO output: a write posts every semaphore of the file (no reader table)."""

    v: _IF.IsioView


def slots(names) -> tuple:
    """A named tuple of indices 0..n-1, one per name: ``X = slots(EXTRAS); ex[X.flux]``.

    Module-level slots are compile-time constants in numba code, so a loop addresses its extras
    and parameter values by name at no cost.
    """
    names = tuple(names)
    return NamedTuple("Slots", [(n, int) for n in names])(*range(len(names)))


def fill_slots(dst: np.ndarray, idx, values) -> None:
    """``dst[idx.NAME] = float(values.NAME)`` for every name of ``idx`` (parameter values into a loop's array)."""
    for name, i in zip(idx._fields, idx):
        try:
            dst[i] = float(getattr(values, name))
        except AttributeError:
            raise AttributeError(f"the compiled loop reads parameter {name!r}, which the table does not "
                                 f"declare (declared: {', '.join(vars(values))})") from None


# ---------------------------------------------------------------------------- real bundles
def new_drv(ctl: np.ndarray, sem_ptr: int, params, status) -> Drv:
    """The driver bundle of a process with parameter block ``params`` and status block ``status``."""
    v = status.views()
    return Drv(ctl, np.zeros(2, np.int64), np.zeros(SIGSET_WORDS, np.int64), np.array([sem_ptr], np.int64),
               params.header_words(), v.words, v.ring_iter, v.ring_time, v.extras)


def link_in(s: streams.Stream, buf: np.ndarray | None = None) -> In:
    """An input bundle of stream ``s`` (``buf``: the copy the loop reads into; a new one by default)."""
    buf = np.zeros(s.shape, s.dtype) if buf is None else buf
    return In(s.header_words(), s.payload_flat(), buf.reshape(-1))


def link_out(s: streams.Stream, table: SemTable) -> Out:
    """An output bundle of stream ``s`` posting the semaphores of ``table`` (claims the stream)."""
    s.claim()
    return Out(s.header_words(), s.payload_flat(), table.ptrs, table.n)


def link_isio_in(s, buf: np.ndarray | None = None) -> IsioIn:
    """An input bundle of ImageStreamIO stream ``s`` (`streams.isio.IsioStream`)."""
    buf = np.zeros(s.shape, s.dtype) if buf is None else buf
    return IsioIn(s.view, buf.reshape(-1))


def link_isio_out(s) -> IsioOut:
    return IsioOut(s.view)


# ---------------------------------------------------------------------------- stand-ins
def stand_in_drv(ctl: np.ndarray, n_extras: int) -> Drv:
    """A driver bundle of the same types as `new_drv`'s, on private arrays (for compiling)."""
    z = np.zeros
    return Drv(ctl, z(2, np.int64), z(SIGSET_WORDS, np.int64), z(1, np.int64), z(_PARAM_HEADER // 8, np.int64),
               z(_status.HEADER // 8, np.int64), z(_status.RING, np.int64), z(_status.RING, np.int64),
               z(n_extras, np.float64))


def stand_in_in(shape, dtype) -> In:
    return In(np.zeros(L.HEADER_BYTES // 8, np.int64), np.zeros(int(np.prod(shape)), dtype),
              np.zeros(int(np.prod(shape)), dtype))


def stand_in_out(shape, dtype) -> Out:
    return Out(np.zeros(L.HEADER_BYTES // 8, np.int64), np.zeros(int(np.prod(shape)), dtype),
               np.zeros(MAX_SEMS, np.int64), np.zeros(1, np.int64))


def stand_in_isio(shape, dtype) -> _IF.IsioView:
    """An `streams.isio_fast.IsioView` of the same types as a mapped stream's, on private arrays."""
    n = int(np.prod(shape))
    z = np.zeros
    return _IF.IsioView(z(64, np.int64), z(512, np.uint8), z(128, np.int32), z(n, dtype), z(1, np.int64),
                        z(_IF.META_SIZE, np.int64), z(2, np.int32))


# ---------------------------------------------------------------------------- reader semaphores
class SemTable:
    """The ``sem_t *`` of every active reader of one output stream, for `rtc.fast.prims.write_frame`.

    ``ptrs[:n[0]]`` are the pointers; ``version`` the ``slots_version`` they were read at. Call
    `refresh` when the header's slots_version moved (the compiled loop returns to say so).
    """

    def __init__(self, s: streams.Stream):
        self.stream = s
        self.ptrs = np.zeros(MAX_SEMS, np.int64)
        self.n = np.zeros(1, np.int64)
        self.version = -1
        self._open: dict[tuple[int, int], int] = {}  # (slot, gen) -> sem_t *

    def refresh(self) -> None:
        """Re-read the slot table: open semaphores of new readers, close those of gone ones."""
        s = self.stream
        self.version = int(s.header_words()[L.WORD_SLOTS_VERSION])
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
        vals = list(keep.values())
        self.n[0] = 0  # never a count beyond the pointers being rewritten
        self.ptrs[:] = 0
        self.ptrs[:len(vals)] = vals
        self.n[0] = len(vals)

    def close(self) -> None:
        """Close every semaphore pointer (readers own and unlink them)."""
        for ptr in self._open.values():
            sem_close_ptr(ptr)
        self._open = {}
        self.n[0] = 0
        self.ptrs[:] = 0
