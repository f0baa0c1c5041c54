"""The loop benchmark's arithmetic (bench/bench_loop.py): grid jitter, per-hop join, percentiles."""

import sys

import numpy as np
import pytest  # noqa: E402
from isio_tools import milk  # noqa: F401 - fixture
from looptools import wait_for

from bench.bench_loop import StampRecorder, hop_latencies, hop_streams, jitter_us, main, miss_causes, parse_pin, pct  # noqa: E402
from rtc import config
from streams import isio


def _stamps(cnt, t_ns):
    """(source_cnt, write_time_ns, source_time_ns) rows as the recorder keeps them."""
    cnt = np.asarray(cnt, np.int64)
    t = np.asarray(t_ns, np.int64)
    return np.stack([cnt, t, t], axis=1)


def test_grid_jitter_is_the_offset_from_the_frame_grid_even_after_a_skipped_slot():
    rng = np.random.default_rng(3)
    slots = np.array([0, 1, 2, 4, 5, 6, 9, 10])  # slots 3, 7, 8 skipped by the camera
    offsets_us = rng.uniform(-200, 200, slots.size)
    offsets_us -= np.median(offsets_us)
    t = 5_000_000_000 + slots * 1_000_000 + np.round(offsets_us * 1e3).astype(np.int64)
    dev = jitter_us(_stamps(np.arange(1, slots.size + 1), t), 1000.0)
    np.testing.assert_allclose(dev - np.median(dev), offsets_us - np.median(offsets_us), atol=1e-3)


def test_hops_are_joined_on_the_camera_frame_counter_and_skip_frames_a_stage_missed():
    t0 = 1_000_000
    rec = {
        "wfsim": _stamps([1, 2, 3, 4], [t0, t0 + 1000_000, t0 + 2000_000, t0 + 3000_000]),
        "wfssig": _stamps([1, 2, 4], [t0 + 10_000, t0 + 1020_000, t0 + 3030_000]),  # frame 3 missed
        "modeval": _stamps([1, 2, 4], [t0 + 15_000, t0 + 1025_000, t0 + 3040_000]),
        "loopch": _stamps([1, 2, 4], [t0 + 20_000, t0 + 1030_000, t0 + 3050_000]),
        "dm": _stamps([1, 2, 4], [t0 + 30_000, t0 + 1040_000, t0 + 3060_000]),
    }
    hops = hop_latencies(rec)
    np.testing.assert_allclose(hops["wfsim->wfssig"], [10.0, 20.0, 30.0])
    np.testing.assert_allclose(hops["wfssig->modeval"], [5.0, 5.0, 10.0])
    np.testing.assert_allclose(hops["loopch->dm"], [10.0, 10.0, 10.0])


def test_percentiles_of_an_empty_sample_are_nan_not_an_error():
    s = pct(np.zeros(0))
    assert s["n"] == 0 and np.isnan(s["median_us"])
    s = pct(np.arange(1001, dtype=float))
    assert (s["median_us"], s["p99_us"], s["max_us"]) == (500.0, 990.0, 1000.0)


