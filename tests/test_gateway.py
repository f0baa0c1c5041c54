"""The gateway process with a real stand-in loop process, over real zenoh sessions on loopback."""

import json
import signal

import numpy as np
import pytest
import zenoh
from looptools import wait_written
from test_gateway_support import env, helper_stderr, wait_for  # noqa: F401  (env is a fixture)

import streams
from rtc.gateway import Client, RefusedError
from rtc.gateway.session import client_config, open_session
from rtc.params import StatusBlock, list_processes

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(90)]


def _live_changes(sub) -> list[tuple[str, str]]:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append((str(s.key_expr).rsplit("/", 1)[1], "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE"))
    return out


def test_the_gateway_holds_a_token_for_each_live_process(env):
    env.start_standin("ctrl")
    env.start_standin("wfsproc")
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        wait_for(lambda: c.live() == ["ctrl", "gateway", "wfsproc"], 10, "the three tokens")  # a get may time out under load


def test_a_get_answers_the_record_from_the_process_block(env):
    env.start_standin()
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        rec = c.get("ctrl", "gain")
        assert {k: rec[k] for k in ("name", "value", "min", "max", "doc")} == {
            "name": "gain", "value": 0.2, "min": 0.0, "max": 2.0, "doc": "leaky-integrator gain"}
        assert [r["name"] for r in c.params("ctrl")] == ["gain", "leak", "loop", "mode_gain", "nmodes"]


def test_a_set_is_used_by_the_process_on_a_later_frame(env):
    env.start_standin(rate_hz=200)
    env.reconf(stream_specs=[{"name": "modeval", "mode": "batch", "batch": 10}])
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.subscribe_stream("modeval")
        before = StatusBlock.open(env.loop, "ctrl")
        frame_at_set = before.loop_count
        assert c.set("ctrl", "gain", 0.05)["value"] == 0.05
        # the stand-in writes [frame counter, gain in use] each frame: find the first frame using 0.05
        def first_new():
            s = sub.try_recv()
            while s is not None:
                _, frames = c.decode_stream(s)
                hit = frames[np.isclose(frames[:, 1], 0.05)]
                if len(hit):
                    return int(hit[0, 0])
                s = sub.try_recv()
            return None
        first = wait_for(first_new, 10, "a stream frame made with gain 0.05")
        assert first > frame_at_set
        assert before.snapshot()["extra"]["gain_used"] == pytest.approx(0.05)
        before.close()


@pytest.mark.parametrize("proc,name,value,match", [
    ("ctrl", "gain", 5.0, "out of range"),
    ("ctrl", "gain", "high", "string"),
    ("ctrl", "nmodes", 3, "read-only"),
    ("ctrl", "gian", 0.1, "no parameter 'gian'"),
    ("camsim", "gain", 0.1, "no process 'camsim'"),
])
def test_a_refused_set_leaves_the_running_process_unchanged(env, proc, name, value, match):
    env.start_standin()
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        before = c.params("ctrl")
        with pytest.raises(RefusedError, match=match):
            c.set(proc, name, value)
        assert c.params("ctrl") == before
        st = StatusBlock.open(env.loop, "ctrl")
        assert st.snapshot()["extra"]["gain_used"] == pytest.approx(0.2) and st.snapshot()["state"] == "running"
        st.close()


@pytest.mark.parametrize("payload", [b'{"value": NaN}', b'{"value": -Infinity}', b'{"value": 1e400}'])
def test_a_raw_non_finite_set_is_refused_with_an_error_reply(env, payload):
    env.start_standin()
    env.start_gateway()
    with open_session(client_config([env.endpoint])) as s:
        replies = list(s.get(f"rtc/{env.loop}/ctrl/set/gain", payload=payload, timeout=3.0))
        assert len(replies) == 1 and replies[0].ok is None
        assert "not finite" in json.loads(replies[0].err.payload.to_bytes())["error"]
        [r] = s.get(f"rtc/{env.loop}/ctrl/param/gain", timeout=3.0)
        assert json.loads(r.ok.payload.to_bytes())["value"] == 0.2


def test_telemetry_carries_the_status_of_each_process_with_rising_sequence_numbers(env):
    env.start_standin()
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.subscribe_telemetry("ctrl")
        msgs = [wait_for(lambda: c.recv_telemetry(sub, 0.5), 10, "ctrl telemetry") for _ in range(3)]
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    for key in ("state", "loop_count", "rate_hz", "iter_us_median", "iter_us_p99", "iter_us_max", "missed_frames"):
        assert key in msgs[-1]
    assert msgs[-1]["state"] == "running" and msgs[-1]["alive"] is True
    assert msgs[-1]["loop_count"] > msgs[0]["loop_count"]
    assert msgs[-1]["extra"]["residual_rms"] == pytest.approx(0.01 * 0.2)


