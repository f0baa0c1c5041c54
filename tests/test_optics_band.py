"""Broadband model, its kernel, exposure integration and spectral dispersion, against physics."""

from __future__ import annotations

import numpy as np
import pytest

from rtc import config, optics
from rtc.frame.wfs import Photometry
from rtc.optics import broadband, detector, simloop
from rtc.optics.bandkernel import BandCamera, exposure_weights


def conf_with(**kw):
    return simloop.derived_conf(None, **kw)


@pytest.fixture(scope="module")
def band(optics_model, optics_cache):
    return broadband.load_band(config.load(), build=True, cache_dir=optics_cache, mono=optics_model)


@pytest.fixture(scope="module")
def mono_band(optics_model, optics_cache):
    c = conf_with(band_um=[1.55], band_weights=[1.0])
    return c, broadband.load_band(c, build=True, cache_dir=optics_cache, mono=optics_model)


def test_one_band_at_the_centre_is_todays_model(optics_model, mono_band):
    _, b1 = mono_band
    np.testing.assert_array_equal(b1.matrices[0], optics_model.matrix)
    rng = np.random.default_rng(3)
    s = 0.05 * rng.standard_normal(optics_model.dm_shape)
    np.testing.assert_allclose(b1.ports(s), optics_model.ports(s), rtol=1e-12)


def test_the_band_kernel_renders_todays_frames_in_the_monochromatic_limit(optics_model, mono_band):
    c, b1 = mono_band
    ck, bc = optics.CameraKernel(optics_model, c), BandCamera(b1, c, symmetric=False)
    rng = np.random.default_rng(4)
    a, b = np.empty(ck.shape, np.float32), np.empty(ck.shape, np.float32)
    for _ in range(3):  # noise included: same generator, same order
        s = (0.05 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32)
        ck.render(s, a)
        bc.render(s, b)
        np.testing.assert_array_equal(a, b)


def test_the_symmetric_path_renders_the_general_paths_fluxes(band, optics_model):
    """The paired half-pupil products (LP modes real, even or odd) give the full complex product's fluxes."""
    c = conf_with(**{"detector.noise": False})
    fast, full = BandCamera(band, c), BandCamera(band, c, symmetric=False)
    assert fast.symmetric and not full.symmetric, fast.sym_reason
    z = optics.modes.zernike(optics_model, 20)
    rng = np.random.default_rng(9)
    out = np.empty(fast.shape, fast.dtype)
    for amp in (0.05, 2.0):  # rad RMS, in and far past the linear range
        s = np.tensordot(amp * rng.standard_normal(20) / np.sqrt(20), z, axes=1).astype(np.float32)
        fast.render(s, out)
        full.render(s, out)
        np.testing.assert_allclose(fast.spot_flux, full.spot_flux, rtol=1e-4, atol=1e-4 * full.spot_flux.max())


def test_the_state_memo_gives_the_same_frames_as_computing_again(band, optics_model):
    """An exposure's state kept from the frame before (`Memo`) gives the photons a fresh render gives."""
    c = conf_with(**{"detector.noise": False})
    a, b = BandCamera(band, c), BandCamera(band, c)
    rng = np.random.default_rng(10)
    s = [(0.1 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32) for _ in range(3)]
    out = np.empty(a.shape, a.dtype)
    for i in range(2):  # frames (s0, s1) then (s1, s2): a keeps s1, b forgets before each frame
        for cam in (a, b):
            cam.band.memo.valid[:] = 0 if cam is b else cam.band.memo.valid
            cam.surfaces[:2] = s[i:i + 2]
            cam.tweights[:2] = (0.25, 0.75)
            cam.render_states(2, out)
        np.testing.assert_array_equal(a.spot_flux, b.spot_flux)
    a.set_transfer(band._u0 @ np.diag(np.exp(0.1j * np.arange(19))))  # a new lantern forgets the kept states
    a.render(s[2], out)
    b.set_transfer(a.model._u0)
    b.render(s[2], out)
    np.testing.assert_array_equal(a.spot_flux, b.spot_flux)
    b.set_transfer(band.mono.transfer)


def test_power_is_conserved_in_every_band(band):
    """sum of ports = power in the guided LP modes of that band (U(lambda) unitary), <= 1."""
    rng = np.random.default_rng(5)
    for _ in range(2):
        s = 0.05 * rng.standard_normal(band.dm_shape)
        phi = band.mono.pupil_phase(s)
        for b in range(band.nbands):
            e = np.exp(1j * band.phase_scale[b] * phi)
            c_lp = band.lp[b] @ e
            a = band.matrices[b] @ e
            assert abs(np.sum(np.abs(a) ** 2) - np.sum(np.abs(c_lp) ** 2)) < 1e-12
            assert np.sum(np.abs(a) ** 2) <= 1.0
            u = band.transfer_at(b)
            assert np.abs(u.conj().T @ u - np.eye(band.nports)).max() < 1e-12


