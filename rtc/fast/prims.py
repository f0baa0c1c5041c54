"""Compiled building blocks of a wait-work-post loop: clock, semaphores, seqlock read and write, status.

Everything here is ``numba.njit(nogil=True, cache=True)`` and callable from another njit
function. libc is reached through `numba.types.ExternalFunction` (a symbol the JIT links
against the process's libc, so the functions cache; ctypes pointers would not).

Stream headers are numpy uint64 views of the mapped 4096-byte header (docs/streams.md), the
payloads flat numpy views of the mapped data.

Memory ordering
---------------
x86-64 keeps stores in program order and loads in program order (TSO), which is all the
seqlock needs from the CPU. From the compiler it needs that loads and stores of the mapped
header are neither cached in registers nor moved across each other. Two things provide it:
every libc call (``sem_clockwait``, ``sem_post``, ``clock_gettime``) is opaque, and `fence`
emits an LLVM ``fence acq_rel`` (no instruction on x86-64, but no memory access is moved
across it) between the steps of a read and of a write. Arrays passed in are not ``noalias``
for numba, so the compiler must also assume any store may change the header.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

from rtc.params.status import RING, WORD_BEAT, WORD_LOOP, WORD_MISSED
from streams import layout as L
from streams.segment import WRITER_STUCK_S

__all__ = ["fence", "now_ns", "wait_sem", "stop_pending", "read_frame", "write_frame", "keep_frame", "tick",
           "POSTED", "TIMED_OUT", "INTERRUPTED", "SEQ", "FW", "WT", "SC", "ST", "TAG", "FLAGS", "SLOTS_VERSION",
           "HIST_DEPTH", "STAMP_WORDS"]

SEQ = L.WORD_SEQ
FW = L.WORD_FRAMES_WRITTEN
WT = L.WORD_WRITE_TIME
SC = L.WORD_SOURCE_CNT
ST = L.WORD_SOURCE_TIME
TAG = L.WORD_TAG
_BACK = L.WORD_STAMP_BACKSTEPS
STAMP_WORDS = L.STAMP_WORDS  # read_frame's stamp: cnt, write time, source cnt, source time, tag
FLAGS = L.WORD_FLAGS
SLOTS_VERSION = L.WORD_SLOTS_VERSION
HIST_DEPTH = L.WORD_HIST_DEPTH
_HIST_OFFSET = L.WORD_HIST_OFFSET
_HIST_ENTRY = L.WORD_HIST_ENTRY
_HIST_STAMP = L.HIST_STAMP_BYTES

POSTED, TIMED_OUT, INTERRUPTED = 0, 1, 2
_CLOCK_MONOTONIC = 1
_YIELD_NS = 100_000      # a writer found mid-write: the CPU yielded for the first 100 us, then sleeps of 100 us
_GIVE_UP_NS = int(WRITER_STUCK_S * 1e9)  # then the read gives up (the writer died or was stopped mid-write)

# status block words, from their owner
_LOOP, _MISSED, _BEAT = WORD_LOOP, WORD_MISSED, WORD_BEAT
_RING_MASK = RING - 1

# libc, called from compiled code (declared here once for every compiled module)
clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
sem_post = types.ExternalFunction("sem_post", types.int32(types.intp))
sched_yield = types.ExternalFunction("sched_yield", types.int32())
_sem_clockwait = types.ExternalFunction("sem_clockwait", types.int32(types.intp, types.int32, types.intp))
_sigpending = types.ExternalFunction("sigpending", types.int32(types.intp))
_usleep = types.ExternalFunction("usleep", types.int32(types.uint32))
_memcpy = types.ExternalFunction("memcpy", types.intp(types.intp, types.intp, types.intp))


@intrinsic
def fence(typingctx):
    """Compiler barrier: no load or store is moved across it (``fence acq_rel``; free on x86-64)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("acq_rel")
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _as_pointer(typingctx, addr):
    """The integer address ``addr`` as a ``void *`` (for numba.carray)."""
    sig = types.voidptr(types.intp)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.voidptr))

    return sig, codegen


@numba.njit(nogil=True, cache=True)
def now_ns(ts):
    """CLOCK_MONOTONIC in ns; ``ts`` is an int64[2] scratch timespec."""
    clock_gettime(_CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] * 1_000_000_000 + ts[1]


@numba.njit(nogil=True, cache=True)
def wait_sem(sem, timeout_ns, ts):
    """Wait on ``sem_t *sem`` at most ``timeout_ns``: POSTED, TIMED_OUT or INTERRUPTED (a signal)."""
    deadline = now_ns(ts) + timeout_ns
    ts[0] = deadline // 1_000_000_000
    ts[1] = deadline % 1_000_000_000
    if _sem_clockwait(sem, _CLOCK_MONOTONIC, ts.ctypes.data) == 0:
        return POSTED
    if now_ns(ts) >= deadline:
        return TIMED_OUT
    return INTERRUPTED


@numba.njit(nogil=True, cache=True)
def stop_pending(sigset, mask):
    """True if a signal of ``mask`` (bit s-1 for signal s; blocked by the caller) is pending."""
    _sigpending(sigset.ctypes.data)
    return (sigset[0] & mask) != 0


