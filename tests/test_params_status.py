"""Status blocks in one process: counters, iteration statistics, state, extras."""

import itertools
import json
import os
import struct
import time

import numpy as np
import pytest

from rtc.params import STATES, ParamError, StatusBlock, remove_blocks
from rtc.params.status import RING, frame_rate

_count = itertools.count()


@pytest.fixture
def loop():
    name = f"ts{os.getpid()}x{next(_count)}"
    yield name
    remove_blocks(name)
    assert not [e for e in os.listdir("/dev/shm") if e.startswith(name + ".")], "blocks left behind"


def test_a_new_block_is_starting_alive_and_has_no_iteration_statistics(loop):
    st = StatusBlock.create(loop, "ctrl", extra=("residual_rms",))
    snap = StatusBlock.open(loop, "ctrl").snapshot()
    assert snap["pid"] == os.getpid() and snap["alive"] is True
    assert snap["state"] == "starting" and snap["loop_count"] == 0 and snap["missed_frames"] == 0
    assert snap["iter_us_median"] is None and snap["rate_hz"] == 0.0
    assert snap["extra"] == {"residual_rms": 0.0}
    json.dumps(snap, allow_nan=False)
    st.close()


def test_ticks_count_frames_and_missed_frames_and_give_iteration_percentiles(loop):
    st = StatusBlock.create(loop, "mvm")
    iters_ns = np.arange(1, 201) * 1000  # 1..200 us
    for i, t in enumerate(iters_ns):
        st.tick(int(t), missed=1 if i % 50 == 0 else 0)
    snap = StatusBlock.open(loop, "mvm").snapshot()
    assert snap["loop_count"] == 200 and snap["missed_frames"] == 4
    assert snap["iter_us_median"] == pytest.approx(100.5)
    assert snap["iter_us_p99"] == pytest.approx(np.percentile(np.arange(1, 201), 99))
    assert snap["iter_us_max"] == 200.0
    assert snap["rate_hz"] > 0.0
    st.close()


def test_the_iteration_ring_keeps_only_the_last_1024_frames(loop):
    st = StatusBlock.create(loop, "mvm")
    for _ in range(RING):
        st.tick(10_000_000)  # 10 ms each: pushed out below
    for _ in range(RING):
        st.tick(5_000)
    snap = st.snapshot()
    assert snap["loop_count"] == 2 * RING
    assert snap["iter_us_max"] == 5.0 and snap["iter_us_median"] == 5.0
    st.close()


@pytest.mark.parametrize("state", STATES)
def test_state_and_reason_are_seen_by_a_reader(loop, state):
    st = StatusBlock.create(loop, "ctrl")
    st.set_state(state, f"because {state} é")
    snap = StatusBlock.open(loop, "ctrl").snapshot()
    assert (snap["state"], snap["reason"]) == (state, f"because {state} é")
    st.close()


def test_a_long_reason_is_truncated_not_refused(loop):
    st = StatusBlock.create(loop, "ctrl")
    st.set_state("error", "é" * 500)
    reason = st.snapshot()["reason"]
    assert 0 < len(reason.encode()) <= 240 and set(reason) == {"é"}
    st.close()


def test_an_unknown_state_or_extra_is_refused_by_name(loop):
    st = StatusBlock.create(loop, "ctrl", extra=("flux",))
    with pytest.raises(ParamError, match=rf"{loop}.ctrl: state 'closed' is not one of starting"):
        st.set_state("closed")
    with pytest.raises(ParamError, match="no extra 'rms' .*declared: flux"):
        st.set_extra("rms", 1.0)
    st.set_extra("flux", 1.5e5)
    assert st.snapshot()["extra"] == {"flux": 1.5e5}
    st.close()


def test_duplicate_extra_names_are_refused(loop):
    with pytest.raises(ParamError, match="distinct"):
        StatusBlock.create(loop, "ctrl", extra=("a", "a"))


def test_a_heartbeat_refreshes_the_age_without_counting_a_frame(loop):
    st = StatusBlock.create(loop, "ctrl")
    t0 = time.monotonic_ns()
    st.heartbeat()
    assert struct.unpack_from("<Q", st._mm, 56)[0] >= t0  # heartbeat_ns, offset 56
    assert st.snapshot()["loop_count"] == 0
    st.close()


S = 1_000_000_000  # ns