def test_a_killed_process_loses_its_token(env):
    victim = env.start_standin("wfsproc")
    env.start_standin("ctrl")
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.live_subscriber()
        wait_for(lambda: ("wfsproc", "PUT") in _live_changes(sub), 10, "the wfsproc token")
        victim.send_signal(signal.SIGKILL)
        victim.wait(5)
        wait_for(lambda: ("wfsproc", "DELETE") in _live_changes(sub), 10, "the wfsproc token to go")
        wait_for(lambda: c.live() == ["ctrl", "gateway"], 10, "the two tokens left")  # a get may time out under load
        wait_for(lambda: c.status().get("wfsproc", {}).get("alive") is False, 10, "wfsproc shown dead")


def test_a_killed_gateway_leaves_the_loop_running_and_a_restarted_one_serves_again(env):
    env.start_standin()
    gw = env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        assert c.set("ctrl", "gain", 0.1)["value"] == 0.1
    st = StatusBlock.open(env.loop, "ctrl")
    gw.send_signal(signal.SIGKILL)
    gw.wait(5)
    n0 = st.loop_count
    wait_for(lambda: st.loop_count > n0 + 50, 10, "the stand-in to keep ticking")
    assert st.snapshot()["state"] == "running" and st.snapshot()["extra"]["gain_used"] == pytest.approx(0.1)
    st.close()
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        assert c.get("ctrl", "gain")["value"] == 0.1
        assert c.set("ctrl", "gain", 0.3)["value"] == 0.3
        wait_for(lambda: "ctrl" in c.live(), 10, "the ctrl token")


def test_a_stopped_gateway_withdraws_its_tokens_and_removes_its_block(env):
    env.start_standin()
    env.reconf(stream_specs=[{"name": "modeval", "mode": "batch", "batch": 10},
                             {"name": "wfssig", "mode": "decimate", "every": 5}])  # one live, one absent
    gw = env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        assert "gateway" in list_processes(env.loop)
        sub = c.live_subscriber()
        wait_for(lambda: ("ctrl", "PUT") in _live_changes(sub), 10, "the ctrl token")
        assert env.children.stop(gw) == 0, helper_stderr(gw)
        wait_for(lambda: ("ctrl", "DELETE") in _live_changes(sub), 10, "the ctrl token to go with the gateway")
    assert "gateway" not in list_processes(env.loop) and "ctrl" in list_processes(env.loop)


@pytest.mark.parametrize("history", [0, 1000])
def test_batched_stream_messages_hold_consecutive_frames_and_count_the_gaps(env, history):
    env.start_standin(rate_hz=500, history=history)
    env.reconf(stream_specs=[{"name": "modeval", "mode": "batch", "batch": 25}])
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.subscribe_stream("modeval")
        msgs = []

        def enough():
            while (s := sub.try_recv()) is not None:
                msgs.append(c.decode_stream(s))
            return len(msgs) >= 12
        wait_for(enough, 20, "12 stream messages")
    for (h0, _f0), (h1, _f1) in zip(msgs, msgs[1:]):
        assert h1["seq"] == h0["seq"] + 1
        assert h1["first_cnt"] == h0["first_cnt"] + h0["count"] + h1["gap"]
    for h, frames in msgs:
        assert h["name"] == "modeval" and h["stream"] == f"{env.loop}_modeval" and h["shape"] == [5]
        # the stand-in's payload is its own frame counter: data and header agree, frame by frame
        np.testing.assert_array_equal(frames[:, 0], h["first_cnt"] + np.arange(h["count"]))
        assert 1 <= h["count"] <= 25
    if history:  # read from the history: every frame, full batches, no gap
        assert all(h["gap"] == 0 and h["count"] == 25 for h, _ in msgs[1:])


