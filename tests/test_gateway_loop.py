"""The gateway and the ``rtc`` CLI against the real loop (camsim, wfsproc, mvm, ctrl, dmcomb).

Tuning is checked in the loop's behaviour: on a static tilt, the closed loop leaves the residual
fraction (1 - leak) / (1 - leak + gain) of the disturbance (the leaky integrator's steady state),
so `rtc set ctrl.gain 0.05` must move the residual from 0.01/0.21 to 0.01/0.06 of the tilt.
"""

import json
import signal

import numpy as np
import pytest
import zenoh
from looptools import RT_PROCS, inject_seen, next_frames, running_loop, wait_for

import streams
from rtc import optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.cli import main
from rtc.control.inject import modal_surface
from rtc.gateway import Client, client_endpoint
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import dm_output

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]


def rtc(conf, *argv, capsys, timeout: float = 15.0) -> tuple[int, str, str]:
    """The `rtc` CLI on the loop; answers awaited `timeout` s (not the CLI's 2 s: a loaded machine)."""
    code = main([*argv, "--conf", str(conf.path), "--timeout", str(timeout)])
    out, err = capsys.readouterr()
    return code, out, err


class Bench:
    """A running loop with its gateway, calibrated, a static tilt on the injection channel."""

    def __init__(self, conf):
        self.conf = conf
        self.model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, self.model))
        self.tilt = inject_seen(conf, self.model, 2, modal_surface(optics.modes.zernike(self.model, 3), {2: 0.2}, first_index=2))
        self.dm = streams.open(dm_output(conf))

    def residual_fraction(self, frames: int = 20) -> float:
        return float(np.mean([self.model.phase_rms(f) for f in next_frames(self.dm, frames)])) / self.tilt

    def fraction(self, gain: float) -> float:
        leak = self.conf.control.leak
        return (1 - leak) / (1 - leak + gain)

    def settled_at(self, gain: float) -> bool:
        return abs(self.residual_fraction(5) - self.fraction(gain)) < 0.01


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    with running_loop(tmp_path_factory.mktemp("gwloop"), procs=(*RT_PROCS, "gateway")) as conf:
        b = Bench(conf)
        yield b
        b.dm.close()


def test_rtc_set_gain_moves_the_closed_loop_residual_to_the_new_integrator_fraction(bench, capsys):
    conf = bench.conf
    assert rtc(conf, "set", "ctrl.gain", "0.2", capsys=capsys)[0] == 0
    assert rtc(conf, "set", "ctrl.loop", "true", capsys=capsys)[0] == 0
    wait_for(lambda: bench.settled_at(0.2), 20, "the loop to settle at gain 0.2")
    assert bench.residual_fraction() == pytest.approx(bench.fraction(0.2), abs=0.01)  # 0.048
    code, out, _ = rtc(conf, "set", "ctrl.gain", "0.05", capsys=capsys)
    assert code == 0 and out.strip() == "ctrl.gain = 0.05 (was 0.2)"
    wait_for(lambda: bench.settled_at(0.05), 20, "the loop to settle at gain 0.05")
    assert bench.residual_fraction() == pytest.approx(bench.fraction(0.05), abs=0.01)  # 0.167
    assert rtc(conf, "set", "ctrl.gain", "0.2", capsys=capsys)[0] == 0
    wait_for(lambda: bench.settled_at(0.2), 20, "the loop to settle back at gain 0.2")


BAD_SETS = [
    (["set", "ctrl.gain", "NaN"], "not finite"),
    (["set", "ctrl.gain", "Infinity"], "not finite"),
    (["set", "ctrl.gain", "2.5"], "out of range"),
    (["set", "ctrl.gain", "-0.1"], "out of range"),
    (["set", "ctrl.gain", "fast"], "string"),
    (["set", "ctrl.gain", "[0.1, 0.2]"], "gain"),
    (["set", "ctrl.mode_gain", "[1, 2]"], "values"),
    (["set", "ctrl.loop", "\"yes\""], "bool"),
    (["set", "ctrl.gian", "0.1"], "no parameter 'gian'"),
    (["set", "ctrll.gain", "0.1"], "no process 'ctrll'"),
    (["set", "ctrl.stroke_um", "5"], "out of range"),
]