def test_modes_cut_off_at_long_wavelengths_lose_their_light(band):
    """V = 2 pi a NA / lambda drops below the LP32 cutoff (8.417) past ~1.57 um: 17 guided modes."""
    v_lo = band.meta["v_interval"][0]
    for b, v in enumerate(band.meta["v_numbers"]):
        assert band.guided[b].sum() == (19 if v > v_lo else 17)
        assert np.all(band.lp[b][~band.guided[b]] == 0)


def test_dephasing_follows_the_step_index_propagation_constants(band):
    """The transfer's phases grow linearly with L and vanish at lambda0; lower-order modes differ least."""
    b = 0
    p10 = np.angle(band.transfer_at(b)[0] / band._u0[0])
    d = broadband.dephasing(band.w_over_a[b], band.wavelengths_um[b], 10.0) - \
        broadband.dephasing(band.w0_over_a, band.mono.wavelength_um, 10.0)
    np.testing.assert_allclose(np.exp(1j * p10), np.exp(1j * d), atol=1e-9)
    d20 = broadband.dephasing(band.w_over_a[b], band.wavelengths_um[b], 20.0) - \
        broadband.dephasing(band.w0_over_a, band.mono.wavelength_um, 20.0)
    np.testing.assert_allclose(d20, 2 * d, rtol=1e-12)


def test_the_band_kernel_ports_equal_the_models(band, optics_model):
    c = config.load()
    cam = BandCamera(band, c)
    rng = np.random.default_rng(6)
    s = (0.05 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32)
    cam.render(s, np.empty(cam.shape, cam.dtype))
    p = band.ports(s.astype(np.float64))
    expect = p * c.optics.detector.flux_photons / band.coupling_efficiency
    np.testing.assert_allclose(cam.spot_flux, expect, rtol=2e-4)


def test_the_band_jacobian_equals_central_differences(band):
    z = optics.modes.zernike(band.mono, 3)
    jac = band.jacobian(z, channels=5)
    h = 1e-4
    for i in range(3):
        def f(a, i=i):
            s = band.signals(a * z[i].astype(np.float64), 5)
            return s / s.sum()
        np.testing.assert_allclose((f(h) - f(-h)) / (2 * h), jac[:, i], atol=2e-7)


def test_exposure_integration_is_the_time_average_of_the_dm_states(band, optics_model):
    c = conf_with(**{"detector.noise": False})
    cam = BandCamera(band, c)
    rng = np.random.default_rng(7)
    s1 = (0.05 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32)
    s2 = (0.05 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32)
    w = exposure_weights(np.array([0, 700]), 100, 1100, 4)  # samples at 225, 475, 725, 975 ns
    np.testing.assert_allclose(w, [0.5, 0.5])
    cam.surfaces[:4] = [s1, s1, s2, s2]
    cam.tweights[:4] = 0.25
    out = np.empty(cam.shape, cam.dtype)
    cam.render_states(4, out)
    mixed = cam.spot_flux.copy()
    cam.render(s1, out)
    f1 = cam.spot_flux.copy()
    cam.render(s2, out)
    np.testing.assert_allclose(mixed, 0.5 * (f1 + cam.spot_flux), rtol=1e-12)


def test_exposure_integration_gives_the_sinc_of_appendix_b(band, optics_model):
    """A DM tilt oscillating at f, sampled S times over a frame Te: the signal's amplitude is
    sinc-like, sin(pi f Te) / (S sin(pi f Te / S)) -> sinc(Te f) as S grows (linear regime)."""
    c = conf_with(**{"detector.noise": False})
    cam = BandCamera(band, c)
    tilt = optics.modes.zernike(optics_model, 1)[0]
    jac = band.jacobian(tilt[None])[:, 0]
    out = np.empty(cam.shape, cam.dtype)
    samples, f_te = 16, 0.4
    p0 = band.ports(np.zeros(band.dm_shape))
    p0 = p0 / p0.sum()
    a = 0.01
    amps = []
    t = (np.arange(samples) + 0.5) / samples - 0.5  # frame centred on t = 0
    for phase in (0.0, np.pi / 2):
        est = []
        for sgn in (1, -1):  # the odd part: the quadratic response cancels
            for i in range(samples):
                cam.surfaces[i] = (sgn * a * np.cos(2 * np.pi * f_te * t[i] + phase) * tilt).astype(np.float32)
            cam.tweights[:samples] = 1 / samples
            cam.render_states(samples, out)
            est.append(jac @ (cam.spot_flux / cam.spot_flux.sum() - p0) / (jac @ jac) / a)
        amps.append((est[0] - est[1]) / 2)
    expect = np.sin(np.pi * f_te) / (samples * np.sin(np.pi * f_te / samples))
    assert abs(amps[0] - expect) < 3e-3 * expect  # cos phase: the centred average
    assert abs(amps[1]) < 3e-3                     # sin phase averages out
    assert abs(expect - np.sinc(f_te)) < 0.01


