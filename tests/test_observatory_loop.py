"""What the observatory keeps, on a running loop with its gateway and logger: the flight recorder
takes every frame, a mark keeps the frames around it, the database holds the telemetry, who set
what and the starts with their provenance, and the interlock opens the loop on its frame and is
raised as an alarm, acknowledged, and counted."""

import json
import os
import signal
import threading

import numpy as np
import pytest
from looptools import RT_PROCS, TILT, ClosedLoop, make_conf, running_loop, wait_for

from rtc import optics
from rtc.cli import main
from rtc.control import integrator as ig
from rtc.control.inject import modal_surface, write_channel
from rtc.flight import reader
from rtc.flight.recorder import flight_dir
from rtc.gateway import Client, client_endpoint
from rtc.ops import record as rec
from rtc.params import StatusBlock
from rtc.telemetry.db import Database, database_url

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(400)]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("observatory")
    conf = make_conf(tmp, overrides={"logger.trigger_s": 0.5, "telemetry.sample_s": 0.0, "telemetry.batch_s": 0.2,
                                     "logger.flight_streams": ["wfssig", "modeval", "modecmd"],  # not GB in /tmp
                                     "logger.keep_gb": 0.5})
    with running_loop(tmp, conf=conf, procs=(*RT_PROCS, "gateway", "logger")):
        loop = ClosedLoop(conf)
        yield conf, loop
        loop.close()


def _db(conf):
    return Database(database_url(conf))


def _events(conf, *kinds):
    db = _db(conf)
    try:
        return db.events(kinds, 0, 4e9)
    finally:
        db.close()


def test_the_flight_recorder_takes_every_frame_of_the_loop_s_streams(bench):
    conf, _ = bench
    lg = StatusBlock.open(conf.loop.name, "logger")
    wait_for(lambda: lg.snapshot()["extra"]["flight_frames"] > 5000, 60, "the flight recorder to write frames")
    ex = lg.snapshot()["extra"]
    assert ex["flight_lost"] == 0 and ex["flight_paused"] == 0 and ex["flight_ratio"] > 1.0
    recs = reader.load(flight_dir(conf))
    sig = recs[f"{conf.loop.name}_wfssig"]
    assert len(sig) > 1000 and sig.gaps == 0
    assert sig.meta["provenance"]["conf_hash"] and sig.meta["provenance"]["commit"]


def test_a_mark_keeps_the_frames_around_it_as_a_recording(bench, capsys):
    conf, _ = bench
    kept = flight_dir(conf) / "kept"
    assert main(["mark", "test mark", "--conf", str(conf.path)]) == 0
    capsys.readouterr()
    done = lambda: kept.exists() and next((p for p in kept.iterdir() if p.name.endswith("test-mark")
                                           and not p.name.startswith(".")), None)  # renamed once whole
    folder = wait_for(done, 60, "the logger to keep the frames around the mark")
    sig = rec.load(folder)[f"{conf.loop.name}_wfssig"]
    span = (sig.write_time_ns[-1] - sig.write_time_ns[0]) * 1e-9
    assert 0.9 < span <= 1.0 and sig.gaps == 0
    assert json.loads((folder / "event.json").read_text())["text"] == "test mark"
    assert any(e["text"] == "test mark" for e in _events(conf, "mark"))


