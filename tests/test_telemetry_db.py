"""rtc.telemetry: the database (SQLite, and a real PostgreSQL server), the batched store, the
journal, process lifecycle events, and the rtc history/audit/events/mark commands."""

import json
import os
import time

import pytest
from looptools import make_conf, wait_for
from pgtools import postgres

from rtc.cli import main
from rtc.cli.history import parse_time
from rtc.telemetry import journal
from rtc.telemetry.db import Database, Store, database_url, numeric_fields
from rtc.telemetry.lifecycle import Lifecycle


def _fill(db: Database, t0: float) -> None:
    db.write([("mvm.residual_rms", t0 + i, 0.1 * i) for i in range(10)] + [("ctrl.gain", t0 + 3.5, 0.4)],
             [{"time_unix": t0 + 2, "kind": "mark", "proc": "operator", "text": "seeing jumped", "login": "ann"},
              {"time_unix": t0 + 4, "kind": "param", "proc": "ctrl", "text": "ctrl.gain = 0.4", "login": "bob",
               "name": "gain", "value": 0.4}])


def _check_queries(db: Database, t0: float) -> None:
    assert db.history("mvm.residual_rms", t0 + 2, t0 + 4) == [(t0 + 2, 0.2), (t0 + 3, pytest.approx(0.3)), (t0 + 4, 0.4)]
    assert db.history("ctrl.gain", t0, t0 + 10) == [(t0 + 3.5, 0.4)]
    (p,) = db.events(("param",), t0, t0 + 10)
    assert p["login"] == "bob" and p["name"] == "gain" and p["value"] == 0.4
    assert [e["kind"] for e in db.events(("mark", "param"), t0, t0 + 10)] == ["mark", "param"]
    assert db.last_event_time() == t0 + 4
    assert db.retain(t0 + 5) == 5 + 1 + 2  # residual 0..4, the gain at 3.5, both events
    assert db.history("mvm.residual_rms", t0, t0 + 10)[0] == (t0 + 5, 0.5)


def test_sqlite_keeps_samples_and_events_and_answers_ranges(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 't.sqlite'}")
    _fill(db, 1e9)
    _check_queries(db, 1e9)
    db.close()


@pytest.mark.multiproc
@pytest.mark.timeout(300)
def test_postgresql_keeps_samples_and_events_and_answers_ranges():
    with postgres() as url:
        db = Database(url)
        _fill(db, 1e9)
        _check_queries(db, 1e9)
        db.close()


def test_a_bad_database_url_is_refused_with_what_is_allowed(tmp_path):
    from rtc.errors import RTCError

    with pytest.raises(RTCError, match=r"telemetry.database = 'mysql://x': expected '', sqlite:///PATH or postgresql"):
        Database("mysql://x")
    with pytest.raises(RTCError, match="cannot connect"):
        Database("postgresql://nobody@127.0.0.1:1/none")


def test_the_store_writes_in_batches_at_most_one_record_per_process_every_sample_s(tmp_path):
    conf = make_conf(tmp_path, overrides={"telemetry.batch_s": 0.05, "telemetry.sample_s": 1.0})
    store = Store(conf)
    t0 = time.time() - 10  # within telemetry.keep_days: retention (run at the first batch) keeps it
    for i in range(30):  # 3 s of 10 Hz telemetry from one process
        store.telemetry({"proc": "mvm", "time_unix": t0 + 0.1 * i, "loop_count": i, "alive": True,
                         "extra": {"residual_rms": 0.01 * i, "bad": float("nan")}})
    store.event({"time_unix": t0, "kind": "mark", "text": "m"})
    wait_for(lambda: store.batches >= 1 and store.q.empty(), 10, "the store to write")
    store.close()
    db = Database(database_url(conf))
    assert [v for _, v in db.history("mvm.loop_count", 0, 2e9)] == [0.0, 10.0, 20.0]
    assert db.history("mvm.bad", 0, 2e9) == [] and "mvm.alive" not in db.keys()
    assert db.events(("mark",), 0, 2e9)[0]["text"] == "m"


def test_a_store_whose_server_is_down_says_why_and_never_blocks_its_caller(tmp_path):
    conf = make_conf(tmp_path, overrides={"telemetry.batch_s": 0.05,
                                          "telemetry.database": "postgresql://nobody@127.0.0.1:1/none"})
    t0 = time.monotonic()
    store = Store(conf)
    for i in range(100):
        store.telemetry({"proc": f"p{i}", "time_unix": 1e9, "loop_count": i})
    assert time.monotonic() - t0 < 1.0  # queued, whatever the server does
    wait_for(lambda: "cannot connect" in store.error, 30, "the store to say why")
    store.close()


