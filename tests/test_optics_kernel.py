"""The numba camera kernel: same numbers as the model and the numpy reference, honest noise."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from rtc import config, optics
from rtc.optics import detector
from rtc.optics.reference import NumpyCamera


def conf_with(**detector_values):
    """The default conf with some optics.detector values replaced (validated by rtc.config)."""
    data = yaml.safe_load(config.DEFAULT_CONF.read_text())
    data["optics"]["detector"].update(detector_values)
    return config.loads(yaml.safe_dump(data), "test conf")


@pytest.fixture(scope="module")
def surface(optics_model):
    z = optics.modes.zernike(optics_model, 8)
    return np.ascontiguousarray(0.3 * z[2] - 0.2 * z[5] + 0.1 * z[7], dtype=np.float32)


def test_kernel_ports_equal_the_model_ports(optics_model, surface):
    kern = optics.CameraKernel(optics_model, conf_with(noise=False))
    out = np.empty(kern.shape, np.float32)
    kern.render(surface, out)
    expect = optics_model.ports(surface) * kern.flux_photons / optics_model.coupling_efficiency
    np.testing.assert_allclose(kern.port_flux, expect, rtol=2e-4, atol=1e-3 * expect.max())


def test_noiseless_kernel_frame_equals_the_numpy_reference(optics_model, surface):
    conf = conf_with(noise=False)
    kern, ref = optics.CameraKernel(optics_model, conf), NumpyCamera(optics_model, conf)
    a, b = np.empty(kern.shape, np.float32), np.empty(kern.shape, np.float32)
    kern.render(surface, a)
    ref.render(surface, b)
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-3)


def test_flat_frame_holds_the_conf_photons_above_the_dark(optics_model):
    conf = conf_with(noise=False)
    kern = optics.CameraKernel(optics_model, conf)
    out = np.empty(kern.shape, np.float32)
    kern.render(np.zeros(optics_model.dm_shape, np.float32), out)
    photons = out.sum() - kern.dark_e * out.size
    assert photons == pytest.approx(conf.optics.detector.flux_photons, rel=1e-4)


def test_spot_masks_recover_each_port_flux(optics_model, surface):
    conf = conf_with(noise=False)
    kern = optics.CameraKernel(optics_model, conf)
    out = np.empty(kern.shape, np.float32)
    kern.render(surface, out)
    masks = optics.spot_masks(conf)
    flux = np.tensordot(masks, out - kern.dark_e, axes=2)
    np.testing.assert_allclose(flux, kern.port_flux, rtol=1e-3, atol=0.05)


def test_spots_sit_on_a_hexagonal_grid_inside_the_frame():
    conf = config.load()
    pos = optics.spot_positions(conf)
    pitch = conf.optics.detector.spot_pitch_px
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert pos.shape == (19, 2)
    assert d.min(axis=1) == pytest.approx(np.full(19, pitch))
    assert np.sum(np.isclose(d[0], pitch)) == 6  # the centre spot has six neighbours
    assert np.all(pos > 0) and np.all(pos < np.array(conf.optics.detector.shape) - 1)


def test_a_frame_too_small_for_the_spots_is_refused():
    with pytest.raises(ValueError, match="optics.detector.shape"):
        optics.spot_positions(conf_with(shape=[20, 20]))


def test_source_off_renders_only_the_dark(optics_model, surface):
    kern = optics.CameraKernel(optics_model, conf_with(noise=False))
    out = np.empty(kern.shape, np.float32)
    kern.render(surface, out, source_on=False)
    np.testing.assert_allclose(out, kern.dark_e)
    assert not kern.port_flux.any()


def test_dark_noise_has_the_mean_and_variance_of_dark_plus_read_noise(optics_model):
    conf = conf_with(noise=True, dark_e=4.0, read_noise_e=1.5)  # below the normal threshold: exact Poisson
    kern = optics.CameraKernel(optics_model, conf)
    frames = np.empty((400, *kern.shape), np.float32)
    flat = np.zeros(optics_model.dm_shape, np.float32)
    for f in frames:
        kern.render(flat, f, source_on=False)
    n = frames.size
    var = 4.0 + 1.5 ** 2
    assert frames.mean() == pytest.approx(4.0, abs=5 * np.sqrt(var / n))
    assert frames.var() == pytest.approx(var, rel=5 * np.sqrt(2 / n) * 1.2)
    skew = np.mean((frames - 4.0) ** 3) / var ** 1.5
    assert skew == pytest.approx(4.0 / var ** 1.5, abs=0.05)  # Poisson's third moment survives


def test_bright_pixels_have_photon_noise_variance(optics_model):
    kern = optics.CameraKernel(optics_model, conf_with(noise=True))
    frames = np.empty((400, *kern.shape), np.float32)
    flat = np.zeros(optics_model.dm_shape, np.float32)
    for f in frames:
        kern.render(flat, f)
    mean, var = frames.mean(axis=0), frames.var(axis=0)
    bright = mean > 500
    expect = mean[bright] + kern.read_noise_e ** 2
    ratio = var[bright] / expect
    assert bright.sum() > 20
    assert np.mean(ratio) == pytest.approx(1.0, abs=5 * np.sqrt(2 / 400 / bright.sum()) * 3)


def test_the_same_seed_gives_the_same_frames_and_another_seed_does_not(optics_model, surface):
    conf = conf_with(noise=True)
    a, b = optics.CameraKernel(optics_model, conf), optics.CameraKernel(optics_model, conf)
    fa, fb = np.empty(a.shape, np.float32), np.empty(a.shape, np.float32)
    a.warmup()
    for _ in range(3):
        a.render(surface, fa)
        b.render(surface, fb)
    np.testing.assert_array_equal(fa, fb)
    data = yaml.safe_load(config.DEFAULT_CONF.read_text())
    data["loop"]["seed"] += 1
    c = optics.CameraKernel(optics_model, config.loads(yaml.safe_dump(data), "seed+1"))
    c.render(surface, fb)
    assert not np.array_equal(fa, fb)


def test_uint16_frames_are_rounded_and_clipped(optics_model):
    kern = optics.CameraKernel(optics_model, conf_with(dtype="uint16", noise=True, flux_photons=1.0e8))
    out = np.empty(kern.shape, np.uint16)
    kern.render(np.zeros(optics_model.dm_shape, np.float32), out)
    assert out.max() == 65535 and out.min() > 0


def test_render_refuses_a_surface_of_the_wrong_dtype(optics_model):
    kern = optics.CameraKernel(optics_model, conf_with())
    with pytest.raises(ValueError, match="float32"):
        kern.render(np.zeros(optics_model.dm_shape), np.empty(kern.shape, np.float32))


def test_changing_the_transfer_matrix_changes_the_ports_but_not_their_sum(optics_model, surface):
    from rtc.optics.lantern import haar_unitary

    kern = optics.CameraKernel(optics_model, conf_with(noise=False))
    out = np.empty(kern.shape, np.float32)
    u0 = optics_model.transfer
    try:
        kern.render(surface, out)
        before = kern.port_flux.copy()
        kern.set_transfer(haar_unitary(19, 99))
        kern.render(surface, out)
        assert not np.allclose(kern.port_flux, before, rtol=1e-2)
        assert kern.port_flux.sum() == pytest.approx(before.sum(), rel=1e-4)
    finally:
        kern.set_transfer(u0)


_ALLOC_PROBE = """
import sys, numba, numpy as np
from numba.core.runtime import rtsys
from rtc import config, optics
from rtc.optics.kernel import render
conf = config.load()
kern = optics.CameraKernel(optics.load_model(conf, cache_dir=sys.argv[1]), conf)
out = np.empty(kern.shape, kern.dtype)
surface = np.full(kern.model.dm_shape, 0.01, np.float32)

@numba.njit
def frames(n, surface, cam, scale, flux, out):  # calls the kernel from numba: no argument unboxing per frame
    for _ in range(n):
        render(surface, cam, scale, flux, out)

args = (kern.camera, kern.scale, kern.port_flux)
frames(1, surface, *args, out)
counts = []
for n in (1, 200):  # the call itself unboxes its arguments (one count per array), once per call
    before = rtsys.get_allocation_stats().alloc
    frames(n, surface, *args, out)
    counts.append(rtsys.get_allocation_stats().alloc - before)
print(counts[1] - counts[0])
"""


def test_render_allocates_no_memory_per_frame(optics_model, optics_cache):
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_NRT_STATS="1")
    res = subprocess.run([sys.executable, "-c", _ALLOC_PROBE, str(optics_cache)], capture_output=True, text=True,
                         timeout=120, env=env, cwd=str(config.PROJECT_ROOT))
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.split()[-1]) == 0  # numba allocations made by 199 extra frames


def test_footprints_integrate_to_one():
    windows, _ = detector.spot_footprints(config.load())
    np.testing.assert_allclose(windows.sum(axis=(1, 2)), 1.0, atol=1e-4)
