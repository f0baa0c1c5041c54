"""The dashboard's pieces that need no process: modal rings, PSD and rejection, argument checks, names."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtc import config
from rtc.control.tf import rejection
from rtc.dashboard.analysis import ModalRing, StripBinner, measured_rejection, model_rejection, spectrum
from rtc.dashboard.page import state_view
from rtc.dashboard.server import parse_listen, url
from rtc.errors import ConfigError
from rtc.gateway.actions import ACTIONS, validate_args
from rtc.gateway.errors import GatewayError
from rtc.gateway.views import aimed_at, published_views, resolve_view


def _ramp(first: int, n: int, modes: int = 2) -> np.ndarray:
    c = np.arange(first, first + n, dtype=np.float32)
    return np.stack([c, -c][:modes], axis=1)


def test_ring_keeps_the_newest_contiguous_run():
    r = ModalRing(50)
    r.append(1, _ramp(1, 30))
    cnt, vals = r.run()
    assert cnt.tolist() == list(range(1, 31)) and vals[:, 0].tolist() == list(range(1, 31))
    r.append(41, _ramp(41, 5))  # frames 31..40 lost: a new run
    cnt, _ = r.run()
    assert cnt.tolist() == list(range(41, 46))
    r.append(46, _ramp(46, 60))  # longer than the ring: its newest 50 frames
    cnt, vals = r.run()
    assert cnt.tolist() == list(range(56, 106)) and vals[-1, 1] == -105
    assert r.run(min_cnt=100)[0].tolist() == list(range(100, 106))


def test_bins_are_whole_aligned_and_never_repeated():
    r = ModalRing(1000)
    r.append(1, _ramp(1, 35))
    cnt, means = r.binned_since(0, 10)
    assert cnt.tolist() == [19, 29]  # bin 0..9 lacks frame 0; bin 30..39 is not whole yet
    assert means[:, 0].tolist() == [14.5, 24.5]
    r.append(36, _ramp(36, 10))
    cnt, means = r.binned_since(29, 10)
    assert cnt.tolist() == [39] and means[0, 0] == 34.5
    assert r.binned_since(39, 10)[0].size == 0
    _, sq = r.binned_since(29, 10, squares=True)
    assert sq[0, 0] == pytest.approx(np.mean(np.arange(30, 40.0) ** 2))
    assert r.binned_since(0, 10, until_cnt=38)[0].tolist() == [19, 29]  # bin 30..39 ends after 38


def test_strip_rows_hold_one_bin_of_every_ring_and_a_stalled_ring_is_not_waited_for():
    a, b = ModalRing(1000), ModalRing(1000)
    strips = StripBinner(("a", "b"), 10, max_bins=100, stall_calls=2)
    rings = {"a": a, "b": b}
    a.append(1, _ramp(1, 45))
    b.append(501, _ramp(501, 25))  # its own counters, two bins behind
    cnt, got = strips.take(rings)
    assert cnt.tolist() == [19] and got["a"][0][:, 0].tolist() == [14.5] and got["b"][0][:, 0].tolist() == [514.5]
    assert got["a"][1][0, 0] == pytest.approx(np.mean(np.arange(10, 20.0) ** 2))
    b.append(526, _ramp(526, 20))
    cnt, got = strips.take(rings)  # a's extra bins waited for b's
    assert cnt.tolist() == [29, 39] and got["b"][0][:, 0].tolist() == [524.5, 534.5]
    a.append(46, _ramp(46, 30))
    assert strips.take(rings)[0].size == 0  # b silent for one call: still waited for
    cnt, got = strips.take(rings)  # silent for stall_calls calls: a goes on alone, b's points NaN
    assert cnt.tolist() == [49, 59, 69] and np.isnan(got["b"][0][:, 0]).all()
    cnt, got = StripBinner(("a", "b"), 10, max_bins=100).take({"a": a, "b": ModalRing(10)})
    assert list(got) == ["a"] and cnt.tolist() == [19, 29, 39, 49, 59, 69]  # an empty ring is left out
    _, got = StripBinner(("a", "b"), 10, max_bins=100, stall_calls=2, squares=("a",)).take(rings)
    assert got["a"][1] is not None and got["b"][1] is None  # the squares only of the rings asked for


def test_rejection_is_the_ratio_of_the_psds():
    rng = np.random.default_rng(1)
    rate, n = 1000.0, 16384
    x = rng.standard_normal((n + 1, 3))
    y = x[1:] - x[:-1]  # first difference: |H|^2 = 4 sin^2(pi f / rate)
    cnt = np.arange(1, n + 1)
    open_ = spectrum(cnt, x[1:], rate, 1024, n)
    closed = spectrum(cnt, y, rate, 1024, n)
    f, ratio = measured_rejection(closed, open_)
    want = 4 * np.sin(np.pi * f / rate) ** 2
    band = (f > 20) & (f < 450)
    assert np.allclose(ratio[band], want[band, None], rtol=0.25)
    assert spectrum(cnt[:2000], x[:2000], rate, 1024, n) is None  # under two segments


def test_model_is_appendix_b():
    f = np.linspace(1, 400, 50)
    got = model_rejection(f, 0.2, 0.99, 1000.0, 2.7e-3)
    assert np.allclose(got, np.abs(rejection(f, 0.2, 0.99, 1e-3, 2.7e-3)) ** 2)
    assert model_rejection(f, 0.0, 0.99, 1000.0, 2.7e-3) is None


@pytest.mark.parametrize("name, payload, words", [
    ("inject", {"mode": 1, "amplitude": 0.1}, ["mode = 1", "[2, 101]"]),
    ("inject", {"mode": 2}, ["missing amplitude"]),
    ("inject", {"mode": 2, "amplitude": 0.1, "x": 1}, ["unknown key 'x'"]),
    ("inject", {"mode": True, "amplitude": 0.1}, ["not a number"]),
    ("inject", {"mode": 2.5, "amplitude": 0.1}, ["not an integer"]),
    ("inject", {"mode": 2, "amplitude": 11}, ["amplitude = 11", "[-10.0, 10.0]"]),
    ("start", {"proc": "camsim"}, ["proc = 'camsim'", "disturb, logger, psfcam"]),
    ("launch", {}, ["no action 'launch'", "inject"]),
])
def test_action_arguments_are_checked(name, payload, words):
    with pytest.raises(GatewayError) as exc:
        validate_args(name, json.dumps(payload).encode())
    for w in words:
        assert w in str(exc.value), str(exc.value)


def test_action_arguments_pass():
    assert validate_args("inject", b'{"mode": 4, "amplitude": -0.3}') == {"mode": 4, "amplitude": -0.3}
    assert validate_args("calib", b"{}") == {}
    with pytest.raises(GatewayError, match="not a JSON object"):
        validate_args("calib", b"[1]")
    with pytest.raises(GatewayError, match="finite"):
        validate_args("inject", b'{"mode": 4, "amplitude": NaN}')
    assert set(ACTIONS) == {"inject", "clear", "start", "calib"}


def test_view_names_and_query_aim():
    conf = config.load()
    assert resolve_view(conf, "wfsim") == f"{conf.loop.name}_wfsim"
    assert resolve_view(conf, "dmdisp") == f"dm{conf.loop.dm_index:02d}disp"
    assert resolve_view(conf, "dmdisp03") == f"dm{conf.loop.dm_index:02d}disp03"
    with pytest.raises(GatewayError, match="channels are 0..11"):  # conf dm.channels, 12 by default
        resolve_view(conf, "dmdisp12")
    with pytest.raises(GatewayError, match="not a valid key chunk"):
        resolve_view(conf, "a b")
    assert aimed_at("rtc/pl0/view/wfsim", "view") and aimed_at("rtc/pl0/action/*", "action")
    assert not aimed_at("rtc/pl0/*/telemetry", "view") and not aimed_at("rtc/pl0/**", "action")
    published = published_views(conf)  # the conf's views, then every DM channel
    assert published[:2] == ["wfsim", "dmdisp"] and published[2:] == [f"dmdisp{k:02d}" for k in range(12)]


def test_listen_address():
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert url("0.0.0.0", 9000) == "http://127.0.0.1:9000/"
    for bad in ("8765", "host:", "h:99999", "h:0"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_listen(bad)


def test_conf_without_a_dashboard_section_gets_the_defaults(tmp_path):
    text = config.DEFAULT_CONF.read_text()
    head, _, tail = text.partition("\ndashboard:")
    rest = tail.split("\n\n", 1)[1] if "\n\n" in tail else ""
    conf = config.loads(head + "\n" + rest)
    assert conf.dashboard.listen == "127.0.0.1:8765" and conf.dashboard.image_hz == 5.0
    assert tuple(conf.dashboard.views) == ("wfsim", "dmdisp")
    for bad in ("500.0", "0.5"):
        with pytest.raises(ConfigError, match=r"dashboard.image_hz.*" + bad):
            config.loads(text.replace("image_hz: 5.0", f"image_hz: {bad}"))


def test_state_at_a_glance():
    rec = {"alive": True, "state": "running", "reason": ""}
    assert state_view("ctrl", rec, 0.1, True) == ("closed", "closed")
    assert state_view("ctrl", dict(rec, state="open"), 0.1, True) == ("open", "open")
    assert state_view("ctrl", dict(rec, state="open", reason="watchdog: diverged"), 0.1, True)[1] == "watchdog"
    assert state_view("ctrl", dict(rec, state="held", reason="dm not updated"), 0.1, True) == ("held", "held")
    assert state_view("mvm", dict(rec, state="waiting"), 0.1, True) == ("waiting", "waiting")
    assert state_view("mvm", rec, 2.5, True)[1] == "silent"
    assert state_view("mvm", dict(rec, alive=False), 0.1, True) == ("dead", "dead")
    assert state_view("mvm", None, None, False) == ("dead", "dead")


def test_hub_port_fluxes_of_a_camera_frame_minus_the_dark():
    from rtc.dashboard.hub import Hub
    from rtc.optics.detector import spot_footprints

    conf = config.load()
    hub = Hub(conf)  # not started: no zenoh session
    windows, origins = spot_footprints(conf)
    n = windows.shape[1]
    want = np.linspace(1000.0, 5000.0, len(windows))
    dark = np.full(tuple(conf.optics.detector.shape), 30.0, np.float32)
    frame = dark.copy()
    for k, ((r, c), win) in enumerate(zip(origins, windows)):
        frame[r:r + n, c:c + n] += want[k] * win
    hub._put_image("wfsim", {}, frame[None])  # before the dark is read: raw fluxes
    assert np.all(hub.fluxes > want)
    hub.dark = dark
    hub._put_image("wfsim", {}, np.round(frame)[None].astype(np.uint16))  # a uint16 camera
    np.testing.assert_allclose(hub.fluxes, want, rtol=5e-3)
    assert hub.images["wfsim"][0] == 2 and hub.images["wfsim"][2].dtype == np.float32
    head = {"stream": "x_dmdisp", "first_cnt": 7, "first_time_ns": 123}
    for k in range(3):  # the same frame again (a keepalive, a polled static channel) is not a new image
        hub._put_image("dmdisp", dict(head), np.full((1, 2, 2), k, np.float32))
    assert hub.images["dmdisp"][0] == 1 and hub.images["dmdisp"][2].max() == 0
    hub._put_image("dmdisp", dict(head, first_cnt=8, first_time_ns=456), np.ones((1, 2, 2), np.float32))
    assert hub.images["dmdisp"][0] == 2 and hub.images["dmdisp"][2].max() == 1


def test_the_installed_bokeh_batches_a_refresh_into_one_message():
    """rtc.dashboard.batching relies on private parts of Bokeh's server session; an upgrade that
    drops them must fail here, not fall back silently to one message per change."""
    from bokeh.server.session import ServerSession

    from rtc.dashboard import batching

    assert batching.install() and ServerSession._rtc_batched
    assert batching.install()  # once per process: a second call changes nothing


def test_a_message_made_here_carries_what_bokehs_own_carries():
    """batching makes the PATCH-DOC itself (references made once, arrays inline, `Floats` in one
    pass): the same events as Bokeh's own message, arrays decoded to the same values."""
    import base64
    import gzip

    from bokeh.document import Document
    from bokeh.models import ColumnDataSource, Div
    from bokeh.protocol import Protocol

    from rtc.dashboard import batching

    batching.install()
    doc, events = Document(), []
    div, src = Div(text="a"), ColumnDataSource({"t": [0.0], "y": [1.0]})
    img = ColumnDataSource({"image": [np.zeros((2, 3), np.float32)]})
    for m in (div, src, img):
        doc.add_root(m)
    doc.models.flush_synced()  # as after the page went to the browser
    doc.on_change(events.append)
    refs, proto = batching._Refs(), Protocol()
    for k in range(2):  # the second message reuses the references made for the first
        div.text = f"b{k}"
        src.stream({"t": batching.Floats([1.0, 2.0]), "y": batching.Floats([float("nan"), 3.5])}, rollover=5)
        frame = np.arange(6, dtype=np.float32).reshape(2, 3) + k
        img.data = {"image": [frame]}
        ours = json.loads(refs.patch(list(events), proto).content_json)["events"]
        theirs = proto.create("PATCH-DOC", list(events))
        mine_img, their_img = ours.pop(2), json.loads(theirs.content_json)["events"].pop(2)
        assert ours == json.loads(theirs.content_json)["events"][:2]
        assert dict(ours[1]["data"]["entries"])["y"] == [{"type": "number", "value": "nan"}, 3.5]
        arr = dict(mine_img["data"]["entries"])["image"][0]  # the image column's one array, inline
        assert arr["shape"] == [2, 3] and dict(their_img["data"]["entries"])["image"][0]["shape"] == [2, 3]
        data = gzip.decompress(base64.b64decode(arr["array"]["data"]))
        assert np.array_equal(np.frombuffer(data, np.float32).reshape(2, 3), frame)
        assert not theirs.buffers or len(theirs.buffers) == 1  # Bokeh's: the array as a buffer
        events.clear()


