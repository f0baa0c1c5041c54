"""Compiled per-frame primitives on ImageStreamIO streams: wait, read untorn, write and post.

Everything here is ``numba.njit(nogil=True, cache=True)`` and callable from a compiled loop with
no Python per frame; `streams.isio` calls the same functions for its Python API, so the
protocol is written once. A stream is seen through an `IsioView` (made by
`streams.isio.IsioStream.view`): numpy views of the mapped file and the addresses of its
semaphores, which libc posts and waits on by pointer (``sem_post``, ``sem_clockwait``).

The protocol (libImageStreamIO's ``ImageStreamIO_UpdateIm`` order, and what its readers rely on):

* write: ``write = 1``; copy the data; writetime (CLOCK_TAI) and atime (the origin of the data);
  the stream proc trace entry 0 (this process, the source frame counter); ``cnt1 = 0``;
  ``cnt0 += 1``; ``write = 0``; then post each semaphore whose value is below SEMAPHORE_MAXVAL
  (recording this pid in semWritePID), and the semlog semaphore.
* read: take ``cnt0`` with ``write == 0``, copy, and keep the copy only if ``write`` is still 0
  and ``cnt0`` unchanged (else copy again): never a torn frame from a writer that raises the
  write flag or counts its frames.

Stamps are the project's (`streams.Stamp` order: cnt, write time, source cnt, source time, all
CLOCK_MONOTONIC ns): ISIO's CLOCK_TAI times are converted with the TAI - MONOTONIC offset
(`tai_offset`, read so that a preemption cannot skew it). A frame's source is its atime and, when
the writer filled the trace entry 0, that entry's cnt0 (else the frame's own cnt0).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import types

from rtc.fast.prims import INTERRUPTED, POSTED, TIMED_OUT, clock_gettime, fence, now_ns, sem_post, wait_sem, writer_backoff
from streams import isio_layout as IL

__all__ = ["IsioView", "M_PID", "M_SEMLOG", "M_TRACE", "M_WRITEPID", "M_READPID", "M_NOTIME", "M_SLICES", "now_tai",
           "cnt", "read", "settle", "SETTLE_NS", "SETTLE_WAIT_NS",
           "write", "post_all", "wait", "wait_new", "POSTED", "TIMED_OUT", "INTERRUPTED"]

_sem_getvalue = types.ExternalFunction("sem_getvalue", types.int32(types.intp, types.intp))

_G = 1_000_000_000

# meta words of an IsioView
M_PID = 0       # this process's pid (written into semWritePID and the trace)
M_SEMLOG = 1    # address of the semlog sem_t
M_TRACE = 2     # byte offset of proc trace entry 0
M_WRITEPID = 3  # byte offset of semWritePID[0]
M_READPID = 4   # byte offset of semReadPID[0]
M_NOTIME = 5    # frames read whose writetime was unknown (0, or before the creation): stamped at the take
M_SLICES = 6    # > 0: the stream is a circular buffer of this many frames; a read takes slice cnt1
META_SIZE = 8

_W_ATIME, _W_WT, _W_CNT0, _W_CNT1 = IL.W_ATIME, IL.W_WRITETIME, IL.W_CNT0, IL.W_CNT1
_W_CREATED = IL.MD_CREATIONTIME // 8
SETTLE_NS = 20_000  # ns, a reader woken before its frame is counted spins this long for it (`settle`)
SETTLE_WAIT_NS = 200_000  # ns, then waits this long at most, again and again, while the write flag stays up
_B_WRITE = IL.MD_WRITE
_MAXVAL = IL.SEM_MAXVAL


class IsioView(NamedTuple):
    """What the compiled code needs of one mapped ImageStreamIO stream.

    w : int64 view of the whole file (``w[W_CNT0]`` is cnt0)
    b : uint8 view of the whole file (``b[MD_WRITE]`` is the write flag)
    i32 : int32 view of the whole file (pids)
    data : flat view of the data, in the stream's dtype
    sems : int64 addresses of the stream's sem_t, one per semaphore index
    meta : int64[META_SIZE], the ``M_*`` words
    tmp : int32[2] scratch (sem_getvalue)
    """

    w: np.ndarray
    b: np.ndarray
    i32: np.ndarray
    data: np.ndarray
    sems: np.ndarray
    meta: np.ndarray
    tmp: np.ndarray


@numba.njit(nogil=True, cache=True)
def now_tai(ts):
    """CLOCK_TAI (libImageStreamIO's CLOCK_ISIO) in ns; ``ts`` is an int64[2] scratch timespec."""
    clock_gettime(IL.CLOCK_TAI, ts.ctypes.data)
    return ts[0] * _G + ts[1]


@numba.njit(nogil=True, cache=True)
def tai_offset(ts):
    """CLOCK_TAI - CLOCK_MONOTONIC in ns, read so that a preemption cannot skew it.

    The TAI read is bracketed by two monotonic reads and the tightest of a few brackets is kept:
    a process descheduled between two reads (hundreds of microseconds on a loaded machine) would
    otherwise move every converted time by as much.
    """
    best, off = 1 << 62, 0
    for _ in range(4):
        m0 = now_ns(ts)
        t = now_tai(ts)
        m1 = now_ns(ts)
        if m1 - m0 < best:
            best, off = m1 - m0, t - (m0 + (m1 - m0) // 2)
        if best < 2_000:
            break
    return off


@numba.njit(nogil=True, cache=True)
def cnt(v):
    """cnt0: frames written so far."""
    return v.w[_W_CNT0]


@numba.njit(nogil=True, cache=True)
def read(v, dst, stamp, ts):
    """Copy the latest frame into ``dst`` (flat, same size; cast to its dtype), never torn.

    ``stamp`` (int64[4]) gets cnt0, write time, source cnt, source time (CLOCK_MONOTONIC ns). A
    writetime of 0, or one before the stream's creation (a writer that sets none, as
    ImageStreamIOWrap's ``Image.write``), is unknown: the write time is then this reader's clock at
    the take, the source time likewise if atime is unknown too, and ``meta[M_NOTIME]`` counts the
    frame. A circular buffer of frames (``meta[M_SLICES]`` > 0) gives the slice ``cnt1`` names.
    Returns False if the write flag stayed up for WRITER_STUCK_S (the writer died or was stopped
    mid-write).
    """
    w, b, data = v.w, v.b, v.data
    trace = v.meta[M_TRACE]
    slices = v.meta[M_SLICES]
    n = dst.shape[0]
    since = 0
    while True:
        c = w[_W_CNT0]
        k = w[_W_CNT1]
        if b[_B_WRITE] != 0:
            since = writer_backoff(since, ts)
            if since < 0:
                return False
            continue
        fence()
        base = (k % slices) * n if slices > 0 else 0
        for i in range(n):
            dst[i] = data[base + i]
        wt = w[_W_WT] * _G + w[_W_WT + 1]
        at = w[_W_ATIME] * _G + w[_W_ATIME + 1]
        tpid = v.i32[(trace + IL.TRACE_PID) // 4]
        tcnt = w[(trace + IL.TRACE_CNT0) // 8]
        fence()
        if b[_B_WRITE] == 0 and w[_W_CNT0] == c and w[_W_CNT1] == k:
            break
    created = w[_W_CREATED] * _G + w[_W_CREATED + 1]
    off = tai_offset(ts)
    stamp[0] = c
    if wt > created:
        stamp[1] = wt - off
    else:  # unknown: the take
        stamp[1] = now_ns(ts)
        v.meta[M_NOTIME] += 1
    stamp[2] = tcnt if tpid > 0 else c
    stamp[3] = at - off if at > created else stamp[1]
    return True


@numba.njit(nogil=True, cache=True)
def settle(v, last, spin_ns, ts):
    """After a post that brought no frame past ``last``: wait ``spin_ns`` at most (a bounded spin) for the
    frame that writer is publishing. ImageStreamIOWrap's ``Image.write`` (pyMilk's ``set_data``) posts
    before it clears the write flag and counts the frame, so its readers wake a moment early.

    Returns True if a frame came, or the write flag is still up (the writer is between its posts and
    its count: the caller's next wait is a short one, so that the frame is not left for the next post).
    """
    t0 = now_ns(ts)
    while now_ns(ts) - t0 < spin_ns:
        if v.w[_W_CNT0] > last:
            return True
        fence()
    return v.w[_W_CNT0] > last or v.b[_B_WRITE] != 0


@numba.njit(nogil=True, cache=True)
def post_all(v):
    """Post every semaphore whose value is below SEMAPHORE_MAXVAL, then semlog (as ImageStreamIO_sempost(-1))."""
    sems, tmp = v.sems, v.tmp
    pid = v.meta[M_PID]
    wp = v.meta[M_WRITEPID] // 4
    for i in range(sems.shape[0]):
        _sem_getvalue(sems[i], tmp.ctypes.data)
        if tmp[0] < _MAXVAL:
            sem_post(sems[i])
            v.i32[wp + i] = pid
    log = v.meta[M_SEMLOG]
    _sem_getvalue(log, tmp.ctypes.data)
    if tmp[0] < _MAXVAL:
        sem_post(log)


@numba.njit(nogil=True, cache=True)
def write(v, src, source_cnt, source_time_ns, ts):
    """Write ``src`` (flat, same size; cast to the stream's dtype) as the next frame and post.

    ``source_cnt`` / ``source_time_ns`` (CLOCK_MONOTONIC ns) name the frame's origin; negative
    makes the frame its own origin (its cnt0, its write time). Returns the new cnt0.
    """
    w, b, data = v.w, v.b, v.data
    b[_B_WRITE] = 1
    fence()
    for i in range(data.shape[0]):
        data[i] = src[i]
    fence()
    tai = now_tai(ts)
    n = w[_W_CNT0] + 1
    sc = n if source_cnt < 0 else source_cnt
    at = tai if source_time_ns < 0 else source_time_ns + tai_offset(ts)
    w[_W_WT] = tai // _G
    w[_W_WT + 1] = tai % _G
    w[_W_ATIME] = at // _G
    w[_W_ATIME + 1] = at % _G
    tr = v.meta[M_TRACE]
    v.i32[(tr + IL.TRACE_PID) // 4] = v.meta[M_PID]
    w[(tr + IL.TRACE_PROCSTART) // 8] = at // _G
    w[(tr + IL.TRACE_PROCSTART) // 8 + 1] = at % _G
    w[(tr + IL.TRACE_UPDATE) // 8] = tai // _G
    w[(tr + IL.TRACE_UPDATE) // 8 + 1] = tai % _G
    w[(tr + IL.TRACE_CNT0) // 8] = sc
    w[_W_CNT1] = 0
    fence()
    w[_W_CNT0] = n
    fence()
    b[_B_WRITE] = 0
    fence()
    post_all(v)
    return n


@numba.njit(nogil=True, cache=True)
def wait(v, semindex, timeout_ns, ts):
    """Wait on semaphore ``semindex`` at most ``timeout_ns``: POSTED, TIMED_OUT or INTERRUPTED."""
    return wait_sem(v.sems[semindex], timeout_ns, ts)


@numba.njit(nogil=True, cache=True)
def wait_new(v, semindex, last, timeout_ns, ts):
    """Until cnt0 passes ``last`` (the last frame consumed): POSTED, or TIMED_OUT / INTERRUPTED.

    A frame already there returns at once (the semaphore's count it left is absorbed by a later
    call); a post with no new frame is `settle`d: the frame a writer is still publishing is waited
    for (a bounded spin, then short waits while its write flag is up), a post with no frame at all
    (a semaphore flushed late, a writer re-posting) waits again.
    """
    deadline = now_ns(ts) + timeout_ns
    short = False
    while True:
        if v.w[_W_CNT0] > last:
            return POSTED
        left = deadline - now_ns(ts)
        if left <= 0:
            return TIMED_OUT
        r = wait_sem(v.sems[semindex], min(left, SETTLE_WAIT_NS) if short else left, ts)
        if r == INTERRUPTED:
            return r
        short = settle(v, last, SETTLE_NS if r == POSTED else 0, ts) if r == POSTED or short else False
