"""The skeleton every compiled loop is written on: the control words, the return codes, and the steps
of a frame (wait, check, read, post, tick).

A compiled loop runs frames until Python must act, then returns a code saying why; the driver
(`rtc.fast.driver.Runner`) acts and calls it again. A chain process's loop reads::

    while True:
        r = begin(drv, inp, outs, cals)        # wait for a new input frame, checks, untorn read
        if r != R_FRAME:
            return r
        ...the process's per-frame function...
        post(drv, outs[0], result)             # write with the input's source stamp, post readers
        r = finish(drv)                        # status tick; R_DONE / R_HOUSEKEEP / go on
        if r != R_FRAME:
            return r

The loop never consumes a frame it does not process: it checks for a new frame
(``frames_written`` beyond the last consumed) *before* waiting on the semaphore, so a frame that
was announced when the loop returned is processed at once on re-entry (the semaphore's extra
count then costs one spurious wake-up, which the counter check absorbs).

The control array ``ctl`` (int64, `CTL_SIZE`) carries the loop's state across calls; indices
below. Python sets the known versions and counters; the loop compares them with the headers.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core import types as _nbt
from numba.extending import overload

from rtc.fast.bind import IsioIn, IsioOut
from rtc.fast.prims import (
    FLAGS,
    FW,
    POSTED,
    SLOTS_VERSION,
    STAMP_WORDS,
    TIMED_OUT,
    now_ns,
    read_frame,
    stop_pending,
    tick,
    wait_sem,
    write_frame,
)
from rtc.params.block import WORD_VERSION
from streams import isio_fast as _IF
from streams import isio_layout as _IL

__all__ = ["new_ctl", "next_input", "in_cnt", "in_settle", "read_in", "write_out", "next_any", "frame_end", "missed_before",
           "arrive", "take", "begin", "checks", "post", "finish",
           "rms", "R_FRAME", "R_STOP", "R_TIMEOUT", "R_RECREATED", "R_PARAMS", "R_SLOTS", "R_CALIB",
           "R_HOUSEKEEP", "R_WATCHDOG", "R_TORN", "R_DONE", "R_DRY", "R_EVENT", "REASONS"]

# return codes
R_FRAME = 0       # internal: a new frame is there / go on
R_STOP = 1        # SIGTERM/SIGINT pending
R_TIMEOUT = 2     # no frame within ctl[C_TIMEOUT] ns (Python checks the writer and the segment)
R_RECREATED = 3   # an input segment is obsolete: re-attach
R_PARAMS = 4      # the parameter block's version moved (before the frame: it is processed on re-entry)
R_SLOTS = 5       # an output's reader table moved: refresh the semaphore pointers
R_CALIB = 6       # a calibration stream's counter moved: load it
R_HOUSEKEEP = 7   # periodic, after a frame: status extras, dead-reader reclaim, signals
R_WATCHDOG = 8    # ctrl: a step was refused and the loop opened (after that frame's post)
R_TORN = 9        # an input's writer stayed mid-write (died?): the frame is dropped
R_DONE = 10       # one frame done and ctl[C_ONE] was set (Python wanted to see it: end of a gap)
R_DRY = 11        # ctl[C_DRY] was set: returned at once (compiles the loop before it is needed)
R_EVENT = 12      # process-specific, after a frame's post (ctrl: the DM stopped or resumed updating)
REASONS = ("frame", "stop", "timeout", "recreated", "params", "slots", "calib", "housekeep",
           "watchdog", "torn", "done", "dry", "event")

# ctl indices
C_ACC = 0          # frames_written of the input last consumed (single-input loops)
C_PVER = 1         # parameter block version the loop's parameter values belong to
C_TIMEOUT = 2      # ns, one wait at most before returning R_TIMEOUT
C_SIGMASK = 3      # bit s-1 for each stop signal s (blocked while the loop runs)
C_NEXT_HK = 4      # CLOCK_MONOTONIC ns of the next R_HOUSEKEEP
C_HK_PERIOD = 5    # ns between two R_HOUSEKEEP
C_DRY = 6          # 1: return R_DRY at once
C_ONE = 7          # 1: return R_DONE after the next frame
C_T0 = 8           # ns, start of the current frame's work
C_MISSED = 9       # frames missed before the current frame
C_STAMP = 10       # 10..14: stamp (cnt, write time, source cnt, source time, tag) of the last frame read
C_SLOTS = 16       # 16..19: slots_version known, per output
C_CAL = 20         # 20..27: frames_written known, per calibration stream
C_USER = 32        # 32..63: process-specific
CTL_SIZE = 64
C_STAMP_END = C_STAMP + STAMP_WORDS
MAX_OUTPUTS = C_CAL - C_SLOTS
MAX_CALS = C_USER - C_CAL


def new_ctl(timeout_s: float, sigmask: int, hk_period_s: float = 0.25) -> np.ndarray:
    """A fresh control array (everything else is set by the driver before the first call)."""
    ctl = np.zeros(CTL_SIZE, np.int64)
    ctl[C_TIMEOUT] = int(timeout_s * 1e9)
    ctl[C_SIGMASK] = sigmask
    ctl[C_HK_PERIOD] = int(hk_period_s * 1e9)
    return ctl


# ---------------------------------------------------------------- the edges: a project stream or ImageStreamIO
# An input bundle is an `In` (a project stream) or an `IsioIn` (an ImageStreamIO camera or DM), an
# output an `Out` or an `IsioOut`; these four choose at compile time, so each loop is written once.
def _isio(t, cls) -> bool:
    return isinstance(t, _nbt.BaseNamedTuple) and t.instance_class is cls


def in_cnt(inp):
    """Frames written to input ``inp`` (frames_written, cnt0)."""


def in_obsolete(inp):
    """Non-zero once input ``inp`` was re-created or removed (an ImageStreamIO file says so only to a stat)."""


def in_settle(drv, inp, last, spin_ns):
    """After a post that brought no frame past ``last``: True if input ``inp``'s writer is still publishing
    one (`streams.isio_fast.settle`: an ImageStreamIO writer that posts before it counts); a project
    stream counts before it posts (False)."""


def read_in(drv, inp, dst, stamp):
    """Untorn copy of input ``inp``'s latest frame into ``dst``, its stamp into ``stamp``; False if torn."""