def test_the_benchmark_takes_the_gateways_extra_against_the_idle_phases_on_either_side(capsys):
    from bench import dashboard as bd

    def phase(gw, threads=0.0, server=None, split=None):
        r = {"gateway_cpu_pct": gw, "gateway_dash_threads_cpu_pct": threads, "missed_total": 0,
             "latency_ms": {"n": 1, "median": 0.1, "p99": 0.2, "max": 0.3}}
        if server is not None:
            r.update(dashboard_cpu_pct=server, dashboard_threads_cpu_pct=split)
        return r

    split = {"page": 3.0, "hub": 1.0, "other": 1.0}
    res = {"rate_hz": 1000.0, "seconds_per_phase": 10, "rounds": 2, "load_average": (1.0,), "load_average_end": (1.0,),
           "gateway_alone": phase(4.0), "idle": [phase(4.0), phase(6.0), phase(8.0)],  # the gateway drifting up
           "dashboard": [phase(6.0, 1.0, 2.0, split), phase(8.0, 1.0, 2.0, split)],
           "browser": [phase(8.0, 2.0, 5.0, split), phase(9.0, 2.0, 6.0, split)]}
    res["extra"] = bd._extra(res)
    first, second = res["extra"]["browser"]
    assert first == {"gateway_extra_pct": 3.0, "server_pct": 5.0, "extra_pct": 8.0, "floor_pct": 7.0}  # 8 - (4 + 6) / 2
    assert second["gateway_extra_pct"] == 2.0 and second["extra_pct"] == 8.0  # 9 - (6 + 8) / 2, not 9 - 4
    assert [r["extra_pct"] for r in res["extra"]["dashboard"]] == [3.0, 3.0]
    bd._print(res)
    out = capsys.readouterr().out
    assert "with a browser on the page, median (range) over 2 rounds: 8.0 (8.0-8.0)% of a core" in out
    assert "of which the gateway 2.5 (2.0-3.0)% and the server 5.5 (5.0-6.0)%" in out
