"""wfsproc: detector frame -> normalised, reference-subtracted port signals (one per lantern port).

Per frame (compiled, `wfs_loop`): wait for ``{loop}_wfsim``, subtract the dark, take the
photometry of the output spots (weighted masks, `rtc.frame.wfs.extract`), normalise by the total
flux, subtract the reference, and write ``{loop}_wfssig`` with the camera frame's source stamp.
New darks, references and port maps are taken between frames, when the loop's calibration
generation moves (``{loop}_calgen``, `rtc.calib.products.Follower`): a dark, a reference and the
photometry masks of one load. The masks are the detector geometry's (`rtc.optics.spot_masks`) until
a measured port map (``{loop}_wfsmask``, `rtc calib ports`) is loaded; from then on they are its.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rtc import edges, optics
from rtc.calib.ports import sparse_from_dense
from rtc.calib.products import Follower
from rtc.config import wfs_signals
from rtc.fast import core
from rtc.fast.bind import IsioIn, fill_slots, slots, stand_in_drv, stand_in_in, stand_in_isio, stand_in_out
from rtc.fast.core import R_CALIB, R_DRY, R_FRAME, R_PARAMS
from rtc.fast.driver import Runner
from rtc.frame.wfs import Photometry, Spots, extract
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name

PARAMS = (
    Param("use_dark", True, doc="subtract the dark frame"),
    Param("use_ref", True, doc="subtract the reference signal"),
    Param("min_flux", 1.0, min=0.0, max=1e12, doc="photons; below this total the frame is flagged dark"),
)
P = slots(p.name for p in PARAMS)
# untimed: camera frames with no writetime (stamped at the take); camera_rate_hz: what the camera's keywords say
EXTRAS = ("flux", "dark_frames", "untimed_frames", "camera_rate_hz")
X = slots(EXTRAS)


class Work(NamedTuple):
    """wfsproc's per-frame buffers and parameter values."""

    spots: Spots        # the photometry masks
    dark: np.ndarray    # float32, flat frame: the dark in use
    ref: np.ndarray     # float32 (nsig,): the reference in use
    zdark: np.ndarray   # zeros like dark (use_dark off)
    zref: np.ndarray    # zeros like ref (use_ref off)
    sig: np.ndarray     # float32 (nsig,): the frame's result
    pv: np.ndarray      # float64, parameter values by `P`


@numba.njit(nogil=True, cache=True)
def wfs_step(w, frame):
    """One frame's signal into ``w.sig``; returns the total flux."""
    d = w.dark if w.pv[P.use_dark] != 0.0 else w.zdark
    rf = w.ref if w.pv[P.use_ref] != 0.0 else w.zref
    return extract(frame, d, w.spots, rf, w.sig)


@numba.njit(nogil=True, cache=True)
def wfs_loop(drv, inp, outs, cals, w):
    """Frames until Python must act; returns a `rtc.fast.core` code."""
    if drv.ctl[core.C_DRY] != 0:
        return R_DRY
    while True:
        r = core.begin(drv, inp, outs, cals)
        if r != R_FRAME:
            return r
        total = wfs_step(w, inp.buf)
        core.post(drv, outs[0], w.sig)
        drv.ex[X.flux] = total
        if total < w.pv[P.min_flux]:
            drv.ex[X.dark_frames] += 1.0
        r = core.finish(drv)
        if r != R_FRAME:
            return r


def work(spots: Spots, npix: int, nsig: int) -> Work:
    """wfsproc's work bundle (the process and the warm-up build it here)."""
    z = np.zeros
    return Work(spots, z(npix, np.float32), z(nsig, np.float32), z(npix, np.float32), z(nsig, np.float32),
                z(nsig, np.float32), z(len(P), np.float64))


_preloaded: dict = {}  # a hot standby's spot masks, read before it waits


def preload(conf, log) -> None:
    """Read the spot masks before a hot standby waits (`rtc.runtime.standby`)."""
    _preloaded[str(conf.path)] = optics.spot_masks(conf)


