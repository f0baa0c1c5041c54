"""Gateway pieces on their own: keys, settings, batching, the stream layout, telemetry, param answers."""

import itertools
import json
import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtc.config import STREAM_HISTORY_BATCHES, load, loads
from rtc.errors import ConfigError
from rtc.gateway import GatewayError, GatewaySettings, StreamSpec, client_endpoint, keys, streamcodec, telemetry
from rtc.gateway.batcher import Batcher
from rtc.gateway.paramquery import answer, parse_set_payload
from rtc.gateway.registry import Registry
from rtc.gateway.session import open_session, peer_config
from rtc.params import Param, ParamBlock, remove_blocks
from rtc.runtime.proc import stream_history

_count = itertools.count()
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- keys and settings
def test_keys_are_the_ones_of_the_design():
    assert keys.telemetry_key("pl0", "ctrl") == "rtc/pl0/ctrl/telemetry"
    assert keys.param_key("pl0", "ctrl", "gain") == "rtc/pl0/ctrl/param/gain"
    assert keys.param_key("pl0", "ctrl") == "rtc/pl0/ctrl/param/*"
    assert keys.liveliness_key("pl0", "ctrl") == "rtc/pl0/ctrl"
    assert keys.stream_key("pl0", "modeval") == "rtc/pl0/stream/modeval"


@pytest.mark.parametrize("bad", ["a/b", "", "x*", "g$", "sp ace"])
def test_a_key_chunk_with_reserved_characters_is_refused(bad):
    with pytest.raises(GatewayError, match="not a valid key chunk"):
        keys.param_key("pl0", "ctrl", bad)


def test_a_parameter_key_splits_into_loop_process_and_name():
    assert keys.split_param_key("rtc/pl0/ctrl/param/gain") == ("pl0", "ctrl", "gain")
    with pytest.raises(GatewayError, match="not a parameter key"):
        keys.split_param_key("rtc/pl0/ctrl/telemetry")


def test_settings_come_from_the_default_conf():
    s = GatewaySettings.from_conf(load())
    assert s.loop == "pl0" and s.listen == ("tcp/127.0.0.1:7447",) and s.connect == ()
    assert s.telemetry_hz == 10.0
    assert s.streams == (StreamSpec("modeval", "batch", 100), StreamSpec("wfssig", "decimate", 50),
                         StreamSpec("modecmd", "batch", 100))


def test_a_wildcard_listen_host_is_reached_on_loopback():
    assert client_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert client_endpoint("tcp/192.168.1.5:7000") == "tcp/192.168.1.5:7000"


@pytest.mark.parametrize("mode,size,match", [("sometimes", 3, "mode"), ("batch", 0, "size"), ("decimate", 2.5, "size")])
def test_a_bad_stream_spec_is_refused(mode, size, match):
    with pytest.raises(GatewayError, match=match):
        StreamSpec("modeval", mode, size)


def _streams_conf(entries):
    text = (ROOT / "conf" / "plwfs.yaml").read_text()
    data = yaml.safe_load(text)
    data["zenoh"]["streams"] = entries
    return loads(yaml.safe_dump(data, sort_keys=False), "test.yaml")


def test_a_batched_stream_gets_the_history_the_conf_asks_for_and_only_it():
    conf = load()
    assert stream_history(conf, "pl0_modeval") == 2000  # conf/plwfs.yaml: 2 s at 1 kHz
    assert stream_history(conf, "pl0_wfsim") == conf.logger.history  # not batched; the flight recorder's ring
    assert stream_history(conf, "pl0_psfim") == 0  # neither batched nor logged
    assert stream_history(conf, "pl0_modecmd") == 2000  # batched for the dashboard's strip charts
    # decimated (wfssig): only the logger's ring (logger.streams)
    assert stream_history(conf, "pl0_wfssig") == conf.logger.history
    conf = _streams_conf([{"name": "modecmd", "mode": "batch", "batch": 50},
                          {"name": "dm00disp", "mode": "batch", "batch": 10, "history": 0}])
    assert stream_history(conf, "pl0_modecmd") == 50 * STREAM_HISTORY_BATCHES  # the default
    assert stream_history(conf, "dm00disp") == conf.logger.history  # history 0 for the gateway; the flight recorder's
    assert stream_history(conf, "pl0_dm00disp") == 0


@pytest.mark.parametrize("entry,match", [
    ({"name": "modeval", "mode": "batch", "batch": 100, "history": -1}, "history = -1 frames"),
    ({"name": "modeval", "mode": "batch", "batch": 100, "history": 2.5}, "history = 2.5 frames"),
    ({"name": "wfssig", "mode": "decimate", "every": 10, "history": 100}, "unknown key 'history'"),
])
def test_a_bad_history_in_the_conf_is_refused_naming_it(entry, match):
    with pytest.raises(ConfigError, match=match):
        _streams_conf([entry])


