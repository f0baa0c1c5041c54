"""The chain and scale benchmarks (bench/chain.py, bench/scale.py) and the memory report (bench/memory.py):
each run for a second or two at a low rate on a private loop, their JSON checked for its fields and for
counts that add up. No timed asserts: the figures are the benchmarks' output."""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import pytest
from isio_tools import isio_lib  # noqa: F401 - fixture
from looptools import TEST_PUPIL_SAMPLES, make_conf

from bench import chain, memory, scale
from rtc import config

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

REPO = config.PROJECT_ROOT


def _relay(tmp: Path) -> str:
    exe = tmp / "c_relay"
    subprocess.run(["cc", "-O2", "-o", str(exe), str(REPO / "bench" / "c_relay.c"), "-pthread"], check=True, timeout=120)
    return str(exe)


def _small_conf(tmp: Path):
    return make_conf(tmp, overrides={"optics.pupil_samples": TEST_PUPIL_SAMPLES})


def _no_leftovers(tmp: Path) -> None:
    assert not [f for f in os.listdir("/dev/shm") if f.startswith(f"bch{os.getpid() % 100000}")]


@pytest.mark.timeout(900)  # a fresh clone builds the model and compiles the loops first
def test_chain_bench_writes_a_row_per_rate_whose_counts_add_up(isio_lib, tmp_path):
    conf = _small_conf(tmp_path)
    out = tmp_path / "chain.json"
    assert chain.main(["--conf", str(conf.path), "--c-relay", _relay(tmp_path), "--rates", "200,500",
                       "--seconds", "1.5", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["rate_hz"] for r in rows] == [200.0, 500.0]
    for r in rows:
        for key in ("processed_fraction", "e2e_median_us", "e2e_p99_us", "relay_median_us", "relay_p99_us"):
            assert isinstance(r[key], float) and math.isfinite(r[key]), (key, r[key])
        assert 0.0 <= r["processed_fraction"] <= 1.0 and r["processed_fraction"] > 0.5, r
        assert r["frames_written"] == int(r["rate_hz"] * 1.5) and 0 < r["frames_counted"] <= r["frames_written"]
        # no stage makes more frames than the one before it gave it
        p = r["processed"]
        assert p["dmcomb"] <= p["ctrl"] <= p["mvm"] <= p["wfsproc"] <= r["frames_counted"], r
        assert r["processed_fraction"] == min(p["dmcomb"], r["frames_counted"]) / r["frames_counted"]
        assert 0 < r["frames_recorded_at_dm"] <= p["dmcomb"]
        assert 0 < r["e2e_median_us"] <= r["e2e_p99_us"] <= r["e2e_p999_us"] <= r["e2e_max_us"]
        assert 0 < r["relay_median_us"] <= r["relay_p99_us"]
        for p in chain.CHAIN:
            m = r["memory_mb"][p]
            assert 0 < m["private_dirty_mb"] <= m["rss_mb"] and m["pss_mb"] > 0 and m["locked_mb"] >= 0
            assert r["cpu_percent"][p] >= 0
    _no_leftovers(tmp_path)


def test_chain_rates_out_of_range_are_refused_naming_the_option():
    for bad in ("", "abc", "5", "1000,200000"):
        with pytest.raises(ValueError, match="--rates"):
            chain.parse_rates(bad)
    assert chain.parse_rates("1000,2000") == [1000.0, 2000.0]


@pytest.mark.timeout(900)
def test_scale_quick_on_one_axis_writes_points_with_bounds(isio_lib, tmp_path):
    conf = _small_conf(tmp_path)
    out = tmp_path / "scale.json"
    assert scale.main(["--conf", str(conf.path), "--quick", "--only", "modes", "--seconds", "1", "--rate", "300",
                       "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert all(x > 0 for x in rec["copy_gbs"] + rec["gemv_gflops"])
    assert [(p["axis"], p["value"]) for p in rec["points"]] == [("modes", 5), ("modes", 500)]
    for p in rec["points"]:
        assert "error" not in p, p
        assert p["modes"] == p["value"] and 0.0 <= p["processed_fraction"] <= 1.0
        assert p["processed"]["dmcomb"] <= p["processed"]["wfsproc"] <= p["frames_counted"]
        for s in p["stages"].values():
            assert s["bound_us"] == max(s["memory_us"], s["flops_us"]) > 0
    # the modes' cost is in mvm's and ctrl's bytes: 100x the modes, more than 10x their bound
    small, large = (p["stages"] for p in rec["points"])
    assert large["ctrl"]["bytes"] > 10 * small["ctrl"]["bytes"] and large["mvm"]["flops"] == 100 * small["mvm"]["flops"]
    assert out.with_suffix(".png").stat().st_size > 0


def test_stage_work_counts_each_stages_bytes_and_flops_from_the_conf(tmp_path):
    conf = _small_conf(tmp_path)
    w = scale.stage_work(conf)
    n, m, a = conf.control.nmodes, 19, conf.optics.dm.actuators ** 2
    assert w["mvm"] == (4 * (n * m + m + n), 2.0 * n * m)
    assert w["ctrl"][1] == 2.0 * n * a and w["dmcomb"][0] == 4 * 9 * a
    b = scale.bounds_us(conf, gbs=10.0, gflops=1.0)
    assert b["ctrl"]["flops_us"] == pytest.approx(2.0 * n * a / 1e3)


def test_memory_breakdown_reports_every_step_of_a_process_in_a_fresh_interpreter(tmp_path):
    conf = _small_conf(tmp_path)
    rows = memory.breakdown("dmcomb", str(conf.path))
    libs = memory.imported_libraries("dmcomb")
    assert "numpy" in libs and "numba" in libs
    assert [r["step"] for r in rows] == [s for s, _ in memory.steps("dmcomb", str(conf.path), libs)]
    assert all(r["private_dirty_mb"] > 0 for r in rows)
    assert sum(r["added_private_dirty_mb"] for r in rows) == pytest.approx(rows[-1]["private_dirty_mb"])
    numba_row = next(r for r in rows if r["step"].startswith("numba"))
    assert numba_row["added_private_dirty_mb"] > 1.0  # numba and llvmlite are not free
    me = memory.smaps()
    assert me["private_dirty_mb"] > 0 and me["pss_mb"] > 0
