"""camsim's pacing loop, compiled: DM sample -> optical render -> release ``latency`` later -> wfsim.

The same loop as `processes.camsim` (conf ``loop.fast_path: false``), in one numba function:
absolute deadlines on a 1/rate grid (libc ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``),
a deadline overslept by whole periods counts those periods as missed frames and skips them,
the DM is sampled with the stream seqlock, the frame is rendered by the numba kernel
`rtc.optics.kernel._render` into one of a ring of buffers, queued, and written to
``{loop}_wfsim`` at its release time (``sched_yield`` after each release, as the Python loop).
Same kernel, same noise state, same order of renders: the same frames bit for bit for the same
seed and DM input. Parameters (rate, latency, source, drift) are Python's, when the parameter
block's version moves, with the Python loop's rules (a new rate or drift restarts the grid).

Render order (``render_ahead``)
-------------------------------
The Python loop renders at the sample, so a sample that wakes late pushes its render into the
next release. Here the sample only copies the DM (a few us); the render of each sampled frame
runs in sample order whenever no release is due within the time of a render (the longest of
the recent ones), and in any case before its own release. Samples and releases are then on the
grid whenever the CPU is there at all. ``render_ahead=False`` renders at the sample, exactly as
the Python loop (A/B runs: environment PLWFS_CAMSIM=inline; docs/performance.md).
"""

from __future__ import annotations

import math
import signal
import time

import numba
import numpy as np
from numba import types

import streams
from rtc.fast import core
from rtc.fast.bind import PARAM_VERSION, SemTable, header, param_header, payload, status_views
from rtc.fast.core import C_DRY, C_NEXT_HK, C_PVER, C_SLOTS, C_STAMP, C_USER, R_DRY, R_HOUSEKEEP, R_PARAMS, \
    R_SLOTS, R_STOP, R_TORN
from rtc.fast.driver import SIGMASK, SIGSET_WORDS, STOP_SIGNALS
from rtc.fast.prims import SLOTS_VERSION, now_ns, read_frame, stop_pending, tick, write_frame
from rtc.optics.kernel import _render
from streams.liveness import pid_alive

__all__ = ["run", "warm", "cam_loop", "RENDER_AHEAD", "nbufs"]

RENDER_AHEAD = True
MAX_SLEEP_NS = 200_000_000  # one sleep at most (a stop is seen within it, even at 1 Hz)
RENDER_WINDOW = 64          # renders whose longest time is the render estimate

# ctl words (C_USER..)
C_PERIOD = C_USER          # ns between two samples
C_LAT = C_USER + 1         # ns from a sample to its release
C_TNEXT = C_USER + 2       # ns, next sample deadline
C_HEAD = C_USER + 3        # ring index of the oldest queued frame
C_COUNT = C_USER + 4       # frames queued (sampled, not yet released)
C_NREND = C_USER + 5       # of the queued frames, how many are rendered (the oldest ones)
C_K = C_USER + 6           # samples since the start (the flux extra every 100)
C_AHEAD = C_USER + 7       # 1: render ahead of the releases; 0: render at the sample
C_NRT = C_USER + 8         # renders timed so far (index into the render-time ring)

EX_FLUX, EX_LATE = 0, 1    # camsim's status extras ("flux", "late_us")

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_clock_nanosleep = types.ExternalFunction("clock_nanosleep",
                                          types.int32(types.int32, types.int32, types.intp, types.intp))
_sched_yield = types.ExternalFunction("sched_yield", types.int32())


def nbufs(latency_max: float) -> int:
    """Frame buffers in the ring: the deepest latency in frames, rounded up, plus 2 (as the Python loop)."""
    return int(math.ceil(latency_max)) + 2


@numba.njit(nogil=True, cache=True)
def sleep_until(t_ns, ts):
    """clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) to ``t_ns``; an interruption just returns early."""
    ts[0] = t_ns // 1_000_000_000
    ts[1] = t_ns % 1_000_000_000
    _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ts.ctypes.data, 0)


@numba.njit(nogil=True, cache=True)
def _render_one(ctl, surfs, bufs, pv, port_flux, rtimes, kb, kt, tmp, phase, phase_flat, index, buf, er, ei,
                mr, mi, amps, windows, origins, dark, read_noise, noise, is_int, state, lam, ts):
    """Render the oldest queued frame not yet rendered (its own DM sample); time it."""
    nb = bufs.shape[0]
    j = (ctl[C_HEAD] + ctl[C_NREND]) % nb
    t0 = now_ns(ts)
    _render(surfs[j], kb, kt, tmp, phase, phase_flat, index, buf, er, ei, mr, mi, amps, pv[0] * pv[1], port_flux,
            windows, origins, dark, read_noise, noise, is_int, state, lam, bufs[j])
    ctl[C_NREND] += 1
    rtimes[ctl[C_NRT] % rtimes.size] = now_ns(ts) - t0
    ctl[C_NRT] += 1