def test_numeric_fields_are_the_status_numbers_and_extras_of_a_record():
    msg = {"proc": "ctrl", "loop_count": 5, "missed_frames": 0, "state": "running", "alive": True,
           "extra": {"watchdog_trips": 1.0, "inf": float("inf")}, "latency_ms": None}
    assert numeric_fields(msg) == {"ctrl.loop_count": 5.0, "ctrl.missed_frames": 0.0, "ctrl.watchdog_trips": 1.0}


def test_the_journal_is_appended_by_several_writers_and_followed_by_a_tail(tmp_path):
    conf = make_conf(tmp_path)
    tail = journal.Tail(journal.journal_path(conf))
    pids = []
    for k in range(3):  # three processes append at once
        pid = os.fork()
        if pid == 0:
            for i in range(50):
                journal.append(conf, "mark", f"w{k} {i}")
            os._exit(0)
        pids.append(pid)
    for pid in pids:
        os.waitpid(pid, 0)
    got = tail.read()
    assert len(got) == 150 and {e["text"] for e in got} == {f"w{k} {i}" for k in range(3) for i in range(50)}
    with open(journal.journal_path(conf), "ab") as f:  # a writer that died mid-line
        f.write(b'{"time_unix": 1, "kind": "ma')
    assert tail.read() == []
    with pytest.raises(Exception, match="event kind 'nope' unknown"):
        journal.append(conf, "nope")


def test_lifecycle_says_restarts_deaths_and_stops():
    lc = Lifecycle()
    assert lc.update([("mvm", {"pid": 10, "alive": True}), ("ctrl", {"pid": 11, "alive": True})]) == []
    ev = lc.update([("mvm", {"pid": 12, "alive": True}), ("ctrl", {"pid": 11, "alive": False, "state": "running"})])
    assert [(e["kind"], e["proc"]) for e in ev] == [("restart", "mvm"), ("death", "ctrl")]
    assert lc.update([("mvm", {"pid": 12, "alive": True}), ("ctrl", {"pid": 11, "alive": False})]) == []  # said once
    assert [(e["kind"], e["proc"]) for e in lc.update([])] == [("stop", "mvm")]  # its block removed


def test_times_are_read_as_relative_unix_or_iso():
    assert parse_time("-2h", now=10_000.0) == parse_time("2h", now=10_000.0) == 10_000.0 - 7200
    assert parse_time("now", now=5.0) == 5.0 and parse_time("123.5") == 123.5
    assert abs(parse_time("2026-12-25T03:12") - time.mktime((2026, 12, 25, 3, 12, 0, 0, 0, -1))) < 1


def test_rtc_history_audit_events_and_mark_read_and_write_the_loop_s_database(tmp_path, capsys):
    conf = make_conf(tmp_path)
    db = Database(database_url(conf))
    now = time.time()
    _fill(db, now - 60)
    db.close()
    assert main(["history", "mvm.residual_rms", "--conf", str(conf.path), "--since", "59s", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["value"] == pytest.approx([0.2 + 0.1 * i for i in range(8)])  # t0+2 .. t0+9
    assert main(["audit", "--conf", str(conf.path), "--json"]) == 0
    (change,) = json.loads(capsys.readouterr().out)
    assert change["login"] == "bob" and change["text"] == "ctrl.gain = 0.4"
    assert main(["mark", "seeing jumped again", "--conf", str(conf.path)]) == 0
    capsys.readouterr()
    ev = journal.Tail(journal.journal_path(conf), from_start=True).read()
    assert ev[-1]["kind"] == "mark" and ev[-1]["text"] == "seeing jumped again"
    assert main(["events", "--conf", str(conf.path)]) == 0
    assert "seeing jumped" in capsys.readouterr().out
    assert main(["history", "mvm.residuals", "--conf", str(conf.path)]) == 1
    assert "did you mean mvm.residual_rms" in capsys.readouterr().err
    png = tmp_path / "h.png"
    assert main(["history", "mvm.residual_rms", "--conf", str(conf.path), "--plot", str(png)]) == 0
    assert png.stat().st_size > 1000
