"""What every compiled loop shares: the control array, the return codes, the input wait, the frame end.

A compiled loop runs frames until Python must act, then returns a code saying why; Python acts
and calls it again. The loop never consumes a frame it does not process: it checks for a new
frame (``frames_written`` beyond the last consumed) *before* waiting on the semaphore, so a
frame that was announced when the loop returned is processed at once on re-entry (the
semaphore's extra count then costs one spurious wake-up, which the counter check absorbs).

The control array ``ctl`` (int64, `CTL_SIZE`) carries the loop's state across calls; indices
below. Python sets the known versions and counters; the loop compares them with the headers.
"""

from __future__ import annotations

import numba
import numpy as np

from rtc.fast.prims import FLAGS, FW, TIMED_OUT, now_ns, stop_pending, wait_sem

__all__ = ["new_ctl", "next_input", "frame_end", "missed_before",
           "R_FRAME", "R_STOP", "R_TIMEOUT", "R_RECREATED", "R_PARAMS", "R_SLOTS", "R_CALIB",
           "R_HOUSEKEEP", "R_WATCHDOG", "R_TORN", "R_DONE", "R_DRY", "R_EVENT", "REASONS"]

# return codes
R_FRAME = 0       # internal to next_input: a new frame is there
R_STOP = 1        # SIGTERM/SIGINT pending
R_TIMEOUT = 2     # no frame within ctl[C_TIMEOUT] ns (Python checks the writer and the segment)
R_RECREATED = 3   # an input segment is obsolete: re-attach
R_PARAMS = 4      # the parameter block's version moved (before the frame: it is processed on re-entry)
R_SLOTS = 5       # an output's reader table moved: refresh the semaphore pointers
R_CALIB = 6       # a calibration stream's counter moved: load it
R_HOUSEKEEP = 7   # periodic, after a frame: status extras, dead-reader reclaim, signals
R_WATCHDOG = 8    # ctrl: the integrator refused a step; the frame is Python's to finish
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
C_T0 = 8           # ns, start of the frame handed back with R_WATCHDOG
C_MISSED = 9       # frames missed before the frame handed back with R_WATCHDOG
C_STAMP = 10       # 10..13: stamp (cnt, write time, source cnt, source time) of the last frame read
C_SLOTS = 16       # 16..19: slots_version known, per output
C_CAL = 20         # 20..27: frames_written known, per calibration stream
C_USER = 32        # 32..63: process-specific
CTL_SIZE = 64


def new_ctl(timeout_s: float, sigmask: int, hk_period_s: float = 0.25) -> np.ndarray:
    """A fresh control array (everything else is set by the process before the first call)."""
    ctl = np.zeros(CTL_SIZE, np.int64)
    ctl[C_TIMEOUT] = int(timeout_s * 1e9)
    ctl[C_SIGMASK] = sigmask
    ctl[C_HK_PERIOD] = int(hk_period_s * 1e9)
    return ctl


@numba.njit(nogil=True, cache=True)
def next_input(ctl, ts, sigset, sem, hdr):
    """Until the input (header ``hdr``, woken through ``sem``) holds a frame newer than ctl[C_ACC].

    Returns R_FRAME, or R_STOP / R_TIMEOUT / R_RECREATED for Python.
    """
    while True:
        if hdr[FLAGS] != 0:
            return R_RECREATED
        if hdr[FW] > ctl[C_ACC]:
            return R_FRAME
        r = wait_sem(sem, ctl[C_TIMEOUT], ts)
        if stop_pending(sigset, ctl[C_SIGMASK]):
            return R_STOP
        if r == TIMED_OUT and hdr[FW] <= ctl[C_ACC] and hdr[FLAGS] == 0:
            return R_TIMEOUT


@numba.njit(nogil=True, cache=True)
def missed_before(ctl, cnt):
    """Frames skipped before frame ``cnt`` of the input; records ``cnt`` as consumed."""
    m = cnt - ctl[C_ACC] - 1
    ctl[C_ACC] = cnt
    return m if m > 0 else 0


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
