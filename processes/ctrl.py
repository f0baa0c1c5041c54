"""ctrl: the control law (leaky integrator ``cmd = leak * cmd - gain * modeval``, LQG or predictor) onto the DM.

Per frame (compiled, `ctrl_loop`): wait for ``{loop}_modeval``, run the law (or hold the command
while the loop is open), write the command to ``{loop}_modecmd`` and the DM map (cmd x control
modes, clipped to the stroke) to the loop channel ``dm{NN}disp01``, both with the camera frame's
source stamp. The law (`rtc.control.laws`) is the parameter ``law`` (0 integrator, 1 lqg,
2 predictive; ``control.law`` at start), switched between frames without a jump: every law's
filters observe the pseudo-open loop on every frame, the integrator is incremental, and a switch
to lqg/predictive ramps over ``control.law_ramp_frames``. Their matrices come from the streams
``{loop}_lawlqg`` and ``{loop}_lawpred`` (`rtc.control.lawstreams`, written by ``rtc exp control``
or any re-fit), taken between frames like new control modes (started on lqg/predictive with empty
streams, ctrl first writes the conf's AR(1) model's, `rtc.control.lawstreams.conf_laws`); the
loop delay D they assume is `rtc.control.lawstreams.loop_delay`.

Calibration: new control modes are taken between frames when the loop's calibration generation
moves (``{loop}_calgen``, `rtc.calib.products.Follower`), into a second buffer, and used from the
first ``modeval`` frame that mvm tagged with that generation: every frame's command is made with
the control modes of the matrix that measured it. A frame tagged with a generation ctrl has not
taken yet makes it take that generation first.

Guards: non-finite measurements and a diverging command open the loop on that very frame (the
watchdog says why in the status block); nothing non-finite or beyond the stroke is ever written.
The interlock (the conf's ``open_loop`` alarm rule, `rtc.telemetry.alarms`; parameters
``interlock_frac``, ``interlock_frames``) opens the loop, on the frame, once the loop channel's
peak has stayed at or above that fraction of the stroke for that many frames (extras
``dm_peak_frac``, ``interlock_trips``).
On start ctrl takes up the command the last run left in ``modecmd``, so a restarted ctrl holds
the DM where it was. When the DM itself stops moving (``dm{NN}disp`` not rewritten for
``dm_stall_frames`` frames: dmcomb dead or stalled), the command is held, state ``held``, rather
than integrating a residual the DM no longer answers; it resumes when the DM does.

Status extras ``param_version``, ``param_frame`` and ``param_ns`` say which parameter-block
version ctrl runs with, the camera frame (source counter) of the first frame processed with it,
and when (CLOCK_MONOTONIC ns): the exact time from a set to its first use.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numba
import numpy as np

import streams
from rtc.calib.products import Follower
from rtc.config import controlled_modes
from rtc.control import integrator as ig
from rtc.control import laws, lawstreams
from rtc.fast import core
from rtc.fast.bind import fill_slots, slots, stand_in_drv, stand_in_in, stand_in_out
from rtc.fast.core import (
    C_CAL,
    C_STAMP,
    C_T0,
    C_USER,
    R_CALIB,
    R_DRY,
    R_EVENT,
    R_FRAME,
    R_PARAMS,
    R_WATCHDOG,
)
from rtc.fast.driver import Runner
from rtc.fast.prims import FW, TAG
from rtc.params import Param
from rtc.runtime.proc import RTProcess, dm_channel, dm_output, run_main, stream_name
from rtc.telemetry.alarms import interlock as alarm_interlock


def make_params(conf):
    """The parameter table; vector lengths and the stroke ceiling come from the conf."""
    n = controlled_modes(conf)
    stroke = conf.optics.dm.stroke_um
    frac, frames = alarm_interlock(conf.alarms, conf.loop.rate_hz)
    frames = max(frames, 1)
    return (
        Param("loop", False, doc="loop closed (true) or open: the command is held"),
        Param("gain", conf.control.gain, min=0.0, max=2.0, remote_max=0.5, doc="integrator gain"),
        Param("leak", conf.control.leak, min=0.0, max=1.0, doc="integrator leak (1 = pure integrator)"),
        Param("mode_gain", 1.0, min=0.0, max=10.0, remote_max=2.0, size=n, doc="per-mode gain multiplier"),
        Param("mode_leak", 1.0, min=0.0, max=1.0, size=n, doc="per-mode leak multiplier"),
        Param("zero", False, doc="true: zero the command once (reset to false by ctrl)"),
        Param("stroke_um", stroke, min=0.0, max=stroke, unit="um", doc="largest |surface| sent to the DM"),
        Param("divergence_rad", conf.control.divergence_rad, min=0.01, max=100.0, remote_max=5.0, unit="rad",
              doc="command RMS above which the watchdog opens the loop"),
        Param("dm_stall_frames", 10, min=1, max=1_000_000, remote_max=100, unit="frame",
              doc="frames without a new DM map (dmcomb down) after which the command is held"),
        Param("law", laws.law_id(conf.control.law), min=0, max=len(laws.LAWS) - 1,
              doc="control law: " + ", ".join(f"{i} {name}" for i, name in enumerate(laws.LAWS))),
        Param("interlock_frac", frac, min=0.0, max=1.0,
              doc="open the loop when the loop channel's peak |surface| / stroke_um stays at or above this for "
                  "interlock_frames frames (0: off; the conf's open_loop alarm rule)"),
        Param("interlock_frames", frames, min=1, max=1_000_000, unit="frame", doc="frames the interlock waits"),
    )


# the scalar parameters the compiled loop reads, rows of `make_params` (`fill_slots` refuses a name it lacks)
P = slots(("loop", "gain", "leak", "stroke_um", "divergence_rad", "dm_stall_frames", "interlock_frac",
           "interlock_frames"))
assert P.leak == P.gain + 1  # `work` hands the law pv[P.gain:P.gain + 2] as [gain, leak]
EXTRAS = ("watchdog_trips", "param_version", "param_frame", "param_ns", "dm_holds", "dm_peak_frac", "interlock_trips")
INTERLOCK = len(ig.STATUS)  # ctrl's own guard code beside the laws' (rtc.control.integrator.STATUS)
X = slots(EXTRAS)

# ctl words of ctrl's own
C_VERDICT = C_USER      # the integrator's code for the frame that tripped the watchdog
C_PNEW = C_USER + 1     # 1: the parameters were just (re)loaded; stamp the next frame in the extras
C_DMO_FW = C_USER + 2   # frames_written of dm{NN}disp at the last frame
C_DMO_STILL = C_USER + 3  # frames in a row with no new DM map
C_HELD = C_USER + 4     # 1: the command is held because the DM stopped updating
C_ACTIVE = C_USER + 5   # which of the two control-mode buffers is in use
C_GEN_USED = C_USER + 6   # the calibration generation of the modes in use
C_GEN_NEXT = C_USER + 7   # the generation taken into the other buffer, waiting for its first frame (-1: none)
C_GEN_ASKED = C_USER + 8  # the newest generation a frame asked ctrl to take
C_PEAK_RUN = C_USER + 9   # frames in a row with the DM peak at or above interlock_frac


class Work(NamedTuple):
    """ctrl's per-frame state, buffers and parameter values."""

    cmd: np.ndarray        # float64 (n,): the modal command (integrator state)
    trial: np.ndarray      # float64 (n,): scratch for a guarded step
    mode_gain: np.ndarray  # float64 (n,)
    mode_leak: np.ndarray  # float64 (n,)
    dmmodes: np.ndarray    # float32 (2, n, A, A): two buffers of control modes as DM surfaces, um per rad
    dmmap: np.ndarray      # float32 (A, A): the loop channel's map
    dmflat: np.ndarray     # float32 (A * A,): the same, flat (for the write)
    pv: np.ndarray         # float64 parameter values by `P`
    dmo: np.ndarray        # int64 header of dm{NN}disp: is the DM moving?
    law: laws.LawState     # the control law's state (shares cmd, mode_gain, mode_leak)


