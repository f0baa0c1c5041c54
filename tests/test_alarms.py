"""rtc.telemetry.alarms: rules refused at load with the key named, the gateway's evaluation
(duration, clear, acknowledge), and ctrl's compiled interlock counting its frames."""

import numpy as np
import pytest
from looptools import make_conf

from rtc.errors import ConfigError
from rtc.telemetry.alarms import AlarmEngine, interlock, parse_rules

GOOD = {"name": "residual", "when": "mvm.residual_rms > 0.5", "for_s": 1.0, "priority": 3, "action": "warn"}


@pytest.mark.parametrize("change, match", [
    ({"when": "mvm.residual > 0.5"}, r"alarms\[0\].when = 'mvm.residual > 0.5': mvm publishes no field 'residual'"),
    ({"when": "mvn.residual_rms > 0.5"}, r"no process 'mvn'"),
    ({"when": "mvm.residual_rms is big"}, r"expected 'PROC.FIELD OP NUMBER'"),
    ({"for_s": -1}, r"alarms\[0\].for_s = -1: a duration in s"),
    ({"for_s": "1s"}, r"alarms\[0\].for_s = '1s': a duration in s"),
    ({"priority": 9}, r"alarms\[0\].priority = 9: an integer 1 \(most urgent\) to 5"),
    ({"action": "page"}, r"alarms\[0\].action = 'page': one of warn, open_loop"),
    ({"action": "open_loop"}, r"an open_loop rule acts in ctrl's compiled guard"),
    ({"colour": "red"}, r"alarms\[0\] has unknown key 'colour'"),
    ({"name": "Bad Name"}, r"alarms\[0\].name = 'Bad Name'"),
])
def test_a_bad_rule_is_refused_when_the_conf_loads_naming_the_line_and_the_key(tmp_path, change, match):
    with pytest.raises(ConfigError, match=match) as err:
        make_conf(tmp_path, overrides={"alarms": [{**GOOD, **change}]})
    assert ", line " in str(err.value)


def test_two_rules_of_one_name_are_refused():
    with pytest.raises(ValueError, match=r"alarms\[1\].name = 'residual': expected a new"):
        parse_rules([GOOD, GOOD])


def _msg(proc, t, **extra):
    return {"proc": proc, "time_unix": t, "heartbeat_age_s": extra.pop("age", 0.01), "rate_hz": extra.pop("rate", 1000.0),
            "extra": extra}


def test_a_warn_rule_raises_after_its_duration_clears_and_goes_once_acknowledged(tmp_path):
    conf = make_conf(tmp_path, overrides={"alarms": [GOOD]})
    eng = AlarmEngine(conf)
    assert eng.update([_msg("mvm", 0.0, residual_rms=0.6)], 0.0) == []   # true, not yet for 1 s
    assert eng.update([_msg("mvm", 0.5, residual_rms=0.4)], 0.5) == []   # false again: the clock restarts
    assert eng.update([_msg("mvm", 1.0, residual_rms=0.7)], 1.0) == []
    (a,) = eng.update([_msg("mvm", 2.0, residual_rms=0.8)], 2.0)
    assert a["alarm"] == "residual" and a["priority"] == 3 and a["value"] == 0.8 and not a["acked"]
    assert eng.update([_msg("mvm", 3.0, residual_rms=0.9)], 3.0) == []   # raised once
    eng.update([_msg("mvm", 4.0, residual_rms=0.1)], 4.0)
    assert [x["state"] for x in eng.listing()] == ["cleared"]            # shown until acknowledged
    assert eng.ack("residual", "ann") and eng.listing() == []


def test_rules_on_every_process_and_on_the_loop_rate_sort_by_priority(tmp_path):
    rules = [{"name": "silent", "when": "*.heartbeat_age_s > 1.0", "for_s": 0, "priority": 2, "action": "warn"},
             {"name": "rate", "when": "camsim.rate_hz off 5% of loop.rate_hz", "for_s": 0, "priority": 1,
              "action": "warn"}]
    eng = AlarmEngine(make_conf(tmp_path, overrides={"alarms": rules}))
    got = eng.update([_msg("wfsproc", 1.0, age=3.0), _msg("camsim", 1.0, rate=940.0), _msg("mvm", 1.0)], 1.0)
    assert sorted((a["alarm"], a["proc"]) for a in got) == [("rate", "camsim"), ("silent", "wfsproc")]
    assert [a["alarm"] for a in eng.listing()] == ["rate", "silent"]
    assert eng.update([_msg("camsim", 2.0, rate=1040.0)], 2.0) == []  # within 5 %: no new alarm


def test_the_open_loop_rule_is_raised_when_ctrl_s_interlock_trips(tmp_path):
    rule = {"name": "dm_peak", "when": "ctrl.dm_peak_frac >= 0.98", "for_s": 0.05, "priority": 1, "action": "open_loop"}
    conf = make_conf(tmp_path, overrides={"alarms": [rule]})
    assert interlock(conf.alarms, conf.loop.rate_hz) == (0.98, 50)
    eng = AlarmEngine(conf)
    assert eng.update([_msg("ctrl", 0.0, interlock_trips=0.0, dm_peak_frac=0.5)], 0.0) == []
    (a,) = eng.update([_msg("ctrl", 0.1, interlock_trips=1.0, dm_peak_frac=0.99)], 0.1)
    assert a["action"] == "open_loop" and "opened the loop" in a["text"]


@pytest.mark.parametrize("frames", [1, 5, 50])
def test_ctrl_s_interlock_opens_the_loop_on_the_frame_the_peak_has_held_for_its_frames(frames):
    from processes import ctrl

    n, a = 3, 4
    w = ctrl.work(n, (a, a), np.zeros(8, np.int64))
    w.pv[ctrl.P.loop], w.pv[ctrl.P.stroke_um] = 1.0, 1.0
    w.pv[ctrl.P.interlock_frac], w.pv[ctrl.P.interlock_frames] = 0.9, frames
    ctl, ex = np.zeros(64, np.int64), np.zeros(len(ctrl.EXTRAS))
    w.dmflat[:] = 0.5
    assert ctrl.interlock(ctl, ex, w, 0) == 0 and ex[ctrl.X.dm_peak_frac] == 0.5
    w.dmflat[5] = -0.95  # the peak, at or above 90 % of the stroke from this frame on
    codes = [ctrl.interlock(ctl, ex, w, 0) for _ in range(frames + 3)]
    assert codes.index(ctrl.INTERLOCK) == frames - 1 and w.pv[ctrl.P.loop] == 0.0
    assert ex[ctrl.X.dm_peak_frac] == pytest.approx(0.95)
    assert codes[frames:] == [0, 0, 0]  # open: it acts no more
