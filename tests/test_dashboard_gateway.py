"""The gateway's views and actions (rtc/gateway/views.py, actions.py) on a real loop, through `Client`."""

from __future__ import annotations

import time

import numpy as np
import pytest
from looptools import RT_PROCS, running_loop, wait_for

from rtc.gateway import Client, RefusedError, client_endpoint

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dashgw")
    with running_loop(tmp, procs=(*RT_PROCS, "gateway"), overrides={"loop.rt_priority": 0}) as conf:
        with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=15.0) as client:  # a loaded machine
            yield conf, client


def test_views_answer_the_latest_frame_of_loop_streams(loop):
    conf, c = loop
    head, frame = c.view("wfsim")
    assert head["stream"] == f"{conf.loop.name}_wfsim" and head["mode"] == "view"
    assert frame.shape == tuple(conf.optics.detector.shape) and frame.max() > frame.min()
    # the latest frame, not a cached one: a later query answers a later frame (the camera may be
    # descheduled for one round trip on a loaded machine, so ask until it has written again)
    wait_for(lambda: c.view("wfsim")[0]["first_cnt"] > head["first_cnt"], 30, "a view of a later wfsim frame")
    head, frame = c.view("dmdisp")
    assert head["stream"] == f"dm{conf.loop.dm_index:02d}disp" and frame.shape == (50, 50)
    with pytest.raises(RefusedError, match="no stream"):
        c.view("nosuchstream")
    with pytest.raises(RefusedError, match="channels are 0..11"):
        c.view("dmdisp12")
    status = c.status()  # a wildcard telemetry query is not answered by the views or actions
    assert {"ctrl", "gateway"} <= set(status)


def test_views_are_published_while_subscribed(loop):
    conf, _ = loop
    # a client of its own: a full FIFO subscriber left behind would stall the shared client's session
    with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=15.0) as c:
        sub = c.subscribe_stream("wfsim", capacity=64)
        ch_sub = c.subscribe_stream("dmdisp01", capacity=64)  # a DM channel: published too, not in dashboard.views
        heads, ch_heads = [], []
        deadline = time.monotonic() + 30
        while (len(heads) < 5 or len(ch_heads) < 2) and time.monotonic() < deadline:
            s, t = sub.try_recv(), ch_sub.try_recv()
            if s is None and t is None:
                time.sleep(0.02)
                continue
            if s is not None and len(heads) < 5:
                heads.append(c.decode_stream(s)[0])
            if t is not None:
                ch_heads.append(c.decode_stream(t)[0])
    assert len(heads) == 5, f"{len(heads)} wfsim images in 30 s"
    assert len(ch_heads) >= 2, f"{len(ch_heads)} images of DM channel 01 in 30 s"
    assert {(h["stream"], h["name"], h["mode"]) for h in ch_heads} == {
        (f"dm{conf.loop.dm_index:02d}disp01", "dmdisp01", "view")}
    seqs = [h["seq"] for h in heads]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    # newer frames in order (a frame can come twice: the 1 s keepalive of a camera that wrote nothing new)
    assert all(b["first_cnt"] >= a["first_cnt"] for a, b in zip(heads, heads[1:]))
    assert heads[-1]["first_cnt"] > heads[0]["first_cnt"]


def test_inject_and_clear_channel_02_and_refusals_change_nothing(loop):
    conf, c = loop
    rec = c.action("inject", mode=4, amplitude=0.2)
    assert rec["state"] == "done" and "Zernike 4" in rec["message"]
    _, ch = c.view("dmdisp02")
    peak = float(np.abs(ch).max())
    assert 0.005 < peak < conf.optics.dm.stroke_um
    for bad, words in (({"mode": 4, "amplitude": 9.0}, "beyond the DM stroke"),
                       ({"mode": 1, "amplitude": 0.1}, "[2, 101]"),
                       ({"mode": 4}, "missing amplitude")):
        with pytest.raises(RefusedError, match=words.replace("[", r"\[").replace("]", r"\]")):
            c.action("inject", **bad)
    _, again = c.view("dmdisp02")
    assert np.array_equal(again, ch), "a refused injection changed channel 02"
    assert c.action("clear")["state"] == "done"
    _, flat = c.view("dmdisp02")
    assert not flat.any()


def test_start_a_helper_and_refuse_it_twice(loop):
    conf, c = loop
    rec = c.action("start", proc="disturb")
    wait_for(lambda: c.action_status("start")["state"] != "running", 180, "disturb to start")
    rec = c.action_status("start")
    assert rec["state"] == "done", rec
    wait_for(lambda: "disturb" in c.live(), 10, "the disturb token")
    with pytest.raises(RefusedError, match="disturb is already running"):
        c.action("start", proc="disturb")
    c.set("disturb", "on", False)


def test_calibration_runs_with_its_progress(loop):
    conf, c = loop
    rec = c.action("calib")  # a child process measuring 1000 frames at least: longer than the reply's 1 s
    assert rec["state"] == "running", rec
    with pytest.raises(RefusedError, match="calib is already running"):
        c.action("calib")
    seen = []
    wait_for(lambda: seen.append(c.action_status("calib")) or seen[-1]["state"] != "running", 300,
             "the calibration to end")
    last = seen[-1]
    assert last["state"] == "done", last
    assert last["progress"] == 1.0 and last["step"] == "loaded"
    assert any(line.startswith("control matrix:") for line in last["log"]), last["log"]
    progress = [s["progress"] for s in seen]
    assert progress == sorted(progress)
    _, ref = c.view("wfsref")
    assert ref.shape == (conf.optics.lantern.ports,) and ref.sum() == pytest.approx(1.0, rel=1e-3)


def _modeval_for_a_second(conf, hub) -> None:
    """Wait until the hub has taken a second of modeval frames more: the images (5 Hz) and modecmd
    would have come meanwhile, were it subscribed to them."""
    n0 = hub.rings["modeval"].n
    wait_for(lambda: hub.rings["modeval"].n >= n0 + conf.loop.rate_hz, 30, "a second of modeval frames in the hub")


def test_the_hub_takes_the_images_and_modecmd_only_while_a_page_is_open(loop):
    from rtc.dashboard.hub import Hub

    conf, _ = loop
    hub = Hub(conf).start()  # in process: a dashboard server's hub with no page
    try:
        wait_for(lambda: hub.link == "connected", 60, "the hub connected")
        wait_for(lambda: hub.rings["modeval"].n > 0, 60, "modeval with no page open (the PSDs go on)")
        _modeval_for_a_second(conf, hub)
        assert not hub.images and hub.rings["modecmd"].n == 0, "images or modecmd taken with no page open"
        hub.want_page(+1)
        wait_for(lambda: {"wfsim", "dmdisp"} <= set(hub.images) and hub.rings["modecmd"].n > 0, 60,
                 "the images and modecmd of an open page")
        hub.want_page(-1)
        wait_for(lambda: not hub.images and hub.rings["modecmd"].n == 0, 30, "what only a page shows dropped")
        _modeval_for_a_second(conf, hub)
        assert not hub.images and hub.rings["modecmd"].n == 0, "images or modecmd still coming with the page closed"
        assert hub.rings["modeval"].n > 0
    finally:
        hub.close()