@numba.njit(nogil=True, cache=True)
def modes_for(ctl, tag):
    """Switch to the control modes of a frame of calibration generation ``tag``; 1 if ctrl must take it first.

    The modes in use stay for a frame of their generation (or an older one); the modes waiting in
    the other buffer are switched to by the first frame of their generation or a newer one; a
    generation newer than both is asked for once (R_CALIB before the frame is read).
    """
    if tag <= ctl[C_GEN_USED]:
        return 0
    if ctl[C_GEN_NEXT] >= 0 and tag >= ctl[C_GEN_NEXT]:
        ctl[C_ACTIVE] = 1 - ctl[C_ACTIVE]
        ctl[C_GEN_USED] = ctl[C_GEN_NEXT]
        ctl[C_GEN_NEXT] = -1
        return 0
    if tag > ctl[C_GEN_ASKED] and tag > ctl[C_GEN_NEXT]:  # newer than all ctrl has, and not asked yet
        ctl[C_GEN_ASKED] = tag
        return 1
    return 0


@numba.njit(nogil=True, cache=True)
def ctrl_step(w, modes, modeval, held):
    """One frame's command and DM map (control modes ``modes``); returns the guard's code
    (`rtc.control.integrator.STATUS`).

    Closed and not held: the law's guarded step (`rtc.control.laws.law_control_step`). A refused
    step (non-finite input, divergence) opens the loop here (``pv[P.loop] = 0``; Python confirms
    it in the block), and a diverged command is zeroed: no shape to hold. Open or held: the
    command is held while the law's filters keep observing.
    """
    pv = w.pv
    if pv[P.loop] != 0.0 and not held:
        code = laws.law_control_step(w.law, w.trial, modeval, modes, pv[P.stroke_um], pv[P.divergence_rad], w.dmmap)
        if code == ig.NONFINITE or code == ig.DIVERGED:
            pv[P.loop] = 0.0
            if code == ig.DIVERGED:
                w.cmd[:] = 0.0
                laws.law_amend(w.law)
                ig.hold(w.cmd, modes, pv[P.stroke_um], w.dmmap)
        return code
    laws.law_hold(w.law, modeval, modes, pv[P.stroke_um], w.dmmap)
    return ig.OK


