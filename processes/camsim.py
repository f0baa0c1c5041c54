"""camsim: the simulated bench and the loop's clock.

Every frame period it samples the latest ``dm{NN}disp``, runs the optical kernel (DM surface ->
pupil phase -> lantern ports -> detector frame) and, ``readout_latency_frames`` later, writes the
frame to ``{loop}_wfsim``. Deadlines are absolute (t0 + k/rate), so a late wake-up does not push
the grid; a deadline missed by more than a period counts as missed frames and is skipped.
With conf ``loop.fast_path`` the same loop runs compiled (`rtc.fast.camsim`; same frames).
"""

from __future__ import annotations

import math
import os
import time
from collections import deque

import numpy as np

import streams
from rtc import optics
from rtc.optics.drift import drifted_transfer
from rtc.errors import RTCError
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_output, run_main, stream_name

LATENCY_MAX = 20.0
PATH_ENV = "PLWFS_CAMSIM"
PATHS = ("ahead", "inline", "python")

PARAMS = (
    Param("source", True, doc="light source on (false for darks)"),
    Param("rate_hz", 1000.0, min=1.0, max=20000.0, doc="frame rate, Hz (takes effect at once)"),
    Param("drift_days", 0.0, min=0.0, max=10000.0, unit="day",
          doc="simulated time of the lantern's drift (changes the transfer matrix; ~10 ms, frames skipped)"),
    Param("latency_frames", 2.2, min=0.0, max=LATENCY_MAX, doc="frames from the DM sample to the frame's release"),
)


def _initial(conf):
    return {"rate_hz": conf.loop.rate_hz, "latency_frames": conf.loop.readout_latency_frames}


def _path(conf) -> str:
    """Which loop runs: "ahead" (compiled, renders ahead of releases), "inline" (compiled, render
    at the sample) or "python". conf loop.fast_path chooses "ahead" or "python"; the environment
    variable PLWFS_CAMSIM (ahead, inline, python) overrides it, for A/B benchmark runs."""
    env = os.environ.get(PATH_ENV, "")
    if env and env not in PATHS:
        raise RTCError(f"{PATH_ENV}={env!r}: allowed {', '.join(PATHS)}")
    return env or ("ahead" if conf.loop.fast_path else "python")


def main(argv=None) -> int:
    rt = RTProcess("camsim", PARAMS, argv, extra=("flux", "late_us"), initial=_initial,
                   description=__doc__.splitlines()[0])
    conf, log = rt.conf, rt.log
    model = optics.load_model(conf)
    kern = optics.CameraKernel(model, conf)
    kern.warmup()
    shape = tuple(conf.optics.detector.shape)
    dtype = np.dtype(conf.optics.detector.dtype)
    dm = rt.open_or_create(dm_output(conf), model.dm_shape, np.float32)
    wfsim = stream_name(conf, "wfsim")
    out = streams.create(wfsim, shape, dtype, history=rt.history(wfsim))  # a ring if logged or batched
    log.info("model: coupling %.3f, %d ports, frame %s %s", model.coupling_efficiency, model.nports, shape, dtype)

    # Frames rendered and waiting for their release time: a ring of buffers, deepest latency + 2.
    nbuf = int(math.ceil(LATENCY_MAX)) + 2
    bufs = [np.zeros(shape, dtype) for _ in range(nbuf)]
    pending: deque[tuple[int, int]] = deque()  # (release time ns, buffer index)
    surface = np.zeros(model.dm_shape, np.float32)
    u0 = model.transfer.copy()
    drift_days = 0.0

    def set_drift(days: float) -> None:
        kern.set_transfer(drifted_transfer(u0, conf.optics.lantern.drift_per_day, days, conf.loop.seed))
        log.info("lantern drifted to %.3f days", days)

    path = _path(conf)
    if path != "python":  # the same loop, compiled (rtc/fast/camsim.py)
        from rtc.fast import camsim as fast

        fast.run(rt, kern, dm, out, set_drift, LATENCY_MAX, render_ahead=path == "ahead")
    p = rt.params.values()
    version = -1  # the first pass takes the initial values as a change (an inherited drift too)
    period = int(round(1e9 / p.rate_hz))
    k = 0
    ibuf = 0
    if rt.alive:
        rt.running_now(priority_offset=1)  # the clock outranks the chain it drives
    t_next = time.monotonic_ns() + period  # after running_now: locking memory takes tens of ms
    while rt.alive:
        if rt.params.version != version:
            version = rt.params.version
            p = rt.params.values()
            new_period = int(round(1e9 / p.rate_hz))
            if new_period != period:
                period = new_period
                t_next = time.monotonic_ns() + period
                pending.clear()
            if p.drift_days != drift_days:
                drift_days = p.drift_days
                set_drift(drift_days)
                t_next = time.monotonic_ns() + period  # the change took several periods: restart the grid
        latency_ns = int(p.latency_frames * period)

        # Sleep to whichever comes first: the next DM sample or the next release.
        t_rel = pending[0][0] if pending else None
        t_wake = t_next if t_rel is None or t_next <= t_rel else t_rel
        now = time.monotonic_ns()
        if t_wake > now:
            time.sleep((t_wake - now) * 1e-9)
        now = time.monotonic_ns()

        if pending and pending[0][0] <= now:
            t_r, ib = pending.popleft()
            out.write(bufs[ib])
            # a reader woken on this CPU has our priority and would wait for our next sleep
            # (~20 us of Python): let it run first (returns at once if nobody is waiting)
            os.sched_yield()
            rt.status.set_extra("late_us", (now - t_r) * 1e-3)
            continue

        if now >= t_next:
            t0 = now
            late = (now - t_next) // period  # whole periods overslept: frames the bench lost
            if late:
                t_next += late * period
            dm.read_into(surface)
            kern.render(surface, bufs[ibuf], source_on=bool(p.source))
            pending.append((t_next + latency_ns, ibuf))
            ibuf = (ibuf + 1) % nbuf
            if len(pending) >= nbuf:  # latency longer than the ring: release the oldest now
                pending[0] = (now, pending[0][1])
            t_next += period
            k += 1
            rt.status.tick(time.monotonic_ns() - t0, missed=int(late))
            if k % 100 == 0:
                rt.status.set_extra("flux", float(kern.port_flux.sum()))
    out.close()
    dm.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "camsim"))
