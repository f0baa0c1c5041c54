"""psfcam: the bench's monitoring camera, the focal-plane PSF of ``dm{NN}disp`` at a decimated rate.

On the bench, 10% of the light goes to a focal-plane camera so the user sees the correction. Here,
at ``rate_hz`` (conf ``psfcam.rate_hz``, 50 Hz by default) it takes the latest DM surface, computes
the PSF image with the optical model (`OpticalModel.psf`: pupil field -> focal plane, in units of
the flat PSF's peak, so the image's peak is the Strehl ratio) and writes it to ``{loop}_psfim``
with the DM frame's source stamp. Its status carries ``strehl`` and ``residual_rad`` (the pupil
phase RMS of the DM surface, rad). It is not part of the real-time loop: it runs time-shared so
it never takes a core from the loop's processes.
"""

from __future__ import annotations

import os
import time

import numpy as np

import streams
from rtc import optics
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_output, run_main, stream_name

PARAMS = (
    Param("rate_hz", 50.0, min=0.1, max=1000.0, remote_max=100.0, unit="Hz", doc="image rate"),
    Param("on", True, doc="take images (false: hold the last)"),
)


def main(argv=None) -> int:
    rt = RTProcess("psfcam", PARAMS, argv, extra=("strehl", "residual_rad"),
                   initial=lambda c: {"rate_hz": c.psfcam.rate_hz}, description=__doc__.splitlines()[0])
    conf = rt.conf
    model = optics.load_model(conf)
    shape = tuple(conf.psfcam.shape)
    dm = rt.open_input(dm_output(conf), model.dm_shape, np.float32)
    out = streams.create(stream_name(conf, "psfim"), shape, np.float32)
    surface = np.zeros(model.dm_shape, np.float32)
    img = np.zeros(shape, np.float32)
    model.psf(surface, out=img)  # warm-up, and checks the model's PSF shape against the conf
    p = rt.params.values()
    version = rt.params.version

    rt.running_now()
    try:  # a monitor, not a loop process: give the cores back to the loop
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    t_next = time.monotonic()
    while rt.alive:
        if rt.params.version != version:
            version = rt.params.version
            p = rt.params.values()
        period = 1.0 / p.rate_hz
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:  # late (a loaded machine): skip the missed images, keep the grid
            missed = int(-delay // period) + 1
            t_next += (missed - 1) * period
            if missed > 1:
                rt.status.tick(0, missed=missed - 1)
        if not p.on:
            rt.status.heartbeat()
            continue
        t0 = time.monotonic_ns()
        stamp = dm.read_into(surface)
        model.psf(surface, out=img)
        out.write(img, source_cnt=stamp.source_cnt, source_time_ns=stamp.source_time_ns)
        rt.status.set_extra("strehl", float(img.max()))
        rt.status.set_extra("residual_rad", model.phase_rms(surface))
        rt.status.tick(time.monotonic_ns() - t0)
    out.close()
    dm.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "psfcam"))
