"""The optical-model cache: keyed by what it depends on, loaded without hcipy, clear when missing."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from rtc import config, optics
from rtc.optics import cache


def conf_from(edit):
    """The default conf after ``edit(data)`` on its YAML mapping (validated by rtc.config)."""
    data = yaml.safe_load(config.DEFAULT_CONF.read_text())
    edit(data)
    return config.loads(yaml.safe_dump(data), "test conf")


def test_loading_without_a_cache_says_how_to_build_it(tmp_path):
    with pytest.raises(optics.ModelCacheError, match="run: rtc model build --conf"):
        optics.load_model(config.load(), cache_dir=tmp_path)


def test_loading_the_cache_never_imports_hcipy(optics_model, optics_cache):
    probe = ("import sys; from rtc import config, optics; conf = config.load(); "
             f"m = optics.load_model(conf, cache_dir={str(optics_cache)!r}); "
             "k = optics.CameraKernel(m, conf); optics.modes.zernike(m, 20); optics.modes.lwe(m); "
             "print('hcipy' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                         cwd=str(config.PROJECT_ROOT))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"


def test_loaded_model_equals_the_built_one(optics_model, optics_cache):
    loaded = optics.load_model(config.load(), cache_dir=optics_cache)
    np.testing.assert_array_equal(loaded.matrix, optics_model.matrix)
    assert loaded.coupling_efficiency == optics_model.coupling_efficiency


@pytest.mark.parametrize("edit", [
    lambda d: d["optics"]["lantern"].update(f_number=6.0),
    lambda d: d["optics"]["lantern"].update(offset_lambda_over_d=[0.5, 0.0]),
    lambda d: d["optics"]["dm"].update(coupling=0.2),
    lambda d: d["loop"].update(seed=d["loop"]["seed"] + 1),
    lambda d: d["psfcam"].update(shape=[32, 32]),
])
def test_the_key_changes_with_what_the_model_depends_on(edit):
    assert cache.cache_key(conf_from(edit)) != cache.cache_key(config.load())


@pytest.mark.parametrize("edit", [
    lambda d: d["optics"]["detector"].update(flux_photons=1.0e4),
    lambda d: d["optics"]["detector"].update(noise=False),
    lambda d: d["control"].update(gain=0.1),
])
def test_the_key_ignores_what_the_camera_applies_at_run_time(edit):
    assert cache.cache_key(conf_from(edit)) == cache.cache_key(config.load())


def test_a_transfer_matrix_file_is_used_and_its_bytes_are_in_the_key(tmp_path, optics_model):
    from rtc.optics.lantern import haar_unitary

    path = tmp_path / "u.npy"
    np.save(path, haar_unitary(19, 5))
    conf = conf_from(lambda d: d["optics"]["lantern"].update(transfer=str(path)))
    key = cache.cache_key(conf)
    from rtc.optics.build import build_arrays

    arrays, meta = build_arrays(conf)
    np.testing.assert_allclose(arrays["transfer"], haar_unitary(19, 5))
    np.save(path, haar_unitary(19, 6))
    assert cache.cache_key(conf) != key


def test_a_non_unitary_transfer_file_is_refused_by_name(tmp_path):
    from rtc.optics.lantern import load_unitary

    path = tmp_path / "bad.npy"
    np.save(path, np.eye(19) * 1.1)
    with pytest.raises(ValueError, match="bad.npy.*not unitary"):
        load_unitary(path, 19)
    np.save(path, np.eye(18))
    with pytest.raises(ValueError, match=r"shape \(18, 18\)"):
        load_unitary(path, 19)


def test_a_cache_of_another_format_version_is_refused(tmp_path):
    conf = config.load()
    path = cache.cache_path(conf, tmp_path)
    cache.save_arrays(path, {"x": np.zeros(1)}, {"version": cache.MODEL_VERSION - 1, "key": cache.cache_key(conf)})
    with pytest.raises(optics.ModelCacheError, match="format v"):
        optics.load_model(conf, cache_dir=tmp_path)


def test_the_lantern_admits_exactly_19_lp_modes():
    from rtc.optics.lantern import v_number_for

    v, lo, hi = v_number_for(19)
    assert lo == pytest.approx(8.4172, abs=1e-3) and hi == pytest.approx(8.6537, abs=1e-3)  # j_2,2 and j_0,3
    assert lo < v < hi
    with pytest.raises(ValueError, match="ports = 20"):
        v_number_for(20)
