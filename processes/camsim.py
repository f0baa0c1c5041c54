"""camsim: the simulated bench and the loop's clock.

Every frame period it samples the latest ``dm{NN}disp``, runs the optical kernel (DM surface ->
pupil phase -> lantern ports -> detector frame, `rtc.optics.kernel.render`) and,
``latency_frames`` later, writes the frame to ``{loop}_wfsim``. All of it in one compiled loop
(`cam_loop`): absolute deadlines on a 1/rate grid (libc ``clock_nanosleep(CLOCK_MONOTONIC,
TIMER_ABSTIME)``), so a late wake-up does not push the grid; a deadline overslept by whole periods
counts those periods as missed frames and skips them. The DM is sampled with the stream seqlock,
the frame is rendered into one of a ring of buffers, queued, and written at its release time
(``sched_yield`` after each release, so that a reader woken on this CPU runs first).

Render order: the sample only copies the DM (a few us); the render of each sampled frame runs in
sample order whenever no release is due within the time of a render (the longest of the recent
ones), and in any case before its own release, so samples and releases stay on the grid whenever
the CPU is there at all. Same kernel, same noise state, same order of renders: the same frames
bit for bit for the same seed and DM input.

An extra pupil-plane phase, when ``{loop}_pupphase`` exists (first-stage AO residuals, finer than
the DM: `processes.aores`), is sampled with the DM and added to its phase in the kernel.

The camera is ``optics.camera`` (`rtc.optics.bandkernel.make_camera`): ``mono``, the monochromatic
kernel; ``band``, the band camera (the sub-bands of ``optics.band_um``, the spectral channels of
``optics.detector.spectral_channels``), which also integrates the exposure: with
``optics.exposure_samples`` S > 1 the DM is sampled S times per frame, a period / S apart, the
last at the frame's sample (so the exposure is the frame period before it), and the frame sums
the S states with equal shares (identical ones merged, the last state's photons kept for the next
frame). A sub-sample waits for a render in progress (it is late by at most one render); the extra
pupil phase is sampled once per frame, with the last DM sample.

Parameters (rate, latency, source, drift) are taken when the parameter block's version moves; a
new rate or drift restarts the grid.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numba
import numpy as np
from numba import types

import streams
from rtc import edges, optics
from rtc.fast import core
from rtc.fast.bind import In, IsioIn, IsioOut, slots, stand_in_drv, stand_in_in, stand_in_isio, stand_in_out
from rtc.fast.core import (
    C_MISSED,
    C_NEXT_HK,
    C_STAMP,
    C_STAMP_END,
    C_T0,
    C_USER,
    R_DRY,
    R_FRAME,
    R_HOUSEKEEP,
    R_PARAMS,
    R_STOP,
    R_TORN,
)
from rtc.fast.driver import Runner
from rtc.fast.prims import STAMP_WORDS, now_ns, read_frame, sched_yield, stop_pending
from rtc.optics.bandkernel import Band, band_render, make_camera, merge_states, stand_in_band
from rtc.optics.drift import drifted_transfer
from rtc.optics.kernel import NO_PHASE, Camera, render
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_output, run_main, stream_name

LATENCY_MAX = 20.0
MAX_SLEEP_NS = 200_000_000  # one sleep at most (a stop is seen within it, even at 1 Hz)
RENDER_WINDOW = 64          # renders whose longest time is the render estimate

PARAMS = (
    Param("source", True, doc="light source on (false for darks)"),
    Param("rate_hz", 1000.0, min=1.0, max=20000.0, unit="Hz", remote_min=10.0, remote_max=2000.0,
          doc="frame rate, Hz (takes effect at once)"),
    Param("drift_days", 0.0, min=0.0, max=10000.0, unit="day",
          doc="simulated time of the lantern's drift (changes the transfer matrix; ~10 ms, frames skipped)"),
    Param("latency_frames", 2.2, min=0.0, max=LATENCY_MAX, doc="frames from the DM sample to the frame's release"),
)
EXTRAS = ("flux", "late_us")
X = slots(EXTRAS)

# ctl words of camsim's own
C_PERIOD = C_USER          # ns between two samples
C_LAT = C_USER + 1         # ns from a sample to its release
C_TNEXT = C_USER + 2       # ns, next sample deadline
C_HEAD = C_USER + 3        # ring index of the oldest queued frame
C_COUNT = C_USER + 4       # frames queued (sampled, not yet released)
C_NREND = C_USER + 5       # of the queued frames, how many are rendered (the oldest ones)
C_K = C_USER + 6           # samples since the start (the flux extra every 100)
C_NRT = C_USER + 7         # renders timed so far (index into the render-time ring)
C_PUP = C_USER + 8         # 1: a pupil-phase stream is attached (sampled with the DM)
C_SUB = C_USER + 9         # ns between two DM sub-samples of an exposure (period / exposure_samples)
C_TSUB = C_USER + 10       # ns, next sub-sample deadline
C_ISUB = C_USER + 11       # DM states taken so far of the frame being exposed

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_clock_nanosleep = types.ExternalFunction("clock_nanosleep",
                                          types.int32(types.int32, types.int32, types.intp, types.intp))


class Ring(NamedTuple):
    """The frames camsim holds between their DM sample and their release."""

    surfs: np.ndarray       # float32 (nb, S, A, A): the S DM samples of each queued frame's exposure
    surfs_flat: np.ndarray  # (nb, S, A * A) view
    bufs: np.ndarray        # (nb, H, W) of the detector dtype: its frame
    bufs_flat: np.ndarray   # (nb, H * W) view
    rel_t: np.ndarray       # int64 (nb,): release time, ns
    rtimes: np.ndarray      # int64 (RENDER_WINDOW,): recent render times, ns
    pups: np.ndarray        # float32 (nb, N, N): the extra pupil phase sampled with each queued frame
    pups_flat: np.ndarray   # (nb, N * N) view
    use_pup: np.ndarray     # int64 (nb,): 1 if that frame has one
    pstamp: np.ndarray      # int64 (STAMP_WORDS,): scratch stamp of the pupil-phase read
    no_pup: np.ndarray      # float32 (0, 0): `render`'s "no extra phase"


class Render(NamedTuple):
    """The camera kernel's bundle and what a render takes besides."""

    cam: Camera
    port_flux: np.ndarray  # float64 (spots,): photons of the last frame rendered
    pv: np.ndarray         # float64 (2,): source on (0/1), photons per |a|^2 (mono)
    kind: np.ndarray       # int64 (1,): 0 mono (`render`), 1 band (`band_render`)
    band: Band             # the band camera's sub-bands (a stand-in for mono)
    band_off: Band         # the same with the source off
    tw: np.ndarray         # float64 (S,): the exposure's shares, scratch


