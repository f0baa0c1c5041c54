"""dmcomb: sums the DM channels ``dm{NN}disp00..`` (conf ``dm.channels``, 12 as milk's DMcomb) into ``dm{NN}disp``.

Per frame (compiled, `dmcomb_loop`): one semaphore is registered on all the channels, so a
write to any of them wakes dmcomb at once (never a poll). A channel is copied (seqlock) only when
its counter moved since the copy held, so a frame costs one 10 kB copy (the loop channel) instead
of one per channel, and is classified once per copy (`rtc.frame.dm.kind_of`), so the sum skips idle
channels. The sum is clipped to the stroke; a channel holding a non-finite value is left out of
the sum and reported, so nothing non-finite or beyond the stroke ever reaches the DM.

Source stamp: ``dm{NN}disp`` always carries the source stamp of the newest loop-channel (01)
frame in its sum, whichever channel triggered the write, so the stamp never goes backwards and
the end-to-end latency (camera frame -> DM) is read off it. Loop frames the sum never saw are the
missed frames; latency statistics over the last 1000 loop frames are taken at housekeeping.

A flat (conf ``dm.flat``, a FITS map; `rtc.frame.flat`) is checked and written into channel 00 at
the start, before the first sum; a bad one stops dmcomb with an error naming the file and the fault.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

import streams
from rtc import edges
from rtc.calib.products import Follower
from rtc.fast import core
from rtc.fast.bind import IsioIn, IsioOut, fill_slots, slots, stand_in_drv, stand_in_in, stand_in_isio, stand_in_out
from rtc.fast.core import C_MISSED, C_STAMP, C_STAMP_END, C_T0, C_USER, R_CALIB, R_DRY, R_FRAME, R_PARAMS, R_TORN
from rtc.fast.driver import Runner
from rtc.fast.prims import FW, now_ns, read_frame
from rtc.frame.dm import kind_of, sum_channels
from rtc.frame.flat import load_flat
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_channel, dm_output, nchannels, run_main

LOOP_CHANNEL = 1
NLAT = 1000  # loop frames in the latency window

PARAMS = (
    Param("enabled", 65535, min=0, max=65535,
          doc="bit mask of the channels summed (bit c = channel c; bits past dm.channels are ignored)"),
)
P = slots(p.name for p in PARAMS)
EXTRAS = ("latency_us", "latency_us_median", "latency_us_p99", "bad_channels", "clipped")
X = slots(EXTRAS)

C_LOOPCNT = C_USER      # loop-channel frames_written last summed
C_NLAT = C_USER + 1     # loop frames whose latency is in the ring
C_ISIO = C_USER + 2     # 1: conf dm.isio, the ImageStreamIO channels are summed and dm{NN}disp written there too
ISIO_SLICE_S = 0.02     # s, dmcomb's wait slice with ImageStreamIO channels (their writes post no semaphore of ours)


class Chans(NamedTuple):
    """The channel streams (rebuilt when one is re-created), and with conf dm.isio as many
    ImageStreamIO channels and the ImageStreamIO dm{NN}disp (stand-ins otherwise)."""

    hdrs: tuple   # int64 header views
    pays: tuple   # float32 flat payloads
    ich: tuple    # IsioIn of ImageStreamIO dm{NN}disp00.., summed as rows len(hdrs) + c
    iout: IsioOut  # ImageStreamIO dm{NN}disp


class Work(NamedTuple):
    """dmcomb's per-frame state and buffers."""

    buf: np.ndarray    # float32 (nch, npix): the copy held of each channel
    kinds: np.ndarray  # int64 (nch,): what each copy holds (ZERO, NONZERO, NONFINITE)
    acc: np.ndarray    # int64 (nch,): frames_written consumed, per channel
    have: np.ndarray   # int64 (nch,): frames_written of the copy held (-1: none)
    src: np.ndarray    # int64 (2,): source stamp (cnt, time) of the newest loop-channel frame held
    out: np.ndarray    # float32 (npix,): the sum
    pv: np.ndarray     # float64 parameter values by `P`, then the stroke (um)
    lat: np.ndarray    # float64 (NLAT,): us, camera frame -> DM write, of recent loop frames


