"""rtc exp firststage: the PLWFS behind a first-stage AO loop, in process (a short scan, its physics, the CLI)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtc import config
from rtc.exp import firststage


@pytest.fixture(scope="module")
def conf_file(tmp_path_factory, optics_cache):
    from looptools import make_conf

    return Path(make_conf(tmp_path_factory.mktemp("firststage"), overrides={"loop.cache_dir": str(optics_cache)}).path)


@pytest.fixture(scope="module")
def scan(conf_file):
    """Scale scan at s = 0, 1 and the first-stage Strehl 0.6 (about 0.98 at s = 1 on this conf)."""
    return firststage.run_firststage(conf_file, **{**firststage.QUICK, "strehls": (0.6,), "modes": ()})


def test_extra_pupil_phase_is_added_to_the_dms_phase(optics_model):
    """A DM surface's phase given as the extra pupil phase makes the same ports as the surface itself."""
    from rtc import optics

    conf = config.loads(config.DEFAULT_CONF.read_text().replace("noise: true", "noise: false"))
    kern = optics.CameraKernel(optics_model, conf)
    surf = (0.3 * optics.modes.zernike(optics_model, 4)[3]).astype(np.float32)
    frame = np.empty(kern.shape, kern.dtype)
    kern.render(surf, frame)
    direct = kern.port_flux.copy()
    pup = optics_model.phase_from_surface(surf).astype(np.float32)
    kern.render(np.zeros_like(surf), frame, pupil_phase=pup)
    np.testing.assert_allclose(kern.port_flux, direct, rtol=1e-4)
    assert abs(kern.port_flux - kern.scale * optics_model.ports(np.zeros_like(surf))).max() > 0.01 * direct.max()
    with pytest.raises(ValueError, match="pupil_phase"):
        kern.render(np.zeros_like(surf), frame, pupil_phase=pup.astype(np.float64))


def test_strehl_follows_the_marechal_law_of_the_residual_phase(scan):
    pts = scan["scan_scale"]
    assert [p["scale"] for p in pts][0] == 0.0 and pts[0]["fs_strehl"] == pytest.approx(1.0)
    for p in pts[1:]:  # Gaussian phase: <e^{i phi}> = exp(-var / 2), so S = exp(-var); measured frame by frame
        assert abs(p["fs_strehl"] - p["fs_strehl_from_variance"]) < 0.02 * p["fs_strehl"], p
    assert min(p["fs_strehl"] for p in pts) < 0.7 < 0.95 < pts[1]["fs_strehl"]


def test_ideal_sensor_beats_the_lantern_and_both_beat_no_loop(scan):
    base = scan["scan_scale"][0]["runs"]
    # no turbulence: the lantern corrects the NCPA as well as the ideal sensor (the leak's residual, plus noise)
    assert base["noiseless"]["lo_rad"] < 1.3 * base["ideal"]["lo_rad"]
    assert base["ideal"]["lo_rad"] < 0.2 * base["open"]["lo_rad"]
    for p in scan["scan_scale"][1:]:
        r = p["runs"]
        assert not any(r[k]["tripped"] for k in firststage.RUNS)
        assert r["ideal"]["lo_rad"] < r["noiseless"]["lo_rad"] < r["open"]["lo_rad"]
        assert r["ideal"]["strehl"] >= r["lantern"]["strehl"] - 1e-3
        assert r["ideal"]["strehl"] > r["open"]["strehl"]


def test_floor_and_strehl_follow_the_first_stage(scan):
    pts = sorted(scan["scan_scale"], key=lambda p: -p["fs_strehl"])
    floors = [p["floor_rad"] for p in pts]
    assert floors == sorted(floors) and floors[-1] > 3 * floors[1]       # more residual, more aliasing
    for run in ("lantern", "ideal"):
        s = [p["runs"][run]["strehl"] for p in pts]
        assert s == sorted(s, reverse=True)                             # Strehl rises with the first stage's


def test_cli_writes_numbers_and_figure(conf_file):
    assert firststage.main(["--conf", str(conf_file), "--quick", "--scan", "modes"]) == 0
    d = Path(config.load(conf_file).loop.run_dir) / "exp" / "firststage"
    res = json.loads((d / "result.json").read_text())
    assert (d / "firststage.png").is_file()
    assert [p["fs_modes"] for p in res["scan_modes"]] == [100] and res["scan_scale"] == []
    assert res["scan_modes"][0]["fs_strehl"] < 0.95
