"""Frozen-flow turbulence layers seen through a first-stage AO loop, as precomputed periodic screens.

One layer is a von Karman phase screen (hcipy's `power_spectral_density_von_karman`, r0 of the
layer at the science wavelength from its share of the Cn2 profile through hcipy's
`Cn_squared_from_fried_parameter` / `fried_parameter_from_Cn_squared`), drawn by FFT on a long
periodic strip aligned with the layer's wind: u along the wind (``length`` pixels), w across it
(``width`` pixels), pixel = the pupil sampling. Frozen flow carries the screen over the pupil
along +u at v: the pupil point at u sees S(u - v t), so a Fourier component
exp(2 pi i (k_u u + k_w w)) is seen at the temporal frequency f = -k_u v.

The first stage is a modal loop on the Fourier modes of the pupil inside a disc of radius
f_c = sqrt(N / pi) / D (N controlled modes; 45 actuators across make f_c = 22.5 / D for N = 1590):
in steady state it multiplies each controlled component by its rejection h_rej(k_u v) at its
own rate, gain, leak and latency (`rtc.control.tf.rejection`, the paper's appendix-B model) and
leaves the others (fitting error). So the residual of a frozen-flow layer is again a frozen-flow
screen, computed once: the per-frame cost is a gather and a blend (`rtc.atmo.residual`). Not
modelled: WFS noise, aliasing, chromatic/anisoplanatic terms, the loop's transient at start.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rtc.control.tf import rejection

__all__ = ["FirstStage", "layer_r0", "strip_spectrum", "synthesize", "strip_screen", "residual_gain",
           "theory_variance", "vk_psd"]


class FirstStage(NamedTuple):
    """The first-stage AO loop: modal correction of the Fourier modes inside a disc."""

    modes: int        # N controlled modes (0: no first stage)
    rate_hz: float    # its frame rate
    gain: float       # its integrator gain
    leak: float       # its leak (1 = pure integrator)
    delay_frames: float  # its latency tau in its own frames (tf.rejection's tau = delay / rate)
    diameter_m: float

    @property
    def cutoff(self) -> float:
        """f_c, cycles/m: the disc holding N modes of spacing 1/D."""
        return float(np.sqrt(self.modes / np.pi) / self.diameter_m)


def layer_r0(r0_500nm_m: float, weights, wavelength_um: float) -> np.ndarray:
    """Each layer's Fried parameter (m) at the wavelength, from the total r0 at 500 nm and Cn2 weights."""
    import hcipy

    w = np.asarray(weights, float)
    if np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"Cn2 weights {weights!r} must be >= 0 with a positive sum")
    cn2 = hcipy.Cn_squared_from_fried_parameter(r0_500nm_m, 500e-9) * w / w.sum()
    return np.array([hcipy.fried_parameter_from_Cn_squared(c, wavelength_um * 1e-6) if c > 0 else np.inf for c in cn2])


def vk_psd(f_cycles_per_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """The von Karman phase PSD, rad^2 m^2 per (cycle/m)^2, at |f| (hcipy's formula, 0 at f = 0).

    hcipy's `power_spectral_density_von_karman` is evaluated on a fine logarithmic grid of |f|
    and interpolated in log-log (it is a power law with a knee: the error is below 1e-6), since
    evaluating it on millions of grid points directly takes seconds.
    """
    import hcipy

    f = np.abs(np.asarray(f_cycles_per_m, float))
    pos = f > 0
    if not pos.any():
        return np.zeros(f.shape)
    lo, hi = f[pos].min(), f.max()
    fg = np.geomspace(lo, hi * (1 + 1e-9), 4096) if hi > lo else np.array([lo])
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([2 * np.pi * fg, np.zeros(fg.size)]))
    pg = np.asarray(hcipy.power_spectral_density_von_karman(r0_m, L0_m)(grid), float)
    out = np.zeros(f.shape)
    out[pos] = np.exp(np.interp(np.log(f[pos]), np.log(fg), np.log(pg))) if fg.size > 1 else pg[0]
    return out


