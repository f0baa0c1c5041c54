"""The soak's verdicts (rtc.ops.soak): memory, counters, and missed frames against the machine's own noise."""

import numpy as np

from rtc.ops import soak


def _rows(missed_per_proc: int, frames: int = 100_000):
    def row(t, k):
        return {"t": t, **{p: {"rss_kib": 100_000, "missed": k * missed_per_proc, "loop_count": k * frames,
                                "alive": True, "written": k * frames} for p in soak.PROCS}}
    return [row(0.0, 0), row(50.0, 1), row(100.0, 2)]


def test_the_probe_counts_the_periods_it_overslept(tmp_path):
    period = 1_000_000
    lateness = [10_000, 2_500_000, 50_000, 999_999, 1_000_001]
    rec = np.array([[i * period, late, 0] for i, late in enumerate(lateness)], np.int64)
    path = tmp_path / "probe.bin"
    rec.tofile(path)
    n = soak.probe_noise(path, period)
    assert n["wakes"] == 5 and n["missed"] == 3  # 2 periods, then 1
    assert n["missed_fraction"] == 3 / 8 and n["wakes_late_over_1_period"] == 2


def test_missed_frames_within_twice_the_machines_noise_pass_and_beyond_it_fail():
    rows = _rows(missed_per_proc=300)  # 0.3 % of 100 000 frames a sample
    label = next(k for k in soak.summarise(None, rows, 2.0, {"missed_fraction": 0.002})["checks"] if "missed" in k)
    assert soak.summarise(None, rows, 2.0, {"missed_fraction": 0.002})["checks"][label]  # 0.3 % <= 2 x 0.2 %
    strict = soak.summarise(None, rows, 2.0, {"missed_fraction": 0.0001})
    assert not strict["passed"]  # 0.3 % against a quiet machine's 0.01 %: beyond the noise
    assert not soak.summarise(None, rows, 2.0, None)["passed"]  # no probe: the fixed 0.1 %


def test_few_missed_frames_pass_without_a_probe():
    assert soak.summarise(None, _rows(missed_per_proc=10), 2.0, None)["passed"]