@numba.njit(nogil=True, cache=True)
def cam_loop(ctl, ts, sigset, dm_hdr, dm_pay, surfs, surfs_flat, bufs, bufs_flat, rel_t, pv, port_flux, rtimes,
             kb, kt, tmp, phase, phase_flat, index, buf, er, ei, mr, mi, amps, windows, origins, dark, read_noise,
             noise, is_int, state, lam, out_hdr, out_pay, sems, nsems, par_hdr, q, ring_i, ring_t, ex):
    """Samples and releases until Python must act; returns a `rtc.fast.core` code.

    ``pv`` = (source on 0/1, photon scale of the kernel); ``surfs`` (nbuf, 50, 50) the DM sample
    of each queued frame, ``bufs`` (nbuf, H, W) its frame, ``rel_t`` its release time (ns).
    """
    if ctl[C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP + 4]
    nb = bufs.shape[0]
    while True:
        if par_hdr[PARAM_VERSION] != ctl[C_PVER]:
            return R_PARAMS
        if out_hdr[SLOTS_VERSION] != ctl[C_SLOTS]:
            return R_SLOTS
        head = ctl[C_HEAD]
        count = ctl[C_COUNT]
        t_next = ctl[C_TNEXT]
        now = now_ns(ts)
        if count > 0 and ctl[C_NREND] > 0 and rel_t[head] <= now:  # a release is due
            ctl[C_HEAD] = (head + 1) % nb
            ctl[C_COUNT] = count - 1
            ctl[C_NREND] -= 1
            write_frame(out_hdr, out_pay, bufs_flat[head], -1, -1, sems, nsems, ts)
            # a reader woken on this CPU with our priority would wait for our next sleep: let it run first
            _sched_yield()
            ex[EX_LATE] = (now - rel_t[head]) * 1e-3
            continue
        if now >= t_next and count < nb:  # a DM sample is due (a full ring releases its oldest first)
            t0 = now
            period = ctl[C_PERIOD]
            late = (now - t_next) // period  # whole periods overslept: frames the bench lost
            if late:
                t_next += late * period
            tail = (head + count) % nb
            if not read_frame(dm_hdr, dm_pay, surfs_flat[tail], stamp):
                return R_TORN
            rel_t[tail] = t_next + ctl[C_LAT]
            count += 1
            ctl[C_COUNT] = count
            if count >= nb:  # latency longer than the ring: release the oldest now
                rel_t[head] = now
            if ctl[C_AHEAD] == 0:
                _render_one(ctl, surfs, bufs, pv, port_flux, rtimes, kb, kt, tmp, phase, phase_flat, index, buf,
                            er, ei, mr, mi, amps, windows, origins, dark, read_noise, noise, is_int, state, lam, ts)
            ctl[C_TNEXT] = t_next + period
            k = ctl[C_K] + 1
            ctl[C_K] = k
            t1 = now_ns(ts)
            work = t1 - t0
            if ctl[C_AHEAD] != 0 and ctl[C_NRT] > 0:  # the frame's work includes its render, done later
                work += rtimes[(ctl[C_NRT] - 1) % rtimes.size]
            tick(q, ring_i, ring_t, work, late, t1)
            if k % 100 == 0:
                ex[EX_FLUX] = port_flux.sum()
            if t1 >= ctl[C_NEXT_HK]:
                ctl[C_NEXT_HK] = t1 + ctl[core.C_HK_PERIOD]
                return R_HOUSEKEEP
            continue
        if ctl[C_NREND] < count:  # a sampled frame waits for its render: now, if no deadline comes first
            est = 0
            for i in range(min(ctl[C_NRT], rtimes.size)):
                est = max(est, rtimes[i])
            t_due = t_next
            if ctl[C_NREND] > 0:
                t_due = min(t_due, rel_t[head])
            if ctl[C_NREND] == 0 or now + est < t_due:
                _render_one(ctl, surfs, bufs, pv, port_flux, rtimes, kb, kt, tmp, phase, phase_flat, index, buf,
                            er, ei, mr, mi, amps, windows, origins, dark, read_noise, noise, is_int, state, lam, ts)
                continue
        # sleep to whichever comes first: the next DM sample or the next release
        t_wake = t_next if count == 0 or t_next <= rel_t[head] else rel_t[head]
        sleep_until(min(t_wake, now + MAX_SLEEP_NS), ts)
        if stop_pending(sigset, ctl[core.C_SIGMASK]):
            return R_STOP


class _Ring:
    """The frames camsim holds between their DM sample and their release (numpy, shared with the loop)."""

    def __init__(self, nb: int, dm_shape, shape, dtype):
        self.surfs = np.zeros((nb, *dm_shape), np.float32)
        self.bufs = np.zeros((nb, *shape), dtype)
        self.rel_t = np.zeros(nb, np.int64)
        self.rtimes = np.zeros(RENDER_WINDOW, np.int64)


