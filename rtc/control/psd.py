"""The measured rejection transfer function: closed- over open-loop PSDs (Lin et al., Fig. 3)."""

from __future__ import annotations

import numpy as np

__all__ = ["psd", "rejection_from_psd"]


def psd(series: np.ndarray, rate_hz: float, nperseg: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD of each column of a time series.

    Parameters
    ----------
    series : ndarray, shape (nframes,) or (nframes, nmodes)
        Modal amplitudes per frame, rad.
    rate_hz : float
        Frame rate, Hz.
    nperseg : int
        Frames per Welch segment (Hann window, 50 % overlap); the resolution is rate/nperseg.

    Returns
    -------
    f : ndarray, shape (nperseg // 2 + 1,)
        Hz.
    p : ndarray, shape (nperseg // 2 + 1,) or (nperseg // 2 + 1, nmodes)
        rad^2 / Hz.
    """
    from scipy.signal import welch  # here, not at import: ctrl imports rtc.control and not this (0.5 s)

    x = np.asarray(series, dtype=np.float64)
    if x.ndim not in (1, 2) or x.shape[0] < nperseg:
        raise ValueError(f"time series of shape {x.shape} needs at least nperseg={nperseg} frames "
                         f"along its first axis")
    if not np.all(np.isfinite(x)):
        raise ValueError("time series has non-finite values")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"frame rate {rate_hz!r} Hz must be > 0")
    f, p = welch(x, fs=rate_hz, nperseg=nperseg, axis=0, detrend="constant")
    return f, p


def rejection_from_psd(open_loop: np.ndarray, closed_loop: np.ndarray, rate_hz: float,
                       nperseg: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """|h_rej(f)|^2 estimated as PSD(closed loop) / PSD(open loop).

    Parameters
    ----------
    open_loop, closed_loop : ndarray, shape (nframes,) or (nframes, nmodes)
        WFS modal signals logged with the loop open and closed (the same disturbance statistics).
    rate_hz : float
        Frame rate, Hz.
    nperseg : int
        Welch segment length, frames.

    Returns
    -------
    f : ndarray
        Hz (the zero frequency is dropped: detrending removes it).
    ratio : ndarray
        |h_rej|^2 per frequency (and per mode for 2-D input); compare with
        ``abs(rejection(f, ...)) ** 2``.
    """
    f, p_open = psd(open_loop, rate_hz, nperseg)
    _, p_closed = psd(closed_loop, rate_hz, nperseg)
    if p_open.shape != p_closed.shape:
        raise ValueError(f"open- and closed-loop series differ in modes: {np.shape(open_loop)} vs "
                         f"{np.shape(closed_loop)}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = p_closed[1:] / p_open[1:]
    return f[1:], ratio
