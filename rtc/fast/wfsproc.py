"""wfsproc's wait-work-post loop, compiled: frame -> dark, photometry, normalisation, reference -> wfssig.

Same arithmetic as the Python loop (`rtc.frame.wfs` kernel), same stamps, same status. Returns to
Python for parameters (``use_dark``, ``use_ref``, ``min_flux``), a new dark or reference, and
the shared codes of `rtc.fast.driver`.
"""

from __future__ import annotations

import numba
import numpy as np

from rtc.fast import core
from rtc.fast.bind import PARAM_VERSION, header, payload
from rtc.fast.core import C_CAL, C_DRY, C_PVER, C_SLOTS, C_STAMP, R_CALIB, R_DRY, R_FRAME, R_PARAMS, R_SLOTS, R_TORN
from rtc.fast.driver import Runner
from rtc.fast.prims import FW, SLOTS_VERSION, now_ns, read_frame, tick, write_frame
from rtc.frame.wfs import _extract

__all__ = ["run"]


@numba.njit(nogil=True, cache=True)
def wfs_loop(ctl, ts, sigset, sem, in_hdr, in_pay, frame, dark_hdr, ref_hdr, dark, ref, zdark, zref, pv,
             start, index, weight, sig, out_hdr, out_pay, sems, nsems, par_hdr, q, ring_i, ring_t, ex):
    """Frames until Python must act; returns a `rtc.fast.core` code. ``pv`` = use_dark, use_ref, min_flux."""
    if ctl[C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP + 4]
    while True:
        r = core.next_input(ctl, ts, sigset, sem, in_hdr)
        if r != R_FRAME:
            return r
        t0 = now_ns(ts)
        if par_hdr[PARAM_VERSION] != ctl[C_PVER]:
            return R_PARAMS
        if out_hdr[SLOTS_VERSION] != ctl[C_SLOTS]:
            return R_SLOTS
        if dark_hdr[FW] != ctl[C_CAL] or ref_hdr[FW] != ctl[C_CAL + 1]:
            return R_CALIB
        if not read_frame(in_hdr, in_pay, frame, stamp):
            return R_TORN
        missed = core.missed_before(ctl, stamp[0])
        d = dark if pv[0] != 0.0 else zdark
        rf = ref if pv[1] != 0.0 else zref
        total = _extract(frame, d, start, index, weight, rf, sig)
        if total < pv[2]:
            ex[1] += 1.0
        write_frame(out_hdr, out_pay, sig, stamp[2], stamp[3], sems, nsems, ts)
        now = now_ns(ts)
        tick(q, ring_i, ring_t, now - t0, missed, now)
        ex[0] = total
        r = core.frame_end(ctl, now)
        if r != R_FRAME:
            return r


def run(rt, reader, wfsim, dark_s, ref_s, out, phot, frame, dark, ref, sig) -> None:
    """Run wfsproc's loop compiled until the process is asked to stop (same buffers as the Python loop)."""
    run_ = Runner(rt, reader, [out])
    ctl = run_.ctl
    pv = np.zeros(3, np.float64)
    zdark = np.zeros(dark.size, np.float32)
    zref = np.zeros_like(ref)
    flat_frame, flat_dark = frame.reshape(-1), dark.reshape(-1)

    def load_params():
        ctl[C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        p = rt.params.values()
        pv[:] = (float(p.use_dark), float(p.use_ref), p.min_flux)

    def load_calib():
        ctl[C_CAL] = dark_s.cnt
        dark_s.read_into(dark)
        ctl[C_CAL + 1] = ref_s.cnt
        ref_s.read_into(ref)

    def args():
        t = run_.tables[0]
        return (ctl, run_.ts, run_.sigset, run_.sem, header(wfsim), payload(wfsim), flat_frame, header(dark_s),
                header(ref_s), flat_dark, ref, zdark, zref, pv, phot._start, phot._index, phot._weight, sig,
                header(out), payload(out), t.ptrs, t.n, run_.par_hdr, run_.q, run_.ri, run_.rt_ring, run_.ex)

    load_params()
    load_calib()
    run_.compile(wfs_loop, args())
    rt.running_now()
    run_.serve("wfsproc", wfs_loop, args, {R_PARAMS: load_params, R_CALIB: load_calib})