@numba.njit(nogil=True, cache=True)
def interlock(ctl, ex, w, code):
    """The open_loop alarm rule, on the frame: the loop channel's peak over the stroke (into the
    extras), and the loop opened (``INTERLOCK``) once it has stayed at or above ``interlock_frac``
    for ``interlock_frames`` frames in a row. Otherwise `code` as it was."""
    pv = w.pv
    peak = 0.0
    for v in w.dmflat:
        peak = max(peak, abs(v))
    peak = peak / pv[P.stroke_um] if pv[P.stroke_um] > 0.0 else 0.0
    ex[X.dm_peak_frac] = peak
    if pv[P.interlock_frac] <= 0.0 or pv[P.loop] == 0.0 or peak < pv[P.interlock_frac]:
        ctl[C_PEAK_RUN] = 0
        return code
    ctl[C_PEAK_RUN] += 1
    if ctl[C_PEAK_RUN] < pv[P.interlock_frames]:
        return code
    ctl[C_PEAK_RUN] = 0
    pv[P.loop] = 0.0  # open from the next frame: the command is held where it is
    return INTERLOCK


@numba.njit(nogil=True, cache=True)
def dm_still(ctl, w):
    """Is the DM stalled? Counts frames without a new ``dm{NN}disp``; 1 once ``dm_stall_frames`` in a row."""
    fw = w.dmo[FW]  # has dmcomb turned our last map (or anyone's) into a DM frame since?
    if fw != ctl[C_DMO_FW]:
        ctl[C_DMO_FW] = fw
        ctl[C_DMO_STILL] = 0
    else:
        ctl[C_DMO_STILL] += 1
    return 1 if ctl[C_DMO_STILL] >= w.pv[P.dm_stall_frames] else 0


