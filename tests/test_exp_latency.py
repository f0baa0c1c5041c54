"""The latency experiment on a private loop: the delay follows the camera's readout latency, frame by frame."""

import json
import math

import pytest
from looptools import make_conf, running_loop

from rtc.cli import main as rtc_main
from rtc.exp import latency
from rtc.exp.common import ExperimentError
from rtc.params import ParamBlock

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(600)]

POKES = 40


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("latency")
    conf = make_conf(tmp)
    with running_loop(tmp, conf=conf, procs=("dmcomb", "camsim", "wfsproc")):
        yield conf


@pytest.fixture(scope="module")
def results(loop):
    """The experiment at the conf's readout latency (2.2 frames) and at 0.6 frames."""
    conf = loop
    out = {2.2: latency.run(conf, pokes=POKES)}
    with ParamBlock.open(conf.loop.name, "camsim") as cam:
        cam.set("latency_frames", 0.6)
        try:
            out[0.6] = latency.measure(conf, pokes=POKES, seed=1)
        finally:
            cam.set("latency_frames", conf.loop.readout_latency_frames)
    return out


@pytest.mark.parametrize("L", [2.2, 0.6])
def test_pokes_are_answered_one_or_two_frames_after_the_frames_already_in_flight(results, L):
    res = results[L]
    assert res["readout_latency_frames"] == pytest.approx(L)
    assert res["valid"] > POKES // 2 and res["no_response"] == 0
    # released before the poke: k; sampled before it: up to k + floor(L); so the answer is k + floor(L) + 1
    # (the poke made the next sample) or k + floor(L) + 2 (it landed just too late for it). A camera
    # that releases a frame late (a loaded machine) can add one more, rarely.
    first = math.floor(L) + 1
    counts = {int(k): v for k, v in res["frames_to_response"].items()}
    print(f"L = {L}: frames to the response {sorted(counts.items())}")
    assert min(counts) >= first  # never before the frames already in flight
    assert max(counts, key=counts.get) in (first, first + 1)  # the usual answer (a late camera adds rare others)


@pytest.mark.parametrize("L", [2.2, 0.6])
def test_the_delay_spreads_over_one_frame_above_the_readout_latency(results, L):
    f = results[L]["delay_frames"]
    # percentiles, not extremes: a camera that wakes late for its sample catches a poke early or late
    assert L - 0.2 <= f["p5"] and f["median"] <= L + 1.3
    assert 0.5 < f["p95"] - f["p5"] < 1.5     # uniform poke phases: the spread of one frame


def test_lowering_the_readout_latency_shortens_the_delay_by_the_same_number_of_frames(results):
    shift = results[2.2]["delay_frames"]["mean"] - results[0.6]["delay_frames"]["mean"]
    assert shift == pytest.approx(1.6, abs=0.25)


def test_the_result_is_written_as_json_and_png_for_the_dynamic_experiment(results, loop):
    res = results[2.2]
    saved = latency.load(loop)
    assert saved["latency_ms"] == pytest.approx(res["latency_ms"])
    assert saved["loop_delay_frames"] >= math.floor(2.2) + 1
    assert open(res["files"]["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert len(json.loads(open(res["files"]["json"]).read())["samples"]["delay_ms"]) == res["valid"]


def test_rtc_exp_latency_runs_from_the_command_line(loop, capsys):
    assert rtc_main(["exp", "latency", "--conf", str(loop.path), "--pokes", "10", "--seed", "3"]) == 0
    assert "DM poke -> WFS signal" in capsys.readouterr().out


def test_a_loop_that_is_not_running_is_refused_with_a_clear_error(tmp_path):
    conf = make_conf(tmp_path)
    with pytest.raises(ExperimentError, match="not running"):
        latency.measure(conf, pokes=3)
