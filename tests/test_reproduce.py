"""scripts/reproduce.sh --quick: every experiment of the paper on its own (private) loop, measured, one report."""

import re

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.multiproc, pytest.mark.timeout(1600), pytest.mark.xdist_group("reproduce")]


def test_reproduce_quick_runs_the_five_experiments_and_writes_one_report(reproduced):
    p, out, confs = reproduced.proc, reproduced.out, reproduced.confs
    assert p.returncode == 0, reproduced.log()
    # a progress line per step, with the time spent and left
    progress = [ln for ln in p.stdout.splitlines() if re.match(r"\[\s*\d+/\d+\] \d+:\d\d spent, ~\d+:\d\d left: ", ln)]
    assert len(progress) == 4 * 3 + 5, p.stdout
    page = (out / "index.html").read_text()
    md = (out / "report.md").read_text()
    for name in ("latency", "static", "lwe", "dynamic", "stability"):
        assert (out / "figs" / f"{name}.png").stat().st_size > 1000, name
        assert f"figs/{name}.png" in page and f"figs/{name}.png" in md
    # the paper's numbers beside the model's and ours, for every experiment
    for quantity in ("loop latency", "static correction fraction", "LWE degrees of freedom sensed",
                     "0 dB of the rejection, gain 0.2", "selfRM err"):
        row = next(ln for ln in md.splitlines() if ln.startswith(f"| {quantity}"))
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", row.strip("|"))]
        assert len(cells) == 4 and cells[1] not in ("", "-") and cells[3] not in ("", "-"), row
    # the calibration was measured on each loop, not the model's
    assert "synthetic" not in md.split("Calibration used by each experiment:")[1].splitlines()[0]
    # what the experiments printed, and the environment
    assert "lwe:" in md and "static scan" in md
    for key in ("commit", "machine", "RLIMIT_MEMLOCK", "wall time"):
        assert key in page
    for c in confs.values():
        assert f"conf {c.path}" in md