def test_a_stream_is_read_and_published_only_while_someone_subscribes(env):
    env.start_standin(rate_hz=500, history=1000)
    env.reconf(stream_specs=[{"name": "modeval", "mode": "batch", "batch": 25}])
    env.start_gateway()

    def status() -> dict:
        return StatusBlock.open(env.loop, "gateway").snapshot()

    def sent() -> int:
        return status()["extra"]["stream_frames"]

    def ticks(n: int) -> None:  # n more status updates of the gateway (each one sets its extras)
        start = status()["loop_count"]
        wait_for(lambda: status()["loop_count"] >= start + n, 10, f"{n} status updates of the gateway")

    with Client(env.loop, [env.endpoint]) as c:
        wait_for(lambda: "ctrl" in c.live(), 10, "the stand-in's token")
        with streams.open(f"{env.loop}_modeval") as modeval:
            wait_written(modeval, 500)  # 500 frames written, nobody listening
        ticks(2)
        assert sent() == 0
        with Client(env.loop, [env.endpoint]) as listener:
            sub = listener.subscribe_stream("modeval")
            wait_for(lambda: sub.try_recv(), 10, "a message once subscribed")
            head = listener.decode_stream(sub.recv())[0]
            assert head["count"] == 25
            wait_for(lambda: sent() > 0, 30, "the gateway's count of frames sent (its status is sampled)")
        # the publisher sees the subscriber gone (within MATCH_EVERY_S of zenoh telling it) and stops
        wait_for(lambda: status()["extra"]["streams_watched"] == 0, 10, "the gateway to see nobody subscribes")
        ticks(2)  # a batch in flight when it stopped is counted by now
        before = sent()
        ticks(5)  # 0.5 s at the gateway's 10 Hz: 250 frames written meanwhile, none sent
        assert sent() == before


def test_a_decimated_stream_sends_one_frame_in_n(env):
    env.start_standin(rate_hz=500)
    env.reconf(stream_specs=[{"name": "modeval", "mode": "decimate", "every": 20}])
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.subscribe_stream("modeval")
        msgs = []

        def enough():
            while (s := sub.try_recv()) is not None:
                msgs.append(c.decode_stream(s))
            return len(msgs) >= 6
        wait_for(enough, 20, "6 decimated messages")
    cnts = [int(f[0, 0]) for _, f in msgs]
    assert all(h["count"] == 1 and h["first_cnt"] == n for (h, _), n in zip(msgs, cnts))
    slots = [n // 20 for n in cnts]
    # each message is the first frame the gateway read in its slot of 20 frames
    for (h, _), s0, s1 in zip(msgs[1:], slots, slots[1:]):
        assert s1 == s0 + 1 + h["gap"]


def test_a_second_gateway_on_a_taken_port_exits_with_a_clear_error(env):
    env.start_gateway()
    p = env.children.start("-m", "processes.gateway", "--conf", str(env.conf))
    assert p.wait(20) == 1
    err = p.stderr.read()
    assert "cannot open the gateway session" in err and "Address already in use" in err
    assert "Traceback" not in err


def test_a_recreated_batch_stream_is_republished_from_its_first_frame(env):
    p = env.start_standin(rate_hz=500, history=5000)  # 10 s: the gateway re-opens it well within
    env.reconf(stream_specs=[{"name": "modeval", "mode": "batch", "batch": 25}])
    env.start_gateway()
    with Client(env.loop, [env.endpoint]) as c:
        sub = c.subscribe_stream("modeval")
        msgs = []

        def take(n):
            def enough():
                while (s := sub.try_recv()) is not None:
                    msgs.append(c.decode_stream(s))
                return len(msgs) >= n
            return enough
        wait_for(take(3), 20, "3 stream messages")
        env.children.stop(p)  # the stand-in removes its stream on SIGTERM
        env.start_standin(rate_hz=500, history=5000)  # and a new one creates it again: counters from 1
        wait_for(lambda: take(len(msgs) + 1)() and any(
            h1["first_cnt"] < h0["first_cnt"] for (h0, _), (h1, _) in zip(msgs, msgs[1:])), 30,
            "a message of the re-created stream")
        wait_for(take(len(msgs) + 3), 20, "3 more messages")
    heads = [h for h, _ in msgs]
    k = next(i for i in range(1, len(heads)) if heads[i]["first_cnt"] < heads[i - 1]["first_cnt"])
    assert heads[k]["first_cnt"] == 1 and heads[k]["gap"] is None  # the new stream, from its first frame
    assert [h["seq"] for h in heads] == list(range(heads[0]["seq"], heads[0]["seq"] + len(heads)))
    new = np.concatenate([f[:, 0] for _, f in msgs[k:]])
    np.testing.assert_array_equal(new, np.arange(1, len(new) + 1))  # every frame of it, in order
