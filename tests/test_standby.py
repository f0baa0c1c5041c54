"""Hot standbys (loop.standby): blocked with no CPU, they take over a killed process with its state."""

import os
import signal
from pathlib import Path

import pytest
from looptools import TILT, ClosedLoop, running_loop, wait_for

from rtc.ops import chaos
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl, standby

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]


def _all_standing(conf) -> bool:
    pids = runctl.loop_pids(conf)
    return all(f"{p}.standby" in pids and standby.is_ready(conf, p) for p in runctl.RT_PROCS)


def test_a_standby_takes_over_with_the_parameters_calibration_and_command_and_a_new_one_follows(tmp_path):
    procs = (*runctl.RT_PROCS, "supervise")
    with running_loop(tmp_path, procs=procs, overrides={"loop.standby": True}) as conf:
        loop = ClosedLoop(conf)
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("gain", 0.25)  # not the conf's: a take-over must keep it
        wait_for(lambda: _all_standing(conf), 600, "a ready standby beside every RT process")
        cost = chaos.standby_cost(conf, 2.0)
        print("standbys waiting:", {p: f"{c['rss_mib']:.0f} MiB, {c['cpu_s']:.2f} s CPU" for p, c in cost.items()})
        assert all(c["cpu_s"] <= 0.01 for c in cost.values()), cost  # blocked in poll: not one tick of CPU
        meter = chaos.SilenceMeter(conf)
        gen = chaos.generation_in_use(conf)
        for proc in ("ctrl", "mvm", "dmcomb"):
            spare = runctl.loop_pids(conf)[f"{proc}.standby"]
            old = runctl.loop_pids(conf)[proc]
            t0 = chaos.time.monotonic_ns()
            os.kill(old, signal.SIGKILL)
            new = wait_for(lambda proc=proc, old=old: chaos._recovered(conf, proc, old), 60, f"{proc} taken over")
            assert new == spare  # the standby, not a restart
            assert loop.residual() < 0.1 * TILT  # held and closed: no re-convergence from zero
            wait_for(lambda proc=proc: StatusBlock.open(conf.loop.name, proc).loop_count > 100, 30, "its frames")
            print(f"{proc}: DM silence {1e3 * meter.silence(t0, chaos.time.monotonic_ns()):.1f} ms")
            wait_for(lambda: _all_standing(conf), 600, f"a new standby of {proc}")
        assert ctrl.values().gain == 0.25 and ctrl.values().loop  # the parameters in force
        assert chaos.generation_in_use(conf) == gen  # the same calibration generation
        assert loop.residual() < 0.1 * TILT
        sup = StatusBlock.open(conf.loop.name, "supervise").snapshot()["extra"]
        assert sup["takeovers"] == 3 and sup["restarts"] == 0 and sup["standbys_started"] == 8
        meter.close()
        assert meter.nonfinite == 0 and meter.beyond == 0
        ctrl.close()
        loop.close()
    assert runctl.loop_pids(conf) == {}  # the standbys stopped with the loop
    log = (Path(conf.loop.run_dir) / "logs" / "supervise.log").read_text()
    assert "took over ctrl" in log and "took over mvm" in log and "took over dmcomb" in log
