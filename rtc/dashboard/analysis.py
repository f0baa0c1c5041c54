"""What the dashboard computes from the gateway's batches: modal rings, strip-chart bins, PSDs, rejection.

Pure numpy (no zenoh, no Bokeh), so it is tested on series made by hand. The PSD is
`rtc.control.psd.psd` (Welch) and the model is `rtc.control.tf.rejection` (appendix B): the same
code the dynamic experiment uses.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtc.control.psd import psd
from rtc.control.tf import rejection

__all__ = ["ModalRing", "Spectrum", "spectrum", "model_rejection", "measured_rejection"]


class ModalRing:
    """The last `capacity` frames of a modal stream (nmodes,), with their frame counters.

    Frames come in batches (``first_cnt``, frames); a batch that does not follow the previous one
    (a gap, or a re-created stream) starts a new contiguous run.
    """

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.values: np.ndarray | None = None  # (capacity, nmodes) float32, once the first batch came
        self.cnt = np.zeros(self.capacity, np.int64)  # counter of each slot (0: empty)
        self.n = 0  # frames ever appended
        self.run_start = 0  # index (in frames ever appended) where the current contiguous run began

    @property
    def last_cnt(self) -> int:
        """Counter of the newest frame (0 before any)."""
        return int(self.cnt[(self.n - 1) % self.capacity]) if self.n else 0

    def append(self, first_cnt: int, frames: np.ndarray) -> None:
        """Add a batch of frames ``first_cnt, first_cnt + 1, ...``."""
        frames = np.asarray(frames, np.float32)
        if frames.ndim != 2 or not len(frames):
            return
        if self.values is None or self.values.shape[1] != frames.shape[1]:
            self.values = np.zeros((self.capacity, frames.shape[1]), np.float32)
            self.n = self.run_start = 0
        if self.n and first_cnt != self.last_cnt + 1:
            self.run_start = self.n
        over = len(frames) - self.capacity
        if over > 0:  # a batch longer than the ring: its newest frames
            frames, first_cnt = frames[over:], first_cnt + over
        idx = (self.n + np.arange(len(frames))) % self.capacity
        self.values[idx] = frames
        self.cnt[idx] = first_cnt + np.arange(len(frames))
        self.n += len(frames)

    def run(self, min_cnt: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The newest contiguous run of frames with counter >= `min_cnt`: (counters, values (k, nmodes))."""
        if self.values is None:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        k = min(self.n - self.run_start, self.capacity)
        if min_cnt > 0:  # counters of a run are consecutive: only its newest frames can be >= min_cnt
            k = min(k, max(0, self.last_cnt - int(min_cnt) + 1))
        idx = (self.n - k + np.arange(k)) % self.capacity
        cnt, vals = self.cnt[idx], self.values[idx]
        keep = cnt >= min_cnt
        return cnt[keep], vals[keep]

    def binned_since(self, after_cnt: int, bin_frames: int, squares: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Means of `bin_frames` consecutive frames newer than `after_cnt`, whole bins only.

        ``squares``: means of the squared values (for an RMS over the bin).

        Bins are aligned on counters (a bin holds counters ``b*bin .. b*bin + bin - 1``), so two
        callers get the same points. Returns (bin end counters, means (nbins, nmodes)).
        """
        cnt, vals = self.run(after_cnt + 1)  # copies only the frames not yet binned
        if not len(cnt):
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        b = int(bin_frames)
        first = -(-max(after_cnt + 1, int(cnt[0])) // b) * b  # first whole bin not yet returned
        end = (int(cnt[-1]) + 1) // b * b  # counters below this are in whole bins
        keep = (cnt >= first) & (cnt < end)  # a contiguous run: a multiple of b frames
        vals = vals[keep].astype(np.float64) ** (2 if squares else 1)
        nb = len(vals) // b
        if nb == 0:
            return np.zeros(0, np.int64), np.zeros((0, vals.shape[1]), np.float32)
        return first + b * np.arange(1, nb + 1) - 1, vals[:nb * b].reshape(nb, b, -1).mean(axis=1)


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """A modal PSD: f (Hz), p (nf, nmodes) rad^2/Hz, from `frames` frames ending at counter `last_cnt`."""

    f: np.ndarray
    p: np.ndarray
    frames: int
    last_cnt: int


def spectrum(cnt: np.ndarray, values: np.ndarray, rate_hz: float, nperseg: int, max_frames: int) -> Spectrum | None:
    """The Welch PSD of the newest `max_frames` frames of a contiguous run; None if under 2 segments."""
    if len(cnt) < 2 * nperseg:
        return None
    cnt, values = cnt[-max_frames:], values[-max_frames:]
    f, p = psd(values, rate_hz, nperseg)
    return Spectrum(f, p, len(cnt), int(cnt[-1]))


def measured_rejection(closed: Spectrum, open_: Spectrum) -> tuple[np.ndarray, np.ndarray]:
    """|h_rej|^2 per mode as PSD(closed) / PSD(open), zero frequency dropped: (f, ratio (nf-1, nmodes))."""
    if closed.p.shape != open_.p.shape:
        raise ValueError(f"closed- and open-loop PSDs differ in shape: {closed.p.shape} vs {open_.p.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        return closed.f[1:], closed.p[1:] / open_.p[1:]


def model_rejection(f: np.ndarray, gain: float, leak: float, rate_hz: float, tau_s: float) -> np.ndarray | None:
    """|h_rej(f)|^2 of appendix B for a mode of gain `gain` and leak `leak`; None for gain 0 (no loop)."""
    if not gain > 0:
        return None
    return np.abs(rejection(f, gain, leak, 1.0 / rate_hz, tau_s)) ** 2
