"""The start builds what the band camera needs: the band model's cache beside the monochromatic one (in-process)."""

from __future__ import annotations

from looptools import make_conf

from rtc import config
from rtc.optics import broadband
from rtc.optics.cache import cache_path
from rtc.runtime.runctl import ensure_model


def test_ensure_model_builds_the_band_cache_for_the_band_camera(tmp_path):
    conf = make_conf(tmp_path, base=config.PROJECT_ROOT / "conf" / "band.yaml",
                     overrides={"loop.cache_dir": str(tmp_path / "cache"), "optics.band_um": [1.53, 1.57],
                                "optics.band_weights": [1.0, 1.0]})
    assert not broadband.band_path(conf).exists()
    ensure_model(conf)
    assert cache_path(conf).is_file() and broadband.band_path(conf).is_file()
    assert broadband.load_band(conf).nbands == 2  # the cache camsim loads, for this conf's band