def render_bundle(kern) -> Render:
    """camsim's `Render` of a `CameraKernel` or a `BandCamera`."""
    if hasattr(kern, "band"):
        return Render(kern.camera, kern.spot_flux, np.zeros(2), np.ones(1, np.int64), kern.band, kern._off,
                      np.zeros(kern.samples))
    stand_in = stand_in_band(kern.model.nports, kern.model.dm_shape, kern.camera.phase.shape)
    return Render(kern.camera, kern.port_flux, np.zeros(2), np.zeros(1, np.int64), stand_in, stand_in, np.zeros(1))


def ring_size(latency_max: float) -> int:
    """Frame buffers in the ring: the deepest latency in frames, rounded up, plus 2."""
    return int(math.ceil(latency_max)) + 2


def ring(nb: int, dm_shape, shape, dtype, phase_shape, samples: int = 1) -> Ring:
    surfs = np.zeros((nb, samples, *dm_shape), np.float32)
    bufs = np.zeros((nb, *shape), dtype)
    pups = np.zeros((nb, *phase_shape), np.float32)
    return Ring(surfs, surfs.reshape(nb, samples, -1), bufs, bufs.reshape(nb, -1), np.zeros(nb, np.int64),
                np.zeros(RENDER_WINDOW, np.int64), pups, pups.reshape(nb, -1), np.zeros(nb, np.int64),
                np.zeros(STAMP_WORDS, np.int64), NO_PHASE)


@numba.njit(nogil=True, cache=True)
def sleep_until(t_ns, ts):
    """clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) to ``t_ns``; an interruption just returns early."""
    ts[0] = t_ns // 1_000_000_000
    ts[1] = t_ns % 1_000_000_000
    _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ts.ctypes.data, 0)


