"""The one status table (rtc.ops.statusview): fitted to 80 columns in a terminal, whole when piped."""

import json
import subprocess
import sys

from rtc.ops.statusview import COLUMNS, lines, render


def _records():
    """Status records as a running loop publishes them (one process dead, one with a long reason)."""
    base = {"alive": True, "state": "running", "reason": "", "rate_hz": 1000.2, "iter_us_median": 12.3,
            "iter_us_p99": 45.6, "iter_us_max": 300.0, "loop_count": 1234567, "missed_frames": 295,
            "missed_running": 60, "missed_10s": 0, "pid": 4123456}
    recs = {p: dict(base) for p in ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb", "gateway")}
    recs["ctrl"].update(state="held", reason="the DM (dm00disp) stopped updating: holding the command",
                        extra={"residual_rms": 0.0123, "watchdog_trips": 0.0, "param_version": 3.0,
                               "param_frame": 12345.0, "param_ns": 1.7e12, "dm_holds": 1.0})
    recs["dmcomb"]["extra"] = {"latency_us": 2710.0, "latency_us_median": 2702.5, "latency_us_p99": 2950.0,
                               "bad_channels": 0.0, "clipped": 0.0}
    recs["mvm"].update(alive=False, extra={"residual_rms": float("nan")})
    recs["camsim"]["extra"] = {"flux": 1.23e6, "late_us": 3.5}
    return recs


def test_at_80_columns_every_line_fits_and_no_cell_is_cut():
    out = lines(_records(), width=80, title="loop pl0 (conf/plwfs.yaml)  06:30:00")
    assert all(len(t) <= 80 for t, _ in out), [t for t, _ in out if len(t) > 80]
    text = "\n".join(t for t, _ in out)
    assert "…" not in text
    for word in ("camsim", "wfsproc", "dmcomb", "gateway", "running", "held", "DEAD", "missed 10s/run/all",
                 "0/60/295", "iter us med/p99", "12/46"):
        assert word in text, word
    # the notes wrap under their row, whole: the reason and every shown extra
    assert "holding the command" in text.replace("\n    ", " ") and "dm_holds=1" in text
    assert "latency_us_median=2702" in text.replace("\n    ", " ")
    # what is dropped first at 80 columns: the pid, never the missed frames
    assert out[1][0].split()[:2] == ["process", "state"] and "4123456" not in text


def test_a_dead_process_is_red_and_a_never_set_extra_is_a_dash():
    out = lines(_records(), width=80)
    dead = [(t, s) for t, s in out if t.startswith("mvm")]
    assert dead and dead[0][1] == "red" and "DEAD" in dead[0][0]
    assert "residual_rms=-" in render(_records(), None)


def test_piped_the_table_is_whole_one_line_per_process():
    text = render(_records(), None)
    rows = text.splitlines()
    assert len(rows) == 1 + 6
    assert rows[0].split()[:2] == ["process", "pid"] and rows[0].rstrip().endswith("notes")
    assert "4123456" in text and "1234567" in text and "2.70" in text  # pid, frames, e2e ms
    assert [r.split()[0] for r in rows[1:]] == ["dmcomb", "camsim", "wfsproc", "mvm", "ctrl", "gateway"]


def test_the_columns_that_are_never_dropped_fit_in_80():
    keep = [c[0] for c in COLUMNS if c[3] == 0]
    assert keep == ["process", "state", "Hz", "iter us med/p99", "missed 10s/run/all"]
    out = lines(_records(), width=60)
    assert all(h in out[0][0] for h in keep)


def test_status_sh_piped_prints_the_plain_table_and_json_when_asked(tmp_path):
    """scripts/status.sh | cat on a loop that is not running, and its --json (a real subprocess)."""
    from looptools import make_conf

    conf = make_conf(tmp_path)
    p = subprocess.run([sys.executable, "-m", "rtc.runtime.runctl", "status", "--conf", str(conf.path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "no process of this loop is running" in p.stdout and "\x1b[" not in p.stdout
    p = subprocess.run([sys.executable, "-m", "rtc.runtime.runctl", "status", "--conf", str(conf.path), "--json"],
                       capture_output=True, text=True, timeout=60)
    assert json.loads(p.stdout) == []