@pytest.mark.parametrize("argv,match", BAD_SETS, ids=[" ".join(a[1:]) for a, _ in BAD_SETS])
def test_a_bad_set_is_refused_and_the_closed_loop_goes_on_unchanged(bench, capsys, argv, match):
    conf = bench.conf
    rtc(conf, "set", "ctrl.loop", "true", capsys=capsys)
    wait_for(lambda: bench.settled_at(0.2), 20, "the loop to settle at gain 0.2")
    pb = ParamBlock.open(conf.loop.name, "ctrl")
    st = StatusBlock.open(conf.loop.name, "ctrl")
    version, records, trips = pb.version, pb.records(), st.snapshot()["extra"]["watchdog_trips"]
    code, out, err = rtc(conf, *argv, capsys=capsys)
    assert code == 1 and match in err and len(err.strip().splitlines()) == 1
    n0 = st.loop_count
    wait_for(lambda: st.loop_count > n0 + 100, 10, "100 more ctrl frames")
    assert pb.version == version and pb.records() == records
    snap = st.snapshot()
    assert snap["state"] == "running" and snap["extra"]["watchdog_trips"] == trips
    assert bench.residual_fraction() == pytest.approx(bench.fraction(0.2), abs=0.01)
    pb.close()
    st.close()


def test_a_killed_gateway_leaves_the_loop_closed_and_a_restarted_one_serves_again(bench, capsys):
    """On the module's loop (after the tests that need it whole): restored to gain 0.2 at the end."""
    import os

    from rtc.runtime import runctl

    conf, b = bench.conf, bench
    rtc(conf, "set", "ctrl.loop", "true", capsys=capsys)
    wait_for(lambda: b.settled_at(0.2), 20, "the loop to settle")
    statuses = {p: StatusBlock.open(conf.loop.name, p) for p in RT_PROCS}
    gw = runctl.loop_pids(conf)["gateway"]
    os.kill(gw, signal.SIGKILL)
    try:
        wait_for(lambda: "gateway" not in runctl.loop_pids(conf), 10, "the gateway to die")
        counts = {p: s.loop_count for p, s in statuses.items()}
        wait_for(lambda: all(s.loop_count > counts[p] + 500 for p, s in statuses.items()), 10,
                 "500 more frames in every loop process without a gateway")
        assert all(s.snapshot()["state"] == "running" for s in statuses.values())
        assert b.residual_fraction() == pytest.approx(b.fraction(0.2), abs=0.01)
        assert rtc(conf, "status", capsys=capsys, timeout=2.0)[0] == 3  # no gateway: unreachable, said in one line
    finally:  # the module's later tests need a gateway, whatever failed here
        if "gateway" not in runctl.loop_pids(conf):
            runctl.start(conf, ("gateway",), timeout=60)
    code, out, _ = rtc(conf, "set", "ctrl.gain", "0.05", "--json", capsys=capsys)
    assert code == 0 and json.loads(out)["value"] == 0.05
    wait_for(lambda: b.settled_at(0.05), 20, "the loop to settle at the gain set through the new gateway")
    assert rtc(conf, "set", "ctrl.gain", "0.2", capsys=capsys)[0] == 0
    for s in statuses.values():
        s.close()


def test_a_killed_loop_process_loses_its_token_and_shows_dead_in_status(bench, capsys):
    """On the module's loop, last: mvm is started again at the end."""
    import os

    from rtc.runtime import runctl

    conf = bench.conf
    try:
        with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=15.0) as c:
            wait_for(lambda: c.live() == sorted((*RT_PROCS, "gateway")), 10, "every token, the gateway's too")
            sub = c.live_subscriber()
            os.kill(runctl.loop_pids(conf)["mvm"], signal.SIGKILL)

            def mvm_gone():
                while (s := sub.try_recv()) is not None:
                    if str(s.key_expr).endswith("/mvm") and s.kind == zenoh.SampleKind.DELETE:
                        return True
                return False
            wait_for(mvm_gone, 10, "the mvm token to be withdrawn")
            assert "mvm" not in c.live()
        code, out, _ = rtc(conf, "status", "--json", capsys=capsys)
        rows = json.loads(out)
        assert code == 0 and rows["mvm"]["alive"] is False and rows["mvm"]["token"] is False
        assert rows["ctrl"]["alive"] is True
    finally:
        runctl.start(conf, ("mvm",), timeout=60)  # the module's loop whole again for its stop