def residual_gain(fu: np.ndarray, fw: np.ndarray, speed_mps: float, stage: FirstStage) -> np.ndarray:
    """Complex factor of each Fourier component after the first stage (1 outside its disc)."""
    out = np.ones(np.broadcast(fu, fw).shape, complex)
    if stage.modes <= 0:
        return out
    inside = fu ** 2 + fw ** 2 <= stage.cutoff ** 2
    f = (-fu * speed_mps * np.ones_like(fw))[inside]  # temporal frequency of the component, Hz (signed)
    te = 1.0 / stage.rate_hz
    out[inside] = rejection(f, stage.gain, stage.leak, te, stage.delay_frames * te)
    return out


def strip_spectrum(rng: np.random.Generator, length: int, width: int, pixel_m: float, r0_m: float, L0_m: float,
                   speed_mps: float, stage: FirstStage | None) -> np.ndarray:
    """The Fourier components c (length, width) of a periodic strip: von Karman, through the first stage.

    Axis 0 is u, along the wind, axis 1 is w, across. c_k = (a + i b) sqrt(PSD(k) dk^2) with
    a, b ~ N(0, 1), times the first stage's factor; the screen is Re sum c_k e^{2 pi i k.x}
    (`synthesize`), whose variance is sum PSD dk^2 at every point.
    """
    fu = np.fft.fftfreq(length, pixel_m)[:, None]
    fw = np.fft.fftfreq(width, pixel_m)[None, :]
    dk2 = 1.0 / (length * pixel_m * width * pixel_m)
    amp = np.sqrt(vk_psd(np.hypot(fu, fw), r0_m, L0_m) * dk2)
    if stage is not None:
        amp = amp * residual_gain(fu, fw, speed_mps, stage)
    return (rng.standard_normal((length, width)) + 1j * rng.standard_normal((length, width))) * amp


def synthesize(c: np.ndarray, shift_px: float = 0.0) -> np.ndarray:
    """The screen (length, width) float32 rad of spectrum ``c``, moved by ``shift_px`` along u (exactly)."""
    length, width = c.shape
    if shift_px:
        c = c * np.exp(-2j * np.pi * np.fft.fftfreq(length)[:, None] * shift_px)
    return np.ascontiguousarray((np.fft.ifft2(c) * (length * width)).real, dtype=np.float32)


def strip_screen(rng: np.random.Generator, length: int, width: int, pixel_m: float, r0_m: float, L0_m: float,
                 speed_mps: float, stage: FirstStage | None) -> np.ndarray:
    """One periodic strip (length, width) of phase, rad (`strip_spectrum` then `synthesize`)."""
    return synthesize(strip_spectrum(rng, length, width, pixel_m, r0_m, L0_m, speed_mps, stage))


def theory_variance(r0_m, L0_m: float, speeds, stage: FirstStage | None, nyquist: float | None = None,
                    nf: int = 4000, nth: int = 256) -> float:
    """Phase variance (rad^2) of the summed layers: sum over layers of the PSD times |residual gain|^2.

    Integrated in polar coordinates, independently of the FFT screens: over every frequency
    (``nyquist`` None), or over the square |f_u|, |f_w| <= ``nyquist`` cycles/m that screens
    sampled at pixel p hold (nyquist = 1 / (2 p)).
    """
    total = 0.0
    r0s = np.atleast_1d(np.asarray(r0_m, float))
    for r0, v in zip(r0s, np.broadcast_to(np.asarray(speeds, float), r0s.shape)):
        if not np.isfinite(r0):
            continue
        top = np.sqrt(2) * nyquist if nyquist is not None else 1000.0 / r0
        f = np.geomspace(1e-4, top, nf)
        th = (np.arange(nth) + 0.5) * 2 * np.pi / nth
        fu, fw = f[:, None] * np.cos(th)[None, :], f[:, None] * np.sin(th)[None, :]
        g2 = np.abs(residual_gain(fu, fw, v, stage)) ** 2 if stage is not None else np.ones(fu.shape)
        if nyquist is not None:
            g2 = g2 * ((np.abs(fu) <= nyquist) & (np.abs(fw) <= nyquist))
        ring = (vk_psd(f, r0, L0_m)[:, None] * g2).mean(axis=1) * 2 * np.pi * f  # per df
        total += float(np.trapezoid(ring, f))
    return total