# ---------------------------------------------------------------- stream messages
def _feed(b: Batcher, counts) -> list[tuple[dict, np.ndarray]]:
    out = []
    for c in counts:
        if not b.wants(c):
            continue
        b.row[...] = c  # payload = own frame counter, so the test checks data and counters together
        out += [streamcodec.decode(m) for m in b.push(c, 1000 * c, c - 3)]
    return out


def test_batches_hold_consecutive_frames_with_their_first_counter():
    b = Batcher(StreamSpec("modeval", "batch", 4), "pl0_modeval", (3,), np.float32)
    msgs = _feed(b, range(1, 13))
    assert [h["first_cnt"] for h, _ in msgs] == [1, 5, 9]
    assert [h["seq"] for h, _ in msgs] == [0, 1, 2]
    assert [h["gap"] for h, _ in msgs] == [None, 0, 0]
    for h, frames in msgs:
        assert frames.shape == (4, 3) and h["count"] == 4
        np.testing.assert_array_equal(frames[:, 0], h["first_cnt"] + np.arange(4))
        assert h["first_source_cnt"] == h["first_cnt"] - 3 and h["last_time_ns"] == 1000 * (h["first_cnt"] + 3)


def test_a_missed_frame_ends_the_batch_and_the_next_message_reports_the_gap():
    b = Batcher(StreamSpec("modeval", "batch", 4), "pl0_modeval", (2,), np.float32)
    msgs = _feed(b, [1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 12, 13])  # 7, 8 missed; 12 read twice
    assert [(h["first_cnt"], h["count"], h["gap"]) for h, _ in msgs] == [(1, 4, None), (5, 2, 0), (9, 4, 2)]
    np.testing.assert_array_equal(msgs[2][1][:, 0], [9, 10, 11, 12])
    assert b.flush() and b.gaps == 2


def test_decimation_sends_one_frame_in_n_and_counts_skipped_slots():
    b = Batcher(StreamSpec("wfssig", "decimate", 10), "pl0_wfssig", (2,), np.float32)
    msgs = _feed(b, [*range(1, 31), *range(41, 52)])  # 31..40 missed: 41 stands in for the 40 slot
    assert [h["first_cnt"] for h, _ in msgs] == [1, 10, 20, 30, 41, 50]
    assert [h["gap"] for h, _ in msgs] == [None, 0, 0, 0, 0, 0]
    msgs = _feed(b, [71])  # 52..70 missed: 71 stands in for the 70 slot, the 60 slot is lost
    assert msgs[0][0]["gap"] == 1 and msgs[0][1][0, 0] == 71


def test_the_stream_layout_is_magic_length_json_then_little_endian_frames():
    frames = np.arange(6, dtype=">f4").reshape(2, 3)  # big-endian input must go out little-endian
    msg = streamcodec.encode({"name": "x", "first_cnt": 7}, frames)
    magic, hlen = struct.unpack_from("<4sI", msg)
    head = json.loads(msg[8:8 + hlen])
    assert magic == b"RTCS" and head["count"] == 2 and head["shape"] == [3] and head["dtype"] == "float32"
    np.testing.assert_array_equal(np.frombuffer(msg[8 + hlen:], "<f4"), np.arange(6))
    _, back = streamcodec.decode(msg)
    np.testing.assert_array_equal(back, frames)


@pytest.mark.parametrize("mangle,match", [(lambda m: b"XXXX" + m[4:], "magic"), (lambda m: m[:-1], "data bytes"),
                                          (lambda m: m[:5], "shorter")])
def test_a_damaged_stream_message_is_refused(mangle, match):
    msg = streamcodec.encode({"name": "x"}, np.zeros((1, 2), np.float32))
    with pytest.raises(GatewayError, match=match):
        streamcodec.decode(mangle(msg))


# ---------------------------------------------------------------- telemetry
def test_telemetry_json_has_no_nan_and_no_numpy_types():
    snap = {"pid": np.int64(3), "alive": True, "rate_hz": float("nan"), "iter_us_p99": np.float32(2.5),
            "extra": {"residual_rms": float("inf"), "flux": np.float64(1e5)}}
    msg = telemetry.decode(telemetry.encode(telemetry.telemetry_message("pl0", "ctrl", snap, 4, latency_ms=2.7)))
    assert msg["rate_hz"] is None and msg["extra"]["residual_rms"] is None
    assert msg["pid"] == 3 and msg["iter_us_p99"] == 2.5 and msg["extra"]["flux"] == 1e5
    assert msg["loop"] == "pl0" and msg["proc"] == "ctrl" and msg["seq"] == 4 and msg["latency_ms"] == 2.7