@numba.njit(nogil=True, cache=True)
def writer_backoff(since, ts):
    """One wait for a writer found mid-write; ``since`` is 0 at the first such wait, else what the last
    call returned (CLOCK_MONOTONIC ns of the first). The CPU is yielded for the first 100 us, then
    slept in steps of 100 us. Returns ``since``, or -1 once WRITER_STUCK_S have gone by the clock (the
    writer died, or was stopped, mid-write: the reader gives up, whatever the sleeps really took)."""
    now = now_ns(ts)
    if since == 0:
        since = now
    elif now - since > _GIVE_UP_NS:
        return -1
    if now - since > _YIELD_NS:
        _usleep(100)
    else:
        sched_yield()
    return since


@numba.njit(nogil=True, cache=True)
def read_frame(hdr, src, dst, stamp):
    """Seqlock read: copy payload ``src`` into ``dst`` (flat, same size) untorn.

    ``stamp`` (int64[STAMP_WORDS] = int64[5]) gets frames_written, write_time_ns, source_cnt,
    source_time_ns and the tag of the copied frame (an int64[4] gets the first four). Returns
    False if the writer stayed mid-write for WRITER_STUCK_S (it died or was stopped, and no new writer
    has written since).
    """
    since = 0
    ts = np.zeros(0, np.int64)  # the clock's scratch, made only if a writer is found mid-write
    n = dst.shape[0]
    while True:
        s1 = hdr[SEQ]
        if s1 & 1:
            if since == 0:
                ts = np.zeros(2, np.int64)
            since = writer_backoff(since, ts)
            if since < 0:
                return False
            continue
        fence()
        for i in range(n):
            dst[i] = src[i]
        stamp[0] = hdr[FW]
        stamp[1] = hdr[WT]
        stamp[2] = hdr[SC]
        stamp[3] = hdr[ST]
        if stamp.shape[0] > 4:
            stamp[4] = hdr[TAG]
        fence()
        if hdr[SEQ] == s1:
            return True


@numba.njit(nogil=True, cache=True)
def write_frame(hdr, dst, src, source_cnt, source_time_ns, sems, nsems, ts, tag=0):
    """Seqlock write of ``src`` into payload ``dst`` (flat; cast to its dtype), then post ``sems[:nsems]``.

    A negative ``source_cnt`` / ``source_time_ns`` makes the frame its own origin (the new
    frames_written / the write time), like ``Stream.write`` without a stamp. ``tag`` (>= 0) is
    stored with the frame (`read_frame` returns it in ``stamp[4]``). Returns the new
    frames_written. The caller holds the stream's writer claim (``Stream.claim()`` in Python,
    before the loop): no lock, no reclaim and no allocation here. A ``seq`` left odd by a writer
    that died mid-write stays odd through this write and is even after it (the repair).
    """
    seq = hdr[SEQ]
    seq -= seq & 1
    hdr[SEQ] = seq + 1
    fence()
    for i in range(dst.shape[0]):
        dst[i] = src[i]
    fence()
    t = now_ns(ts)
    n = hdr[FW] + 1
    sc = n if source_cnt < 0 else source_cnt
    st = t if source_time_ns < 0 else source_time_ns
    if hdr[HIST_DEPTH] > 0:  # the one cost of the history ring for a stream without one
        keep_frame(hdr, dst, n, t, sc, st, tag)
    if sc < hdr[SC]:
        hdr[_BACK] += 1
    hdr[FW] = n
    hdr[WT] = t
    hdr[SC] = sc
    hdr[ST] = st
    hdr[TAG] = tag
    fence()
    hdr[SEQ] = seq + 2
    for i in range(nsems):
        sem_post(sems[i])
    return n


@numba.njit(nogil=True, cache=True)
def keep_frame(hdr, dst, n, t, sc, st, tag):
    """Copy payload ``dst`` (just written) and its stamp and tag into history entry (n - 1) mod depth.

    ``hdr`` must be the view of a mapped header whose segment holds the ring (the ring's offset
    and entry size are header fields, checked when the segment was mapped); docs/streams.md
    "History ring" gives the entry layout and the order of the stores, which readers rely on.
    """
    depth = hdr[HIST_DEPTH]
    addr = hdr.ctypes.data + hdr[_HIST_OFFSET] + ((n - 1) % depth) * hdr[_HIST_ENTRY]
    words = numba.carray(_as_pointer(addr), STAMP_WORDS, numba.int64)
    words[0] = 0  # being rewritten
    fence()
    _memcpy(addr + _HIST_STAMP, dst.ctypes.data, dst.size * dst.itemsize)
    words[1] = t
    words[2] = sc
    words[3] = st
    words[4] = tag
    fence()
    words[0] = n


@numba.njit(nogil=True, cache=True)
def tick(q, ring_iter, ring_time, iteration_ns, missed, now):
    """StatusBlock.tick in compiled code: one processed frame, its iteration time and the frames missed."""
    n = q[_LOOP]
    i = n & _RING_MASK
    ring_iter[i] = iteration_ns
    ring_time[i] = now
    q[_LOOP] = n + 1
    if missed > 0:
        q[_MISSED] += missed
    q[_BEAT] = now


@numba.njit(nogil=True, cache=True)
def heartbeat(q, now):
    """StatusBlock.heartbeat in compiled code."""
    q[_BEAT] = now