def write_out(drv, out, data, source_cnt, source_time_ns, tag):
    """Write ``data`` to output ``out`` with that source stamp (and ``tag``: a project stream's) and post its readers."""


def out_slots(out, known):
    """The reader-table version of ``out`` (an ImageStreamIO output has none: ``known``)."""


@overload(in_cnt, jit_options={"nogil": True, "cache": True})
def _in_cnt(inp):
    if _isio(inp, IsioIn):
        return lambda inp: inp.v.w[_IL.W_CNT0]
    return lambda inp: inp.hdr[FW]


@overload(in_obsolete, jit_options={"nogil": True, "cache": True})
def _in_obsolete(inp):
    if _isio(inp, IsioIn):
        return lambda inp: 0
    return lambda inp: inp.hdr[FLAGS]


@overload(in_settle, jit_options={"nogil": True, "cache": True})
def _in_settle(drv, inp, last, spin_ns):
    if _isio(inp, IsioIn):
        return lambda drv, inp, last, spin_ns: _IF.settle(inp.v, last, spin_ns, drv.ts)
    return lambda drv, inp, last, spin_ns: False


@overload(read_in, jit_options={"nogil": True, "cache": True})
def _read_in(drv, inp, dst, stamp):
    if _isio(inp, IsioIn):
        return lambda drv, inp, dst, stamp: _IF.read(inp.v, dst, stamp, drv.ts)
    return lambda drv, inp, dst, stamp: read_frame(inp.hdr, inp.pay, dst, stamp)


@overload(write_out, jit_options={"nogil": True, "cache": True})
def _write_out(drv, out, data, source_cnt, source_time_ns, tag):
    if _isio(out, IsioOut):  # an ImageStreamIO frame has no tag
        return lambda drv, out, data, source_cnt, source_time_ns, tag: _IF.write(out.v, data, source_cnt,
                                                                                 source_time_ns, drv.ts)
    return lambda drv, out, data, source_cnt, source_time_ns, tag: write_frame(
        out.hdr, out.pay, data, source_cnt, source_time_ns, out.sems, out.nsems[0], drv.ts, tag)


@overload(out_slots, jit_options={"nogil": True, "cache": True})
def _out_slots(out, known):
    if _isio(out, IsioOut):
        return lambda out, known: known
    return lambda out, known: out.hdr[SLOTS_VERSION]


@numba.njit(nogil=True, cache=True)
def next_input(drv, inp):
    """Until input ``inp`` (woken through ``drv.sem``) holds a frame newer than ctl[C_ACC].

    A post that brings no frame is `in_settle`d: a writer that posts before it counts (ImageStreamIOWrap)
    is waited for, with short waits while its write flag stays up, so its frame is taken now and not
    at the next post. Returns R_FRAME, or R_STOP / R_TIMEOUT / R_RECREATED for Python.
    """
    ctl = drv.ctl
    short = False
    deadline = 0
    while True:
        if in_obsolete(inp) != 0:
            return R_RECREATED
        if in_cnt(inp) > ctl[C_ACC]:
            return R_FRAME
        r = wait_sem(drv.sem[0], min(ctl[C_TIMEOUT], _IF.SETTLE_WAIT_NS) if short else ctl[C_TIMEOUT], drv.ts)
        if stop_pending(drv.sigset, ctl[C_SIGMASK]):
            return R_STOP
        if r == POSTED:
            short = in_settle(drv, inp, ctl[C_ACC], _IF.SETTLE_NS)
            if short and deadline == 0:
                deadline = now_ns(drv.ts) + ctl[C_TIMEOUT]
        elif r == TIMED_OUT and in_cnt(inp) <= ctl[C_ACC] and in_obsolete(inp) == 0:
            if not short or now_ns(drv.ts) > deadline:
                return R_TIMEOUT
            short = in_settle(drv, inp, ctl[C_ACC], 0)  # the write flag still up?


