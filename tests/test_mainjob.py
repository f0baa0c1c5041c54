"""scripts/run.sh, the README's main job, end to end on a private loop: it starts the loop,
calibrates, closes it on the static injection, shows the status, and stops leaving nothing."""

import re
import subprocess

import pytest
from looptools import make_conf

from rtc import config
from rtc.ops.smoke import leftovers
from rtc.runtime import runctl

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(600)]

RESULT = re.compile(r"open (?P<open>[\d.]+) rad -> closed (?P<closed>[\d.]+) rad = (?P<pct>[\d.]+)% "
                    r"\(gain (?P<gain>[\d.]+), leak (?P<leak>[\d.]+) predict (?P<predict>[\d.]+)%\)")


def test_run_sh_closes_the_loop_to_the_integrators_fraction_and_stops_clean(tmp_path):
    conf = make_conf(tmp_path)
    try:
        out = subprocess.run(["bash", "scripts/run.sh", "--conf", str(conf.path), "--seconds", "6"],
                             cwd=config.PROJECT_ROOT, capture_output=True, text=True, timeout=400)
    finally:
        runctl.stop(conf, quiet=True)  # the script's own stop is what is tested; this one only cleans up after a failure
    print(out.stdout, out.stderr)
    assert out.returncode == 0, out.stderr
    got = RESULT.search(out.stdout)
    assert got, out.stdout
    assert float(got["open"]) == pytest.approx(0.3, rel=0.05)  # the default injection: 0.3 rad of tilt + defocus
    assert (float(got["gain"]), float(got["leak"])) == (conf.control.gain, conf.control.leak)
    # the leaky integrator's static fraction (1 - l) / (1 - l + g), on the loop's own calibration; the
    # script reads one DM map, whose noise-driven jitter (~0.007 rad, 2 points of 0.3 rad) adds to it
    assert float(got["pct"]) == pytest.approx(float(got["predict"]), abs=2.5)
    for proc in ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb", "gateway"):
        assert re.search(rf"^{proc}\s+\d+\s+running\s", out.stdout, re.M), proc  # the status table, every process
    assert f"loop {conf.loop.name} stopped; nothing left behind" in out.stdout
    assert not leftovers(conf)