@numba.njit(nogil=True, cache=True)
def render_next(ctl, rg, rd, ts):
    """Render the oldest queued frame not yet rendered (from its own DM sample); time it."""
    j = (ctl[C_HEAD] + ctl[C_NREND]) % rg.bufs.shape[0]
    t0 = now_ns(ts)
    pup = rg.pups[j] if rg.use_pup[j] != 0 else rg.no_pup
    if rd.kind[0] == 0:
        render(rg.surfs[j, 0], pup, rd.cam, rd.pv[0] * rd.pv[1], rd.port_flux, rg.bufs[j])
    else:
        ns = rg.surfs.shape[1]
        for i in range(ns):
            rd.tw[i] = 1.0 / ns
        n = merge_states(rg.surfs[j], rd.tw, ns)
        band_render(rg.surfs[j], rd.tw, n, pup, rd.cam, rd.band if rd.pv[0] != 0.0 else rd.band_off, rd.port_flux,
                    rg.bufs[j])
    ctl[C_NREND] += 1
    rg.rtimes[ctl[C_NRT] % rg.rtimes.size] = now_ns(ts) - t0
    ctl[C_NRT] += 1


@numba.njit(nogil=True, cache=True)
def release_due(ctl, rg, now):
    """Is the oldest queued frame rendered and due for release?"""
    return ctl[C_COUNT] > 0 and ctl[C_NREND] > 0 and rg.rel_t[ctl[C_HEAD]] <= now


@numba.njit(nogil=True, cache=True)
def render_fits(ctl, rg, now):
    """Render a sampled frame now? Yes if one waits and no deadline comes within a render's time."""
    if ctl[C_NREND] >= ctl[C_COUNT]:
        return False
    if ctl[C_NREND] == 0:  # the oldest frame is not rendered: nothing can be released before it is
        return True
    est = 0
    for i in range(min(ctl[C_NRT], rg.rtimes.size)):
        est = max(est, rg.rtimes[i])
    return now + est < min(ctl[C_TNEXT], rg.rel_t[ctl[C_HEAD]])


@numba.njit(nogil=True, cache=True)
def cam_loop(drv, dm, pup, outs, cals, rg, rd):
    """Samples and releases until Python must act; returns a `rtc.fast.core` code."""
    ctl = drv.ctl
    if ctl[core.C_DRY] != 0:
        return R_DRY
    nb = rg.bufs.shape[0]
    nsub = rg.surfs.shape[1]
    out = outs[0]
    while True:
        r = core.checks(drv, outs, cals)
        if r != R_FRAME:
            return r
        head = ctl[C_HEAD]
        count = ctl[C_COUNT]
        now = now_ns(drv.ts)
        if release_due(ctl, rg, now):
            ctl[C_HEAD] = (head + 1) % nb
            ctl[C_COUNT] = count - 1
            ctl[C_NREND] -= 1
            core.write_out(drv, out, rg.bufs_flat[head], -1, -1, 0)
            sched_yield()  # a reader woken on this CPU with our priority would wait for our next sleep
            drv.ex[X.late_us] = (now - rg.rel_t[head]) * 1e-3
            continue
        t_next = ctl[C_TNEXT]
        if nsub > 1 and ctl[C_ISUB] < nsub - 1 and now >= ctl[C_TSUB] and now < t_next and count < nb:
            # a DM sub-sample of the exposure (a torn read is skipped: the frame's sample fills in)
            if core.read_in(drv, dm, rg.surfs_flat[(head + count) % nb, ctl[C_ISUB]], rg.pstamp):
                ctl[C_ISUB] += 1
            ctl[C_TSUB] += ctl[C_SUB]
            continue
        if now >= t_next and count < nb:  # a DM sample is due (a full ring releases its oldest first)
            period = ctl[C_PERIOD]
            late = (now - t_next) // period  # whole periods overslept: frames the bench lost
            t_next += late * period
            tail = (head + count) % nb
            i0 = min(ctl[C_ISUB], nsub - 1)
            if not core.read_in(drv, dm, rg.surfs_flat[tail, i0], ctl[C_STAMP:C_STAMP_END]):
                return R_TORN
            for i in range(i0 + 1, nsub):  # sub-samples not taken (late or torn): this sample's state
                rg.surfs_flat[tail, i, :] = rg.surfs_flat[tail, i0]
            ctl[C_ISUB] = 0
            ctl[C_TSUB] = t_next + period - (nsub - 1) * ctl[C_SUB]
            rg.use_pup[tail] = 0
            if ctl[C_PUP] != 0 and read_frame(pup.hdr, pup.pay, rg.pups_flat[tail], rg.pstamp):
                rg.use_pup[tail] = 1
            rg.rel_t[tail] = t_next + ctl[C_LAT]
            ctl[C_COUNT] = count + 1
            if count + 1 >= nb:  # latency longer than the ring: release the oldest now
                rg.rel_t[head] = now
            ctl[C_TNEXT] = t_next + period
            ctl[C_K] += 1
            if ctl[C_K] % 100 == 0:
                drv.ex[X.flux] = rd.port_flux.sum()
            # the frame's work is its sample and its render (done later): the last render's time
            ctl[C_T0] = now - (rg.rtimes[(ctl[C_NRT] - 1) % rg.rtimes.size] if ctl[C_NRT] > 0 else 0)
            ctl[C_MISSED] = late
            r = core.finish(drv)
            if r == R_HOUSEKEEP:
                return r
            continue
        if render_fits(ctl, rg, now):
            render_next(ctl, rg, rd, drv.ts)
            continue
        # sleep to whichever comes first: the next DM sample or the next release
        t_wake = t_next if count == 0 or t_next <= rg.rel_t[head] else rg.rel_t[head]
        if nsub > 1 and ctl[C_ISUB] < nsub - 1 and count < nb:
            t_wake = min(t_wake, ctl[C_TSUB])
        sleep_until(min(t_wake, now + MAX_SLEEP_NS), drv.ts)
        if stop_pending(drv.sigset, ctl[core.C_SIGMASK]):
            return R_STOP


