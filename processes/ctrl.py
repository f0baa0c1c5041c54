"""ctrl: the leaky integrator, ``cmd = leak * cmd - gain * modeval`` per mode, onto the DM.

Writes the integrator state to ``{loop}_modecmd`` and the DM map (cmd x control modes, clipped to
the stroke) to the loop channel ``dm{NN}disp01``. Non-finite measurements and a diverging command
open the loop (the watchdog says why in the status block); nothing non-finite or beyond the stroke
is ever written. On start it takes up the command the last run left in ``modecmd``, so a restarted
ctrl holds the DM where it was. When the DM itself stops moving (``dm{NN}disp`` not rewritten for
``dm_stall_frames`` frames: dmcomb dead or stalled), the command is held, state ``held``, rather
than integrating a residual the DM no longer answers; it resumes when the DM does.

Status extras ``param_version``, ``param_frame`` and ``param_ns`` say which parameter-block
version ctrl runs with, the camera frame (source counter) of the first frame processed with it,
and when (CLOCK_MONOTONIC ns): the exact time from a set to its first use.
"""

from __future__ import annotations

import time

import numpy as np

import streams
from rtc.config import controlled_modes
from rtc.control.integrator import LeakyIntegrator
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_channel, dm_output, run_main, stream_name

MAX_MODES = 2500


def make_params(conf):
    """The parameter table; vector lengths and the stroke ceiling come from the conf."""
    n = controlled_modes(conf)
    stroke = conf.optics.dm.stroke_um
    return (
        Param("loop", False, doc="loop closed (true) or open: the command is held"),
        Param("gain", conf.control.gain, min=0.0, max=2.0, doc="integrator gain"),
        Param("leak", conf.control.leak, min=0.0, max=1.0, doc="integrator leak (1 = pure integrator)"),
        Param("mode_gain", 1.0, min=0.0, max=10.0, size=n, doc="per-mode gain multiplier"),
        Param("mode_leak", 1.0, min=0.0, max=1.0, size=n, doc="per-mode leak multiplier"),
        Param("zero", False, doc="true: zero the command once (reset to false by ctrl)"),
        Param("stroke_um", stroke, min=0.0, max=stroke, unit="um", doc="largest |surface| sent to the DM"),
        Param("divergence_rad", conf.control.divergence_rad, min=0.01, max=100.0, unit="rad",
              doc="command RMS above which the watchdog opens the loop"),
        Param("dm_stall_frames", 10, min=1, max=1_000_000, unit="frame",
              doc="frames without a new DM map (dmcomb down) after which the command is held"),
    )