def run(rt, kern, dm: streams.Stream, out: streams.Stream, set_drift, latency_max: float,
        render_ahead: bool = RENDER_AHEAD) -> None:
    """Run camsim's loop compiled until the process is asked to stop.

    Parameters
    ----------
    rt : rtc.runtime.proc.RTProcess
    kern : rtc.optics.CameraKernel
        The warmed-up kernel; its buffers and noise state are the loop's.
    dm, out : streams.Stream
        ``dm{NN}disp`` (sampled) and ``{loop}_wfsim`` (written).
    set_drift : callable(days)
        camsim's handler of a new ``drift_days`` (changes the kernel's transfer matrix).
    latency_max : float
        frames, the largest ``latency_frames`` (sizes the ring, as the Python loop).
    render_ahead : bool
        Render ahead of the releases (default) or at the sample, as the Python loop.
    """
    ctl = core.new_ctl(MAX_SLEEP_NS * 1e-9, SIGMASK)
    ts = np.zeros(2, np.int64)
    sigset = np.zeros(SIGSET_WORDS, np.int64)
    nb = nbufs(latency_max)
    ring = _Ring(nb, dm.shape, kern.shape, kern.dtype)
    if not out._claimed:
        out._claim()
    table = SemTable(out)
    par_hdr = param_header(rt.params)
    q, ri, rtr, ex = status_views(rt.status)
    pv = np.zeros(2, np.float64)  # source on, photon scale
    ka = kern.kernel_args(True)
    kargs = ka[:12] + ka[14:]  # without the scale (pv[1]) and port_flux (passed on its own)
    ctl[C_AHEAD] = int(render_ahead)
    state = {"period": 0, "drift": 0.0}

    def refresh_slots():
        table.refresh()
        ctl[C_SLOTS] = table.version

    def clear_ring():
        ctl[C_HEAD] = ctl[C_COUNT] = ctl[C_NREND] = 0

    def load_params(now_ns_: int) -> None:
        ctl[C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        p = rt.params.values()
        period = int(round(1e9 / p.rate_hz))
        if period != state["period"]:
            state["period"] = period
            ctl[C_PERIOD] = period
            ctl[C_TNEXT] = now_ns_ + period
            clear_ring()
        if p.drift_days != state["drift"]:
            state["drift"] = p.drift_days
            set_drift(p.drift_days)
            ctl[C_TNEXT] = _now() + period  # the change took several periods: restart the grid
        pv[0] = float(bool(p.source))
        pv[1] = kern._scale
        ctl[C_LAT] = int(p.latency_frames * period)

    def args():
        return (ctl, ts, sigset, header(dm), payload(dm), ring.surfs, ring.surfs.reshape(nb, -1), ring.bufs,
                ring.bufs.reshape(nb, -1), ring.rel_t, pv, kern.port_flux, ring.rtimes, *kargs,
                header(out), payload(out), table.ptrs, table.n, par_hdr, q, ri, rtr, ex)

    refresh_slots()
    ctl[C_DRY] = 1
    assert cam_loop(*args()) == R_DRY  # compile (or load from the cache) before joining the loop
    ctl[C_DRY] = 0
    rt.running_now(priority_offset=1)  # the clock outranks the chain it drives
    load_params(_now())  # after running_now (locking memory takes tens of ms): the grid starts here
    try:
        while rt.alive:
            signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
            try:
                code = cam_loop(*args())
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # a pending stop runs its handler now
            if code == R_STOP:
                rt.alive = False
            elif code == R_PARAMS:
                load_params(_now())
            elif code == R_SLOTS:
                refresh_slots()
            elif code == R_HOUSEKEEP:
                if any(not pid_alive(info.pid) for info in out.readers()):
                    out.reclaim_dead_readers()
            elif code == R_TORN:
                raise streams.StreamError(f"stream {dm.name!r}: its writer (pid {dm.writer_pid}) died "
                                          "in the middle of a write; the last frame is lost")
            else:
                raise AssertionError(f"camsim fast loop returned {core.REASONS[code]}")
    finally:
        table.close()


def _now() -> int:
    return time.monotonic_ns()


def warm(conf) -> float:
    """Compile (or load from numba's cache) `cam_loop` for ``conf``'s model and frame dtype; seconds taken."""
    from rtc import optics
    from rtc.fast.warm import _z

    t0 = time.monotonic()
    kern = optics.CameraKernel(optics.load_model(conf), conf)
    ring = _Ring(2, kern.model.dm_shape, kern.shape, kern.dtype)
    ka = kern.kernel_args(True)
    ctl = _z(core.CTL_SIZE)
    ctl[C_DRY] = 1
    hdr, sems = _z(512), _z(32)
    args = (ctl, _z(2), _z(SIGSET_WORDS), hdr, ring.surfs[0].reshape(-1), ring.surfs, ring.surfs.reshape(2, -1),
            ring.bufs, ring.bufs.reshape(2, -1), ring.rel_t, np.zeros(2), kern.port_flux, ring.rtimes,
            *ka[:12], *ka[14:], hdr, ring.bufs[0].reshape(-1), sems, 0, _z(8), _z(40), _z(1024), _z(1024),
            np.zeros(2))
    assert cam_loop(*args) == R_DRY
    return time.monotonic() - t0