_preloaded: dict = {}  # a hot standby's model and camera kernel, made before it waits


def preload(conf, log) -> None:
    """Load the model and make the camera kernel before a hot standby waits (`rtc.runtime.standby`)."""
    _preloaded[str(conf.path)] = _model_and_camera(conf)


def _model_and_camera(conf):
    """The model and the camera kernel (warmed up): a standby's, or made now."""
    if str(conf.path) in _preloaded:
        return _preloaded.pop(str(conf.path))
    model = optics.load_model(conf)
    kern = make_camera(conf, model)
    kern.warmup()
    return model, kern


def warm(conf) -> None:
    """Compile `cam_loop` for ``conf``'s model and frame dtype on stand-in bundles (`rtc.fast.warm`)."""
    kern = make_camera(conf, optics.load_model(conf))
    dm_shape = kern.camera.bt.shape[0], kern.camera.bt.shape[0]
    rg = ring(2, dm_shape, kern.shape, kern.dtype, kern.camera.phase.shape, exposure_samples(conf))
    ctl = core.new_ctl(0.2, 0)
    ctl[core.C_DRY] = 1
    dm = stand_in_in(dm_shape, np.float32)
    pup = stand_in_in(kern.camera.phase.shape, np.float32)
    cals = (dm.hdr,)
    if edges.dm_isio(conf):
        dm = IsioIn(stand_in_isio(dm_shape, np.float32), dm.buf)
    out = stand_in_out(kern.shape, kern.dtype) if edges.camera_isio(conf) is None else \
        IsioOut(stand_in_isio(kern.shape, kern.dtype))
    assert cam_loop(stand_in_drv(ctl, len(EXTRAS)), dm, pup, (out,), cals, rg, render_bundle(kern)) == R_DRY


def exposure_samples(conf) -> int:
    """DM samples per exposure: ``optics.exposure_samples`` for the band camera, 1 for the mono one."""
    return int(conf.optics.exposure_samples) if conf.optics.camera == "band" else 1


