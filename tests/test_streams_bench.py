"""The stream benchmark runs end to end and writes its JSON (figures are not asserted)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.multiproc
@pytest.mark.timeout(900)  # a loaded machine starts 15 Python processes slowly
def test_the_benchmark_prints_figures_and_writes_json_with_c_and_python_side_by_side(tmp_path):
    out = tmp_path / "streams.json"
    run = subprocess.run(["bash", "scripts/bench_streams.sh", "--frames", "300", "--warmup", "50",
                          "--rounds", "1", "--no-bare", "--out", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=800)
    assert run.returncode == 0, run.stderr
    assert "Python/C" in run.stdout and "free-running" in run.stdout
    record = json.loads(out.read_text())
    for mode in ("paced", "free"):
        r = record["results"][mode]
        assert r["c"]["frames"] == r["python"]["frames"] == 250
        assert r["python"]["median_us"] > 0 and r["c"]["median_us"] > 0
        assert r["ratio_python_over_c"]["median_us"] == pytest.approx(
            r["python"]["median_us"] / r["c"]["median_us"])
