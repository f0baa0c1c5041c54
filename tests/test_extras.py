"""Every declared status extra of every RT process is set by its process on a running loop.

One real loop (module fixture) is driven through what each extra reports: a calibration and a
closed loop on a static aberration (residuals, latency, flux), a dark (wfsproc's dark frames), a
parameter set (ctrl's param marks), a non-finite and
an over-stroke DM channel (dmcomb), dmcomb stopped for a moment (ctrl holds), a watchdog threshold
below the command (ctrl trips), an interlock fraction below the command's peak (ctrl's interlock
trips). An extra counts as set when it left the 0 a fresh block holds.
"""

import os
import signal
import time

import numpy as np
import pytest
from looptools import RT_PROCS, running_loop, wait_for

import streams
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import dm_channel

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

# the extras each RT process declares, as its status block carries them (read from the running loop)
_declared: dict[str, tuple[str, ...]] = {}


@pytest.fixture(scope="module")
def seen(tmp_path_factory):
    from rtc import optics
    from rtc.calib import measured
    from rtc.calib.products import load_into_loop
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.control.inject import modal_surface, write_channel

    got: dict[str, dict[str, bool]] = {}
    with running_loop(tmp_path_factory.mktemp("extras"), procs=RT_PROCS) as conf:
        blocks = {p: StatusBlock.open(conf.loop.name, p) for p in RT_PROCS}
        got.update({p: {x: False for x in b.extra} for p, b in blocks.items()})

        def look(seconds=0.5, until=None):
            """Sample every extra for `seconds`, and on (up to 10 s) until extra `until` = (proc, name) is seen:
            a value the process resets at its next write shows only while the machine lets it run."""
            now = time.monotonic()
            end, give_up = now + seconds, now + 10.0
            while time.monotonic() < end or (until and not got[until[0]][until[1]] and time.monotonic() < give_up):
                for p, b in blocks.items():
                    for k, v in b.snapshot()["extra"].items():
                        got[p][k] |= bool(v != 0.0 and np.isfinite(v))
                time.sleep(0.05)

        model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, model))
        measured.run_dark(conf, nframes=50, load=False)  # the source off: wfsproc counts dark frames
        zern = optics.modes.zernike(model, 3)
        write_channel(conf, 2, modal_surface(zern, {2: 0.2, 4: 0.2}, first_index=2))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        ctrl.set("gain", 0.1)
        look(1.5)
        a = conf.optics.dm.actuators
        with streams.open(dm_channel(conf, 5)) as ch5:  # a free channel dmcomb sums
            ch5.write(np.full((a, a), np.nan, np.float32))
            look(0.3, until=("dmcomb", "bad_channels"))
            ch5.write(np.full((a, a), 10 * conf.optics.dm.stroke_um, np.float32))
            look(0.3, until=("dmcomb", "clipped"))
            ch5.write(np.zeros((a, a), np.float32))
        dmcomb = blocks["dmcomb"].snapshot()["pid"]
        os.kill(dmcomb, signal.SIGSTOP)
        try:  # the DM stops updating: ctrl holds its command (and counts it) within a few frames
            wait_for(lambda: blocks["ctrl"].snapshot()["extra"]["dm_holds"] > 0, 30,
                     "ctrl to hold its command while dmcomb is stopped")
        finally:
            os.kill(dmcomb, signal.SIGCONT)
        look(0.5)
        ctrl.set("divergence_rad", 0.01)
        look(1.0)
        ctrl.set("divergence_rad", 100.0)  # the interlock: the loop channel's peak above a tiny fraction of the stroke
        ctrl.set("interlock_frames", 5)
        ctrl.set("interlock_frac", 1e-6)
        ctrl.set("loop", True)
        look(0.5, until=("ctrl", "interlock_trips"))
        ctrl.close()
        for b in blocks.values():
            b.close()
    return got


CASES = [(p, x) for p, xs in {
    "camsim": ("flux", "late_us"),
    "wfsproc": ("flux", "dark_frames"),
    "mvm": ("residual_rms",),
    "ctrl": ("watchdog_trips", "param_version", "param_frame", "param_ns", "dm_holds", "dm_peak_frac",
             "interlock_trips"),
    "dmcomb": ("latency_us", "latency_us_median", "latency_us_p99", "bad_channels", "clipped"),
}.items() for x in xs]
# set only on an ImageStreamIO camera, which this native loop has not: a frame with no writetime
# (tests/test_isio_pywriter.py counts them), a rate keyword the camera driver publishes
ISIO_CAMERA_ONLY = [("wfsproc", "untimed_frames"), ("wfsproc", "camera_rate_hz")]


def test_the_cases_are_every_declared_extra(seen):
    assert sorted((p, x) for p, xs in seen.items() for x in xs) == sorted(CASES + ISIO_CAMERA_ONLY)


@pytest.mark.parametrize("proc,extra", CASES)
def test_every_declared_extra_is_set_by_its_process(seen, proc, extra):
    assert seen[proc][extra], f"{proc}'s status extra {extra!r} never left 0 on a running loop"