def main(argv=None) -> int:
    rt = RTProcess("camsim", PARAMS, argv, extra=EXTRAS,
                   initial=lambda c: {"rate_hz": c.loop.rate_hz, "latency_frames": c.loop.readout_latency_frames},
                   description=__doc__.splitlines()[0])
    conf, log = rt.conf, rt.log
    model, kern = _model_and_camera(conf)
    if edges.dm_isio(conf):  # the DM map as a DM driver sees it (conf/cacao.yaml)
        dm_s = edges.open_or_create_isio(conf, dm_output(conf), model.dm_shape, np.float32)
    else:
        dm_s = rt.open_or_create(dm_output(conf), model.dm_shape, np.float32)
    cam = edges.camera_isio(conf)
    if cam is None:
        out = rt.create_output(stream_name(conf, "wfsim"), kern.shape, kern.dtype)  # a ring if logged or batched
    else:  # the camera as a CACAO camera driver writes it
        out = edges.create_isio(conf, cam, kern.shape, kern.dtype)
    log.info("model: coupling %.3f, %d ports, frame %s %s", model.coupling_efficiency, model.nports, kern.shape,
             kern.dtype)
    if conf.optics.camera == "band":
        log.info("band camera: %d sub-bands %s um, %d spectral channels, %d DM samples per exposure, %s path",
                 kern.model.nbands, list(kern.model.wavelengths_um), kern.channels, kern.samples,
                 "symmetric" if kern.symmetric else f"general ({kern.sym_reason})")
    run = Runner(rt, None, [out], timeout=MAX_SLEEP_NS * 1e-9)
    ctl = run.ctl
    nsub = exposure_samples(conf)
    rg = ring(ring_size(LATENCY_MAX), model.dm_shape, kern.shape, kern.dtype, kern.camera.phase.shape, nsub)
    rd = render_bundle(kern)
    dm = In(dm_s.header_words(), dm_s.payload_flat(), rg.surfs_flat[0, 0]) if not edges.dm_isio(conf) else \
        IsioIn(dm_s.view, rg.surfs_flat[0, 0])
    pup_name, pup_shape = stream_name(conf, "pupphase"), kern.camera.phase.shape
    extra = {"stream": None, "bundle": stand_in_in(pup_shape, np.float32)}

    def follow_pupphase():  # the extra pupil phase: attached when its writer (aores) creates it
        nonlocal pup
        s = extra["stream"]
        if s is not None and not s.obsolete:
            return
        ctl[C_PUP] = 0
        pup = extra["bundle"]
        if s is not None:
            s.close()
            extra["stream"] = None
        try:
            s = streams.open(pup_name, shape=pup_shape, dtype=np.float32)
        except streams.StreamError:
            return  # none (yet): the DM's phase alone
        extra["stream"] = s
        pup = In(s.header_words(), s.payload_flat(), rg.pups_flat[0])
        ctl[C_PUP] = 1
        log.info("adding the pupil phase of %s", pup_name)

    pup = extra["bundle"]
    follow_pupphase()
    run.periodic.append(follow_pupphase)
    u0 = model.transfer.copy()
    state = {"period": 0, "drift": 0.0}

    def restart_grid():  # the next sample one period from now, its exposure's sub-samples before it
        ctl[C_TNEXT] = time.monotonic_ns() + ctl[C_PERIOD]
        ctl[C_TSUB] = ctl[C_TNEXT] - (nsub - 1) * ctl[C_SUB]
        ctl[C_ISUB] = 0

    def load_params() -> None:
        ctl[core.C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        p = rt.params.values()
        period = int(round(1e9 / p.rate_hz))
        if period != state["period"]:
            state["period"] = period
            ctl[C_PERIOD] = period
            ctl[C_SUB] = period // nsub
            restart_grid()
            ctl[C_HEAD] = ctl[C_COUNT] = ctl[C_NREND] = 0  # frames of the old rate are dropped
        if p.drift_days != state["drift"]:
            state["drift"] = p.drift_days
            kern.set_transfer(drifted_transfer(u0, conf.optics.lantern.drift_per_day, p.drift_days, conf.loop.seed))
            log.info("lantern drifted to %.3f days", p.drift_days)
            restart_grid()  # the change took several periods
        rd.pv[:] = (float(bool(p.source)), getattr(kern, "scale", 0.0))
        ctl[C_LAT] = int(p.latency_frames * period)

    def torn():  # the DM's writer stayed mid-write: this sample is skipped, the next period tries again
        log.error("stream %r: its writer (pid %d) stayed in the middle of a write; DM sample skipped",
                  dm_s.name, dm_s.writer_pid)
        ctl[C_TNEXT] += ctl[C_PERIOD]

    def args():
        return run.drv, dm, pup, run.outs, run.cals, rg, rd

    run.compile(cam_loop, args())
    rt.running_now(priority_offset=1)  # the clock outranks the chain it drives
    ctl[C_NEXT_HK] = 0
    load_params()  # after running_now (locking memory takes tens of ms): the grid starts here
    run.serve("camsim", cam_loop, args, {R_PARAMS: load_params, R_TORN: torn})
    dm = pup = None
    if extra["stream"] is not None:
        extra["stream"].close()
    out.close()
    dm_s.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "camsim"))