def main(argv=None) -> int:
    rt = RTProcess("ctrl", make_params, argv,
                   extra=("residual_rms", "watchdog_trips", "param_version", "param_frame", "param_ns", "dm_holds"),
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    n = controlled_modes(conf)
    dmshape = (conf.optics.dm.actuators,) * 2
    modeval_s = rt.open_input(stream_name(conf, "modeval"), (n,), np.float32)
    dmmodes_s = rt.open_or_create(stream_name(conf, "dmmodes"), (n, *dmshape), np.float32)
    dm = rt.open_or_create(dm_channel(conf, 1), dmshape, np.float32)
    dmo = DMWatch(rt.open_or_create(dm_output(conf), dmshape, np.float32))  # is the DM moving?
    cmd_s = _open_state(rt, stream_name(conf, "modecmd"), n)
    reader = streams.Reader(modeval_s)

    p = rt.params.values()
    version = rt.params.version
    integ = LeakyIntegrator(n, divergence=p.divergence_rad)
    state = np.zeros(n, np.float32)
    cmd_s.read_into(state)  # take up where the last run left the DM
    integ.cmd[:] = state if np.isfinite(state).all() else 0.0
    modeval = np.zeros(n, np.float32)
    dmmodes = np.zeros((n, *dmshape), np.float32)
    dmmap = np.zeros(dmshape, np.float32)
    dmmodes_s.read_into(dmmodes)
    dmmodes_cnt = dmmodes_s.cnt
    trips = 0
    _warmup(n, dmshape)

    held_why = ""  # why the command is held (the DM stopped updating); "" when it is not

    def loop_state():
        return "held" if held_why else "running" if p.loop else "open"

    def on_params():  # a parameter set: re-read the block, apply the one-shot zero
        nonlocal p
        p = rt.params.values()
        integ.divergence = p.divergence_rad
        if p.zero:
            integ.zero()
            rt.params.set_internal("zero", False)
        rt.status.set_state(loop_state(), held_why)
        return p

    holds, quiet_until, unlogged = 0, 0.0, 0

    def on_held(now_held: bool, frames: int):  # the DM stopped (or resumed) updating
        nonlocal held_why, holds, quiet_until, unlogged
        held_why = f"{dmo.name} not updated for {frames} frames (dmcomb down?): command held" if now_held else ""
        rt.status.set_state(loop_state(), held_why)
        if now_held:
            holds += 1
            rt.status.set_extra("dm_holds", holds)
            now = time.monotonic()
            if now >= quiet_until:  # a host stall can hold for a few ms: one line per 10 s at most
                more = f" ({unlogged} shorter holds since the last line)" if unlogged else ""
                rt.log.warning(held_why + more)
                quiet_until, unlogged = now + 10.0, 0
            else:
                unlogged += 1
        elif not unlogged:
            rt.log.info("%s updating again: command released", dmo.name)

    def watchdog(verdict):  # a refused step: open the loop and say why
        nonlocal trips, p
        trips += 1
        why = ("non-finite measurement or DM map" if verdict == "nonfinite"
               else f"command RMS beyond {p.divergence_rad} rad")
        if verdict == "diverged":
            integ.zero()  # a diverged command is no shape to hold on the DM
            integ.hold(dmmodes, p.stroke_um, dmmap)
        rt.params.set_internal("loop", False)
        p = rt.params.values()
        rt.status.set_state("open", f"watchdog: {verdict}: {why}")
        rt.status.set_extra("watchdog_trips", trips)
        rt.log.error("watchdog opened the loop: %s", why)

    def on_watchdog_fast(verdict, stamp, t0, missed):  # the compiled loop hands the frame back
        watchdog(verdict)
        cmd_s.write(integ.cmd, source_cnt=stamp[2], source_time_ns=stamp[3])
        dm.write(dmmap, source_cnt=stamp[2], source_time_ns=stamp[3])
        rt.status.tick(time.monotonic_ns() - t0, missed=missed)
        rt.status.set_extra("residual_rms", float(np.sqrt(np.dot(modeval, modeval) / n)))

    if conf.loop.fast_path:  # the same loop, compiled (rtc/fast/ctrl.py)
        from rtc.fast import ctrl as fast

        fast.run(rt, reader, modeval_s, dmmodes_s, cmd_s, dm, dmo, integ, modeval, dmmodes, dmmap, on_params,
                 on_watchdog_fast, on_held)
    else:
        rt.running_now()
        rt.status.set_state(loop_state(), "")
    pnew = True  # stamp the next frame as the first of this parameter version
    dmo_fw, still = dmo.cnt, 0
    while rt.alive:
        res = reader.wait(0.2)
        if res.status != streams.OK:  # input missing: hold the last command, say so
            rt.input_gap(reader, res)
            continue
        rt.input_back(loop_state())
        t0 = time.monotonic_ns()
        if rt.params.version != version:
            version = rt.params.version
            on_params()
            pnew = True
        if dmmodes_s.cnt != dmmodes_cnt:  # new control modes: taken between frames
            dmmodes_cnt = dmmodes_s.cnt
            dmmodes_s.read_into(dmmodes)
        stamp = modeval_s.read_into(modeval)
        if pnew:
            pnew = False
            rt.status.set_extra("param_version", version)
            rt.status.set_extra("param_frame", stamp.source_cnt)
            rt.status.set_extra("param_ns", t0)
        if held_why and dmo.follow():  # the DM stream was re-created: watch the new one
            dmo_fw = dmo.cnt
        fw = dmo.cnt
        dmo_fw, still = (fw, 0) if fw != dmo_fw else (dmo_fw, still + 1)
        if (still >= p.dm_stall_frames) != bool(held_why):
            on_held(not held_why, still)
        if p.loop and not held_why:
            verdict = integ.step(modeval, p.gain, p.leak, p.mode_gain, p.mode_leak, dmmodes, p.stroke_um, dmmap)
            if verdict in ("nonfinite", "diverged"):
                watchdog(verdict)
                version = rt.params.version
                pnew = True
        else:
            integ.hold(dmmodes, p.stroke_um, dmmap)
        cmd_s.write(integ.cmd, source_cnt=stamp.source_cnt, source_time_ns=stamp.source_time_ns)
        dm.write(dmmap, source_cnt=stamp.source_cnt, source_time_ns=stamp.source_time_ns)
        rt.status.tick(time.monotonic_ns() - t0, missed=res.missed)
        rt.status.set_extra("residual_rms", float(np.sqrt(np.dot(modeval, modeval) / n)))
    reader.close()
    cmd_s.close()
    dm.close()
    dmo.close()
    rt.close()
    return 0


class DMWatch:
    """The DM output, watched (never read): has it been rewritten since the last frame?"""

    def __init__(self, stream: streams.Stream):
        self.stream = stream

    @property
    def name(self) -> str:
        return self.stream.name

    @property
    def cnt(self) -> int:
        return self.stream.cnt

    def follow(self) -> bool:
        """Re-open the stream if its segment was re-created; True if it did."""
        if not self.stream.obsolete:
            return False
        try:
            new = streams.open(self.stream.name, shape=self.stream.shape, dtype=self.stream.dtype)
        except streams.StreamError:  # not back yet: retry later
            return False
        self.stream.close()
        self.stream = new
        return True

    def close(self) -> None:
        self.stream.close()


def _warmup(n: int, dmshape) -> None:
    """Compile the integrator kernels before joining the loop."""
    w = LeakyIntegrator(n)
    out = np.zeros(dmshape, np.float32)
    ones = np.ones(n)
    w.step(np.zeros(n, np.float32), 0.1, 0.99, ones, ones, np.zeros((n, *dmshape), np.float32), 1.0, out)
    w.hold(np.zeros((n, *dmshape), np.float32), 1.0, out)


def _open_state(rt: RTProcess, name: str, n: int) -> streams.Stream:
    """The integrator-state stream: kept across restarts if its shape still fits."""
    try:
        old = streams.open(name, shape=(n,), dtype=np.float32)
        state = old.read().data
        old.close()
    except streams.StreamError:
        state = np.zeros(n, np.float32)
    s = streams.create(name, (n,), np.float32, history=rt.history(name))
    s.write(state)
    return s


if __name__ == "__main__":
    raise SystemExit(run_main(main, "ctrl"))
