"""ctrl's wait-work-post loop, compiled: the guarded leaky integrator onto the loop channel.

The same kernels as the Python loop (`rtc.control.integrator.control_step`, the hold path of
`LeakyIntegrator.hold`), on the integrator's own state arrays. Python keeps what is rare or
wordy: parameters (including the one-shot ``zero``), new control modes, and the watchdog: when
a step comes back non-finite or diverged the loop returns R_WATCHDOG *before* writing, and
Python opens the loop, writes that frame and ticks, exactly as the Python loop does.
"""

from __future__ import annotations

import math

import numba
import numpy as np


from rtc.control import integrator as ig
from rtc.fast import core
from rtc.fast.bind import PARAM_VERSION, header, payload
from rtc.fast.core import (C_CAL, C_DRY, C_MISSED, C_PVER, C_SLOTS, C_STAMP, C_T0, C_USER, R_CALIB, R_DRY,
                           R_EVENT, R_FRAME, R_HOUSEKEEP, R_PARAMS, R_SLOTS, R_TORN, R_WATCHDOG)
from rtc.fast.driver import Runner
from rtc.fast.prims import FW, SLOTS_VERSION, now_ns, read_frame, tick, write_frame

__all__ = ["run", "ctrl_loop"]

# pv: loop closed, gain, leak, stroke_um, divergence_rad, dm_stall_frames
P_LOOP, P_GAIN, P_LEAK, P_STROKE, P_DIV, P_STALL = range(6)
# ctl words of ctrl's own (C_USER: the integrator's verdict on a refused step)
C_PNEW = C_USER + 1     # 1: the parameters were just (re)loaded; stamp the next frame in the extras
C_DMO_FW = C_USER + 2   # frames_written of dm{NN}disp at the last frame
C_DMO_STILL = C_USER + 3  # frames in a row with no new DM map
C_HELD = C_USER + 4     # 1: the command is held because the DM stopped updating
# extras: residual_rms, watchdog_trips, param_version, param_frame, param_ns
X_RMS, X_TRIPS, X_PVER, X_PFRAME, X_PNS = range(5)


@numba.njit(nogil=True, cache=True)
def ctrl_loop(ctl, ts, sigset, sem, in_hdr, in_pay, modeval, dmm_hdr, dmmodes, cmd, trial, pv, mode_gain,
              mode_leak, dmmap, dmflat, cmd_hdr, cmd_pay, sems0, n0, dm_hdr, dm_pay, sems1, n1, par_hdr,
              q, ring_i, ring_t, ex, dmo_hdr):
    """Frames until Python must act; returns a `rtc.fast.core` code (ctl[C_USER] = integrator code).

    R_EVENT: the DM stopped (or resumed) updating; ctl[C_HELD] says which.
    """
    if ctl[C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP + 4]
    n = modeval.shape[0]
    while True:
        r = core.next_input(ctl, ts, sigset, sem, in_hdr)
        if r != R_FRAME:
            return r
        t0 = now_ns(ts)
        if par_hdr[PARAM_VERSION] != ctl[C_PVER]:
            return R_PARAMS
        if cmd_hdr[SLOTS_VERSION] != ctl[C_SLOTS] or dm_hdr[SLOTS_VERSION] != ctl[C_SLOTS + 1]:
            return R_SLOTS
        if dmm_hdr[FW] != ctl[C_CAL]:
            return R_CALIB
        if not read_frame(in_hdr, in_pay, modeval, stamp):
            return R_TORN
        missed = core.missed_before(ctl, stamp[0])
        if ctl[C_PNEW] != 0:  # the first frame processed with the parameters of version C_PVER
            ctl[C_PNEW] = 0
            ex[X_PVER] = ctl[C_PVER]
            ex[X_PFRAME] = stamp[2]
            ex[X_PNS] = t0
        fw = dmo_hdr[FW]  # has dmcomb turned our last map (or anyone's) into a DM frame since?
        if fw != ctl[C_DMO_FW]:
            ctl[C_DMO_FW] = fw
            ctl[C_DMO_STILL] = 0
        else:
            ctl[C_DMO_STILL] += 1
        held = 1 if ctl[C_DMO_STILL] >= pv[P_STALL] else 0
        if pv[P_LOOP] != 0.0 and held == 0:
            code = ig.control_step(cmd, trial, modeval, pv[P_GAIN], pv[P_LEAK], mode_gain, mode_leak, dmmodes,
                                   pv[P_STROKE], pv[P_DIV], dmmap)
            if code == ig.NONFINITE or code == ig.DIVERGED:
                ctl[C_USER] = code
                ctl[C_T0] = t0
                ctl[C_MISSED] = missed
                return R_WATCHDOG
        else:  # open loop: hold the command (LeakyIntegrator.hold)
            ig.modes_to_dm(cmd, dmmodes, dmmap)
            if not ig.all_finite(dmmap):
                dmmap[:, :] = 0.0
            else:
                ig.clip_stroke(dmmap, pv[P_STROKE])
        write_frame(cmd_hdr, cmd_pay, cmd, stamp[2], stamp[3], sems0, n0, ts)
        write_frame(dm_hdr, dm_pay, dmflat, stamp[2], stamp[3], sems1, n1, ts)
        now = now_ns(ts)
        tick(q, ring_i, ring_t, now - t0, missed, now)
        ss = 0.0
        for i in range(n):
            ss += np.float64(modeval[i]) * modeval[i]
        ex[X_RMS] = math.sqrt(ss / n)
        if held != ctl[C_HELD]:
            ctl[C_HELD] = held
            return R_EVENT
        r = core.frame_end(ctl, now)
        if r != R_FRAME:
            return r


