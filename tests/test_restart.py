"""scripts/restart.sh after a kill -9, and scripts/status.sh piped, on a real loop."""

import os
import signal
import subprocess

import pytest
from looptools import RT_PROCS, running_loop, wait_for

from rtc import config
from rtc.params import StatusBlock
from rtc.runtime import runctl

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(600)]
SCRIPTS = config.PROJECT_ROOT / "scripts"


def test_restart_after_a_crash_names_the_dead_process_and_status_piped_is_the_plain_table(tmp_path):
    with running_loop(tmp_path, procs=RT_PROCS) as conf:
        old = runctl.loop_pids(conf)["mvm"]
        os.kill(old, signal.SIGKILL)
        wait_for(lambda: "mvm" not in runctl.loop_pids(conf), 10, "mvm to die")
        p = subprocess.run([str(SCRIPTS / "restart.sh"), "mvm", str(conf.path)], capture_output=True, text=True,
                           timeout=180)
        assert p.returncode == 0, p.stderr
        assert "not running" not in p.stdout and "restarted mvm" in p.stdout and "mvm had died" in p.stdout
        new = runctl.loop_pids(conf)["mvm"]
        assert new != old
        wait_for(lambda: StatusBlock.open(conf.loop.name, "mvm").loop_count > 10, 30, "the new mvm's frames")
        # a restart of a running process stops it first, and says so
        p = subprocess.run([str(SCRIPTS / "restart.sh"), "mvm", str(conf.path)], capture_output=True, text=True,
                           timeout=180)
        assert p.returncode == 0 and "had died" not in p.stdout and "restarted mvm" in p.stdout
        # scripts/status.sh | cat: the whole table, plain, one line per process
        p = subprocess.run(f"{SCRIPTS / 'status.sh'} {conf.path} | cat", shell=True, capture_output=True, text=True,
                           timeout=120)
        lines = p.stdout.splitlines()
        assert "\x1b[" not in p.stdout and "…" not in p.stdout
        assert lines[1].split()[:3] == ["process", "pid", "state"]
        assert [ln.split()[0] for ln in lines[2:]] == list(RT_PROCS)
        assert all(ln.split()[2] in runctl.READY_STATES for ln in lines[2:]), p.stdout