def test_lost_frames_are_split_into_back_to_back_releases_and_late_reader_wakes():
    ms = 1_000_000
    rec = {
        # frame 3 is followed 0.1 ms later by frame 4 (a back-to-back release); frame 6 by frame 7 1 ms later
        "wfsim": _stamps([1, 2, 3, 4, 5, 6, 7, 8], [0, ms, 2 * ms, 2 * ms + ms // 10, 4 * ms, 5 * ms, 6 * ms, 7 * ms]),
        "wfssig": _stamps([1, 2, 4, 5, 7, 8], [50_000, ms + 50_000, 3 * ms, 4 * ms + 50_000, 6 * ms + 50_000,
                                               7 * ms + 50_000]),
    }
    assert miss_causes(rec, 1000.0) == {"lost": 2, "back_to_back": 1, "reader_late": 1}


def test_pins_name_loop_processes_and_online_cpus_or_the_option_is_refused():
    assert parse_pin("camsim=0,wfsproc=0") == {"camsim": 0, "wfsproc": 0}
    assert parse_pin("") == {}
    for bad in ("camsim", "nosuch=0", "camsim=x", "camsim=4096"):
        with pytest.raises(ValueError, match="--pin"):
            parse_pin(bad)


def test_the_hops_of_a_loop_on_imagestreamio_edges_are_read_off_the_imagestreamio_streams():
    sim, native = (config.load(config.PROJECT_ROOT / "conf" / c) for c in ("cacao.yaml", "plwfs.yaml"))
    assert hop_streams(sim) == {"wfsim": "isio:plcam", "wfssig": "cacao_wfssig", "modeval": "cacao_modeval",
                                "loopch": "dm00disp01", "dm": "isio:dm00disp"}
    assert hop_streams(native)["wfsim"] == "pl0_wfsim" and hop_streams(native)["dm"] == "dm00disp"


def test_a_loop_without_camsim_is_refused_naming_the_conf(capsys):
    with pytest.raises(SystemExit):
        main(["--conf", "conf/plwfs.yaml", "--c-relay", "unused", "--also", "conf/cacao-hw.yaml"])
    assert "cacao-hw.yaml: camera.source 'isio', camera.simulate False: no camsim runs" in capsys.readouterr().err


def test_the_recorder_keeps_the_stamps_of_imagestreamio_streams_on_the_project_clock(milk):
    """A camera and a DM map written as camsim and dmcomb write them (the DM's source: the camera frame),
    recorded as the bench records conf/cacao.yaml: the DM frame's source is the camera frame's cnt0 and write time."""
    import threading
    import time

    cam, dm = isio.create("cam", (4, 4), "uint16"), isio.create("dm", (5, 5), "float32")
    rec = StampRecorder({"wfsim": "isio:cam", "dm": "isio:dm"}, 1000)
    th = threading.Thread(target=rec.run, daemon=True)
    th.start()
    assert rec.ready.wait(30)  # both readers hold their semaphores

    def accounted(k, i):  # frame i of stream k kept or counted lost (paced on the recorder, not the clock)
        wait_for(lambda: rec.n[k] + rec.lost[k] >= i, 30, f"the recorder to take frame {i} of {k}")

    t_cam = {}
    for i in range(1, 51):
        k = cam.write(np.zeros((4, 4), np.uint16))
        t_cam[k] = cam.read()[1].write_time_ns
        accounted("wfsim", i)
        time.sleep(0.001)
        dm.write(np.zeros((5, 5), np.float32), source_cnt=k, source_time_ns=t_cam[k])
        accounted("dm", i)
    rec.stop.set()
    th.join(5)
    arr = rec.arrays()
    rec.close()
    cam.close()
    dm.close()
    for k in ("wfsim", "dm"):  # every frame kept or counted lost, never twice
        assert arr[k].shape[0] + rec.lost[k] == 50 and len(set(arr[k][:, 0])) == arr[k].shape[0]
    assert arr["dm"].shape[0] == 50 and arr["wfsim"].shape[0] == 50  # paced on the recorder: none lost
    for src, wt, st in arr["dm"]:
        # the camera frame's time, on the project clock (each side converts CLOCK_TAI: within a few us)
        # (and the DM frame after it: by 1 ms, or seconds when this test's thread is stalled by a loaded
        # machine, never by the TAI offset of 37 s that a clock mix-up would show)
        assert abs(st - t_cam[src]) < 100_000 and 0.5e6 < wt - st < 10e9
    np.testing.assert_array_equal(arr["wfsim"][:, 1], arr["wfsim"][:, 2])  # a camera frame is its own source
    assert set(arr["wfsim"][:, 0]) <= set(t_cam)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_bench_runs_on_a_clean_checkout_with_no_model_cache(tmp_path):
    """scripts/bench.sh on a fresh clone: the optical model is built first, as start does (it once
    stopped with ModelCacheError before anything built it). A short run, not a measurement."""
    import shutil
    import subprocess

    from looptools import make_conf

    if shutil.which("cc") is None:
        pytest.skip("no C compiler (cc) for the C relay")
    conf = make_conf(tmp_path, overrides={"loop.cache_dir": str(tmp_path / "empty_cache")})
    relay = tmp_path / "c_relay"
    subprocess.run(["cc", "-O2", "-o", str(relay), "bench/c_relay.c", "-pthread"], check=True, timeout=120)
    p = subprocess.run([sys.executable, "-m", "bench.bench_loop", "--conf", str(conf.path), "--c-relay", str(relay),
                        "--seconds", "1", "--no-search"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "building the optical model" in p.stdout and f"loop {conf.loop.name}: end to end" in p.stdout
    assert "private MB  locked MB  PSS MB" in p.stdout  # memory beside CPU, per process
    assert list((tmp_path / "empty_cache").glob("optics_*.npz"))
