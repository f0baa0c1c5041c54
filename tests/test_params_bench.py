"""The block benchmark runs and reports every measurement (no timing is asserted)."""

import re

from bench import params as bench


def test_the_benchmark_prints_median_p99_max_and_a_ratio_for_each_call(capsys):
    assert bench.main(["--batches", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split("  median")[0].strip() for line in lines]
    assert names[0] == "baseline (empty call)" and "StatusBlock.tick" in names and "ParamBlock.version" in names
    for line in lines[1:]:
        assert re.search(r"median +[\d.]+ +p99 +[\d.]+ +max +[\d.]+ us +x +[\d.]+ baseline", line), line
