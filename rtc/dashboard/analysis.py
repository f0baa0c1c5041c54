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

__all__ = ["ModalRing", "StripBinner", "Spectrum", "spectrum", "model_rejection", "measured_rejection"]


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
        start, k = self.n % self.capacity, len(frames)
        if start + k <= self.capacity:  # (slices: a tenth of the time of an index array, at 10 batches a second)
            self.values[start:start + k] = frames
            self.cnt[start:start + k] = np.arange(first_cnt, first_cnt + k)
        else:
            idx = (start + np.arange(k)) % self.capacity
            self.values[idx] = frames
            self.cnt[idx] = np.arange(first_cnt, first_cnt + k)
        self.n += k

    def run(self, min_cnt: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The newest contiguous run of frames with counter >= `min_cnt`: (counters, values (k, nmodes))."""
        if self.values is None:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        k = min(self.n - self.run_start, self.capacity)
        if min_cnt > 0:  # counters of a run are consecutive: only its newest frames can be >= min_cnt
            k = min(k, max(0, self.last_cnt - int(min_cnt) + 1))
        start = (self.n - k) % self.capacity
        if start + k <= self.capacity:  # copies: the caller may use them outside the lock
            return self.cnt[start:start + k].copy(), self.values[start:start + k].copy()
        idx = (start + np.arange(k)) % self.capacity
        return self.cnt[idx], self.values[idx]

    def binned_since(self, after_cnt: int, bin_frames: int, squares: bool = False,
                     until_cnt: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Means of `bin_frames` consecutive frames newer than `after_cnt`, whole bins only.

        ``squares``: means of the squared values (for an RMS over the bin). ``until_cnt``: only
        the bins ending at or before that counter (two rings binned up to the same frame).

        Bins are aligned on counters (a bin holds counters ``b*bin .. b*bin + bin - 1``), so two
        callers get the same points. Returns (bin end counters, means (nbins, nmodes)).
        """
        cnt, x = self._bins(after_cnt, bin_frames, until_cnt)
        return cnt, (x ** 2 if squares else x).mean(axis=1)

    def _bins(self, after_cnt: int, bin_frames: int, until_cnt: int | None) -> tuple[np.ndarray, np.ndarray]:
        """The whole bins of `binned_since`: (bin end counters, frames (nbins, bin_frames, nmodes) float64)."""
        cnt, vals = self.run(after_cnt + 1)  # copies only the frames not yet binned
        b = int(bin_frames)
        if not len(cnt):
            return np.zeros(0, np.int64), np.zeros((0, b, 0))
        first = -(-max(after_cnt + 1, int(cnt[0])) // b) * b  # first whole bin not yet returned
        last = int(cnt[-1]) if until_cnt is None else min(int(cnt[-1]), int(until_cnt))
        end = (last + 1) // b * b  # counters below this are in whole bins
        nb = max(0, (end - first) // b)
        i0 = max(0, first - int(cnt[0]))  # a contiguous run: frame `first` is at index first - cnt[0]
        x = vals[i0:i0 + nb * b].astype(np.float64)
        return first + b * np.arange(1, nb + 1) - 1, x.reshape(nb, b, vals.shape[1])


class StripBinner:
    """The strip-chart points of several modal rings, as rows of one table (one page's state).

    Each ring is binned on its own counters (`ModalRing.binned_since`, whole bins of `bin_frames`
    after the last one taken); `take` returns the same number of new bins of every ring, so one
    update of the page's table holds one bin of each, and a ring's extra bins wait for the next
    call. A ring whose frames stopped coming for `stall_calls` calls is not waited for (its points
    are NaN) and its backlog is dropped when it comes back; at most `max_bins` pending bins of a
    ring are kept (the newest); a ring whose counters went back (its stream re-created) starts over.
    The means of the squared values (an RMS over a bin) are made for the rings named in `squares`.
    """

    def __init__(self, names: tuple[str, ...], bin_frames: int, max_bins: int, stall_calls: int = 5,
                 squares: tuple[str, ...] | None = None):
        self.bin_frames, self.max_bins, self.stall_calls = int(bin_frames), int(max_bins), int(stall_calls)
        self.squares = set(names if squares is None else squares)
        self.after = {n: 0 for n in names}  # counter of the last bin taken, per ring
        self._idle = {n: (-1, 0) for n in names}  # (frames appended at the last call, calls since that moved)

    def take(self, rings: dict[str, ModalRing]) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """New rows: (bin end counters of the first ring that has them all, {name: (means, means of the
        squares or None if `name` is not in `squares`), each (rows, nmodes)}); an empty ring is left
        out. Call under the rings' lock."""
        got, waited = {}, []
        for name in self.after:
            r = rings[name]
            if not r.n:
                continue
            if r.last_cnt < self.after[name]:
                self.after[name] = 0
            seen, idle = self._idle[name]
            idle = 0 if r.n != seen else idle + 1
            c, x = r._bins(self.after[name], self.bin_frames, None)
            if idle == 0 and self._idle[name][1] >= self.stall_calls and len(c):  # back after a stall
                self.after[name], c, x = int(c[-1]), c[:0], x[:0]
            self._idle[name] = (r.n, idle)
            got[name] = (c[-self.max_bins:], x[-self.max_bins:])
            if idle < self.stall_calls:
                waited.append(len(got[name][0]))
        n = min(waited, default=0)
        if n == 0:
            return np.zeros(0, np.int64), {}
        cnt, out = None, {}
        for name, (c, x) in got.items():
            k = min(n, len(c))
            means, sq = np.full((n, x.shape[2]), np.nan), None
            means[:k] = x[:k].mean(axis=1)
            if name in self.squares:
                sq = np.full((n, x.shape[2]), np.nan)
                sq[:k] = (x[:k] ** 2).mean(axis=1)
            if k:
                self.after[name] = int(c[k - 1])
            if cnt is None and k == n:
                cnt = c[:n]
            out[name] = (means, sq)
        return cnt, out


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
