"""Waiting for frames: one POSIX semaphore per reader, registered on one or several streams.

A reader's frame accounting lives on each Stream handle, so that a read after the wait counts:
a frame is *consumed* when read (read/read_into) or when announced by a wait that no read
followed. ``missed`` is the number of frames that were neither, since the previous wait: it is
exact even when the writer overtakes the reader between its wait and its read.
"""

from __future__ import annotations

import enum
import itertools
import os
import time
import weakref
from collections.abc import Sequence
from typing import NamedTuple

import posix_ipc

from . import access
from . import layout as L
from .errors import StreamClosedError, StreamError
from .segment import Stream
from .slots import register, release

__all__ = ["Status", "WaitResult", "Reader", "SEM_PREFIX"]

SEM_PREFIX = "/plwfs.r."   # reader semaphores: /dev/shm/sem.plwfs.r.<pid>.<n>
SLICE_S = 0.15             # s, a wait re-checks writer and segment at least this often
_counter = itertools.count()
_FW = L.WORD_FRAMES_WRITTEN
_tnew = tuple.__new__
_FLAGS = L.WORD_FLAGS


class Status(enum.IntEnum):
    """Outcome of Reader.wait."""

    OK = 0           # a new frame: read .stream
    TIMEOUT = 1      # nothing written before the timeout
    WRITER_DEAD = 2  # nothing written, and the writer (of every stream) is dead
    RECREATED = 3    # .stream was re-created or removed: call Reader.reattach()


OK, TIMEOUT, WRITER_DEAD, RECREATED = Status.OK, Status.TIMEOUT, Status.WRITER_DEAD, Status.RECREATED


class WaitResult(NamedTuple):
    """What Reader.wait saw.

    status : Status
    stream : Stream, list of Stream or None
        For a one-stream reader, that stream (None on TIMEOUT). For several streams, the list of
        those concerned: written since the previous wait (OK), re-created (RECREATED), or all
        (WRITER_DEAD).
    missed : int
        Frames written and not consumed since the previous wait (summed over ``stream``).
    """

    status: Status
    stream: object
    missed: int

    def __bool__(self) -> bool:
        return self.status is OK


def _release_all(sem: posix_ipc.Semaphore, regs: list) -> None:
    """Free this reader's slots and unlink its semaphore (also run by the finalizer)."""
    for stream, slot, gen in regs:
        m = stream._m
        if m is not None and m.mm is not None:
            try:
                release(m.fd, m.mm, m.words, slot, gen)
            except (ValueError, OSError):
                pass
    regs.clear()
    try:
        sem.unlink()
    except posix_ipc.ExistentialError:
        pass
    sem.close()


def _new_semaphore() -> posix_ipc.Semaphore:
    while True:
        name = f"{SEM_PREFIX}{os.getpid()}.{next(_counter)}"
        try:
            sem = posix_ipc.Semaphore(name, posix_ipc.O_CREX, mode=access.MODE_PRIVATE, initial_value=0)
        except posix_ipc.ExistentialError:
            continue  # left over by a dead process that had our pid
        try:
            access.share_semaphore(name)  # the writer (maybe another user of the group) posts it
        except BaseException:
            sem.unlink()
            sem.close()
            raise
        return sem