@pytest.mark.parametrize("channels", [2, 5])
def test_dispersed_channel_sums_equal_the_undispersed_ports(band, optics_model, channels):
    cd = conf_with(**{"detector.spectral_channels": channels, "detector.spot_pitch_px": 3.0 * channels + 3,
                      "detector.shape": [80, 100], "detector.noise": False})
    c1 = conf_with(**{"detector.noise": False})
    cam_d, cam_1 = BandCamera(band, cd), BandCamera(band, c1)
    assert cam_d.nsignals == config.wfs_signals(cd) == 19 * channels
    rng = np.random.default_rng(8)
    s = (0.1 * rng.standard_normal(optics_model.dm_shape)).astype(np.float32)
    fd, f1 = np.empty(cam_d.shape, np.float32), np.empty(cam_1.shape, np.float32)
    cam_d.render(s, fd)
    cam_1.render(s, f1)
    dark = cd.optics.detector.dark_e
    per_spot = np.tensordot(detector.spot_masks(cd).astype(np.float64), fd - dark, axes=2)
    np.testing.assert_allclose(per_spot, cam_d.spot_flux, rtol=1e-4, atol=1e-3)  # demixing recovers every spot
    summed = per_spot.reshape(channels, 19).sum(axis=0)
    np.testing.assert_allclose(summed, np.tensordot(detector.spot_masks(c1).astype(np.float64), f1 - dark, axes=2), rtol=1e-4)
    np.testing.assert_allclose(band.signals(s.astype(np.float64), channels).reshape(channels, 19).sum(0),
                               band.ports(s.astype(np.float64)), rtol=1e-12)
    phot = Photometry(detector.spot_masks(cd))
    out = np.zeros(19 * channels, np.float32)
    total = phot.compute_into(fd, np.full(fd.shape, dark, np.float32), np.zeros(19 * channels, np.float32), out)
    np.testing.assert_allclose(total, cam_d.spot_flux.sum(), rtol=1e-3)  # its 1e-3 sparsity threshold


def test_overlapping_spectra_are_refused_by_name():
    with pytest.raises(ValueError, match="spot_pitch_px"):
        detector.spot_positions(conf_with(**{"detector.spectral_channels": 5, "detector.shape": [80, 100]}))
    with pytest.raises(ValueError, match="BandCamera"):
        optics.CameraKernel(None, conf_with(**{"detector.spectral_channels": 2, "detector.spot_pitch_px": 9.0}))


def test_more_channels_sense_more_modes(band):
    """Rank grows with the spectral channels: the dispersed 19 K signals see more Zernikes."""
    z = optics.modes.zernike(band.mono, 20)
    counts = []
    for k in (1, 5):
        s = np.linalg.svd(band.jacobian(z, channels=k), compute_uv=False)
        counts.append(int(np.sum(s > 0.1 * s[0])))
    assert counts[1] > counts[0]
    assert counts[0] <= 18


def test_band_cache_key_follows_the_band():
    k0 = broadband.band_key(config.load())
    assert broadband.band_key(conf_with(band_um=[1.55], band_weights=[1.0])) != k0
    assert broadband.band_key(conf_with(**{"lantern.dispersion_length_mm": 3.0})) != k0
    assert broadband.band_key(conf_with(**{"detector.flux_photons": 10.0})) == k0
    with pytest.raises(ValueError, match="band_weights"):
        broadband.band_of(conf_with(band_weights=[1.0, 2.0]))


def test_the_mono_camera_refuses_what_only_the_band_camera_does(optics_model):
    from rtc.optics.bandkernel import make_camera

    with pytest.raises(ValueError, match=r"optics.exposure_samples = 4 needs the band camera"):
        make_camera(conf_with(exposure_samples=4), optics_model)
    assert isinstance(make_camera(conf_with(), optics_model), optics.CameraKernel)
