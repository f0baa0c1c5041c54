"""mvm's nonlinear reconstructor in the running loop: past the linear range, and the live switch."""

from __future__ import annotations

import numpy as np
import pytest
from looptools import inject_seen, next_frames, running_loop, status, wait_for, wait_processed

import streams
from rtc import optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.control.inject import modal_surface
from rtc.params import ParamBlock
from rtc.runtime.proc import dm_output

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]


def test_the_nonlinear_reconstructor_corrects_a_tilt_past_the_linear_range_and_switches_live(tmp_path):
    with running_loop(tmp_path) as conf:
        model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, model))
        zern = optics.modes.zernike(model, 5)
        inject = modal_surface(zern, {2: 1.6}, first_index=2)  # the linear loop loses tilt beyond +0.8
        before = inject_seen(conf, model, 2, inject)
        dm = streams.open(dm_output(conf))
        ctrl, mvm = ParamBlock.open(conf.loop.name, "ctrl"), ParamBlock.open(conf.loop.name, "mvm")
        try:
            assert mvm.set("reconstructor", 1) == 1
            ctrl.set("loop", True)
            expected = (1 - conf.control.leak) / (1 - conf.control.leak + conf.control.gain)
            wait_for(lambda: model.phase_rms(dm.read().data) < 2 * expected * before, 20,
                     "the nonlinear loop to correct 1.6 rad of tilt")
            residual = np.mean([model.phase_rms(f) for f in next_frames(dm, 20)])
            assert residual / before == pytest.approx(expected, abs=0.02)
            assert ctrl.get("loop")  # the watchdog never opened it
            # live switch to the linear reconstructor at the corrected point: no jump, the loop holds
            mvm.set("reconstructor", 0)
            samples = [model.phase_rms(f) for f in next_frames(dm, 400)]  # the switch and 0.4 s after it
            assert max(samples) < 2 * expected * before and ctrl.get("loop")
            # the same injection, closed from zero with the linear reconstructor: it is not corrected
            ctrl.set("loop", False)
            ctrl.set("zero", True)
            wait_for(lambda: model.phase_rms(dm.read().data) > 0.9 * before, 10, "the command to be zeroed")
            ctrl.set("loop", True)
            wait_processed(conf, "ctrl", 2000)  # 2 s of frames: the linear loop has had its chance
            tripped = status(conf, "ctrl")["extra"].get("watchdog_trips", 0) > 0
            assert tripped or model.phase_rms(dm.read().data) > 4 * expected * before
        finally:
            ctrl.set("loop", False)
            dm.close()
            ctrl.close()
            mvm.close()