@numba.njit(nogil=True, cache=True)
def take_isio_channels(drv, ch, w, stamp):
    """`take_channels` for the ImageStreamIO channels (rows len(ch.hdrs).. of the copies)."""
    n0 = len(ch.hdrs)
    for c in range(len(ch.ich)):
        k = n0 + c
        if core.in_cnt(ch.ich[c]) != w.have[k]:
            if not core.read_in(drv, ch.ich[c], w.buf[k], stamp):
                return R_TORN
            w.have[k] = stamp[0]
            w.kinds[k] = kind_of(w.buf[k])
        if w.have[k] > w.acc[k]:
            w.acc[k] = w.have[k]
    return R_FRAME


@numba.njit(nogil=True, cache=True)
def take_channels(ch, w, stamp):
    """Copy every channel whose counter moved since the copy held, classify it; R_TORN if one stays torn."""
    for c in range(len(ch.hdrs)):
        h = ch.hdrs[c]
        if h[FW] != w.have[c]:
            if not read_frame(h, ch.pays[c], w.buf[c], stamp):
                return R_TORN
            w.have[c] = stamp[0]
            w.kinds[c] = kind_of(w.buf[c])
            if c == LOOP_CHANNEL:
                w.src[0] = stamp[2]
                w.src[1] = stamp[3]
        if w.have[c] > w.acc[c]:
            w.acc[c] = w.have[c]
    return R_FRAME


@numba.njit(nogil=True, cache=True)
def dmcomb_loop(drv, ch, outs, cals, w):
    """Frames until Python must act; returns a `rtc.fast.core` code."""
    ctl = drv.ctl
    if ctl[core.C_DRY] != 0:
        return R_DRY
    stamp = ctl[C_STAMP:C_STAMP_END]
    stroke = w.pv[len(P)]
    while True:
        r = core.next_any(drv, ch.hdrs, w.acc)
        if r != R_FRAME:
            return r
        ctl[C_T0] = now_ns(drv.ts)
        r = core.checks(drv, outs, cals)
        if r != R_FRAME:
            return r
        r = take_channels(ch, w, stamp)
        if r == R_FRAME and ctl[C_ISIO] != 0:
            r = take_isio_channels(drv, ch, w, stamp)
        if r != R_FRAME:
            return r
        nch = len(ch.hdrs)
        enabled = np.int64(w.pv[P.enabled]) & ((np.int64(1) << nch) - 1)
        bad, clipped = sum_channels(w.buf, w.kinds, enabled | (enabled << nch), stroke, w.out)
        have = w.have[LOOP_CHANNEL]
        loop_frame = have > ctl[C_LOOPCNT]  # the loop channel brought this update
        ctl[C_MISSED] = max(have - ctl[C_LOOPCNT] - 1, 0) if loop_frame else 0
        if loop_frame:
            ctl[C_LOOPCNT] = have
        stamp[2] = w.src[0]  # the newest loop frame in the sum is the output's source
        stamp[3] = w.src[1]
        core.post(drv, outs[0], w.out)
        if ctl[C_ISIO] != 0:  # the DM driver's copy, same map, same stamp
            core.write_out(drv, ch.iout, w.out, stamp[2], stamp[3], 0)
        if loop_frame:
            k = ctl[C_NLAT]
            w.lat[k % NLAT] = (now_ns(drv.ts) - w.src[1]) * 1e-3
            ctl[C_NLAT] = k + 1
            if (k + 1) % 100 == 0:
                drv.ex[X.latency_us] = w.lat[k % NLAT]
        if bad != 0 or clipped != 0:
            drv.ex[X.bad_channels] = bad
            drv.ex[X.clipped] = clipped
        r = core.finish(drv)
        if r != R_FRAME:
            return r