def warm(conf) -> None:
    """Compile `wfs_loop` for ``conf``'s frame shape and dtype on stand-in bundles (`rtc.fast.warm`)."""
    shape, dtype, m = tuple(conf.optics.detector.shape), np.dtype(conf.optics.detector.dtype), wfs_signals(conf)
    ctl = core.new_ctl(0.2, 0)
    ctl[core.C_DRY] = 1
    hdr = stand_in_in((1,), np.int64).hdr
    spots = Spots(np.zeros(m + 1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.float64))
    inp = stand_in_in(shape, dtype) if edges.camera_isio(conf) is None else \
        IsioIn(stand_in_isio(shape, dtype), np.zeros(int(np.prod(shape)), dtype))
    assert wfs_loop(stand_in_drv(ctl, len(EXTRAS)), inp, (stand_in_out((m,), np.float32),),
                    (hdr, hdr), work(spots, int(np.prod(shape)), m)) == R_DRY


def main(argv=None) -> int:
    rt = RTProcess("wfsproc", PARAMS, argv, extra=EXTRAS, description=__doc__.splitlines()[0])
    conf = rt.conf
    shape = tuple(conf.optics.detector.shape)
    dtype = np.dtype(conf.optics.detector.dtype)
    m = wfs_signals(conf)
    phot = Photometry(_preloaded.pop(str(conf.path)) if str(conf.path) in _preloaded else optics.spot_masks(conf))
    out = rt.create_output(stream_name(conf, "wfssig"), (m,), np.float32)  # before the camera: mvm opens it
    cam = edges.camera_isio(conf)  # an ImageStreamIO camera (a driver's, or camsim's in conf/cacao.yaml)
    wfsim = rt.open_input(stream_name(conf, "wfsim"), shape, dtype) if cam is None else \
        edges.open_isio_input(rt, cam, shape, dtype)
    if wfsim is None:  # stopped while waiting for the camera
        out.close()
        rt.close()
        return 0
    run = Runner(rt, wfsim, [out], semindex=None if conf.camera.semindex < 0 else conf.camera.semindex)
    w = work(phot.spots, int(np.prod(shape)), m)
    cal = Follower(conf, ("dark", "ref", "ports"))
    spare = {"dark": np.zeros(shape, np.float32), "ref": np.zeros(m, np.float32),
             "ports": np.zeros((2, *shape), np.float32)}
    run.watch(cal.calgen)
    if cam is not None:
        rate, src = edges.loop_rate(conf, wfsim, (None, None))
        if rate is not None:  # a camera driver's FRATE / EXPTIME keyword: the loop's rate in the models
            rt.status.set_extra("camera_rate_hz", rate)
            rt.log.info("loop rate %.6g Hz from %s (conf loop.rate_hz %g)", rate, src, conf.loop.rate_hz)

        def untimed():  # the latency of such frames starts at wfsproc's take, not at the camera's write
            run.drv.ex[X.untimed_frames] = wfsim.untimed_reads
        run.periodic.append(untimed)

    def load_params():
        run.ctl[core.C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        fill_slots(w.pv, P, rt.params.values())

    def load_calib():  # a new generation: its dark, reference and masks, between frames
        nonlocal w
        g = run.take_generation(cal, spare)
        if g is not None and cal.changed:
            for key, dst in (("dark", w.dark), ("ref", w.ref)):
                if key in cal.changed:
                    dst[:] = spare[key].reshape(-1)
            if "ports" in cal.changed:
                w = w._replace(spots=Spots(*sparse_from_dense(spare["ports"], m)))
            rt.log.info("calibration generation %d: took %s", g.gen, ", ".join(cal.changed))

    def args():
        return run.drv, run.inp, run.outs, run.cals, w

    load_params()
    load_calib()
    run.compile(wfs_loop, args())
    rt.running_now()
    run.serve("wfsproc", wfs_loop, args, {R_PARAMS: load_params, R_CALIB: load_calib})
    for s in (out, wfsim):
        s.close()
    cal.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "wfsproc"))