def run(rt, reader, modeval_s, dmmodes_s, cmd_s, dm, dmo, integ, modeval, dmmodes, dmmap, on_params, on_watchdog,
        on_held) -> None:
    """Run ctrl's loop compiled until the process is asked to stop.

    ``on_params() -> p`` is ctrl's own parameter handler (re-reads the block, applies ``zero``,
    sets the state) and returns the values; ``on_watchdog(verdict, stamp, t0_ns, missed)`` is its
    own handler of a refused step, which writes that frame and ticks; ``on_held(held, frames)``
    says that the DM output stopped (True) or resumed (False) updating; ``dmo`` watches it
    (``processes.ctrl.DMWatch``).
    """
    run_ = Runner(rt, reader, [cmd_s, dm])
    ctl = run_.ctl
    n = integ.nmodes
    pv = np.zeros(6, np.float64)
    mode_gain = np.ones(n, np.float64)
    mode_leak = np.ones(n, np.float64)
    dmflat = dmmap.reshape(-1)
    state = {"loop": False}
    run_.back_state = lambda: "held" if ctl[C_HELD] else "running" if state["loop"] else "open"
    ctl[C_DMO_FW] = dmo.cnt

    def load_params(apply: bool = True):
        ctl[C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        p = on_params() if apply else rt.params.values()
        pv[:] = (float(p.loop), p.gain, p.leak, p.stroke_um, p.divergence_rad, p.dm_stall_frames)
        ctl[C_PNEW] = 1
        mode_gain[:] = p.mode_gain
        mode_leak[:] = p.mode_leak
        state["loop"] = bool(p.loop)

    def load_calib():
        ctl[C_CAL] = dmmodes_s.cnt
        dmmodes_s.read_into(dmmodes)

    def args():
        t0, t1 = run_.tables
        return (ctl, run_.ts, run_.sigset, run_.sem, header(modeval_s), payload(modeval_s), modeval, header(dmmodes_s),
                dmmodes, integ.cmd, integ._trial, pv, mode_gain, mode_leak, dmmap, dmflat, header(cmd_s),
                payload(cmd_s), t0.ptrs, t0.n, header(dm), payload(dm), t1.ptrs, t1.n, run_.par_hdr, run_.q,
                run_.ri, run_.rt_ring, run_.ex, header(dmo.stream))

    ctl[C_PVER] = rt.params.version
    pv[:] = 0.0
    load_calib()
    run_.compile(ctrl_loop, args())
    rt.running_now()
    load_params()  # and the state, "running" or "open", as on the Python path
    def housekeep():
        run_.housekeep()
        if ctl[C_HELD] and dmo.follow():  # the DM stream was re-created: watch the new one
            ctl[C_DMO_FW] = dmo.cnt

    def watchdog():
        on_watchdog(ig.STATUS[int(ctl[C_USER])], tuple(int(v) for v in ctl[C_STAMP:C_STAMP + 4]), int(ctl[C_T0]),
                    int(ctl[C_MISSED]))
        load_params(apply=False)  # loop = false now; keep the watchdog's state and reason

    run_.serve("ctrl", ctrl_loop, args, {
        R_PARAMS: load_params,
        R_CALIB: load_calib,
        # a gap that ended on this frame (C_ONE) is still reported: by the next frame's R_DONE
        R_EVENT: lambda: on_held(bool(ctl[C_HELD]), int(ctl[C_DMO_STILL])),
        R_HOUSEKEEP: housekeep,
        R_WATCHDOG: watchdog,
    })

