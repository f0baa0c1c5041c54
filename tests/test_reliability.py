"""Faults in a running, closed loop: killed processes, bad values upstream, stale state.

A killed process gets its own private loop (tests/looptools.py); the bad values (a NaN control
matrix, a diverging gain, a wild or NaN channel, a NaN dark) share one, each test starting from
it reset and closed again (`faulted`). Nothing is left behind.
"""

import os
import signal
import time

import numpy as np
import pytest
from looptools import RT_PROCS, ClosedLoop, make_conf, running_loop, wait_for, wait_heard, wait_processed

import streams
from rtc.calib.products import Calibration, load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.errors import CalibrationError
from rtc.ops.smoke import leftovers
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, stream_name
from streams.liveness import pid_alive

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]

CHAIN = ("camsim", "wfsproc", "mvm", "ctrl")  # each feeds the next


def _state(conf, proc):
    return StatusBlock.open(conf.loop.name, proc).snapshot()


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["camsim", "wfsproc", "mvm", "ctrl", "dmcomb"])
def test_a_killed_process_restarts_and_the_loop_closes_again(tmp_path, victim):
    with running_loop(tmp_path) as conf:
        loop = ClosedLoop(conf)
        held = streams.open(dm_channel(conf, 1))
        before = held.read().data
        pid = runctl.loop_pids(conf)[victim]
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: victim not in runctl.loop_pids(conf), 30, f"{victim} to die")
        # downstream of the victim, each process says it is starved (within its input timeout);
        # the DM stopped answering: ctrl holds its command and says why
        starved = list(CHAIN[CHAIN.index(victim) + 1:]) if victim in CHAIN else []
        for proc in starved:
            wait_for(lambda proc=proc: _state(conf, proc)["state"] == "waiting", 10, f"{proc} to say it waits")
        if victim == "dmcomb":
            wait_for(lambda: _state(conf, "ctrl")["state"] == "held", 10, "ctrl to hold its command")
            assert "dmcomb" in _state(conf, "ctrl")["reason"], _state(conf, "ctrl")
        # the others keep running, and the correction on the DM is held, not zeroed or jumped
        for proc in RT_PROCS:
            if proc != victim:
                assert _state(conf, proc)["alive"], f"{proc} died with {victim}"
        h1 = held.read().data
        wait_heard(conf, [p for p in RT_PROCS if p != victim])  # each has looked at its inputs again
        h2 = held.read().data
        assert np.abs(h1).max() > 0.5 * np.abs(before).max(), "the correction was zeroed"
        np.testing.assert_allclose(h1, before, atol=0.2 * np.abs(before).max())  # not jumped
        np.testing.assert_array_equal(h1, h2)  # nothing moves while a loop process is missing
        for proc in starved:  # and still starved
            snap = _state(conf, proc)
            assert snap["state"] == "waiting", (proc, snap["state"], snap["reason"])
        runctl.start(conf, (victim,))
        # ready is not yet running: ctrl says so when the restarted chain brings it frames again
        took = loop.wait_converged(30)
        wait_for(lambda: _state(conf, "ctrl")["state"] == "running", 30, "ctrl to run again")
        n0 = _state(conf, "ctrl")["loop_count"]
        wait_for(lambda: _state(conf, "ctrl")["loop_count"] > n0 + 100, 30, "ctrl to close 100 frames")
        print(f"{victim}: loop closed again {took:.2f} s after the restart was ready")
        assert loop.converged()
        held.close()
        loop.close()


@pytest.fixture(scope="module")
def value_loop(tmp_path_factory):
    """One loop for the bad-value tests (each leaves it to `faulted` to reset)."""
    with running_loop(tmp_path_factory.mktemp("values")) as conf:
        yield conf


@pytest.fixture
def faulted(value_loop):
    """The shared loop as a fresh one would be: open, integrator zeroed, the conf's gain and leak,
    channel 05 flat; then calibrated (dark, reference, matrices: a new generation), the tilt
    injected on channel 02 and closed (`ClosedLoop`)."""
    conf = value_loop
    ctrl = ParamBlock.open(conf.loop.name, "ctrl")
    ctrl.set("loop", False)
    ctrl.set("gain", conf.control.gain)
    ctrl.set("leak", conf.control.leak)
    ctrl.set("zero", True)
    wait_for(lambda: not ctrl.get("zero"), 10, "ctrl to zero its command")
    ctrl.close()
    with streams.open(dm_channel(conf, 5)) as c:  # the wild channel's test leaves it flat; a failed one may not
        c.write(np.zeros(c.shape, np.float32))
    loop = ClosedLoop(conf)
    yield conf, loop
    loop.close()


