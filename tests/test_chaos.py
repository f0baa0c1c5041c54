"""The chaos soak, short: seeded kill -9 of RT processes beside an outside DM writer, measured from outside."""

import pytest
from looptools import make_conf

from rtc.ops import chaos

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(600)]


def test_a_short_chaos_run_keeps_the_dm_finite_the_loop_closed_and_leaves_nothing(tmp_path):
    conf = make_conf(tmp_path, overrides={"loop.supervise": True})
    res = chaos.run_chaos(conf, kills=3, minutes=0.25, seed=7)
    chaos.print_report(res)
    assert [r["proc"] for r in res["rows"]] == [proc for _, proc in chaos.run_plan(7, 3)]  # seeded
    assert res["dm_frames"] > 1000
    assert res["nonfinite"] == 0 and res["beyond_stroke"] == 0
    assert all(r["closed"] for r in res["rows"]), res["rows"]
    assert all(r["generation"] == r["generation_loaded"] for r in res["rows"])
    assert res["left_after_stop"] == []
    assert res["passed"]
