"""Full-rate stream batches from the real loop: gap-free through a gateway stall, honest gaps past the history.

One loop republishes two streams in batches under the same gateway stall (SIGSTOP for
`STALL_S`, then SIGCONT): ``modeval`` with a history of 2000 frames (2 s at 1 kHz, more than the
stall) and ``modecmd`` with 300 (0.3 s, less). A client subscribed to both must get every
modeval frame counter from its first to its last, and, for modecmd, gaps in the messages that
add up to exactly the counters it did not receive, and are counted in the gateway's telemetry.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from looptools import RT_PROCS, running_loop, wait_for

import streams
from rtc.gateway import Client, client_endpoint
from rtc.params import StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]

STALL_S = 1.0  # s the gateway is stopped: between the two histories at 1 kHz
STREAMS = [{"name": "modeval", "mode": "batch", "batch": 100, "history": 2000},
           {"name": "modecmd", "mode": "batch", "batch": 100, "history": 300}]


def collect(c: Client, subs: dict, seconds: float, into: dict) -> None:
    """Decode every message the subscribers get during `seconds` into ``into[name]``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        got = False
        for name, sub in subs.items():
            while (s := sub.try_recv()) is not None:
                into[name].append(c.decode_stream(s))
                got = True
        if not got:
            time.sleep(0.01)


def counters(msgs) -> np.ndarray:
    """Every frame counter the messages carry, in arrival order (from the headers)."""
    return np.concatenate([h["first_cnt"] + np.arange(h["count"]) for h, _ in msgs])


@pytest.fixture(scope="module")
def stalled(tmp_path_factory):
    """Messages of both streams received across one gateway stall, and the gateway's own counts."""
    with running_loop(tmp_path_factory.mktemp("gwhist"), procs=(*RT_PROCS, "gateway"),
                      overrides={"zenoh.streams": STREAMS}) as conf:
        gw = runctl.loop_pids(conf)["gateway"]
        msgs = {"modeval": [], "modecmd": []}
        with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=5.0) as c:
            subs = {name: c.subscribe_stream(name, capacity=4096) for name in msgs}
            wait_for(lambda: (collect(c, subs, 0.1, msgs), all(len(m) >= 3 for m in msgs.values()))[1],
                     60, "three messages of each stream")
            before = StatusBlock.open(conf.loop.name, "gateway").snapshot()["extra"]["stream_gaps"]
            os.kill(gw, signal.SIGSTOP)
            try:
                time.sleep(STALL_S)
            finally:
                os.kill(gw, signal.SIGCONT)
            # the frames written up to the resume, then received: the whole stall is in the messages
            resumed = {}
            for name in msgs:
                with streams.open(stream_name(conf, name)) as s:
                    resumed[name] = s.cnt
            wait_for(lambda: (collect(c, subs, 0.1, msgs),
                              all(msgs[n] and counters(msgs[n])[-1] > k for n, k in resumed.items()))[1],
                     60, "the frames written during the stall")
            wait_for(lambda: StatusBlock.open(conf.loop.name, "gateway").snapshot()["extra"]["stream_gaps"] > before,
                     10, "the gateway's telemetry to count the gap")
            after = StatusBlock.open(conf.loop.name, "gateway").snapshot()["extra"]["stream_gaps"]
        yield msgs, after - before


def test_a_stall_shorter_than_the_history_loses_no_frame(stalled):
    msgs, _ = stalled
    m = msgs["modeval"]
    cnt = counters(m)
    assert cnt[-1] - cnt[0] > 1000 * STALL_S  # the stall is inside what was received
    np.testing.assert_array_equal(cnt, np.arange(cnt[0], cnt[-1] + 1))  # every counter, once, in order
    assert [h["seq"] for h, _ in m] == list(range(m[0][0]["seq"], m[0][0]["seq"] + len(m)))
    assert all(h["gap"] == 0 and h["count"] == 100 for h, _ in m[1:])
    frames = np.concatenate([f for _, f in m])
    assert frames.shape == (len(cnt), m[0][1].shape[1]) and np.all(np.isfinite(frames))


def test_a_stall_longer_than_the_history_reports_exactly_the_frames_lost(stalled):
    msgs, gateway_gaps = stalled
    m = msgs["modecmd"]
    cnt = counters(m)
    assert np.all(np.diff(cnt) > 0)  # in order, none twice
    missing = int(cnt[-1] - cnt[0] + 1 - len(cnt))
    gaps = sum(h["gap"] for h, _ in m[1:])
    assert gaps == missing > 0  # the stall, less the 300 frames the history kept
    for (h0, _), (h1, _) in zip(m, m[1:]):
        assert h1["first_cnt"] == h0["first_cnt"] + h0["count"] + h1["gap"]
    assert gateway_gaps >= gaps  # counted in its telemetry too (modeval lost none)
