"""The modal disturbance (rtc.control.disturb): the AR(1) statistics of appendix A, seeding, live re-tuning."""

import numpy as np
import pytest

from rtc.control.disturb import ModalDisturbance


def _basis(n=3, shape=(6, 6), seed=1):
    return np.random.default_rng(seed).standard_normal((n, *shape)).astype(np.float32)


def _run(dist, nframes):
    c = np.zeros((nframes, dist.n))
    surf = np.zeros(dist.shape, np.float32)
    for i in range(nframes):
        dist.step(c[i], surf)
    return c


def test_ar1_part_has_the_stationary_rms_and_the_decorrelation_time_of_appendix_a():
    tc, amp = 10.0, np.array([0.05, 0.2, 0.0])
    c = _run(ModalDisturbance(_basis(), tc, amp, seed=7), 50_000)
    # 50000 frames / (2 tc) ~ 2500 independent samples: RMS to ~2%
    assert c.std(axis=0)[:2] == pytest.approx(amp[:2], rel=0.05)
    assert np.all(c[:, 2] == 0.0)
    for j in (0, 1):
        x = c[:, j] - c[:, j].mean()
        lag = int(tc)
        rho = np.dot(x[:-lag], x[lag:]) / np.dot(x, x)
        assert rho == pytest.approx(np.exp(-1.0), abs=0.05)


def test_the_surface_is_the_modal_sum_of_the_coefficients():
    basis = _basis()
    dist = ModalDisturbance(basis, 100.0, 0.1, static_rad=[0.3, 0.0, -0.2], seed=3)
    c, surf = np.zeros(3), np.zeros(basis.shape[1:], np.float32)
    for _ in range(5):
        dist.step(c, surf)
        expected = np.tensordot(c, basis.astype(np.float64), axes=1)
        np.testing.assert_allclose(surf, expected, rtol=1e-5, atol=1e-6)


def test_static_offsets_add_to_the_ar1_part():
    dist = ModalDisturbance(_basis(), 100.0, [0.1, 0.0, 0.0], static_rad=[0.0, 0.5, -0.25], seed=3)
    c = _run(dist, 10)
    np.testing.assert_array_equal(c[:, 1], 0.5)
    np.testing.assert_array_equal(c[:, 2], -0.25)
    assert np.ptp(c[:, 0]) > 0


def test_the_same_seed_gives_the_same_sequence_and_restart_repeats_it():
    a = _run(ModalDisturbance(_basis(), 50.0, 0.1, seed=11), 300)
    dist = ModalDisturbance(_basis(), 50.0, 0.1, seed=11)
    np.testing.assert_array_equal(_run(dist, 300), a)
    dist.restart()
    np.testing.assert_array_equal(_run(dist, 300), a)
    other = _run(ModalDisturbance(_basis(), 50.0, 0.1, seed=12), 300)
    assert not np.allclose(other, a)


def test_retune_keeps_the_state_scaled_to_the_new_amplitude():
    dist = ModalDisturbance(_basis(), 1e6, [0.1, 0.1, 0.0], seed=5)  # t_c huge: the state barely moves
    _run(dist, 10)
    z = dist.ar_state
    dist.retune(amplitude_rad=[0.2, 0.0, 0.3])
    z2 = dist.ar_state
    assert z2[0] == pytest.approx(2 * z[0])
    assert z2[1] == 0.0
    assert z2[2] != 0.0  # a mode switched on starts from a stationary draw
    dist.retune(tc_frames=10.0)
    assert dist.tc_frames == 10.0
    np.testing.assert_array_equal(dist.ar_state, z2)


@pytest.mark.parametrize("kwargs, match", [
    ({"amplitude_rad": [-0.1, 0, 0]}, ">= 0"),
    ({"amplitude_rad": [0.1, 0.1]}, "expected 1 or 3"),
    ({"static_rad": [np.nan, 0, 0]}, "not finite"),
    ({"tc_frames": 0.0}, "tc_frames"),
])
def test_bad_settings_are_refused_naming_the_setting(kwargs, match):
    args = {"tc_frames": 10.0, "amplitude_rad": 0.1, "static_rad": 0.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ModalDisturbance(_basis(), args["tc_frames"], args["amplitude_rad"], args["static_rad"], seed=1)
