"""dmcomb's wait-work-post loop, compiled: the eight DM channels summed into ``dm{NN}disp``.

One semaphore on all eight channels, as on the Python path. A channel is copied (seqlock) only
when its counter moved since the copy held, so a frame costs one 10 kB copy (the loop channel)
instead of eight, and is classified once per copy (all zero, finite, non-finite), so the sum
(`sum_channels`, the arithmetic of `rtc.frame.dm.combine_into`) skips idle channels and re-checks none.
The output carries the loop channel's source stamp when that channel brought the update; loop
frames the sum never saw are the missed frames. Latency statistics over the last 1000 loop frames are Python's, every
housekeeping return.
"""

from __future__ import annotations

import numba
import numpy as np

import streams
from rtc.fast import core
from rtc.fast.bind import PARAM_VERSION, header, payload
from rtc.fast.core import C_DRY, C_PVER, C_SLOTS, C_STAMP, C_USER, R_DRY, R_FRAME, R_PARAMS, R_SLOTS, R_TORN
from rtc.fast.driver import Runner
from rtc.fast.prims import FLAGS, FW, SLOTS_VERSION, TIMED_OUT, now_ns, read_frame, stop_pending, tick, \
    wait_sem, write_frame

__all__ = ["run", "dmcomb_loop"]

LOOP_CHANNEL = 1
C_ACC8 = C_USER        # 8 words: frames_written consumed, per channel
C_HAVE8 = C_USER + 8   # 8 words: frames_written of the copy held, per channel (-1: none)
C_LOOPCNT = C_USER + 16  # loop-channel frames_written last summed
C_NLAT = C_USER + 17     # loop frames whose latency is in the ring
C_KIND8 = C_USER + 18    # 8 words: what the copy held of each channel is (ZERO, NONZERO, NONFINITE)
ZERO, NONZERO, NONFINITE = 0, 1, 2
NLAT = 1000


@numba.njit(nogil=True, cache=True)
def next_any(ctl, ts, sigset, sem, hdrs):
    """Until a channel holds a frame newer than its ctl[C_ACC8 + c]: R_FRAME or a code for Python."""
    nch = len(hdrs)
    while True:
        for c in range(nch):
            if hdrs[c][FLAGS] != 0:
                return core.R_RECREATED
        for c in range(nch):
            if hdrs[c][FW] > ctl[C_ACC8 + c]:
                return R_FRAME
        r = wait_sem(sem, ctl[core.C_TIMEOUT], ts)
        if stop_pending(sigset, ctl[core.C_SIGMASK]):
            return core.R_STOP
        if r == TIMED_OUT:
            new = False
            for c in range(nch):
                new = new or hdrs[c][FW] > ctl[C_ACC8 + c] or hdrs[c][FLAGS] != 0
            if not new:
                return core.R_TIMEOUT


@numba.njit(nogil=True, cache=True)
def kind_of(x):
    """ZERO (all zeros), NONZERO (finite) or NONFINITE (a NaN or inf somewhere)."""
    k = ZERO
    for i in range(x.shape[0]):
        v = x[i]
        if not np.isfinite(v):
            return NONFINITE
        if v != 0.0:
            k = NONZERO
    return k


@numba.njit(nogil=True, cache=True)
def sum_channels(ctl, buf, enabled, stroke, out):
    """`rtc.frame.dm.combine_into` on the channel copies, skipping all-zero ones (kinds from ``ctl``).

    Returns (bit mask of the enabled channels left out as non-finite, actuators clipped).
    """
    out[:] = 0.0
    bad = 0
    for c in range(buf.shape[0]):
        if not (enabled >> c) & 1:
            continue
        kind = ctl[C_KIND8 + c]
        if kind == NONFINITE:
            bad |= 1 << c
        elif kind == NONZERO:
            row = buf[c]
            for i in range(out.shape[0]):
                out[i] += row[i]
    clipped = 0
    for i in range(out.shape[0]):
        v = out[i]
        if v > stroke:
            out[i] = stroke
            clipped += 1
        elif v < -stroke:
            out[i] = -stroke
            clipped += 1
    return bad, clipped