def test_the_rate_counts_ticks_of_the_last_second():
    now = 100 * S
    times = now - np.arange(1000) * (S // 500)  # 500 Hz for the last 2 s (ring not full)
    assert frame_rate(times, 1000, started_ns=0, now_ns=now) == pytest.approx(500.0, abs=1.0)


def test_the_rate_of_a_full_ring_faster_than_1024_hz_uses_the_ring_span():
    now = 100 * S
    times = now - np.arange(RING) * 100_000  # 10 kHz: the ring spans 0.1 s
    assert frame_rate(times, 50_000, started_ns=0, now_ns=now) == pytest.approx(1e4, rel=0.01)


def test_the_rate_of_a_young_block_counts_from_its_birth():
    now = 100 * S
    times = now - np.arange(50) * 1_000_000  # 50 ticks at 1 kHz, block born 50 ms ago
    assert frame_rate(times, 50, started_ns=now - 50_000_000, now_ns=now) == pytest.approx(1000.0, rel=0.03)


def test_the_rate_falls_to_zero_when_ticks_stop():
    now = 100 * S
    times = now - 2 * S - np.arange(RING) * 1_000_000  # last tick 2 s ago
    assert frame_rate(times, 10_000, started_ns=0, now_ns=now) == 0.0
    assert frame_rate(np.zeros(0, np.int64), 0, started_ns=0, now_ns=now) == 0.0


def test_remove_blocks_also_removes_what_a_crashed_creation_left(loop):
    leftover = f"/dev/shm/{loop}.ctrl.params.tmp12345"
    open(leftover, "wb").close()
    assert remove_blocks(loop) == [leftover]
    assert not os.path.exists(leftover)


def test_a_reused_pid_is_not_mistaken_for_the_owner(loop):
    st = StatusBlock.create(loop, "ctrl")
    assert st.snapshot()["alive"] is True
    start = struct.unpack_from("<Q", st._mm, 24)[0]  # owner start time, clock ticks since boot
    struct.pack_into("<Q", st._mm, 24, start + 1)  # same pid, another process's start time
    assert StatusBlock.open(loop, "ctrl").snapshot()["alive"] is False
    st.close()


def test_missed_frames_are_counted_since_running_and_over_the_last_ten_seconds(loop, monkeypatch):
    from rtc.params import status as S

    clock = {"t": 1_000_000_000_000}
    monkeypatch.setattr(S, "_now", lambda: clock["t"])
    st = StatusBlock.create(loop, "wfsproc")
    st.tick(1000, missed=235)  # start-up: frames missed before the process was running
    snap = st.snapshot()
    assert snap["missed_frames"] == 235 and snap["missed_running"] is None and snap["missed_10s"] is None
    st.set_state("running")
    for second in range(30):  # 3 missed in each of the first 20 s, none after
        for _ in range(10):
            clock["t"] += 100_000_000
            st.tick(1000, missed=1 if second < 20 and _ < 3 else 0)
    snap = StatusBlock.open(loop, "wfsproc").snapshot()
    assert snap["missed_frames"] == 235 + 60
    assert snap["missed_running"] == 60 and snap["running_s"] == pytest.approx(30.0)
    assert snap["missed_10s"] == 0 and 10.0 <= snap["missed_10s_span_s"] < 11.5
    for _ in range(50):  # 5 s more, 2 missed
        clock["t"] += 100_000_000
        st.tick(1000, missed=1 if _ in (7, 31) else 0)
    snap = StatusBlock.open(loop, "wfsproc").snapshot()
    assert snap["missed_10s"] == 2 and snap["missed_running"] == 62
    json.dumps(snap, allow_nan=False)
    st.close()


def test_a_young_process_reports_its_misses_since_running_as_the_recent_ones(loop):
    st = StatusBlock.create(loop, "mvm")
    st.set_state("running")
    st.tick(1000, missed=4)
    snap = st.snapshot()
    assert snap["missed_running"] == 4 and snap["missed_10s"] == 4 and snap["missed_10s_span_s"] < 5
    st.close()


def test_missed_since_takes_the_newest_sample_older_than_the_window():
    from rtc.params.status import missed_since

    s = np.array([[0, 0], [5, 3], [9, 4], [12, 10]], np.int64)
    assert missed_since(s, 11, 20, 10) == (7, 11e-9)  # ref: t=9, missed 4
    assert missed_since(s, 11, 13, 10) == (11, 13e-9)  # nothing old enough: the oldest
    assert missed_since(np.zeros((0, 2), np.int64), 5, 10, 10) == (None, 0.0)
    assert missed_since(s, 11, 40, 10, stale_ns=5) == (None, 0.0)  # newest sample 28 ns old: stale