@numba.njit(nogil=True, cache=True)
def ctrl_loop(drv, inp, outs, cals, w):
    """Frames until Python must act; returns a `rtc.fast.core` code.

    R_WATCHDOG: this frame's step was refused and the loop opened (ctl[C_VERDICT] says why);
    R_EVENT: the DM stopped (or resumed) updating, ctl[C_HELD] says which. Both after the post.
    """
    ctl = drv.ctl
    if ctl[core.C_DRY] != 0:
        return R_DRY
    while True:
        r = core.arrive(drv, inp, outs, cals)
        if r != R_FRAME:
            return r
        if modes_for(ctl, inp.hdr[TAG]):  # a frame of a calibration generation not taken yet
            return R_CALIB
        r = core.take(drv, inp)
        if r != R_FRAME:
            return r
        modes_for(ctl, ctl[C_STAMP + 4])  # the frame read (newer than the one peeked, rarely)
        if ctl[C_PNEW] != 0:  # the first frame processed with the parameters of version C_PVER
            ctl[C_PNEW] = 0
            drv.ex[X.param_version] = ctl[core.C_PVER]
            drv.ex[X.param_frame] = ctl[C_STAMP + 2]
            drv.ex[X.param_ns] = ctl[C_T0]
        held = dm_still(ctl, w)
        code = interlock(ctl, drv.ex, w, ctrl_step(w, w.dmmodes[ctl[C_ACTIVE]], inp.buf, held))
        core.post(drv, outs[0], w.cmd)
        core.post(drv, outs[1], w.dmflat)
        r = core.finish(drv)
        if code == ig.NONFINITE or code == ig.DIVERGED or code == INTERLOCK:
            ctl[C_VERDICT] = code
            return R_WATCHDOG
        if held != ctl[C_HELD]:
            ctl[C_HELD] = held
            return R_EVENT
        if r != R_FRAME:
            return r


def work(n: int, dmshape, dmo: np.ndarray, delay: int = 3, order: int = 12, law: str = "integrator",
         ramp: int = 50) -> Work:
    """ctrl's work bundle (the process and the warm-up build it here; `law_args` gives the law's from a conf).

    The law's gain and leak are a view of ``pv`` (one copy of each parameter), its command and
    per-mode multipliers are the bundle's own arrays.
    """
    z = np.zeros
    dmmap = z(dmshape, np.float32)
    cmd, mode_gain, mode_leak, pv = z(n), np.ones(n), np.ones(n), z(len(P))
    st = laws.make_law(n, delay, order=order, law=law, ramp=ramp, cmd=cmd, mode_gain=mode_gain, mode_leak=mode_leak)
    st = st._replace(fpar=pv[P.gain:P.gain + 2])  # [gain, leak], the order laws.F_GAIN, F_LEAK read
    return Work(cmd, z(n), mode_gain, mode_leak, z((2, n, *dmshape), np.float32), dmmap, dmmap.reshape(-1), pv, dmo,
                st)


def law_args(conf) -> tuple:
    """(delay, order, law, ramp) of `work` from a conf."""
    c = conf.control
    return lawstreams.loop_delay(conf)[0], c.predictor_order, c.law, c.law_ramp_frames


def warm(conf) -> None:
    """Compile `ctrl_loop` for ``conf`` on stand-in bundles (`rtc.fast.warm`)."""
    n, na = controlled_modes(conf), conf.optics.dm.actuators
    ctl = core.new_ctl(0.2, 0)
    ctl[core.C_DRY] = 1
    hdr = stand_in_in((1,), np.int64).hdr
    outs = (stand_in_out((n,), np.float32), stand_in_out((na * na,), np.float32))
    assert ctrl_loop(stand_in_drv(ctl, len(EXTRAS)), stand_in_in((n,), np.float32), outs, (hdr, hdr, hdr),
                     work(n, (na, na), hdr, *law_args(conf))) == R_DRY


class DMWatch:
    """The DM output, watched (never read): has it been rewritten since the last frame?"""

    def __init__(self, stream: streams.Stream):
        self.stream = stream

    @property
    def name(self) -> str:
        return self.stream.name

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