@numba.njit(nogil=True, cache=True)
def dmcomb_loop(ctl, ts, sigset, sem, hdrs, pays, buf, buf3, out, outflat, pv, out_hdr, out_pay, sems, nsems,
                par_hdr, q, ring_i, ring_t, ex, lat):
    """Frames until Python must act; ``pv`` = enabled mask, stroke (um); extras as dmcomb's status."""
    if ctl[C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP + 4]
    nch = len(hdrs)
    while True:
        r = next_any(ctl, ts, sigset, sem, hdrs)
        if r != R_FRAME:
            return r
        t0 = now_ns(ts)
        if par_hdr[PARAM_VERSION] != ctl[C_PVER]:
            return R_PARAMS
        if out_hdr[SLOTS_VERSION] != ctl[C_SLOTS]:
            return R_SLOTS
        src_cnt = -1
        src_time = -1
        for c in range(nch):
            h = hdrs[c]
            if h[FW] != ctl[C_HAVE8 + c]:
                if not read_frame(h, pays[c], buf[c], stamp):
                    return R_TORN
                ctl[C_HAVE8 + c] = stamp[0]
                ctl[C_KIND8 + c] = kind_of(buf[c])
                if c == LOOP_CHANNEL:
                    src_cnt = stamp[2]
                    src_time = stamp[3]
            if ctl[C_HAVE8 + c] > ctl[C_ACC8 + c]:
                ctl[C_ACC8 + c] = ctl[C_HAVE8 + c]
        bad, clipped = sum_channels(ctl, buf, np.int64(pv[0]), pv[1], outflat)
        missed = 0
        have = ctl[C_HAVE8 + LOOP_CHANNEL]
        if have > ctl[C_LOOPCNT]:  # the loop channel brought this update
            missed = have - ctl[C_LOOPCNT] - 1
            if missed < 0:
                missed = 0
            ctl[C_LOOPCNT] = have
            write_frame(out_hdr, out_pay, outflat, src_cnt, src_time, sems, nsems, ts)
            k = ctl[C_NLAT]
            lat[k % NLAT] = (now_ns(ts) - src_time) * 1e-3
            ctl[C_NLAT] = k + 1
            if (k + 1) % 100 == 0:
                ex[0] = lat[k % NLAT]
        else:
            write_frame(out_hdr, out_pay, outflat, -1, -1, sems, nsems, ts)
        now = now_ns(ts)
        tick(q, ring_i, ring_t, now - t0, missed, now)
        if bad != 0 or clipped != 0:
            ex[3] = bad
            ex[4] = clipped
        r = core.frame_end(ctl, now)
        if r != R_FRAME:
            return r


def run(rt, reader, chans, out, comb) -> None:
    """Run dmcomb's loop compiled until the process is asked to stop (``comb``: its ChannelSum)."""
    run_ = Runner(rt, reader, [out])
    ctl = run_.ctl
    pv = np.zeros(2, np.float64)
    lat = np.zeros(NLAT, np.float64)
    nch = len(chans)
    buf = comb.buf.reshape(nch, -1)
    outflat = comb.out.reshape(-1)

    def load_params():
        ctl[C_PVER] = rt.params.version
        pv[:] = (rt.params.values().enabled, comb.stroke)

    def args():
        t = run_.tables[0]
        return (ctl, run_.ts, run_.sigset, run_.sem, tuple(header(s) for s in chans), tuple(payload(s) for s in chans),
                buf, comb.buf, comb.out, outflat, pv, header(out), payload(out), t.ptrs, t.n, run_.par_hdr, run_.q,
                run_.ri, run_.rt_ring, run_.ex, lat)

    def accounting(fresh=None):
        for c, s in enumerate(chans):
            if fresh is None or s in fresh:
                ctl[C_ACC8 + c] = s._accounted
                ctl[C_HAVE8 + c] = -1
        ctl[C_LOOPCNT] = chans[LOOP_CHANNEL].cnt if fresh is None or chans[LOOP_CHANNEL] in fresh else ctl[C_LOOPCNT]

    load_params()
    run_.compile(dmcomb_loop, args())
    accounting()
    rt.running_now()
    def recreated():  # a channel writer re-created its stream
        gone = [s for s in chans if s.obsolete]
        rt.input_gap(reader, streams.WaitResult(streams.RECREATED, gone, 0))
        accounting([s for s in gone if not s.obsolete])
        rt.status.heartbeat()

    def housekeep():
        run_.housekeep()
        _latency_stats(rt, lat, int(ctl[C_NLAT]))

    run_.serve("dmcomb", dmcomb_loop, args, {
        core.R_TIMEOUT: rt.status.heartbeat,  # no channel written: nothing to do (the DM holds)
        core.R_RECREATED: recreated,
        core.R_HOUSEKEEP: housekeep,
        R_PARAMS: load_params,
    })

def _latency_stats(rt, lat: np.ndarray, nlat: int) -> None:
    if nlat:
        window = lat[: min(nlat, lat.size)]
        rt.status.set_extra("latency_us_median", float(np.median(window)))
        rt.status.set_extra("latency_us_p99", float(np.percentile(window, 99)))
