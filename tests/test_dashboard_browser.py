"""The dashboard in a real headless browser (Debian's chromium via playwright) on a real loop.

One loop (the RT processes and the gateway, synthetic calibration) with zenoh's access control
on (a viewer and an operator login, files made in a tmp folder, never on a command line) and one
dashboard logged in as the operator serve the tests of this module, in order: the page loads
with the loop's name and the operator role and asks nothing of any address but its own;
"close loop" closes ctrl (checked with ``rtc status``); a gain of 5 is refused on the page and
the gain stays; an injection and the disturbance started from the page reach the DM, and the
camera image and the DM map change between two screenshots a second apart; a dashboard logged
in as the viewer shows the loop live with its controls disabled (and ``--viewer`` forces that
role on an operator's login); a stopped loop shows as stopped.

``PLWFS_DASH_SHOTS=docs/figures`` also writes the screenshots of the docs there
(dashboard_open.png, dashboard_closed.png, dashboard_dynamic.png).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import time
from pathlib import Path

import pytest
from dashtools import browser, dashboards, element, free_port, open_page, skip_reason, wait_text
from looptools import RT_PROCS, make_conf, running_loop, wait_for

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(1800)]

_WHY = skip_reason()
if _WHY:
    pytest.skip(f"browser tests skipped: {_WHY}", allow_module_level=True)


# A headless chromium spends ~0.15 s of CPU per refresh of this page (BokehJS redraws every plot):
# at the default 10 Hz it took a whole core and, on this shared 2-core machine (other tests' loops
# at SCHED_FIFO), fell minutes behind the server. The tests refresh the page every 2 s and publish
# images at 2 Hz (bench.dashboard measures the defaults: 10 Hz, `dashboard.image_hz`).
SLOW = "?period_ms=2000"
IMAGE_HZ = 2.0


class Bench:
    """What the tests share: the conf, a client, the page, the requests it made, the shots folder."""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from rtc.calib.products import load_into_loop
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.gateway import Client
    from rtc.gateway.security import ENV_CREDENTIALS, make_credentials

    tmp = tmp_path_factory.mktemp("dash")
    creds = make_credentials(tmp / "creds", ["viewer", "operator"])
    access = {"enabled": True, "users": str(creds["users"]), "viewers": ["viewer"], "operators": ["operator"],
              "credentials": str(creds["operator"])}  # this conf's clients log in as the operator
    # time-shared RT processes: on a loaded 2-core machine the page and the browser get the CPU too
    conf = make_conf(tmp, overrides={"dashboard.listen": f"127.0.0.1:{free_port()}", "loop.rt_priority": 0,
                                     "dashboard.image_hz": IMAGE_HZ,
                                     "zenoh.access": access})
    with pytest.MonkeyPatch.context() as mp, running_loop(tmp, conf=conf, procs=(*RT_PROCS, "gateway")):
        mp.delenv(ENV_CREDENTIALS, raising=False)  # an ambient login must not replace the conf's
        load_into_loop(conf, synthetic_calibration(conf))
        viewer = {ENV_CREDENTIALS: str(creds["viewer"])}  # the same conf, the viewer's login
        with dashboards(conf, ((), None), (("--listen", f"127.0.0.1:{free_port()}"), viewer)) as (url, viewer_url), \
                browser() as b, \
                Client.from_conf(conf, timeout=15.0) as client:
            t = Bench()
            t.conf, t.url, t.browser, t.client, t.requests, t.viewer_url = conf, url, b, client, [], viewer_url
            t.page = open_page(b, url + SLOW, t.requests)
            t.shots = Path(os.environ.get("PLWFS_DASH_SHOTS", "")) if os.environ.get("PLWFS_DASH_SHOTS") else None
            t.tmp = tmp
            yield t


def _shot(t: Bench, name: str) -> Path:
    path = t.tmp / name
    t.page.screenshot(path=str(path), full_page=True)
    if t.shots is not None:
        t.shots.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, t.shots / name)
    return path


def _live(t: Bench, what: str, page=None) -> str:
    return wait_text(page or t.page, "banner", lambda s: s.startswith("LIVE") and what in s, 60,
                     f"the banner to say LIVE ({what})")


def _rtc_status(t: Bench) -> dict:
    """``rtc status --json`` of the loop (the CLI logs in with the conf's credentials file)."""
    from rtc.cli import main as rtc_main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert rtc_main(["status", "--conf", str(t.conf.path), "--json", "--timeout", "10"]) == 0  # a loaded machine
    return json.loads(out.getvalue())


def test_page_loads_with_the_loop_name_and_only_local_requests(bench):
    t = bench
    assert element(t.page, "loopname")["text"] == t.conf.loop.name
    assert t.page.title() == f"plwfs-rtc {t.conf.loop.name}"
    _live(t, "loop open")
    wait_text(t.page, "role", lambda s: "operator" in s and "this login may set" in s, 30, "the operator role")
    wait_text(t.page, "procs", lambda s: all(p in s for p in RT_PROCS), 30, "every process in the table")
    wait_text(t.page, "psdinfo", lambda s: "waiting for" not in s, 60, "the PSDs on the page")
    _shot(t, "dashboard_open.png")
    host = t.url.split("//")[1].split("/")[0]
    assert t.requests, "the page made no request at all"
    foreign = [u for u in t.requests if u.split("//")[1].split("/")[0] != host]
    assert not foreign, f"requests left {host}: {foreign[:5]}"
    assert any("/static/js/bokeh" in u for u in t.requests), "BokehJS was not served by the dashboard itself"


def test_close_loop_button_closes_ctrl(bench):
    t = bench
    assert t.client.get("ctrl", "loop")["value"] is False
    assert _rtc_status(t)["ctrl"]["state"] == "open"
    t.page.locator(".dash-close button").click()
    wait_for(lambda: _rtc_status(t)["ctrl"]["state"] == "running" and t.client.get("ctrl", "loop")["value"],
             60, "ctrl closed (rtc status: running; loop true) after the operator's click")
    _live(t, "loop closed")
    wait_text(t.page, "msg", lambda s: "loop = True" in s, 30, "the page to confirm the set")


def test_gain_of_5_is_refused_and_the_gain_stays(bench):
    t = bench
    before = t.client.get("ctrl", "gain")["value"]
    box = t.page.locator(".dash-gain input")
    box.fill("5")
    box.press("Enter")
    msg = wait_text(t.page, "msg", lambda s: "refused" in s, 120, "the refusal of gain 5")
    assert "gain" in msg and "5" in msg and "[0.0, 2.0]" in msg, msg
    assert element(t.page, "msg")["cls"] == "refused"
    assert t.client.get("ctrl", "gain")["value"] == before
    wait_for(lambda: box.input_value() == f"{before:.6g}", 30, "the gain box back to the gain in use")


def _rad(text: str) -> float:
    """The number of a page text such as "residual (modeval) 0.0123 rad RMS" (inf while there is none)."""
    m = re.search(r"([0-9.eE+-]+) rad", text)
    try:
        return float(m.group(1)) if m else float("inf")
    except ValueError:
        return float("inf")


def _canvas_of(page, css: str) -> str:
    """What the plot's canvas shows, as the browser drew it: its pixels, PNG-encoded by the page
    (a screenshot needs a compositor frame, which took seconds each on a loaded machine)."""
    return page.locator(f".{css} canvas").first.evaluate("c => c.toDataURL()")


def _canvas(t: Bench, css: str) -> str:
    return _canvas_of(t.page, css)


def test_injection_and_disturbance_from_the_page_move_the_images(bench):
    t = bench
    t.page.locator(".dash-amplitude input").fill("0.3")
    t.page.locator(".dash-noll select").select_option("4")
    t.page.locator(".dash-inject button").click()
    wait_text(t.page, "msg", lambda s: "inject: done" in s, 120, "the injection's answer")
    _, ch02 = t.client.view("dmdisp02")
    assert abs(ch02).max() > 0.01, "channel 02 is still flat after the page's injection"
    if t.client.get("ctrl", "loop")["value"]:  # closed (by the close test): the loop corrects the injection
        wait_text(t.page, "residual", lambda s: _rad(s) < 0.05, 60, "the page's residual once the loop corrected")
    _shot(t, "dashboard_closed.png")
    t.page.locator(".dash-dist_on button").click()
    wait_for(lambda: "disturb" in t.client.live(), 180, "the disturb process started from the page")
    wait_for(lambda: t.client.get("disturb", "on")["value"], 30, "the disturbance on")
    # two screenshots a second apart differ; a loaded machine may not have repainted in that
    # second, so up to 20 pairs are taken (each change is the page's, none is faked)
    changed = {"dash-wfs": False, "dash-dm": False, "dash-dmch": False}  # dmch: channel 01, the loop's (a view too)
    for _ in range(20):
        before = {css: _canvas(t, css) for css in changed}
        time.sleep(1.0)
        for css in changed:
            changed[css] |= _canvas(t, css) != before[css]
        if all(changed.values()):
            break
    assert changed["dash-wfs"], "the camera image did not change between screenshots a second apart"
    assert changed["dash-dm"], "the DM map did not change between screenshots a second apart (disturbance on)"
    assert changed["dash-dmch"], "the DM channel 01 (the loop's) did not change between screenshots a second apart"
    # the rejection as the paper measures it: the disturbed loop open (the reference PSD), then closed
    t.page.locator(".dash-open button").click()
    wait_for(lambda: t.client.status()["ctrl"]["state"] == "open", 60, "ctrl open")
    time.sleep(10)
    t.page.locator(".dash-close button").click()
    wait_for(lambda: t.client.status()["ctrl"]["state"] == "running", 60, "ctrl closed again")
    wait_text(t.page, "psdinfo", lambda s: "open-loop reference" in s, 90, "the measured rejection")
    _shot(t, "dashboard_dynamic.png")


def test_a_viewer_login_sees_the_loop_live_with_every_control_disabled(bench):
    t = bench
    from rtc.dashboard.hub import Hub

    page = open_page(t.browser, t.viewer_url + SLOW)
    try:
        wait_text(page, "role", lambda s: "viewer" in s and "may read, not set" in s and "controls disabled" in s,
                  60, "the viewer role, from the gateway's access control")
        _live(t, "loop ", page)  # telemetry and liveliness reach a viewer
        wait_text(page, "procs", lambda s: all(p in s for p in RT_PROCS), 30, "every process in the viewer's table")
        wait_text(page, "dmpeak", lambda s: "DM peak" in s, 30, "the DM view on the viewer's page")
        first = _canvas_of(page, "dash-wfs")
        wait_for(lambda: _canvas_of(page, "dash-wfs") != first, 30, "the camera image to refresh on the viewer's page")
        for css in ("dash-close button", "dash-open button", "dash-zero button", "dash-gain input",
                    "dash-calib button", "dash-inject button"):
            assert page.locator(f".{css}").is_disabled(), f"{css} is enabled for a viewer"
    finally:
        page.close()
    hub = Hub(t.conf, viewer=True).start()  # --viewer: view only on the operator's login (in process, no page)
    try:
        wait_for(lambda: hub.link == "connected", 60, "the --viewer hub connected")
        assert hub.role == "viewer" and "--viewer" in hub.role_from
    finally:
        hub.close()


def test_stopped_loop_shows_as_stopped(bench):
    t = bench
    from rtc.runtime import runctl

    runctl.stop(t.conf, quiet=True)
    text = wait_text(t.page, "banner", lambda s: s.startswith("STOPPED") or s.startswith("LOOP STOPPED"), 60,
                     "the page to show the loop stopped")
    assert element(t.page, "banner")["state"] == "stopped", text
    wait_for(lambda: t.page.locator(".dash-close button").is_disabled(), 30, "controls disabled without a gateway")
