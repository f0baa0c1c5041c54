"""aores: writes the first-stage AO residual pupil phase ``{loop}_pupphase``, one step per camera frame.

Paced by the camera like ``processes.disturb``: it waits on ``{loop}_wfsim`` and, after each
frame, writes the next step of `rtc.atmo.AOResidual` (von Karman frozen-flow layers through the
first-stage loop, plus NCPA drift; the conf's ``aores`` section, seeded from ``loop.seed``) to
``{loop}_pupphase``: (N, N) float32, rad at ``optics.wavelength_um``, on the optical model's
pupil grid (N = ``optics.pupil_samples``, rows = y), zeros outside the pupil pixels, with the
source stamp of the camera frame after which it was written. A frame it missed still advances
the flow (step n goes with camera frame k0 + n). camsim adds it to the DM's phase before
exp(i phi) (``phase[pupil] += pupphase[pupil]``); psfcam adds it to its field.

Parameters: ``on`` (false: the stream is zero), ``scale`` (multiplies the phase: variance x
scale^2, i.e. r0^-5/3 x scale^2, for a Strehl scan without rebuilding the screens), ``restart``
(one-shot: frame 0 again). Status extras: ``rms_rad`` (pupil RMS, piston removed) and ``strehl``
(on-axis, of the phase alone) every 100 steps, ``expected_strehl`` (from theory, at scale 1).
"""

from __future__ import annotations

import time

import numpy as np

import streams
from rtc import optics
from rtc.atmo import AOResidual, params_from_conf, pupil_rms, strehl
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name

STREAM = "pupphase"


def make_params(conf):
    return (
        Param("on", True, doc="write the residual (false: the stream is zero, the flow is held)"),
        Param("scale", 1.0, min=0.0, max=10.0, doc="multiplier of the phase (variance x scale^2)"),
        Param("restart", False, doc="true: start again from frame 0 (reset to false)"),
        Param("steps", 0, min=0, max=2**53, readonly=True, doc="steps written since start"),
    )


def main(argv=None) -> int:
    rt = RTProcess("aores", make_params, argv, extra=("rms_rad", "strehl", "expected_strehl"),
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    model = optics.load_model(conf)
    t0 = time.monotonic()
    gen = AOResidual(params_from_conf(conf), model.amplitude, conf.optics.pupil_diameter_m,
                     model.wavelength_um, conf.loop.rate_hz, conf.loop.seed)
    expected = float(np.exp(-gen.expected_variance() - gen.ncpa_variance))
    rt.log.info("%d layers, screens %s (%.0f MB) built in %.1f s; expected Strehl %.3f at %.2f um",
                len(gen.r0), gen.screens.shape, gen.screens.nbytes / 1e6, time.monotonic() - t0, expected,
                model.wavelength_um)
    rt.status.set_extra("expected_strehl", expected)
    shape = gen.shape
    wfsim = rt.open_input(stream_name(conf, "wfsim"))
    out = streams.create(stream_name(conf, STREAM), shape, np.float32)
    reader = streams.Reader(wfsim)
    phase = np.zeros(shape, np.float32)
    zeros = np.zeros(shape, np.float32)
    out.write(zeros)
    p = rt.params.values()
    steps, written_zero = 0, True

    def on_params() -> bool:
        nonlocal p
        p = rt.params.values()
        if p.restart:
            gen.restart()
            rt.params.set_internal("restart", False)
        return p.restart

    rt.running_now()
    for advance, src_cnt, src_t in rt.camera_steps(reader, wfsim, on_params):
        if p.on:
            gen.skip(advance - 1)
            gen.step(phase)
            if p.scale != 1.0:
                phase *= np.float32(p.scale)
            out.write(phase, source_cnt=src_cnt, source_time_ns=src_t)
            steps += 1
            written_zero = False
            if steps % 100 == 0:
                ph = gen.pupil_phase * p.scale
                rt.params.set_internal("steps", steps)
                rt.status.set_extra("rms_rad", pupil_rms(ph, gen.weight))
                rt.status.set_extra("strehl", strehl(ph, gen.weight))
        elif not written_zero:
            out.write(zeros, source_cnt=src_cnt, source_time_ns=src_t)
            written_zero = True
    out.write(zeros)  # never leave a residual behind
    rt.params.set_internal("steps", steps)
    reader.close()
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "aores"))
