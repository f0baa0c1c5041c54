"""mvm's wait-work-post loop, compiled: ``modeval = cmat @ wfssig``.

A new control matrix is Python's to take (finite check, counters, log): the loop returns
R_CALIB when ``{loop}_cmat``'s counter moves, before the frame, which is then reconstructed
with the new matrix on re-entry, as on the Python path.
"""

from __future__ import annotations

import numba
import numpy as np

from rtc.fast import core
from rtc.fast.bind import header, payload
from rtc.fast.core import C_CAL, C_DRY, C_SLOTS, C_STAMP, R_CALIB, R_DRY, R_FRAME, R_SLOTS, R_TORN
from rtc.fast.driver import Runner
from rtc.fast.prims import FW, SLOTS_VERSION, now_ns, read_frame, tick, write_frame

__all__ = ["run", "mvm_loop"]


@numba.njit(nogil=True, cache=True)
def matvec(cmat, sig, out):
    """``out = cmat @ sig`` (float64 accumulation, cast to out's dtype)."""
    n, m = cmat.shape
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += np.float64(cmat[i, j]) * sig[j]
        out[i] = acc


@numba.njit(nogil=True, cache=True)
def mvm_loop(ctl, ts, sigset, sem, in_hdr, in_pay, sig, cmat_hdr, cmat, modeval,
             out_hdr, out_pay, sems, nsems, q, ring_i, ring_t):
    """Frames until Python must act; returns a `rtc.fast.core` code."""
    if ctl[C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP + 4]
    while True:
        r = core.next_input(ctl, ts, sigset, sem, in_hdr)
        if r != R_FRAME:
            return r
        t0 = now_ns(ts)
        if out_hdr[SLOTS_VERSION] != ctl[C_SLOTS]:
            return R_SLOTS
        if cmat_hdr[FW] != ctl[C_CAL]:
            return R_CALIB
        if not read_frame(in_hdr, in_pay, sig, stamp):
            return R_TORN
        missed = core.missed_before(ctl, stamp[0])
        matvec(cmat, sig, modeval)
        write_frame(out_hdr, out_pay, modeval, stamp[2], stamp[3], sems, nsems, ts)
        now = now_ns(ts)
        tick(q, ring_i, ring_t, now - t0, missed, now)
        r = core.frame_end(ctl, now)
        if r != R_FRAME:
            return r


def run(rt, reader, wfssig, cmat_s, out, sig, cmat, modeval, take_cmat) -> None:
    """Run mvm's loop compiled until the process is asked to stop.

    ``take_cmat()`` is mvm's own handler of a new matrix (reads ``cmat_s``, checks, copies into
    ``cmat``); it is called with ``ctl[C_CAL]`` already set to the counter it reads at.
    """
    run_ = Runner(rt, reader, [out])
    ctl = run_.ctl

    def load_calib():
        ctl[C_CAL] = cmat_s.cnt
        take_cmat()

    def args():
        t = run_.tables[0]
        return (ctl, run_.ts, run_.sigset, run_.sem, header(wfssig), payload(wfssig), sig, header(cmat_s), cmat,
                modeval, header(out), payload(out), t.ptrs, t.n, run_.q, run_.ri, run_.rt_ring)

    load_calib()
    run_.compile(mvm_loop, args())
    rt.running_now()
    run_.serve("mvm", mvm_loop, args, {R_CALIB: load_calib})
