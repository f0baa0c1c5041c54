"""Which loop owns a DM: from the loops' registration, never from who wrote a DM channel last.

An outside tool writing a DM channel (alive, released, dead) never blocks a start or a restart of
the loop that owns the DM; a second loop on the same DM is refused, naming the loop that owns it.
"""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from looptools import make_conf, next_line, running_loop, wait_for

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.params import StatusBlock
from rtc.runtime import owner, runctl
from rtc.runtime.proc import dm_channel

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(300)]
PROCS = ("dmcomb",)


def _outside_writer(conf, *extra) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "rtc.ops.dmwriter", "--conf", str(conf.path), "--um", "0.02",
                          *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=config.PROJECT_ROOT)
    msg = json.loads(next_line(p, 60) or "{}")
    assert msg.get("event") == "ready", msg
    return p


def _end(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    p.wait(10)


@pytest.mark.parametrize("writer", ["alive", "released", "dead"])
def test_an_outside_writer_of_a_dm_channel_never_blocks_a_restart_or_a_start(tmp_path, writer):
    conf = make_conf(tmp_path)
    with running_loop(tmp_path, procs=PROCS, conf=conf):
        p = _outside_writer(conf, *(["--release"] if writer == "released" else []))
        try:
            if writer == "dead":
                os.kill(p.pid, signal.SIGKILL)
                p.wait(10)
            old = runctl.loop_pids(conf)["dmcomb"]
            os.kill(old, signal.SIGKILL)
            wait_for(lambda: "dmcomb" not in runctl.loop_pids(conf), 10, "dmcomb to die")
            _, pids = runctl.restart(conf, PROCS)  # was refused: "DM NN is in use by another loop"
            assert pids["dmcomb"] != old
            wait_for(lambda: StatusBlock.open(conf.loop.name, "dmcomb").snapshot()["pid"] == pids["dmcomb"], 30,
                     "the new dmcomb's status")
            runctl.stop(conf, quiet=True)
            runctl.start(conf, PROCS, timeout=120)  # a whole start too
            with streams.open(dm_channel(conf, 5)) as ch:  # a live writer's offset is kept; a dead one's is cleaned
                assert np.allclose(ch.read().data, 0.0 if writer == "dead" else 0.02)
        finally:
            _end(p)


def test_a_second_loop_on_the_same_dm_is_refused_naming_the_loop_that_owns_it(tmp_path):
    a = make_conf(tmp_path / "a")
    b = make_conf(tmp_path / "b", overrides={"loop.dm_index": a.loop.dm_index})
    with running_loop(tmp_path, conf=a, procs=PROCS):
        with pytest.raises(RTCError, match=f"DM {a.loop.dm_index:02d} belongs to loop {a.loop.name} "):
            runctl.start(b, PROCS)
        assert runctl.loop_pids(b) == {}
        assert owner.read(a.loop.dm_index)["loop"] == a.loop.name  # b's refusal changed nothing
    assert owner.read(a.loop.dm_index) is None  # a's stop removed its registration
    with running_loop(tmp_path, conf=b, procs=PROCS):  # the DM is free now
        assert owner.read(b.loop.dm_index)["loop"] == b.loop.name


def test_a_registration_whose_processes_all_died_is_taken_over(tmp_path):
    conf = make_conf(tmp_path)
    gone = subprocess.Popen(["true"])
    gone.wait()
    owner.registration_path(conf.loop.dm_index).write_text(json.dumps(
        {"loop": "zz", "conf": "/nonexistent.yaml", "conf_hash": "0", "pids": {str(gone.pid): 1}}))
    try:
        with running_loop(tmp_path, conf=conf, procs=PROCS):
            assert owner.read(conf.loop.dm_index)["loop"] == conf.loop.name
    finally:
        owner.registration_path(conf.loop.dm_index).unlink(missing_ok=True)


def _sems(pid: int) -> list[str]:
    return [e for e in os.listdir("/dev/shm") if e.startswith(f"sem.plwfs.r.{pid}.")]


def test_stop_reclaims_the_reader_semaphores_of_killed_processes_and_checks_nothing_is_left(tmp_path):
    conf = make_conf(tmp_path)
    with running_loop(tmp_path, conf=conf, procs=("dmcomb", "camsim", "wfsproc")):
        pids = runctl.loop_pids(conf)
        dead = pids["wfsproc"]  # wfsproc waits on wfsim: it holds a reader semaphore
        assert wait_for(lambda: _sems(dead), 30, "wfsproc's reader semaphore")
        os.kill(dead, signal.SIGKILL)  # then its writer too, before it reclaims the slot,
        os.kill(pids["camsim"], signal.SIGKILL)
        wait_for(lambda: not {"wfsproc", "camsim"} & set(runctl.loop_pids(conf)), 10, "both to die")
        runctl.restart(conf, ("camsim",))  # and wfsim is re-created: the old slot table is gone
        out = subprocess.run([sys.executable, "-m", "rtc.runtime.runctl", "stop", "--conf", str(conf.path)],
                             capture_output=True, text=True, timeout=120, cwd=config.PROJECT_ROOT)
        assert out.returncode == 0, out.stderr
        assert "no segment or semaphore left (checked)" in out.stdout
        assert not _sems(dead)
        assert runctl.left_behind(conf, [dead]) == []
