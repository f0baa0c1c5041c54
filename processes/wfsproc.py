"""wfsproc: detector frame -> 19 normalised, reference-subtracted port signals.

Per frame: dark subtraction, photometry of the 19 output spots (weighted masks), normalisation by
the total flux, reference subtraction; the result goes to ``{loop}_wfssig`` with the camera
frame's source stamp. New darks and references (``{loop}_wfsdark``, ``{loop}_wfsref``) are picked
up between frames, when their frame counter moves.
"""

from __future__ import annotations

import time

import numpy as np

import streams
from rtc import optics
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name
from rtc.frame.wfs import Photometry

PARAMS = (
    Param("use_dark", True, doc="subtract the dark frame"),
    Param("use_ref", True, doc="subtract the reference signal"),
    Param("min_flux", 1.0, min=0.0, max=1e12, doc="photons; below this total the frame is flagged dark"),
)

NPORTS = 19


def main(argv=None) -> int:
    rt = RTProcess("wfsproc", PARAMS, argv, extra=("flux", "dark_frames"),
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    shape = tuple(conf.optics.detector.shape)
    dtype = np.dtype(conf.optics.detector.dtype)
    phot = Photometry(optics.spot_masks(conf))
    phot.warmup(dtype)

    wfsim = rt.open_input(stream_name(conf, "wfsim"), shape, dtype)
    dark_s = rt.open_or_create(stream_name(conf, "wfsdark"), shape, np.float32)
    ref_s = rt.open_or_create(stream_name(conf, "wfsref"), (NPORTS,), np.float32)
    out = streams.create(stream_name(conf, "wfssig"), (NPORTS,), np.float32,
                         history=rt.history(stream_name(conf, "wfssig")))
    reader = streams.Reader(wfsim)

    frame = np.zeros(shape, dtype)
    dark = np.zeros(shape, np.float32)
    ref = np.zeros(NPORTS, np.float32)
    sig = np.zeros(NPORTS, np.float32)
    zeros_dark = np.zeros_like(dark)
    zeros_ref = np.zeros_like(ref)
    dark_cnt = ref_cnt = -1
    p = rt.params.values()
    version = rt.params.version
    dark_frames = 0

    if conf.loop.fast_path:  # the same loop, compiled (rtc/fast/wfsproc.py)
        from rtc.fast import wfsproc as fast

        fast.run(rt, reader, wfsim, dark_s, ref_s, out, phot, frame, dark, ref, sig)
    else:
        rt.running_now()
    while rt.alive:
        res = reader.wait(0.2)
        if res.status != streams.OK:
            rt.input_gap(reader, res)
            continue
        rt.input_back()
        t0 = time.monotonic_ns()
        if rt.params.version != version:
            version = rt.params.version
            p = rt.params.values()
        if dark_s.cnt != dark_cnt:
            dark_cnt = dark_s.cnt
            dark_s.read_into(dark)
        if ref_s.cnt != ref_cnt:
            ref_cnt = ref_s.cnt
            ref_s.read_into(ref)
        stamp = wfsim.read_into(frame)
        total = phot.compute_into(frame, dark if p.use_dark else zeros_dark,
                                  ref if p.use_ref else zeros_ref, sig)
        if total < p.min_flux:
            dark_frames += 1
        out.write(sig, source_cnt=stamp.source_cnt, source_time_ns=stamp.source_time_ns)
        rt.status.tick(time.monotonic_ns() - t0, missed=res.missed)
        rt.status.set_extra("flux", total)
        rt.status.set_extra("dark_frames", dark_frames)
    reader.close()
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "wfsproc"))