@numba.njit(nogil=True, cache=True)
def next_any(drv, hdrs, acc):
    """`next_input` for several inputs on one semaphore: until input c holds a frame newer than ``acc[c]``."""
    ctl = drv.ctl
    while True:
        for c in range(len(hdrs)):
            if hdrs[c][FLAGS] != 0:
                return R_RECREATED
        for c in range(len(hdrs)):
            if hdrs[c][FW] > acc[c]:
                return R_FRAME
        r = wait_sem(drv.sem[0], ctl[C_TIMEOUT], drv.ts)
        if stop_pending(drv.sigset, ctl[C_SIGMASK]):
            return R_STOP
        if r == TIMED_OUT:
            new = False
            for c in range(len(hdrs)):
                new = new or hdrs[c][FW] > acc[c] or hdrs[c][FLAGS] != 0
            if not new:
                return R_TIMEOUT


@numba.njit(nogil=True, cache=True)
def missed_before(ctl, cnt):
    """Frames skipped before frame ``cnt`` of the input; records ``cnt`` as consumed."""
    m = cnt - ctl[C_ACC] - 1
    ctl[C_ACC] = cnt
    return m if m > 0 else 0


@numba.njit(nogil=True, cache=True)
def checks(drv, outs, cals):
    """What Python must take before this frame: new parameters, new output readers, new calibration.

    ``outs`` is a tuple of `Out` bundles (their reader tables), ``cals`` a tuple of headers of
    calibration streams (their frame counters); each is compared with what Python last loaded.
    """
    ctl = drv.ctl
    if drv.par[WORD_VERSION] != ctl[C_PVER]:
        return R_PARAMS
    for i in range(len(outs)):
        if out_slots(outs[i], ctl[C_SLOTS + i]) != ctl[C_SLOTS + i]:
            return R_SLOTS
    for i in range(len(cals)):
        if cals[i][FW] != ctl[C_CAL + i] or cals[i][FLAGS] != 0:  # written, or re-created
            return R_CALIB
    return R_FRAME


@numba.njit(nogil=True, cache=True)
def arrive(drv, inp, outs, cals):
    """Wait for the input's next frame, take the frame's start time (ctl[C_T0]), run `checks`."""
    r = next_input(drv, inp)
    if r != R_FRAME:
        return r
    drv.ctl[C_T0] = now_ns(drv.ts)
    return checks(drv, outs, cals)


@numba.njit(nogil=True, cache=True)
def take(drv, inp):
    """Read the input's newest frame untorn into ``inp.buf``: its stamp to ctl[C_STAMP:C_STAMP_END],
    the frames skipped before it to ctl[C_MISSED]; R_TORN if its writer stayed mid-write."""
    ctl = drv.ctl
    if not read_in(drv, inp, inp.buf, ctl[C_STAMP:C_STAMP_END]):
        return R_TORN
    ctl[C_MISSED] = missed_before(ctl, ctl[C_STAMP])
    return R_FRAME


@numba.njit(nogil=True, cache=True)
def begin(drv, inp, outs, cals):
    """`arrive` then `take`: on R_FRAME the frame is in ``inp.buf`` and its stamp in ctl."""
    r = arrive(drv, inp, outs, cals)
    if r != R_FRAME:
        return r
    return take(drv, inp)


@numba.njit(nogil=True, cache=True)
def post(drv, out, data, tag=0):
    """Write ``data`` to ``out`` with the source stamp of the frame being processed (and ``tag``), post
    its readers."""
    ctl = drv.ctl
    return write_out(drv, out, data, ctl[C_STAMP + 2], ctl[C_STAMP + 3], tag)


@numba.njit(nogil=True, cache=True)
def frame_end(ctl, now):
    """After a frame's post: R_DONE, R_HOUSEKEEP, or R_FRAME (go on)."""
    if ctl[C_ONE] != 0:
        ctl[C_ONE] = 0
        return R_DONE
    if now >= ctl[C_NEXT_HK]:
        ctl[C_NEXT_HK] = now + ctl[C_HK_PERIOD]
        return R_HOUSEKEEP
    return R_FRAME


@numba.njit(nogil=True, cache=True)
def finish(drv):
    """End of a frame: tick the status (iteration time since ctl[C_T0], frames missed); `frame_end`."""
    ctl = drv.ctl
    now = now_ns(drv.ts)
    tick(drv.q, drv.ring_i, drv.ring_t, now - ctl[C_T0], ctl[C_MISSED], now)
    return frame_end(ctl, now)


@numba.njit(nogil=True, cache=True)
def rms(x):
    """Root mean square of a vector (float64 accumulation); 0 for an empty one."""
    n = x.shape[0]
    if n == 0:
        return 0.0
    ss = 0.0
    for i in range(n):
        ss += np.float64(x[i]) * x[i]
    return math.sqrt(ss / n)