def test_the_database_keeps_telemetry_parameter_changes_with_their_login_and_process_starts(bench, capsys):
    conf, _ = bench
    with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=15.0) as c:
        c.set("ctrl", "gain", 0.15)
    change = wait_for(lambda: next((e for e in _events(conf, "param") if e["text"].startswith("ctrl.gain")), None),
                      30, "the change in the database")
    assert change["login"] == "local" and change["value"] == 0.15
    assert main(["history", "ctrl.gain", "--conf", str(conf.path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["value"][-1] == 0.15
    assert main(["history", "mvm.residual_rms", "--conf", str(conf.path), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["value"]) > 5
    cal = wait_for(lambda: next(iter(_events(conf, "calib")), None), 30, "the calibration load in the database")
    assert cal["generation"] >= 1 and cal["calibration"] == "synthetic"
    starts = {e["proc"]: e for e in _events(conf, "start")}
    assert set(RT_PROCS) <= set(starts) and {"commit", "conf_hash", "calibration_generation"} <= set(starts["ctrl"])


def test_the_interlock_opens_the_loop_on_its_frame_and_is_an_alarm_until_acknowledged(bench, capsys):
    conf, loop = bench
    ctrl = StatusBlock.open(conf.loop.name, "ctrl")
    peak = wait_for(lambda: ctrl.snapshot()["extra"]["dm_peak_frac"], 10, "ctrl to publish its DM peak")
    frames = 50  # the conf's rule: 50 ms at 1 kHz
    frac = min(1.5 * peak, 0.99)
    loop.ctrl.set("interlock_frames", frames)
    loop.ctrl.set("interlock_frac", frac)  # above the loop channel's peak now: the condition is false
    recorded: dict = {}
    go = threading.Event()

    def take():
        go.set()
        recorded.update(rec.record(conf, ["modecmd"], seconds=4.0))
    th = threading.Thread(target=take, daemon=True)
    th.start()
    go.wait(5)
    zern = optics.modes.zernike(loop.model, 1)
    write_channel(conf, 2, modal_surface(zern, {2: 3 * TILT}, first_index=2))  # the loop corrects it: the peak rises
    wait_for(lambda: "interlock" in ctrl.snapshot()["reason"], 30, "the interlock to open the loop")
    th.join(30)
    ex = ctrl.snapshot()["extra"]
    cmd = recorded[f"{conf.loop.name}_modecmd"]
    assert cmd.gaps == 0
    # the loop channel's peak, frame by frame, from the recorded command and the control modes
    out = np.zeros(loop.cal.dmmodes.shape[1:], np.float32)
    peaks = []
    for c in np.asarray(cmd.data, np.float64):
        ig.hold(c, loop.cal.dmmodes, conf.optics.dm.stroke_um, out)
        peaks.append(np.abs(out).max() / conf.optics.dm.stroke_um)
    at = np.asarray(peaks) >= frac
    moved = np.any(np.diff(np.asarray(cmd.data, np.float64), axis=0) != 0, axis=1)
    last = int(np.nonzero(moved)[0][-1]) + 1  # the row of the last frame whose command moved: the loop opened on it
    first = last - int(np.argmin(at[last::-1])) + 1  # where the condition's last run began
    print(f"interlock: condition true -> loop open on frame {last - first + 1} of the run (interlock_frames {frames})")
    assert last - first + 1 == frames and not moved[last:].any()
    assert ex["interlock_trips"] == 1
    alarm = wait_for(lambda: next((e for e in _events(conf, "alarm") if e["alarm"] == "dm_peak"), None), 30,
                     "the alarm in the database")
    assert alarm["priority"] == 1 and alarm["action"] == "open_loop" and alarm["proc"] == "ctrl"
    gw = StatusBlock.open(conf.loop.name, "gateway")
    assert gw.snapshot()["extra"]["alarms_raised"] >= 1
    assert main(["ack", "dm_peak", "--conf", str(conf.path)]) == 0
    ack = wait_for(lambda: next((e for e in _events(conf, "ack") if e["alarm"] == "dm_peak"), None), 30,
                   "the acknowledgement in the database")
    assert ack["login"]
    assert main(["ack", "no_such_rule", "--conf", str(conf.path)]) == 1
    write_channel(conf, 2, modal_surface(zern, {2: TILT}, first_index=2))
    loop.ctrl.set("interlock_frac", 0.0)


def test_a_process_death_is_an_event_in_the_database(bench):
    conf, _ = bench
    pid = StatusBlock.open(conf.loop.name, "logger").snapshot()["pid"]
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: any(e["proc"] == "logger" for e in _events(conf, "death")), 30, "the death in the database")
