"""The control benchmark runs and reports the step beside its numpy baseline (no timing is asserted)."""

import re

from bench import control as bench


def test_the_benchmark_prints_the_step_and_its_ratio_to_numpy(capsys):
    assert bench.main(["--frames", "50", "--modes", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("numpy baseline (3 modes")
    assert re.search(r"LeakyIntegrator.step +median +[\d.]+ +p99 +[\d.]+ +max +[\d.]+ us +x *[\d.]+ baseline", out[1])
