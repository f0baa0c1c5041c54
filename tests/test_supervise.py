"""The supervisor (loop.supervise): a real loop, kill -9 of RT processes, restarted by itself, counted and logged."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
from looptools import RT_PROCS, process_gone, running_loop, status, wait_for, wait_heard

import streams
from processes import supervise
from rtc.params import ParamBlock, ParamError
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _snap(conf, proc):
    """``proc``'s status, or None while it has none (killed and cleaned, its successor not yet up)."""
    try:
        return status(conf, proc)
    except ParamError:
        return None


def _replaced(conf, proc, old_pid):
    s = _snap(conf, proc)
    return s if s and s["pid"] != old_pid and s["alive"] and s["loop_count"] > 0 else None


def test_a_killed_process_is_restarted_by_the_supervisor_counted_logged_and_the_dm_held(tmp_path):
    with running_loop(tmp_path, procs=(*RT_PROCS, "supervise"), overrides={"loop.supervise": True}) as conf:
        dm = streams.open(dm_output(conf))
        for proc in ("mvm", "dmcomb"):
            old = _snap(conf, proc)["pid"]
            os.kill(old, signal.SIGKILL)
            new = wait_for(lambda proc=proc, old=old: _replaced(conf, proc, old), 90, f"a new {proc} processing frames")
            assert new["pid"] != old
            assert np.isfinite(dm.read().data).all()
        sup = wait_for(lambda: (s := _snap(conf, "supervise")) and s["extra"]["restarts"] >= 2 and s, 10,
                       "the supervisor's count")
        assert sup["extra"]["restarts"] == 2
        assert sup["extra"]["restarts_mvm"] == 1 and sup["extra"]["restarts_dmcomb"] == 1
        assert sup["extra"]["failed_restarts"] == 0 and 0 < sup["extra"]["last_restart_s"] < 90
        # while dmcomb was away ctrl held its command (the DM did not update for more than 10 frames)
        assert wait_for(lambda: _snap(conf, "ctrl")["extra"]["dm_holds"] >= 1, 10, "ctrl's hold count")
        log = (Path(conf.loop.run_dir) / "logs" / "supervise.log").read_text()
        assert "mvm (pid" in log and "restarted mvm" in log and "restarted dmcomb" in log
        # a restart by hand is a clean stop: not a crash, not counted
        runctl.restart(conf, ("wfsproc",))
        wait_heard(conf, ("supervise",))  # two beats: a whole look at the processes after the restart
        wait_heard(conf, ("supervise",))
        assert _snap(conf, "supervise")["extra"]["restarts"] == 2
        supervisor = _snap(conf, "supervise")["pid"]
        dm.close()
    # stop took the supervisor down with the loop: nothing restarted behind it
    assert process_gone(supervisor)
    assert runctl.loop_pids(conf) == {}
    assert not [f for f in os.listdir("/dev/shm") if f.startswith(conf.loop.name + ".")]


def test_processes_found_dead_together_are_restarted_together(tmp_path):
    with running_loop(tmp_path, procs=(*RT_PROCS, "supervise"), overrides={"loop.supervise": True}) as conf:
        sup = ParamBlock.open(conf.loop.name, "supervise")
        sup.set("on", False)  # watch only, until all three are dead
        wait_heard(conf, ("supervise",))  # a beat after the set: no look in flight still acts on "on"
        victims = ("wfsproc", "mvm", "ctrl")
        old = {p: _snap(conf, p)["pid"] for p in victims}
        for pid in old.values():
            os.kill(pid, signal.SIGKILL)
        wait_for(lambda: all(supervise.crashed(conf.loop.name, p) for p in victims), 30, "all three dead")
        sup.set("on", True)
        for p in victims:
            wait_for(lambda p=p: _replaced(conf, p, old[p]), 120, f"a new {p}")
        s = wait_for(lambda: (s := _snap(conf, "supervise")) and s["extra"]["restarts"] >= 3 and s, 10, "the count")
        assert s["extra"]["restarts"] == 3 and s["extra"]["failed_restarts"] == 0
        path = Path(conf.loop.run_dir) / "logs" / "supervise.log"
        together = lambda: [ln for ln in path.read_text().splitlines()  # noqa: E731
                            if "restarted" in ln and all(f"{p} (pid" in ln for p in victims)]
        wait_for(together, 30, "one 'restarted' line naming all three in supervise.log")  # logged after the count
        assert "restarting them together" in path.read_text()
        sup.close()
    assert not [e for e in os.listdir("/dev/shm") if any(e.startswith(f"sem.plwfs.r.{pid}.") for pid in old.values())]
