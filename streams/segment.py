"""A stream handle: map a segment, write frames (seqlock + semaphore posts), read them untorn."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from . import claim
from . import layout as L
from .errors import StreamClosedError, StreamError, StreamMismatchError, StreamWriterError
from .liveness import pid_alive, pid_stopped, process_start, writer_state
from .mapping import Mapping, create_segment, map_segment, writer_busy
from .slots import Poster, active_slots, reclaim_dead

__all__ = ["Stream", "Frame", "Stamp", "History", "create", "open_stream", "open_or_create"]

_SEQ = L.WORD_SEQ
_FW = L.WORD_FRAMES_WRITTEN
_WT = L.WORD_WRITE_TIME
_SC = L.WORD_SOURCE_CNT
_ST = L.WORD_SOURCE_TIME
_TAG = L.WORD_TAG
_BACK = L.WORD_STAMP_BACKSTEPS
_STATE = L.WORD_WRITER_STATE
_FLAGS = L.WORD_FLAGS
_CLAIM_POLL_S = 0.01  # Stream.claim(wait=...) retries this often
WRITER_STUCK_S = 2.0  # a reader waits this long (by the clock) for a writer found mid-write, then gives up


class Stamp(NamedTuple):
    """What identifies a frame: its counter, write time, origin (CLOCK_MONOTONIC ns) and tag."""

    cnt: int
    write_time_ns: int
    source_cnt: int
    source_time_ns: int
    tag: int = 0


class Frame(NamedTuple):
    """A copy of one frame with its stamp."""

    data: np.ndarray
    cnt: int
    write_time_ns: int
    source_cnt: int
    source_time_ns: int
    tag: int = 0


def _mismatch(name: str, shape, dtype, exp_shape, exp_dtype) -> None:
    bad_shape = exp_shape is not None and tuple(exp_shape) != shape
    bad_dtype = exp_dtype is not None and np.dtype(exp_dtype) != dtype
    if bad_shape or bad_dtype:
        want_shape = shape if exp_shape is None else tuple(exp_shape)
        want_dtype = dtype if exp_dtype is None else np.dtype(exp_dtype)
        raise StreamMismatchError(
            f"stream {name!r} has shape {shape} dtype {dtype}, "
            f"expected shape {want_shape} dtype {want_dtype}")


def _byte_view(arr: np.ndarray) -> memoryview | None:
    """The bytes of a C-contiguous array as a flat memoryview, or None if that is impossible."""
    if not arr.flags.c_contiguous or arr.ndim == 0:
        return None
    try:
        return memoryview(arr).cast("B")
    except (TypeError, ValueError):
        return None


class History(NamedTuple):
    """What Stream.read_history copied: frames ``first .. first + count - 1`` into ``out[:count]``.

    ``lost`` frames (those after the caller's ``after`` and before ``first``) were overwritten
    before they could be read; ``last`` (= first + count - 1) is the ``after`` of the next call.
    """

    first: int
    count: int
    lost: int

    @property
    def last(self) -> int:
        return self.first + self.count - 1


_tnew = tuple.__new__


class Stream:
    """One process's handle on a stream; get one from streams.create or streams.open.

    Attributes
    ----------
    name : str
    shape : tuple of int
    dtype : numpy.dtype
    data : ndarray
        Zero-copy view of the payload (plain, C-contiguous, writable; numba kernels take it).
        Reading it directly may see a frame being written: use read/read_into for untorn copies.
    """

    def __init__(self, m: Mapping, expect_shape=None, expect_dtype=None, owner: bool = False):
        self._attach(m)
        self._expect = (expect_shape, expect_dtype)
        self._owner = owner  # created by this handle (reattach makes no sense then)
        self._poster = Poster()
        self._pid = os.getpid()
        self._claimed = False  # this handle holds the writer claim
        self._initial = owner  # the creator's first write initialises the stream (a momentary claim)
        # per-handle consumption accounting, used by Reader.wait (see reader.py)
        self._accounted = 0
        self._announced = 0
        self._pending = 0
        self._read_since_wait = True

    def _attach(self, m: Mapping) -> None:
        self._m = m
        self.name = m.name
        self.shape = m.shape
        self.dtype = m.dtype
        self.path = m.path
        self.inode = m.inode
        self.creation_id = m.creation_id
        self._h = m.words
        self.data = m.data
        # byte views for the hot path: memoryview slice copies cost far less than np.copyto
        self._payload = _byte_view(m.data)
        self._out_obj = self._in_obj = None
        self._out_mv = self._in_mv = None
        self.history = m.history  # frames kept in the ring (0: the latest frame only)
        self._ring_b = self._ring_w = None
        if m.history:
            self._ring_b = memoryview(m.ring.reshape(-1))  # bytes of the ring, for the writer
            self._ring_w = self._ring_b.cast("Q")
            self._entry_b = m.ring.shape[1]
            self._entry_w = self._entry_b // 8
            self._nbytes = m.data.nbytes

    def _bind(self, arr, writable: bool):
        """A byte view of ``arr`` if it matches the stream exactly (else None: use np.copyto)."""
        if (self._payload is None or type(arr) is not np.ndarray or arr.dtype != self.dtype
                or arr.shape != self.shape or (writable and not arr.flags.writeable)):
            return None
        return _byte_view(arr)

    # ---- header fields -------------------------------------------------------------------
    @property
    def cnt(self) -> int:
        """Frames written so far (CACAO's cnt0); 0 before the first write."""
        return self._h[_FW]

    frames_written = cnt

    @property
    def write_time_ns(self) -> int:
        """CLOCK_MONOTONIC time of the last commit, ns (0 before the first write)."""
        return self._h[_WT]

    @property
    def source_cnt(self) -> int:
        """Origin frame counter of the last frame."""
        return self._h[_SC]

    @property
    def source_time_ns(self) -> int:
        """Origin time of the last frame, CLOCK_MONOTONIC ns."""
        return self._h[_ST]

    @property
    def tag(self) -> int:
        """The tag of the last frame (the writer's own per-frame word, 0 if it passes none)."""
        return self._h[_TAG]

    @property
    def writer_pid(self) -> int:
        """Pid of the process that holds the writer claim, or last held it (see writer_state)."""
        return self._h[L.WORD_WRITER_PID]

    @property
    def writer_state(self) -> str:
        """``"alive"`` (writer_pid is alive), ``"closed"`` (it closed the stream cleanly or handed it
        over) or ``"dead"`` (it died without closing). writer_pid is the claim's holder, or the
        creator while nobody has claimed the stream."""
        h = self._h
        return writer_state(h[_STATE], h[L.WORD_WRITER_PID], h[L.WORD_WRITER_START])

    @property
    def stamp_backsteps(self) -> int:
        """Frames written with a source_cnt below the previous frame's (docs/streams.md)."""
        return self._h[_BACK]

    @property
    def claimed(self) -> bool:
        """True while this handle holds the writer claim."""
        return self._claimed

    @property
    def obsolete(self) -> bool:
        """True once the segment was re-created or removed (re-attach to see the new one)."""
        return bool(self._h[_FLAGS] & L.FLAG_OBSOLETE)

    def writer_alive(self) -> bool:
        """True if the writer process is alive (zombies and recycled pids count as dead)."""
        return pid_alive(self._h[L.WORD_WRITER_PID], self._h[L.WORD_WRITER_START])

    def readers(self) -> list:
        """Active reader slots: SlotInfo(slot, gen, pid, sem_name, last_cnt)."""
        return active_slots(self._m.mm, self._h)

    def reclaim_dead_readers(self, *, block: bool = False) -> int:
        """Free the slots of dead readers (and unlink their semaphores); return how many.

        The writer's housekeeping, off its frame path: it looks for dead readers without a
        lock, and only if it finds one takes the slot table's lock, without waiting for it
        unless ``block`` (if another process holds it, nothing is done: returns 0, try later).
        """
        return reclaim_dead(self._m.fd, self._m.mm, self._h, block=block)

    # ---- the writer claim ----------------------------------------------------------------
    def claim(self, wait: float = 0.0) -> None:
        """Become the stream's one writer (write() does this by itself, see `write`).

        The claim lasts until `release` or `close` (or this process dies: the kernel frees it).
        A frame that a writer which died mid-write left open (``seq`` odd) is repaired by the
        first write after the claim. Does nothing if this handle holds the claim already.

        Parameters
        ----------
        wait : float
            Seconds to wait for a live holder to release it (0: fail at once).

        Raises
        ------
        StreamWriterError
            Another live process (or another handle of this one) holds the claim; the message
            names its pid.
        """
        if self._claimed:
            return
        if self._m is None:
            raise StreamClosedError(f"stream {self.name!r} is closed")
        deadline = time.monotonic() + wait
        while not claim.try_lock(self._m.fd):
            if time.monotonic() >= deadline:
                why = writer_busy(self.name, self._m.fd, self._h)
                raise StreamWriterError(why or f"stream {self.name!r}: its writer claim is held")
            time.sleep(_CLAIM_POLL_S)
        h = self._h
        h[L.WORD_WRITER_PID] = self._pid
        h[L.WORD_WRITER_START] = process_start()
        h[_STATE] = L.WRITER_ACTIVE
        self._claimed = True
        self._initial = False


    def release(self) -> None:
        """Hand the stream over: mark it closed cleanly and free the claim for the next writer.

        The handle stays open (to read, or to claim again later). Called by `close`.
        """
        if not self._claimed:
            return
        self._claimed = False
        if self._m is None:
            return
        self._h[_STATE] = L.WRITER_CLOSED
        claim.unlock(self._m.fd)

    handover = release

    def _initialise(self, write, *args, **kwargs):
        """The creator's first frame: written under a claim held for that frame only.

        So a process that creates a stream for another to write (a DM channel, a calibration
        product) and gives it an initial value does not become its writer; ``writer_state``
        stays "unclaimed" (WRITER_NONE, writer_pid the creator) until a writer claims it.
        """
        self.claim()
        try:
            return write(*args, **kwargs)
        finally:
            self._let_go()

    def _let_go(self) -> None:
        """Free the claim taken for the initial frame (no writer yet: not a clean close)."""
        self._claimed = False
        if self._m is not None:
            self._h[_STATE] = L.WRITER_NONE
            claim.unlock(self._m.fd)

    @contextlib.contextmanager
    def writer(self, wait: float = 0.0) -> Iterator[Stream]:
        """``with s.writer(): s.write(x)``: hold the claim for the block only (tools that write in turn)."""
        self.claim(wait)
        try:
            yield self
        finally:
            self.release()

    # ---- views for compiled code (rtc.fast) ------------------------------------------------
    def header_words(self) -> np.ndarray:
        """int64 view of the mapped header (index it with the ``streams.layout`` WORD_* constants).

        Independent of the views this handle holds; drop it before closing the stream.
        """
        return np.frombuffer(self._m.mm, np.int64, L.HEADER_BYTES // 8, 0)

    def payload_flat(self) -> np.ndarray:
        """Flat zero-copy view of the payload (the stream's dtype)."""
        return self.data.reshape(-1)

    # ---- writing -------------------------------------------------------------------------
    def _keep(self, n: int, t: int, sc: int, st: int, tag: int) -> None:
        """Copy the payload just written, with its stamp, into ring entry (n - 1) mod depth."""
        i = (n - 1) % self.history
        w, e = self._ring_w, i * self._entry_w
        w[e] = 0  # the entry is being rewritten: a reader copying it now sees its cnt change
        if self._payload is not None:
            off = i * self._entry_b + L.HIST_STAMP_BYTES
            self._ring_b[off:off + self._nbytes] = self._payload
        else:
            self._m.ring_data[i] = self.data
        w[e + 1] = t
        w[e + 2] = sc
        w[e + 3] = st
        w[e + 4] = tag
        w[e] = n  # published last

    def _begin(self) -> int:
        """Claim if needed and open the frame: ``seq`` odd. Returns the even base of ``seq``.

        A ``seq`` found odd was left by a writer that died mid-write (we hold the claim, so no
        live writer is mid-write): it stays odd through our write and our commit makes it even.
        """
        if not self._claimed:
            self.claim()
        h = self._h
        seq = h[_SEQ]
        seq -= seq & 1
        h[_SEQ] = seq + 1
        return seq

    def _commit(self, seq: int, source_cnt, source_time_ns, tag: int) -> int:
        h = self._h
        try:
            h[_TAG] = tag  # first: a bad tag abandons the frame like a failed copy
        except (TypeError, ValueError, OverflowError):
            h[_SEQ] = seq + 2
            raise StreamError(f"stream {self.name!r}: tag={tag!r}; expected an int in 0..2**63-1 "
                              "(the frame was not committed)") from None
        t = time.monotonic_ns()
        n = h[_FW] + 1
        sc = n if source_cnt is None else source_cnt
        st = t if source_time_ns is None else source_time_ns
        if self._ring_w is not None:  # the one cost of the ring for a stream without one
            self._keep(n, t, sc, st, tag)
        if sc < h[_SC]:
            h[_BACK] += 1
        h[_FW] = n
        h[_WT] = t
        h[_SC] = sc
        h[_ST] = st
        h[_SEQ] = seq + 2
        if h[L.WORD_SLOTS_VERSION] != self._poster.version:  # a reader came or went: no lock taken
            self._poster.refresh(self._m.mm, h)
        for post in self._poster.posts:
            post()
        return n

    def write(self, array, *, source_cnt: int | None = None,
              source_time_ns: int | None = None, tag: int = 0) -> int:
        """Copy ``array`` in, commit it, and wake every registered reader.

        Parameters
        ----------
        array : array_like
            The frame; broadcast to the stream's shape and cast to its dtype (same-kind casts
            only: float64 into float32 is fine, float into an integer stream raises TypeError).
        source_cnt, source_time_ns : int, optional
            Origin stamp to carry forward (frame counter, CLOCK_MONOTONIC ns). If None the
            frame is its own origin: the new frames_written and the write time. A process with
            several inputs passes the newest stamp among the inputs this frame used.
        tag : int
            The writer's own word for this frame (0 <= tag < 2**63), returned by reads with the
            stamp (e.g. the calibration generation a frame was computed with).

        Returns
        -------
        int
            The new frames_written.

        Raises
        ------
        StreamWriterError
            On the first write, if another live process holds the writer claim (`claim`).

        Notes
        -----
        The first write through a handle claims the stream (`claim`) until `close` or
        `release`, except the first write of the handle that created the stream: that initial
        frame is written under a claim for itself only, and the next write claims. A process
        that creates a stream to keep writing it may call ``claim()`` at once instead.
        """
        if not self._claimed:
            if self._initial:
                return self._initialise(self.write, array, source_cnt=source_cnt,
                                        source_time_ns=source_time_ns, tag=tag)
            self.claim()
        if array is not self._in_obj:
            self._in_obj, self._in_mv = array, self._bind(array, False)
        h = self._h
        seq = h[_SEQ]  # _begin, inlined: this is every writer's hot path
        seq -= seq & 1
        h[_SEQ] = seq + 1
        try:
            if self._in_mv is not None:
                self._payload[:] = self._in_mv
            else:
                np.copyto(self.data, array, casting="same_kind")
        except BaseException:
            h[_SEQ] = seq + 2  # the payload may be partly overwritten, but the stamp is unchanged
            raise
        return self._commit(seq, source_cnt, source_time_ns, tag)

    @contextlib.contextmanager
    def writing(self, source_cnt: int | None = None,
                source_time_ns: int | None = None, tag: int = 0) -> Iterator[np.ndarray]:
        """Fill the payload in place: ``with s.writing() as buf: buf[...] = x``.

        The frame is committed and readers are woken when the block exits. If the block raises,
        nothing is committed (the payload may be partly modified; the stamp is unchanged).
        Claims like `write`.
        """
        if self._initial and not self._claimed:
            self.claim()
            try:
                with self.writing(source_cnt, source_time_ns, tag) as buf:
                    yield buf
            finally:
                self._let_go()
            return
        seq = self._begin()
        h = self._h
        try:
            yield self.data
        except BaseException:
            h[_SEQ] = seq + 2
            raise
        self._commit(seq, source_cnt, source_time_ns, tag)

    # ---- reading -------------------------------------------------------------------------
    def _wait_even(self, since: float) -> float:
        """One wait for the writer found mid-write since ``since`` (time.monotonic(), 0 at the first):
        the CPU yielded for 100 us, then sleeps of 100 us; after WRITER_STUCK_S by the clock, an error
        that says what the writer is doing. Returns ``since``."""
        now = time.monotonic()
        if since == 0:
            return now
        if now - since < 1e-4:
            os.sched_yield()
        elif now - since < WRITER_STUCK_S:
            time.sleep(1e-4)
        else:
            pid = int(self._h[L.WORD_WRITER_PID])
            how = ("was stopped (SIGSTOP or a debugger)" if pid_stopped(pid) else
                   "is alive but has not finished it" if self.writer_alive() else "died")
            raise StreamError(f"stream {self.name!r}: its writer (pid {pid}) {how} in the middle of a "
                                         f"write, {WRITER_STUCK_S:g} s ago; no frame until it finishes or a new "
                                         "writer claims the stream")
        return since

    def read_into(self, out: np.ndarray) -> Stamp:
        """Copy the latest frame into ``out`` (no allocation), never torn; return its Stamp."""
        if out is not self._out_obj:
            self._out_obj, self._out_mv = out, self._bind(out, True)
        dst = self._out_mv
        h = self._h
        since = 0.0
        while True:
            seq = h[_SEQ]
            if seq & 1:
                since = self._wait_even(since)
                continue
            if dst is not None:
                dst[:] = self._payload
            else:
                np.copyto(out, self.data)
            stamp = h[_FW:_ST + 1].tolist()  # cnt, write time, source cnt, source time
            stamp.append(h[_TAG])
            if h[_SEQ] == seq:
                break
        c = stamp[0]
        if c > self._accounted:
            self._pending += c - self._accounted - 1
            self._accounted = c
        self._read_since_wait = True
        return _tnew(Stamp, stamp)

    def read(self) -> Frame:
        """A copy of the latest frame with its stamp, never torn."""
        out = np.empty(self.shape, self.dtype)
        return Frame(out, *self.read_into(out))

    def read_history(self, after: int, out: np.ndarray, stamps: np.ndarray | None = None) -> History:
        """Copy the frames written after frame ``after``, oldest first, into ``out`` (no allocation).

        Parameters
        ----------
        after : int
            The last frame counter (frames_written) the caller has; 0 for all that are kept.
        out : ndarray, shape (k, *shape)
            Receives up to k consecutive frames, the oldest available first.
        stamps : ndarray of int64 or uint64, shape (k, 4) or (k, 5), optional
            Receives each frame's cnt, write_time_ns, source_cnt, source_time_ns (and tag).

        Returns
        -------
        History
            ``first``, ``count`` (frames copied into ``out[:count]``, consecutive) and ``lost``
            (frames after ``after`` that the ring no longer held). A stream with no history is a
            ring of one: only its latest frame is returned, the frames before it count as lost.
            Never a torn frame: a ring entry rewritten while it was copied is dropped (lost if
            it was the oldest asked for; otherwise the next call gets the rest).

        Raises
        ------
        StreamError
            ``after`` is negative or beyond frames_written (a counter of an older segment: start
            from 0 after a re-attach), or ``out`` does not hold frames of this stream.
        """
        m = self._m
        n = self._h[_FW]
        cap = len(out)
        if not 0 <= after <= n:
            raise StreamError(f"stream {self.name!r}: read_history(after={after}) but frames_written "
                              f"is {n}; after a re-attach start again from 0")
        w = 0 if stamps is None else (stamps.shape[1] if stamps.ndim == 2 else -1)
        if out.shape[1:] != self.shape or cap == 0 or (stamps is not None and (len(stamps) < cap
                                                                              or w not in (4, 5))):
            raise StreamError(f"stream {self.name!r}: read_history needs out of shape (k >= 1, "
                              f"*{self.shape}) and stamps of (k, 4) or (k, 5); got {out.shape} and "
                              f"{None if stamps is None else stamps.shape}")
        if n == after:
            return _tnew(History, (after + 1, 0, 0))
        if not self.history:
            st = self.read_into(out[0])
            if stamps is not None:
                stamps[0] = st[:w]
            return _tnew(History, (st.cnt, 1, st.cnt - after - 1))
        oldest = max(after + 1, n - self.history + 1)
        k = min(n - oldest + 1, cap)
        cnts = np.arange(oldest, oldest + k, dtype=np.uint64)
        i0 = (oldest - 1) % self.history
        k1 = min(k, self.history - i0)  # entries i0 .. i0 + k1 - 1, then (wrapped) 0 .. k - k1 - 1
        segs = ((i0, 0, k1), (0, k1, k - k1)) if k > k1 else ((i0, 0, k),)
        rs = m.ring_stamps
        before = np.empty(k, np.uint64)  # each entry's cnt, then its frame and stamp, then its cnt again
        for src, dst, n_ in segs:
            before[dst:dst + n_] = rs[src:src + n_, 0]
        for src, dst, n_ in segs:
            out[dst:dst + n_] = m.ring_data[src:src + n_]
        if stamps is not None:
            for src, dst, n_ in segs:
                stamps[dst:dst + n_] = rs[src:src + n_, :w]
        ok = before == cnts
        for src, dst, n_ in segs:
            ok[dst:dst + n_] &= rs[src:src + n_, 0] == cnts[dst:dst + n_]
        newest = int(rs[(n - 1) % self.history, 0])
        if newest < n and self._h[_FW] < n + self.history - 1:  # neither n nor rewritten for n + depth
            raise StreamError(f"stream {self.name!r}: its writer (pid {self.writer_pid}) does not fill the "
                              f"history ring (frame {n} is not in it): it predates the ring, or runs stale "
                              "compiled code (clear rtc/fast/__pycache__)")
        f, run = 0, k
        if not ok.all():  # overwritten while (or before) we copied: keep the first untorn run
            f = int(np.argmax(ok)) if ok.any() else k
            run = int(np.argmin(ok[f:])) if f < k and not ok[f:].all() else k - f
            if f and run:
                out[:run] = out[f:f + run]
                if stamps is not None:
                    stamps[:run] = stamps[f:f + run]
        first = oldest + f
        if run:
            last = first + run - 1
            if not self._read_since_wait and self._announced > self._accounted:
                self._accounted = self._announced  # announced by the last wait: consumed by it
            if last > self._accounted:  # Reader.wait's accounting: these are consumed
                self._pending += max(0, first - 1 - self._accounted)
                self._accounted = last
            self._read_since_wait = True
        return _tnew(History, (first, run, first - after - 1))

    # ---- life cycle ----------------------------------------------------------------------
    def reattach(self) -> None:
        """Map the stream's current segment after a re-creation (same name, maybe a new shape).

        The shape and dtype given to streams.open are checked again (StreamMismatchError).
        Views of the old ``data`` stay valid but show the old, dead segment.
        """
        if self._m is None:
            raise StreamClosedError(f"stream {self.name!r} is closed")
        new = map_segment(self.name)
        try:
            _mismatch(self.name, new.shape, new.dtype, *self._expect)
        except StreamMismatchError:
            new.close()
            raise
        old = self._m
        self.release()  # a claim on the old segment ends with it
        self._poster.close()
        self._release_views()
        self._attach(new)
        old.close()
        self._owner = self._initial = False
        self._accounted = self._announced = 0  # every frame of the new segment is new
        self._pending = 0
        self._read_since_wait = True

    def close(self) -> None:
        """Unmap the segment (the stream itself lives on; streams.remove deletes it)."""
        if self._m is not None:
            h = self._h
            if self._owner and not self._claimed and h[_STATE] == L.WRITER_NONE and \
                    h[L.WORD_WRITER_PID] == self._pid:
                h[_STATE] = L.WRITER_CLOSED  # the creator, no writer since: finished, not dead
            self.release()
            self._poster.close()
            self._release_views()
            self._h = None
            self.data = None
            self._m.close()
            self._m = None

    def _release_views(self) -> None:
        for mv in (self._payload, self._out_mv, self._in_mv, self._ring_w, self._ring_b):
            if mv is not None:
                mv.release()
        self._payload = self._out_mv = self._in_mv = self._ring_w = self._ring_b = None
        self._out_obj = self._in_obj = None

    @property
    def closed(self) -> bool:
        return self._m is None

    def __del__(self) -> None:
        # a handle dropped without close() must not keep its writer claim (the fd holds it)
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._m is None else f"cnt={self.cnt}"
        return f"<Stream {self.name!r} shape={self.shape} dtype={self.dtype} {state}>"


def create(name: str, shape, dtype, *, replace: bool = True, history: int = 0) -> Stream:
    """Create stream ``name`` in /dev/shm and return its handle.

    The segment is created ``0600`` (``0660`` and of the group set by `streams.access.configure`)
    and its space reserved at once. The handle's first write is the stream's initial frame and
    does not make this process the writer; its second write (or ``claim()``) does (see `write`).

    Parameters
    ----------
    name : str
        Stream name (A-Z a-z 0-9 _ . -); the segment is /dev/shm/<name>.stream.
    shape : tuple of int
    dtype : numpy dtype
    replace : bool
        If a stream of that name exists: True re-creates it (its readers are woken and see
        RECREATED); False raises StreamExistsError.
    history : int
        Frames to keep, with their stamps, in a ring after the payload, so that a reader can
        fetch every frame since the last it saw (`Stream.read_history`); 0 (default): only the
        latest frame, and no cost to the writer beyond one test.

    Raises
    ------
    StreamWriterError
        ``replace`` and another live process holds the old segment's writer claim.
    StreamError
        Bad name, shape, dtype or history, or not enough free space (the bytes needed and free).
    StreamPermissionError
        The old segment belongs to another user.
    """
    return Stream(create_segment(name, shape, dtype, replace=replace, history=history), owner=True)


def open_or_create(name: str, shape, dtype, *, fill=0.0, history: int = 0) -> Stream:
    """Open stream ``name``, or create it with one frame of ``fill``; the handle is not its writer.

    For a process that reads a stream another tool writes (a DM channel, a calibration product)
    and creates it if it comes first: what is already there is kept, and the initial frame does
    not make this process the writer, so the tools write it in turn. Shape and dtype are checked.
    """
    try:
        return open_stream(name, shape, dtype)
    except FileNotFoundError:
        pass
    try:
        s = create(name, shape, dtype, replace=False, history=history)
    except FileExistsError:  # lost a creation race: the other one wins
        return open_stream(name, shape, dtype)
    s.write(np.full(s.shape, fill, dtype=s.dtype))  # the initial frame: the claim is free after it
    return s


def open_stream(name: str, shape=None, dtype=None) -> Stream:
    """Open existing stream ``name``; check ``shape`` and ``dtype`` if given.

    Raises StreamNotFoundError (naming the stream and how to create it) or StreamMismatchError
    (naming the stream and both the expected and actual shape and dtype).
    """
    m = map_segment(name)
    try:
        _mismatch(name, m.shape, m.dtype, shape, dtype)
    except StreamMismatchError:
        m.close()
        raise
    s = Stream(m, shape, dtype)
    s._accounted = s._announced = s.cnt
    return s