class Reader:
    """A semaphore registered on one stream, or on several to wait for the first written.

    Parameters
    ----------
    streams : Stream or sequence of Stream
        Open handles (from streams.open or streams.create); keep them open while reading.
    """

    def __init__(self, streams: Stream | Sequence[Stream]):
        self._single = isinstance(streams, Stream)
        self.streams: list[Stream] = [streams] if self._single else list(streams)
        if not self.streams:
            raise StreamError("Reader needs at least one stream")
        if len({id(s) for s in self.streams}) != len(self.streams):
            raise StreamError("Reader got the same stream handle twice")
        self._sem = _new_semaphore()
        self.sem_name = self._sem.name
        self._regs: list = []
        self._finalizer = weakref.finalize(self, _release_all, self._sem, self._regs)
        try:
            for s in self.streams:
                self._register(s)
        except BaseException:
            self.close()
            raise
        self._acquire = self._sem.acquire
        self._s0 = self.streams[0]

    def _register(self, s: Stream, fresh: bool = False) -> None:
        if s.closed:
            raise StreamClosedError(f"stream {s.name!r} is closed")
        m = s._m
        c0 = s.cnt  # read once: a frame written after it is news, whenever the slot becomes visible
        slot, gen = register(m.fd, m.mm, m.words, s.name, self.sem_name, os.getpid(), c0)
        self._regs.append((s, slot, gen))
        s._slot_last = L.slot_word(slot, L.SLOT_LAST_CNT)
        # frames written before a reader registers are not news to it (but after a reattach,
        # the new segment's frames are)
        s._accounted = s._announced = 0 if fresh else c0
        s._pending = 0
        s._read_since_wait = True

    # ---- the hot path --------------------------------------------------------------------
    def _new_frames(self, s: Stream) -> int:
        """-1 if ``s`` has nothing new, else the frames missed before its newest one."""
        h = s._h
        c = h[_FW]
        if not s._read_since_wait and s._announced > s._accounted:
            s._accounted = s._announced  # announced and never read: consumed by the wait
        if c <= s._accounted or c <= s._announced:
            return -1
        missed = s._pending + c - s._accounted - 1
        s._pending = 0
        s._accounted = c - 1
        s._announced = c
        s._read_since_wait = False
        h[s._slot_last] = c
        return missed

    def wait(self, timeout: float | None = 1.0) -> WaitResult:
        """Block until a new frame, the timeout, a dead writer or a re-created stream.

        Parameters
        ----------
        timeout : float or None
            Seconds to wait at most (None: no limit). The semaphore wait is sliced every
            0.15 s to check the writers' pids and the segments. A signal that interrupts the
            wait (after its Python handler ran) returns TIMEOUT at once, so a process's stop
            flag is seen without a traceback.

        Returns
        -------
        WaitResult
        """
        step = SLICE_S if timeout is None or timeout > SLICE_S else max(timeout, 0.0)
        deadline = None
        while True:
            try:
                self._acquire(step)
                woke = True
            except posix_ipc.BusyError:
                woke = False
            except posix_ipc.SignalError:
                # a signal (SIGTERM from stop.sh) interrupted the wait: its Python handler has
                # run by now; return so the caller sees its stop flag instead of a traceback
                return WaitResult(TIMEOUT, None if self._single else [], 0)
            if self._single:  # _new_frames inlined: this is the hot path of every process
                s = self._s0
                h = s._h
                if h[_FLAGS]:
                    return _tnew(WaitResult, (RECREATED, s, 0))
                c = h[_FW]
                acc = s._accounted
                if not s._read_since_wait and s._announced > acc:
                    acc = s._accounted = s._announced  # announced, never read: consumed
                if c > acc and c > s._announced:
                    missed = s._pending + c - acc - 1
                    s._pending = 0
                    s._accounted = c - 1
                    s._announced = c
                    s._read_since_wait = False
                    h[s._slot_last] = c
                    return _tnew(WaitResult, (OK, s, missed))
            else:
                res = self._scan()
                if res is not None:
                    return res
            if not woke:
                res = self._check_idle()
                if res is not None:
                    return res
                if timeout is not None:
                    now = time.monotonic()
                    if deadline is None:
                        deadline = now - step + timeout
                    left = deadline - now
                    if left <= 0:
                        return WaitResult(TIMEOUT, None if self._single else [], 0)
                    step = min(SLICE_S, left)

    def drain(self) -> int:
        """Take every post pending on this reader's semaphore; return how many there were.

        For a reader that sleeps between waits and then reads many frames at once (from the
        history): the writer posts once a frame, and posts nobody takes would pile up.
        """
        n = 0
        while True:
            try:
                self._acquire(0)
            except posix_ipc.BusyError:
                return n
            n += 1

    def _scan(self) -> WaitResult | None:
        gone = [s for s in self.streams if s._h[_FLAGS]]
        if gone:
            return WaitResult(RECREATED, gone, 0)
        written, missed = [], 0
        for s in self.streams:
            n = self._new_frames(s)
            if n >= 0:
                written.append(s)
                missed += n
        return WaitResult(OK, written, missed) if written else None

    def check_idle(self) -> WaitResult | None:
        """After a wait that timed out: RECREATED (a segment unlinked or replaced), WRITER_DEAD, or None."""
        return self._check_idle()

    def _check_idle(self) -> WaitResult | None:
        """Between slices: a segment unlinked behind our back, or writers all dead."""
        gone = []
        for s in self.streams:
            try:
                if os.stat(s.path).st_ino != s.inode:
                    gone.append(s)
            except FileNotFoundError:
                gone.append(s)
        if gone:
            return WaitResult(RECREATED, gone[0] if self._single else gone, 0)
        if not any(s.writer_alive() for s in self.streams):
            return WaitResult(WRITER_DEAD, self.streams[0] if self._single else list(self.streams), 0)
        return None

    # ---- life cycle ----------------------------------------------------------------------
    def reattach(self) -> None:
        """Re-map every obsolete stream (Stream.reattach) and register on its new segment.

        Raises StreamNotFoundError if a stream was removed rather than re-created, and
        StreamMismatchError if it came back with a shape or dtype its open() did not accept.
        """
        for s, slot, gen in list(self._regs):
            replaced = s._h[_FLAGS] or not os.path.exists(s.path) or os.stat(s.path).st_ino != s.inode
            if not replaced:
                continue
            self._regs.remove((s, slot, gen))
            m = s._m
            release(m.fd, m.mm, m.words, slot, gen)  # the old writer may still be posting
            s.reattach()
            self._register(s, fresh=True)
            self._sem.release()  # the next wait looks at the new segment at once

    def close(self) -> None:
        """Release every slot of this reader and unlink its semaphore."""
        self._finalizer()

    @property
    def closed(self) -> bool:
        return not self._finalizer.alive

    def __enter__(self) -> Reader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        names = ", ".join(s.name for s in self.streams)
        return f"<Reader {self.sem_name} on {names}>"
