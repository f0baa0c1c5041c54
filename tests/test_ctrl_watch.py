"""ctrl watches its own effect: a DM that stops updating holds the command; a set is stamped with its frame.

"""

import os
import signal
import time

import numpy as np
import pytest
from looptools import ClosedLoop, running_loop, wait_for

import streams
from rtc.params import StatusBlock
from rtc.runtime.proc import dm_channel, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]

def test_a_stalled_dmcomb_holds_the_command_until_the_dm_moves_again(tmp_path):
    with running_loop(tmp_path) as conf:
        loop = ClosedLoop(conf)
        ctrl = StatusBlock.open(conf.loop.name, "ctrl")
        ch = streams.open(dm_channel(conf, 1))
        pid = ctrl.snapshot()["pid"]
        dmcomb = StatusBlock.open(conf.loop.name, "dmcomb").snapshot()["pid"]
        assert pid and dmcomb
        os.kill(dmcomb, signal.SIGSTOP)
        try:
            wait_for(lambda: ctrl.snapshot()["state"] == "held", 30, "ctrl to hold the command")
            reason = ctrl.snapshot()["reason"]
            assert "dmcomb" in reason and "held" in reason, reason
            h1 = ch.read().data
            n1 = ctrl.snapshot()["loop_count"]
            wait_for(lambda: ctrl.snapshot()["loop_count"] > n1 + 200, 30, "ctrl to go on processing frames")
            np.testing.assert_array_equal(ch.read().data, h1)  # frames go by; the command does not move
        finally:
            os.kill(dmcomb, signal.SIGCONT)
        wait_for(lambda: ctrl.snapshot()["state"] == "running", 30, "ctrl to release the command")
        loop.wait_converged(30)
        ch.close()
        loop.close()


def test_a_set_is_stamped_with_the_first_frame_that_uses_it(tmp_path):
    with running_loop(tmp_path) as conf:
        loop = ClosedLoop(conf)
        ctrl = StatusBlock.open(conf.loop.name, "ctrl")
        wfsim = streams.open(stream_name(conf, "wfsim"))
        v0 = ctrl.snapshot()["extra"]["param_version"]
        assert v0 == loop.ctrl.version  # the loop's current parameters are the ones in use
        frame0, t0 = wfsim.cnt, time.monotonic_ns()
        loop.ctrl.set("gain", 0.05)
        version = loop.ctrl.version
        ex = wait_for(lambda: (e := ctrl.snapshot()["extra"])["param_version"] == version and e, 5,
                      "ctrl to take up the new gain")
        took_ms = (ex["param_ns"] - t0) * 1e-6
        frames = ex["param_frame"] - frame0
        print(f"set -> first frame using it: {took_ms:.3f} ms, {frames:.0f} camera frames")
        assert took_ms > 0  # after the set, and not some other version's stamp (how soon: gateway bench)
        assert 0 < ex["param_frame"] <= wfsim.cnt  # a camera frame counter, and one already taken
        wfsim.close()
        loop.close()