# ---------------------------------------------------------------- parameter answers (real blocks)
PARAMS = (
    Param("gain", 0.2, min=0.0, max=2.0, doc="leaky-integrator gain"),
    Param("loop", False, doc="loop closed"),
    Param("nmodes", 5, min=1, max=19, readonly=True, doc="controlled modes"),
    Param("mode_gain", 1.0, min=0.0, max=10.0, size=3, doc="per-mode gain multiplier"),
)


@pytest.fixture
def registry():
    loop = f"gu{os.getpid() % 100000}x{next(_count)}"
    pb = ParamBlock.create(loop, "ctrl", PARAMS)
    other = ParamBlock.create(loop, "camsim", (Param("rate_hz", 1000.0, min=1.0, max=5000.0, doc="frame rate"),))
    try:
        with open_session(peer_config([])) as session:  # listens nowhere: only for the tokens
            reg = Registry(loop, session)
            reg.scan()
            yield reg
            reg.close()
    finally:
        pb.close()
        other.close()
        remove_blocks(loop)


def test_a_read_answers_the_record(registry):
    [(key, rec)] = answer(registry, f"rtc/{registry.loop}/ctrl/param/gain", None)
    assert key == f"rtc/{registry.loop}/ctrl/param/gain"
    assert {k: rec[k] for k in ("name", "value", "min", "max", "doc")} == {
        "name": "gain", "value": 0.2, "min": 0.0, "max": 2.0, "doc": "leaky-integrator gain"}


def test_a_read_of_one_process_is_not_confused_by_another(registry):
    [(_, rec)] = answer(registry, f"rtc/{registry.loop}/camsim/param/rate_hz", None)
    assert rec["value"] == 1000.0
    replies = answer(registry, f"rtc/{registry.loop}/*/param/*", None)
    assert sorted(k.split("/")[2] + "." + r["name"] for k, r in replies) == [
        "camsim.rate_hz", "ctrl.gain", "ctrl.loop", "ctrl.mode_gain", "ctrl.nmodes"]


@pytest.mark.parametrize("pattern", ["*", "**"])
def test_a_wildcard_read_answers_every_parameter(registry, pattern):
    replies = answer(registry, f"rtc/{registry.loop}/ctrl/param/{pattern}", None)
    assert sorted(r["name"] for _, r in replies) == ["gain", "loop", "mode_gain", "nmodes"]
    assert all(k.endswith("/" + r["name"]) for k, r in replies)


def test_a_set_answers_the_applied_value_and_writes_the_block(registry):
    [(key, rec)] = answer(registry, f"rtc/{registry.loop}/ctrl/set/mode_gain", b'{"value": 2}')
    assert rec["value"] == [2.0, 2.0, 2.0] and key == f"rtc/{registry.loop}/ctrl/set/mode_gain"
    with ParamBlock.open(registry.loop, "ctrl") as pb:
        np.testing.assert_array_equal(pb.get("mode_gain"), [2.0, 2.0, 2.0])


BAD = [
    ("nope", "gain", b'{"value": 0.1}', "no process 'nope'"),
    ("ctrl", "gian", b'{"value": 0.1}', "no parameter 'gian'"),
    ("ctrl", "gain", b'{"value": "high"}', "string"),
    ("ctrl", "gain", b'{"value": NaN}', "not finite"),
    ("ctrl", "gain", b'{"value": Infinity}', "not finite"),
    ("ctrl", "gain", b'{"value": 1e999}', "not finite"),
    ("ctrl", "gain", b'{"value": 2.5}', "out of range"),
    ("ctrl", "gain", b'{"value": -0.1}', "out of range"),
    ("ctrl", "gain", b'{"value": [0.1, 0.2]}', "gain"),
    ("ctrl", "loop", b'{"value": "yes"}', "loop"),
    ("ctrl", "nmodes", b'{"value": 3}', "read-only"),
    ("ctrl", "mode_gain", b'{"value": [1, 2]}', "3 values"),
    ("ctrl", "gain", b'0.1', "must be a JSON object"),
    ("ctrl", "gain", b'{"value": 0.1, "force": true}', "must be a JSON object"),
    ("ctrl", "gain", b'{value: 0.1}', "not JSON"),
    ("ctrl", "*", b'{"value": 0.1}', "no wildcard"),
]


