"""The running loop: start, close on a static aberration, stop, with real processes."""

import json
import subprocess
import sys

import numpy as np
import pytest
from looptools import RT_PROCS, inject_seen, make_conf, next_frames, running_loop, wait_for

import streams
from rtc import config, optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.control.inject import modal_surface
from rtc.errors import RTCError
from rtc.ops.smoke import leftovers
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]


def test_start_reports_every_process_running_and_stop_leaves_nothing(tmp_path):
    conf = make_conf(tmp_path)
    with running_loop(tmp_path, conf=conf):
        for proc in RT_PROCS:
            snap = StatusBlock.open(conf.loop.name, proc).snapshot()
            assert snap["alive"] and snap["state"] in ("running", "open"), (proc, snap)
        cam = StatusBlock.open(conf.loop.name, "camsim")
        n0 = cam.loop_count
        wait_for(lambda: cam.loop_count > n0 + 200, 10, "camsim to render 200 frames")
    assert leftovers(conf) == []


def test_starting_a_running_loop_is_refused(tmp_path):
    with running_loop(tmp_path) as conf:
        with pytest.raises(RTCError, match="already running"):
            runctl.start(conf, RT_PROCS)


def test_stop_on_a_loop_that_is_not_running_says_so_and_exits_0(tmp_path):
    conf = make_conf(tmp_path)
    out = subprocess.run([sys.executable, "-m", "rtc.runtime.runctl", "stop", "--conf", str(conf.path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "is not running" in out.stdout


def test_the_loop_corrects_a_static_tilt_to_the_leaky_integrator_fraction(tmp_path):
    with running_loop(tmp_path) as conf:
        model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, model))
        zern = optics.modes.zernike(model, 3)
        before = inject_seen(conf, model, 2, modal_surface(zern, {2: 0.2}, first_index=2))
        dm = streams.open(dm_output(conf))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        # 1 - l + g = 0.21 per frame: 1 s is ~200 e-foldings of the integrator
        wait_for(lambda: model.phase_rms(dm.read().data) < 0.1 * before, 10, "the loop to converge")
        residual = np.mean([model.phase_rms(f) for f in next_frames(dm, 20)])
        expected = (1 - conf.control.leak) / (1 - conf.control.leak + conf.control.gain)
        assert residual / before == pytest.approx(expected, abs=0.02)
        ctrl.set("loop", False)
        dm.close()
        ctrl.close()


@pytest.mark.slow
def test_smoke_script_closes_the_loop_and_prints_its_figures(tmp_path):
    """scripts/smoke.sh end to end: the physics and the clean stop are asserted here.

    Its timing checks (camera within 1% of the rate, missed frames under 0.5%) decide the
    script's own exit status and are printed, but this test does not assert them: on a shared
    machine they are measurements (house rule: no timed assertions in tests), and
    scripts/bench.sh is where speed is judged.
    """
    # CI's smoke loop is the default conf's, its 128-px pupil included (the other test loops run 64 px)
    conf = make_conf(tmp_path, overrides={"optics.pupil_samples": config.load().optics.pupil_samples})
    out = subprocess.run(["bash", "scripts/smoke.sh", "--conf", str(conf.path), "--seconds", "20"],
                         capture_output=True, text=True, timeout=240)
    print(out.stdout, out.stderr)
    res = json.loads((tmp_path / conf.loop.name / "smoke.json").read_text())
    assert res["checks"]["residual under 10%"], res["residual_fraction"]
    assert res["checks"]["nothing left behind"], res["leftovers"]
    assert res["frames"]["camsim"] > 0  # the loop ran (at what rate: a figure, printed above)
    timing_ok = res["checks"]["rate within 1%"] and res["checks"]["missed under 0.5%"]
    assert out.returncode == (0 if timing_ok else 1)  # the exit status follows every check
    assert "missed" in out.stdout and "residual" in out.stdout
