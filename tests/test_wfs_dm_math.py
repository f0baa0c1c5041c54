"""The per-frame math of wfsproc and dmcomb, on plain numpy arrays, against independent answers."""

import numpy as np
import pytest

from rtc.control.inject import modal_surface, parse_modes
from rtc.frame.dm import NONFINITE, clip_stroke, kind_of, sum_channels
from rtc.frame.wfs import Photometry


def extract_ports(masks: np.ndarray, frame: np.ndarray, dark: np.ndarray) -> np.ndarray:
    """Plain-numpy port fluxes (no normalisation): the independent answer."""
    return np.tensordot(np.asarray(masks, np.float64), np.asarray(frame, np.float64) - dark, axes=([1, 2], [0, 1]))


def combine_into(chans, enabled, stroke, out):
    """dmcomb's sum as it runs: classify each channel, sum the enabled ones (flat), clip."""
    flat = chans.reshape(chans.shape[0], -1)
    kinds = np.array([kind_of(c) for c in flat], np.int64)
    return sum_channels(flat, kinds, enabled, stroke, out.reshape(-1))


def _masks(n=19, shape=(40, 40), sigma=0.8, seed=3):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    centres = rng.uniform(4, shape[0] - 4, size=(n, 2))
    return np.array([np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2)) for cy, cx in centres])


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_photometry_matches_a_plain_tensordot_and_normalises(dtype):
    masks = _masks()
    rng = np.random.default_rng(1)
    frame = rng.uniform(0, 500, size=masks.shape[1:]).astype(dtype)
    dark = np.full(masks.shape[1:], 20.0, np.float32)
    ref = rng.uniform(0, 0.1, 19).astype(np.float32)
    out = np.zeros(19, np.float32)
    phot = Photometry(masks, threshold=0.0)
    total = phot.compute_into(frame, dark, ref, out)
    flux = extract_ports(masks, frame, dark)
    assert total == pytest.approx(flux.sum(), rel=1e-6)
    np.testing.assert_allclose(out, flux / flux.sum() - ref, rtol=1e-5, atol=1e-7)


def test_photometry_of_a_dark_frame_is_zero_not_nan():
    masks = _masks()
    out = np.full(19, 7.0, np.float32)
    Photometry(masks).compute_into(np.zeros((40, 40), np.float32), np.zeros((40, 40), np.float32),
                                   np.ones(19, np.float32), out)
    assert np.all(out == 0.0)


def test_channel_sum_adds_enabled_channels_and_clips_to_the_stroke():
    chans = np.zeros((8, 4, 4), np.float32)
    chans[1] = 0.3
    chans[2] = 0.4
    chans[3, 0, 0] = 5.0
    out = np.zeros((4, 4), np.float32)
    bad, clipped = combine_into(chans, 0b1111, 1.0, out)
    assert bad == 0 and clipped == 1
    assert out[0, 0] == 1.0 and out[1, 1] == pytest.approx(0.7)
    bad, clipped = combine_into(chans, 0b0010, 1.0, out)  # only channel 1
    assert np.allclose(out, 0.3) and clipped == 0


def test_a_channel_with_a_nan_is_left_out_and_reported():
    chans = np.zeros((8, 4, 4), np.float32)
    chans[1] = 0.2
    chans[3, 2, 2] = np.nan
    chans[4, 1, 1] = np.inf
    out = np.zeros((4, 4), np.float32)
    bad, _ = combine_into(chans, 255, 1.0, out)
    assert bad == (1 << 3) | (1 << 4)
    assert np.isfinite(out).all() and np.allclose(out, 0.2)


def test_modal_surface_sums_modes_by_noll_index():
    modes = np.arange(3 * 2 * 2, dtype=np.float32).reshape(3, 2, 2)
    s = modal_surface(modes, {2: 1.0, 4: 0.5}, first_index=2)
    np.testing.assert_allclose(s, modes[0] + 0.5 * modes[2])
    with pytest.raises(ValueError, match="mode 9 is outside the basis"):
        modal_surface(modes, {9: 1.0}, first_index=2)


@pytest.mark.parametrize("text", ["2=0.1", "2:abc", "2:nan"])
def test_bad_injection_text_is_refused(text):
    with pytest.raises(ValueError, match="mode amplitude"):
        parse_modes(text)


def test_channel_kinds_and_the_clip_agree_with_numpy():
    rng = np.random.default_rng(4)
    x = rng.normal(0, 2, 100).astype(np.float32)
    assert kind_of(np.zeros(5, np.float32)) == 0 and kind_of(x) == 1
    x[7] = np.nan
    assert kind_of(x) == NONFINITE
    y = rng.normal(0, 2, (10, 10)).astype(np.float32)
    expect, beyond = np.clip(y, -1.5, 1.5), int(np.sum(np.abs(y) > 1.5))
    assert beyond > 0
    assert clip_stroke(y, 1.5) == beyond and np.array_equal(y, expect)