@pytest.mark.parametrize("proc,name,payload,match", BAD, ids=[f"{b[0]}.{b[1]}={b[2].decode()}" for b in BAD])
def test_a_bad_set_is_refused_with_a_reason_and_changes_nothing(registry, proc, name, payload, match):
    with ParamBlock.open(registry.loop, "ctrl") as pb:
        version, before = pb.version, pb.records()
        with pytest.raises(GatewayError, match=match):
            answer(registry, f"rtc/{registry.loop}/{proc}/set/{name}", payload)
        assert pb.version == version and pb.records() == before


def test_a_payload_on_a_read_key_is_refused_so_sets_go_only_through_the_set_key(registry):
    # zenoh's access control tells reads from sets by key alone: the read key must never write
    with ParamBlock.open(registry.loop, "ctrl") as pb:
        version = pb.version
        with pytest.raises(GatewayError, match=r"read key and takes no payload; a set goes to rtc/.*/ctrl/set/gain"):
            answer(registry, f"rtc/{registry.loop}/ctrl/param/gain", b'{"value": 0.1}')
        with pytest.raises(GatewayError, match="needs the payload"):
            answer(registry, f"rtc/{registry.loop}/ctrl/set/gain", None)
        assert pb.version == version and pb.get("gain") == 0.2


def test_an_integer_too_large_for_a_float_is_a_clear_refusal_not_an_overflow(registry):
    big = "1" + "0" * 400
    for payload, match in ((f'{{"value": {big}}}', r"gain = 10+\.\.\.0+ \(401 characters\) refused: .*out of range"),
                           (f'{{"value": [1, {big}, 1]}}', r"mode_gain\[1\] = .* refused"),
                           (f'{{"value": 1{"0" * 5000}}}', "set payload of 5012 characters refused: Exceeds the limit")):
        name = "mode_gain" if "[" in payload else "gain"
        with pytest.raises(GatewayError, match=match):
            answer(registry, f"rtc/{registry.loop}/ctrl/set/{name}", payload.encode())


REMOTE = (
    Param("rate_hz", 1000.0, min=1.0, max=20000.0, remote_max=3000.0, unit="Hz", doc="frame rate"),
    Param("offsets", 0.0, min=-5.0, max=5.0, remote_min=-1.0, remote_max=1.0, size=3, doc="a vector"),
    Param("free", 1.0, min=0.0, max=10.0, doc="no remote limit"),
)


def test_remote_limits_are_enforced_on_the_set_path_and_named_in_the_refusal(registry):
    pb = ParamBlock.create(registry.loop, "limited", REMOTE)
    try:
        registry.scan()
        key = f"rtc/{registry.loop}/limited/set/"
        [(_, rec)] = answer(registry, key + "rate_hz", b'{"value": 2500}')
        assert rec["value"] == 2500.0 and rec["remote_max"] == 3000.0 and rec["max"] == 20000.0
        version = pb.version
        with pytest.raises(GatewayError, match=r"rate_hz = 5000\.0 Hz refused from a remote client: its remote_max "
                                               r"is 3000 Hz .*local range \[1\.0, 20000\.0\]"):
            answer(registry, key + "rate_hz", b'{"value": 5000}')
        with pytest.raises(GatewayError, match=r"offsets\[1\] = -2\.0 refused from a remote client: its remote_min is -1"):
            answer(registry, key + "offsets", b'{"value": [0, -2, 0.5]}')
        assert pb.version == version and pb.get("rate_hz") == 2500.0
        pb.set("rate_hz", 5000.0)  # a local tool keeps the full local range
        assert pb.get("rate_hz") == 5000.0
        [(_, rec)] = answer(registry, key + "free", b'{"value": 9.5}')  # no remote limit: the local one
        assert rec["value"] == 9.5 and rec["remote_max"] is None
        [(_, rec)] = answer(registry, f"rtc/{registry.loop}/limited/param/offsets", None)
        assert (rec["remote_min"], rec["remote_max"]) == (-1.0, 1.0)
    finally:
        pb.close()
        pb.unlink()


def test_the_set_payload_must_be_an_object_with_one_finite_value():
    assert parse_set_payload(b'{"value": [1, 2.5]}') == [1, 2.5]
    assert parse_set_payload(b'{"value": true}') is True
    for bad in (b'{"value": -Infinity}', b'\xff', b'[]'):
        with pytest.raises(GatewayError):
            parse_set_payload(bad)
    assert math.isfinite(parse_set_payload(b'{"value": 1e308}'))


def test_the_public_surface_of_rtc_gateway_is_what_the_docs_name():
    import rtc.gateway

    assert sorted(rtc.gateway.__all__) == sorted([
        "Gateway", "GatewaySettings", "StreamSpec", "Client", "client_endpoint", "GATEWAY_PROC",
        "GatewayError", "UnreachableError", "RefusedError", "NoAnswerError"])
    assert all(hasattr(rtc.gateway, n) for n in rtc.gateway.__all__)