def main(argv=None) -> int:
    rt = RTProcess("ctrl", make_params, argv, extra=EXTRAS, description=__doc__.splitlines()[0])
    conf = rt.conf
    n = controlled_modes(conf)
    dmshape = (conf.optics.dm.actuators,) * 2
    modeval_s = rt.open_input(stream_name(conf, "modeval"), (n,), np.float32)
    dm = rt.open_or_create(dm_channel(conf, 1), dmshape, np.float32)
    dmo = DMWatch(rt.open_or_create(dm_output(conf), dmshape, np.float32))
    cmd_s = _open_state(rt, stream_name(conf, "modecmd"), n)
    order = conf.control.predictor_order
    lqg_s = rt.open_or_create(stream_name(conf, lawstreams.LQG_STREAM), (n, 6), np.float64)
    pred_s = rt.open_or_create(stream_name(conf, lawstreams.PRED_STREAM), (n, order, n), np.float64)
    run = Runner(rt, modeval_s, [cmd_s, dm])
    cal = Follower(conf, ("dmmodes",))
    law_streams = (lqg_s, pred_s)
    if conf.control.law != "integrator" and not (lqg_s.read().data.any() or pred_s.read().data.any()):
        lawstreams.publish(conf, *lawstreams.conf_laws(conf, n, lawstreams.loop_delay(conf)[0], order))
        rt.log.info("law %s: no identified matrices in %s/%s: the conf's AR(1) model's written there",
                    conf.control.law, lqg_s.name, pred_s.name)
    run.watch(cal.calgen, *law_streams)  # calgen first: `Runner.take_generation` keeps ctl[C_CAL] for it
    ctl = run.ctl
    w = work(n, dmshape, dmo.stream.header_words(), *law_args(conf))
    rt.log.info("law %s, loop delay D = %d frames (%s)", conf.control.law, *lawstreams.loop_delay(conf))
    taken = cmd_s.read().data  # take up where the last run left the DM
    laws.take_up(w.law, taken if np.isfinite(taken).all() else np.zeros(n))
    ctl[C_DMO_FW] = dmo.stream.cnt
    state = {"loop": False, "held_why": "", "watchdog_trips": 0, "interlock_trips": 0, "holds": 0, "quiet_until": 0.0, "unlogged": 0}

    def loop_state():
        return "held" if state["held_why"] else "running" if state["loop"] else "open"

    run.back_state = loop_state

    def load_params(announce: bool = True):  # a parameter set: re-read the block, apply the one-shot zero
        ctl[core.C_PVER] = rt.params.version  # version first: a set racing this read shows as a new version
        p = rt.params.values()
        fill_slots(w.pv, P, p)
        w.mode_gain[:] = p.mode_gain  # the law's arrays too; its gain and leak are w.pv's
        w.mode_leak[:] = p.mode_leak
        laws.set_law(w.law, laws.LAWS[int(p.law)])
        ctl[C_PNEW] = 1
        if p.zero:
            w.cmd[:] = 0.0
            rt.params.set_internal("zero", False)
        state["loop"] = bool(p.loop)
        if announce:
            rt.status.set_state(loop_state(), state["held_why"])

    lqg_rows, pred_coef = np.zeros((n, 6)), np.zeros((n, order, n))

    def load_modes(first: bool = False):  # a new generation: its control modes, into the buffer not in use
        slot = int(ctl[C_ACTIVE]) if first else 1 - int(ctl[C_ACTIVE])
        g = run.take_generation(cal, {"dmmodes": w.dmmodes[slot]})
        if g is None:
            return
        if first or g.gen <= ctl[C_GEN_USED]:
            ctl[C_GEN_USED] = g.gen
            ctl[C_GEN_NEXT] = -1
        else:  # used from the first frame mvm made with this generation's matrix
            ctl[C_GEN_NEXT] = g.gen

    def load_calib(first: bool = False):  # new control modes or law matrices: taken between frames
        if first or cal.moved() or ctl[C_GEN_ASKED] > ctl[C_GEN_NEXT]:
            load_modes(first)
        for i, s in enumerate(law_streams, 1):
            if ctl[C_CAL + i] == s.cnt:
                continue
            ctl[C_CAL + i] = s.cnt
            try:
                if s is lqg_s:
                    s.read_into(lqg_rows)
                    if s.cnt > 1 or lqg_rows.any():
                        laws.load_lqg(w.law, *lawstreams.unpack_lqg(lqg_rows))
                        rt.log.info("new LQG matrices (frame %d of %s)", s.cnt, s.name)
                else:
                    s.read_into(pred_coef)
                    if s.cnt > 1 or pred_coef.any():
                        laws.load_predictor(w.law, pred_coef)
                        rt.log.info("new predictor weights (frame %d of %s)", s.cnt, s.name)
            except ValueError as exc:  # not finite, wrong shape: keep the previous ones
                rt.log.error("%s refused: %s", s.name, exc)

    def watchdog():  # the loop opened on a refused step or by the interlock: say why, keep it open in the block
        code = int(ctl[C_VERDICT])
        verdict = ig.STATUS[code] if code < INTERLOCK else "interlock"
        key = "interlock_trips" if code == INTERLOCK else "watchdog_trips"
        state[key] += 1
        why = {"nonfinite": "non-finite measurement or DM map",
               "interlock": f"DM peak at or above {w.pv[P.interlock_frac]:.0%} of the stroke for "
                            f"{int(w.pv[P.interlock_frames])} frames (open_loop alarm rule)"}.get(
            verdict, f"command RMS beyond {w.pv[P.divergence_rad]} rad")
        rt.params.set_internal("loop", False)
        load_params(announce=False)  # our own set: no R_PARAMS for it, and the watchdog's reason stays
        rt.status.set_state("open", f"{'interlock' if code == INTERLOCK else 'watchdog'}: {verdict}: {why}")
        rt.status.set_extra(key, state[key])
        rt.log.error("%s opened the loop: %s", "interlock" if code == INTERLOCK else "watchdog", why)

    def on_held():  # the DM stopped (or resumed) updating
        now_held, frames = bool(ctl[C_HELD]), int(ctl[C_DMO_STILL])
        state["held_why"] = (f"{dmo.name} not updated for {frames} frames (dmcomb down?): command held"
                             if now_held else "")
        rt.status.set_state(loop_state(), state["held_why"])
        if now_held:
            state["holds"] += 1
            rt.status.set_extra("dm_holds", state["holds"])
            now = time.monotonic()
            if now >= state["quiet_until"]:  # a host stall can hold for a few ms: one line per 10 s at most
                more = f" ({state['unlogged']} shorter holds since the last line)" if state["unlogged"] else ""
                rt.log.warning(state["held_why"] + more)
                state["quiet_until"], state["unlogged"] = now + 10.0, 0
            else:
                state["unlogged"] += 1
        elif not state["unlogged"]:
            rt.log.info("%s updating again: command released", dmo.name)

    def follow_dm():  # while held: the DM stream may have been re-created: watch the new one
        nonlocal w
        if ctl[C_HELD] and dmo.follow():
            w = w._replace(dmo=dmo.stream.header_words())
            ctl[C_DMO_FW] = dmo.stream.cnt

    run.periodic.append(follow_dm)

    def args():
        return run.drv, run.inp, run.outs, run.cals, w

    ctl[C_GEN_NEXT] = -1
    load_calib(first=True)
    w.pv[:] = 0.0
    ctl[core.C_PVER] = rt.params.version
    run.compile(ctrl_loop, args())
    rt.running_now()
    load_params()  # and the state, "running" or "open"
    run.serve("ctrl", ctrl_loop, args, {R_PARAMS: load_params, R_CALIB: load_calib, R_WATCHDOG: watchdog,
                                        R_EVENT: on_held})
    w = None
    for s in (cmd_s, dm, dmo.stream, lqg_s, pred_s, modeval_s):
        s.close()
    cal.close()
    rt.close()
    return 0


def _open_state(rt: RTProcess, name: str, n: int) -> streams.Stream:
    """The integrator-state stream: kept across restarts if its shape still fits."""
    try:
        old = streams.open(name, shape=(n,), dtype=np.float32)
        state = old.read().data
        old.close()
    except streams.StreamError:
        state = np.zeros(n, np.float32)
    s = rt.create_output(name, (n,), np.float32)
    s.write(state)
    return s


if __name__ == "__main__":
    raise SystemExit(run_main(main, "ctrl"))