def chans(streams_, isio_ch=None, isio_out=None) -> Chans:
    """The channels' bundle; without ImageStreamIO streams, stand-ins of the same types (never touched)."""
    npix = streams_[0].payload_flat().size
    if isio_ch is None:
        ich = tuple(IsioIn(stand_in_isio((npix,), np.float32), np.zeros(npix, np.float32)) for _ in streams_)
        iout = IsioOut(stand_in_isio((npix,), np.float32))
    else:
        ich = tuple(IsioIn(s.view, np.zeros(npix, np.float32)) for s in isio_ch)
        iout = IsioOut(isio_out.view)
    return Chans(tuple(s.header_words() for s in streams_), tuple(s.payload_flat() for s in streams_), ich, iout)


def work(nch: int, npix: int, stroke: float) -> Work:
    """dmcomb's work bundle (the process and the warm-up build it here)."""
    z = np.zeros
    pv = z(len(P) + 1)
    pv[len(P)] = stroke
    return Work(z((nch, npix), np.float32), z(nch, np.int64), z(nch, np.int64), np.full(nch, -1, np.int64),
                z(2, np.int64), z(npix, np.float32), pv, z(NLAT))


def warm(conf) -> None:
    """Compile `dmcomb_loop` for ``conf`` on stand-in bundles (`rtc.fast.warm`)."""
    npix = conf.optics.dm.actuators ** 2
    ctl = core.new_ctl(0.2, 0)
    ctl[core.C_DRY] = 1
    nch = nchannels(conf)
    ins = [stand_in_in((npix,), np.float32) for _ in range(nch)]
    ich = tuple(IsioIn(stand_in_isio((npix,), np.float32), np.zeros(npix, np.float32)) for _ in range(nch))
    ch = Chans(tuple(i.hdr for i in ins), tuple(i.pay for i in ins), ich, IsioOut(stand_in_isio((npix,), np.float32)))
    assert dmcomb_loop(stand_in_drv(ctl, len(EXTRAS)), ch, (stand_in_out((npix,), np.float32),),
                       (ins[0].hdr,), work(2 * nch, npix, 1.0)) == R_DRY


def mark_dm(rt, iout, generation: int | None = None) -> None:
    """Say in the ImageStreamIO dm{NN}disp's keywords which loop writes it: the loop's name, its conf's
    hash (`rtc.config.section_hash` of optics, dm and loop) and, if given, the calibration generation in
    force (`rtc.calib.products`; 0: none loaded); a stream another tool made without free keyword slots
    is left as it is, and said so."""
    from rtc.config import section_hash
    from streams.isio_keywords import write_keywords
    conf = rt.conf
    kws = {"LOOP": (conf.loop.name, "plwfs-rtc loop writing this DM map"),
           "CONFHASH": (section_hash(conf, "optics", "dm", "loop")[:15], "hash of the loop's conf (optics, dm, loop)")}
    if generation is not None:
        kws["CALGEN"] = (int(generation), "the loop's calibration generation in force")
    try:
        write_keywords(iout, kws)
    except streams.StreamError as exc:
        rt.log.warning("%s: the loop's keywords not written", exc)


def put_flat(rt, ch0, flat: np.ndarray) -> None:
    """Write the flat into channel 00 as a tool does: claim it (waiting up to 5 s for a tool that holds
    it), write, hand it over."""
    ch0.claim(wait=5.0)
    try:
        ch0.write(flat)
    finally:
        ch0.release()
    rt.log.info("DM flat %s written into %s (max |flat| %.3g um)", rt.conf.dm.flat, ch0.name,
                float(np.abs(flat).max()))