def test_a_control_matrix_full_of_nan_is_refused_and_the_loop_keeps_correcting(faulted):
    conf, loop = faulted
    good = synthetic_calibration(conf, loop.model)
    bad = Calibration(cmat=np.full_like(good.cmat, np.nan), dmmodes=good.dmmodes, meta={"kind": "synthetic"})
    updates = ParamBlock.open(conf.loop.name, "mvm").get("cmat_updates")
    with pytest.raises(CalibrationError, match="finite"):
        load_into_loop(conf, bad)  # refused whole: nothing written
    with streams.open(stream_name(conf, "cmat")) as cmat:  # written by hand: no generation, not taken
        cmat.write(np.full(cmat.shape, np.nan, np.float32))
    wait_processed(conf, "mvm", 100)  # mvm looks at its matrix stream every frame
    assert ParamBlock.open(conf.loop.name, "mvm").get("cmat_updates") == updates
    assert loop.converged() and np.isfinite(loop.dm.read().data).all()


def test_a_diverging_gain_opens_the_loop_and_the_dm_stays_within_the_stroke(faulted):
    conf, loop = faulted
    stroke = conf.optics.dm.stroke_um
    loop.ctrl.set("gain", 2.0)  # the largest allowed: far beyond stability with 2-3 frames of delay
    worst = 0.0
    deadline = time.monotonic() + 10
    while loop.ctrl.get("loop") and time.monotonic() < deadline:
        frame = loop.dm.read().data
        assert np.isfinite(frame).all()
        worst = max(worst, float(np.abs(frame).max()))
        time.sleep(0.002)
    assert not loop.ctrl.get("loop"), "the watchdog did not open the loop"
    snap = _state(conf, "ctrl")
    assert snap["state"] == "open" and "watchdog" in snap["reason"], snap
    assert worst <= stroke


def test_a_wild_or_nan_channel_never_reaches_the_dm(faulted):
    conf, loop = faulted
    stroke = conf.optics.dm.stroke_um
    wild = streams.open(dm_channel(conf, 5))
    wild.write(np.full(wild.shape, 1e6, np.float32))
    wait_processed(conf, "dmcomb", 20)  # dmcomb has summed the wild channel into the DM
    assert np.abs(loop.dm.read().data).max() <= stroke
    bad = np.zeros(wild.shape, np.float32)
    bad[10, 10] = np.nan
    wild.write(bad)
    dmcomb = StatusBlock.open(conf.loop.name, "dmcomb")
    wait_for(lambda: int(dmcomb.snapshot()["extra"].get("bad_channels", 0)) & (1 << 5), 5,
             "dmcomb to report channel 5")
    assert np.isfinite(loop.dm.read().data).all()
    wild.write(np.zeros(wild.shape, np.float32))
    loop.wait_converged(30)
    wild.close()


def test_a_nan_dark_gives_a_zero_signal_not_a_nan_dm(faulted):
    conf, loop = faulted
    dark = streams.open(stream_name(conf, "wfsdark"))
    dark.write(np.full(dark.shape, np.nan, np.float32))
    sig = streams.open(stream_name(conf, "wfssig"))
    wait_processed(conf, "wfsproc", 20)  # frames with the NaN dark taken off ...
    wait_processed(conf, "dmcomb", 20)   # ... and what the loop made of them on the DM
    assert np.isfinite(sig.read().data).all()
    assert np.isfinite(loop.dm.read().data).all()
    sig.close()
    dark.close()


def test_start_after_every_process_was_killed_cleans_up_and_runs(tmp_path):
    conf = make_conf(tmp_path)
    with running_loop(tmp_path, conf=conf):
        pids = runctl.loop_pids(conf)
        for pid in pids.values():
            os.kill(pid, signal.SIGKILL)
        # a dying process loses its command line before it is gone: wait on the pids themselves
        wait_for(lambda: not any(pid_alive(pid) for pid in pids.values()), 30, "every process to die")
        assert runctl.loop_streams(conf), "a crashed loop should have left its streams"
        runctl.start(conf, RT_PROCS)
        cam = StatusBlock.open(conf.loop.name, "camsim")
        n0 = cam.loop_count
        wait_for(lambda: cam.loop_count > n0 + 100, 10, "the restarted camera to run")
    assert leftovers(conf) == []


def test_two_loops_run_side_by_side_without_touching_each_other(tmp_path):
    a = make_conf(tmp_path / "a")
    b = make_conf(tmp_path / "b")
    assert a.loop.dm_index != b.loop.dm_index
    with running_loop(tmp_path, conf=a), running_loop(tmp_path, conf=b):
        assert set(runctl.loop_streams(a)).isdisjoint(runctl.loop_streams(b))
        runctl.stop(a, quiet=True)
        cam_b = StatusBlock.open(b.loop.name, "camsim")
        n0 = cam_b.loop_count
        wait_for(lambda: cam_b.loop_count > n0 + 100, 10, "loop b to keep running after a stopped")
        assert runctl.loop_streams(a) == []
    assert leftovers(a) == [] and leftovers(b) == []
