"""disturb: writes a modal disturbance into DM channel 03, one step per camera frame.

Paced by the camera: it waits on ``{loop}_wfsim`` and writes one step of `rtc.control.disturb` (static
offsets plus the AR(1) process of Lin et al., appendix A) to ``dm{NN}disp03`` after each frame,
so the process advances exactly one step per frame (a frame it missed still advances the process,
so t_c stays in camera frames: step n of the process goes with camera frame k0 + n). The true modal
coefficients of each step go to ``{loop}_distmodes`` (nmodes,) float32, rad, with the same source
stamp as the DM write: the camera frame after which the step was written. With the camera's readout latency L (frames), the
step written after frame k is first seen by frame k + floor(L) + 1.

Parameters: ``on``, ``tc_frames``, ``amplitude[n]`` (rad RMS of each mode's AR(1) part),
``static[n]`` (rad), ``restart`` (one-shot: start again from the seed). The basis and n come from
the conf's ``disturb`` section; the seed from ``loop.seed``. On exit the channel is left flat.
"""

from __future__ import annotations

import numpy as np

import streams
from rtc import optics
from rtc.control.disturb import ModalDisturbance
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_channel, run_main, stream_name

CHANNEL = 3
AMP_MAX = 10.0  # rad


def make_params(conf):
    """The parameter table; vector lengths come from conf.disturb.nmodes."""
    n = conf.disturb.nmodes
    return (
        Param("on", True, doc="write the disturbance (false: the channel is flat, the process is held)"),
        Param("tc_frames", 1000.0, min=1.0, max=1e9, unit="frames", doc="AR(1) decorrelation time t_c"),
        Param("amplitude", 0.0, min=0.0, max=AMP_MAX, remote_max=0.5, size=n, unit="rad",
              doc="stationary RMS of each mode's AR(1) part (0: mode not driven)"),
        Param("static", 0.0, min=-AMP_MAX, max=AMP_MAX, remote_min=-0.5, remote_max=0.5, size=n, unit="rad",
              doc="static offset of each mode"),
        Param("restart", False, doc="true: start the process again from the seed (reset to false)"),
        Param("steps", 0, min=0, max=2**53, readonly=True, doc="steps written since start"),
    )


def initial(conf) -> dict:
    """Start-up values from the conf: the first `disturb.modes` modes at `disturb.amplitude_rad`."""
    d = conf.disturb
    amp = np.zeros(d.nmodes)
    amp[: d.modes] = d.amplitude_rad
    return {"on": d.enabled, "tc_frames": d.tc_frames, "amplitude": amp}


def main(argv=None) -> int:
    rt = RTProcess("disturb", make_params, argv, extra=("rms_rad", "clipped_steps"), initial=initial,
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    d = conf.disturb
    model = optics.load_model(conf)
    basis = optics.modes.basis(model, d.basis, d.nmodes)
    p = rt.params.values()
    dist = ModalDisturbance(basis, p.tc_frames, p.amplitude, p.static, seed=conf.loop.seed)
    stroke = conf.optics.dm.stroke_um
    shape = model.dm_shape

    wfsim = rt.open_input(stream_name(conf, "wfsim"))
    chan = rt.open_or_create(dm_channel(conf, CHANNEL), shape, np.float32)
    out = streams.create(stream_name(conf, "distmodes"), (d.nmodes,), np.float32)
    reader = streams.Reader(wfsim)
    coeffs = np.zeros(d.nmodes)
    surface = np.zeros(shape, np.float32)
    flat = np.zeros(shape, np.float32)
    steps = clipped = 0
    written_flat = False
    rt.log.info("basis %s, %d modes, %d driven at %.3g rad, t_c %.0f frames", d.basis, d.nmodes,
                int(np.count_nonzero(p.amplitude)), float(np.max(p.amplitude, initial=0)), p.tc_frames)

    def on_params() -> bool:
        nonlocal p
        p = rt.params.values()
        dist.retune(p.tc_frames, p.amplitude)
        dist.set_static(p.static)
        if p.restart:
            dist.restart()
            rt.params.set_internal("restart", False)
        return p.restart

    rt.running_now()
    for advance, src_cnt, src_t in rt.camera_steps(reader, wfsim, on_params):
        if p.on:
            for _ in range(advance - 1):  # frames this process did not see still advance the process
                dist.step(coeffs, surface)
            dist.step(coeffs, surface)
            if np.abs(surface).max() > stroke:
                np.clip(surface, -stroke, stroke, out=surface)
                clipped += 1
                rt.status.set_extra("clipped_steps", clipped)
            chan.write(surface, source_cnt=src_cnt, source_time_ns=src_t)
            out.write(coeffs, source_cnt=src_cnt, source_time_ns=src_t)
            steps += 1
            written_flat = False
            if steps % 100 == 0:
                rt.params.set_internal("steps", steps)
                rt.status.set_extra("rms_rad", float(np.sqrt(np.sum(coeffs**2))))
        elif not written_flat:
            chan.write(flat, source_cnt=src_cnt, source_time_ns=src_t)
            out.write(np.zeros(d.nmodes), source_cnt=src_cnt, source_time_ns=src_t)
            rt.status.set_extra("rms_rad", 0.0)
            written_flat = True
    chan.write(flat)  # never leave a disturbance on the DM behind
    out.write(np.zeros(d.nmodes))
    rt.params.set_internal("steps", steps)
    reader.close()
    chan.close()
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "disturb"))
