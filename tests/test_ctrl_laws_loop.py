"""ctrl's control laws on the real processes: identify from the integrator's telemetry, switch to LQG and
the predictor live, bumplessly, under the AR(1) disturbance; every law corrects and no guard trips."""

import numpy as np
import pytest
from looptools import RT_PROCS, make_conf, running_loop, wait_for, wait_logged, wait_processed

import streams
from rtc import optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.control import ident, laws, lawstreams
from rtc.exp.control import telemetry
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(900)]

D = 3


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("laws")
    conf = make_conf(tmp, overrides={"control.delay_frames": D, "control.predictor_order": 6,
                                     "control.law_ramp_frames": 20, "disturb.modes": 5,
                                     "disturb.tc_frames": 200.0, "disturb.amplitude_rad": 0.1,
                                     "logger.history": 5000})  # a loaded machine: records without gaps
    with running_loop(tmp, conf=conf, procs=RT_PROCS + ("disturb",)):
        model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, model))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        status = StatusBlock.open(conf.loop.name, "ctrl")
        yield conf, ctrl, status
        ctrl.set("loop", False)
        ctrl.close()
        status.close()


def _missed(conf) -> int:
    """Frames missed so far by the loop's processes (a chain late by a whole frame misses one)."""
    total = 0
    for proc in RT_PROCS:
        with StatusBlock.open(conf.loop.name, proc) as st:
            total += int(st.snapshot()["missed_frames"])
    return total


def _closed_from_zero(conf, ctrl) -> None:
    """Zero ctrl's command, close the loop and let it settle for a second of frames."""
    ctrl.set("zero", True)
    ctrl.set("loop", True)
    wait_for(lambda: not ctrl.get("zero"), 10, "ctrl to zero its command")
    wait_processed(conf, "ctrl", int(conf.loop.rate_hz))


def _rms(x):
    return float(np.sqrt(np.mean(x ** 2)))


def test_each_law_corrects_and_switches_without_a_jump(loop):
    conf, ctrl, status = loop
    trips = lambda: status.snapshot()["extra"].get("watchdog_trips", 0)  # noqa: E731
    y_open, _, _ = telemetry(conf, 2.0)
    ctrl.set("law", laws.law_id("integrator"))
    ctrl.set("gain", 0.3)
    _closed_from_zero(conf, ctrl)
    y, u, filled = telemetry(conf, 6.0)
    assert len(y) > 5000 and filled < 0.1 * len(y)
    rms = {"open": _rms(y_open), "integrator": _rms(y)}
    pol = ident.pseudo_open_loop(y, u, D)
    model = ident.fit_ar(pol, order=1)
    lawstreams.publish(conf, ident.lqg_gains(model, D)[:3], ident.fit_predictor(pol, D, 6))
    for what, short in (("LQG matrices", lawstreams.LQG_STREAM), ("predictor weights", lawstreams.PRED_STREAM)):
        with streams.open(stream_name(conf, short)) as s:  # ctrl takes them between frames and says so
            wait_logged(conf, "ctrl", f"new {what} (frame {s.cnt} of {s.name})")
    jumps, late_trips = {}, 0
    for law in ("lqg", "predictive", "integrator"):
        for attempt in range(3):
            missed0 = _missed(conf)
            before = telemetry(conf, 0.5)[1]
            steps = np.abs(np.diff(before, axis=0)).max()
            ctrl.set("law", laws.law_id(law))
            wait_processed(conf, "ctrl", 2)  # the law switched at ctrl's next frame
            y, u, _ = telemetry(conf, 3.0)
            if bool(ctrl.get("loop")):
                break
            # The laws are designed for a delay of D frames. A loaded machine (this test's loop
            # beside another test's, both real-time) can make the chain late, and the delay
            # longer, for a while; then the watchdog may open the loop. Only then is the switch
            # tried again, from the integrator; a law that opens a loop that kept time fails.
            late = _missed(conf) - missed0
            print(f"the loop opened under {law} (attempt {attempt + 1}); frames missed meanwhile: {late}")
            assert late > 0 and attempt < 2, f"the loop opened under {law} ({late} frames missed meanwhile)"
            late_trips += 1
            ctrl.set("law", laws.law_id("integrator"))
            _closed_from_zero(conf, ctrl)
        jumps[law] = (float(np.abs(np.diff(u[:200], axis=0)).max()), float(steps))
        rms[law] = _rms(y[200:])
    print("modeval RMS", rms, "switch jumps (max step, typical)", jumps)
    assert trips() == late_trips
    for law in ("integrator", "lqg", "predictive"):
        assert rms[law] < 0.5 * rms["open"], rms       # every law corrects the disturbance
    for law, (jump, typical) in jumps.items():
        assert jump < 5 * typical + 0.02, (law, jump, typical)   # no jump at the switch