def main(argv=None) -> int:
    rt = RTProcess("dmcomb", PARAMS, argv, extra=EXTRAS, description=__doc__.splitlines()[0])
    conf = rt.conf
    shape = (conf.optics.dm.actuators,) * 2
    npix = shape[0] * shape[1]
    nch = nchannels(conf)
    flat = load_flat(conf)  # checked before anything is opened or written
    channels = [rt.open_or_create(dm_channel(conf, c), shape, np.float32) for c in range(nch)]
    if flat is not None:
        put_flat(rt, channels[0], flat)
    out = rt.open_or_create(dm_output(conf), shape, np.float32)  # readers keep their handles across a restart
    isio_on = edges.dm_isio(conf)
    if isio_on:  # CACAO's side: channels any ImageStreamIO writer offsets the DM with, and the DM driver's map
        ich = [edges.open_or_create_isio(conf, dm_channel(conf, c), shape, np.float32) for c in range(nch)]
        iout = edges.open_or_create_isio(conf, dm_output(conf), shape, np.float32)
    else:
        ich, iout = None, None
    run = Runner(rt, channels, [out], timeout=ISIO_SLICE_S if isio_on else 0.2)
    cal = Follower(conf, ()) if isio_on else None  # no products: only the generation, for dm{NN}disp's keywords
    if cal is not None:
        run.watch(cal.calgen)
    ctl = run.ctl
    ctl[C_ISIO] = int(isio_on)
    w = work(2 * nch, npix, conf.optics.dm.stroke_um)
    ch = chans(channels, ich, iout)

    def load_params():
        ctl[core.C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        fill_slots(w.pv, P, rt.params.values())

    def take_up(fresh):
        """Channels (re)opened: the frames they hold now are not news; the loop channel's count is the start."""
        for c, s in enumerate(channels):
            if s in fresh:
                w.acc[c] = s.cnt
                w.have[c] = -1
        if channels[LOOP_CHANNEL] in fresh:
            ctl[C_LOOPCNT] = channels[LOOP_CHANNEL].cnt
            w.src[:] = (channels[LOOP_CHANNEL].source_cnt, channels[LOOP_CHANNEL].source_time_ns)

    def recreated():  # a channel writer re-created its stream
        nonlocal ch
        gone = [s for s in channels if s.obsolete]
        rt.input_gap(run.reader, streams.WaitResult(streams.RECREATED, gone, 0))
        ch = chans(channels, ich, iout)
        take_up([s for s in gone if not s.obsolete])
        rt.status.heartbeat()

    def torn():  # a channel's writer stayed mid-write: drop that frame, sum the others
        for c, s in enumerate(channels):
            if s.cnt != w.have[c]:
                rt.log.error("stream %r: its writer (pid %d) stayed in the middle of a write; frame %d dropped",
                             s.name, s.writer_pid, s.cnt)
                w.have[c] = w.acc[c] = s.cnt
                break

    def load_calib():  # a new calibration generation (or the one in force at the start): say it on dm{NN}disp
        g = run.take_generation(cal, {})
        if g is not None:
            mark_dm(rt, iout, g.gen)

    def idle():  # no project channel written within the slice: an ImageStreamIO channel may have been
        rt.status.heartbeat()
        if cal is not None and cal.moved():  # the DM idle: the generation is still said at once
            load_calib()
        if isio_on and any(s.cnt != w.have[nch + c] for c, s in enumerate(ich)):
            w.acc[0] = -1  # sum at once on re-entry

    def latency_stats():
        nlat = int(ctl[C_NLAT])
        if nlat:
            window = w.lat[: min(nlat, NLAT)]
            rt.status.set_extra("latency_us_median", float(np.median(window)))
            rt.status.set_extra("latency_us_p99", float(np.percentile(window, 99)))

    run.periodic.append(latency_stats)

    def args():
        return run.drv, ch, run.outs, run.cals, w

    load_params()
    if cal is not None:
        load_calib()
    take_up(channels)
    run.compile(dmcomb_loop, args())
    take_up(channels)
    w.acc[0] = -1  # a first sum of what the channels hold now, at once
    rt.running_now()
    run.serve("dmcomb", dmcomb_loop, args, {
        core.R_TIMEOUT: idle,  # no channel written: nothing to do (the DM holds), unless an ImageStreamIO one was
        core.R_RECREATED: recreated,
        R_TORN: torn,
        R_PARAMS: load_params,
        **({R_CALIB: load_calib} if cal is not None else {}),
    })
    ch = None
    for s in (out, *channels, *(ich or ()), *((iout,) if iout else ())):
        s.close()
    if cal is not None:
        cal.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "dmcomb"))
