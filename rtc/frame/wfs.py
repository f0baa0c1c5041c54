"""Frame processing of the PLWFS: the math of the wfsproc process.

``signal_i = (sum_px w_i(px) (frame(px) - dark(px))) / (sum_j flux_j) - ref_i``

The 19 weighted photometry masks are stored sparse (pixel index, weight) so the per-frame cost is
the spot footprints, not the whole frame.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

__all__ = ["Photometry", "Spots", "extract"]


class Spots(NamedTuple):
    """The photometry masks, sparse: port i's pixels are ``index[start[i]:start[i + 1]]`` with ``weight``."""

    start: np.ndarray   # int64 (nports + 1,)
    index: np.ndarray   # int64, flat pixel indices
    weight: np.ndarray  # float64


@numba.njit(nogil=True, cache=True)
def extract(frame, dark, spots, ref, out):
    """``out = normalised (frame - dark) photometry - ref`` (flat frame and dark); returns the total flux."""
    start, index, weight = spots.start, spots.index, spots.weight
    flat = frame.ravel()
    dflat = dark.ravel()
    n = out.shape[0]
    total = 0.0
    for i in range(n):
        s = 0.0
        for j in range(start[i], start[i + 1]):
            px = index[j]
            s += weight[j] * (np.float64(flat[px]) - dflat[px])
        out[i] = s
        total += s
    if total > 0.0 and np.isfinite(total):
        inv = 1.0 / total
        for i in range(n):
            out[i] = out[i] * inv - ref[i]
    else:  # no light (or a corrupt frame): a zero signal, never NaN
        for i in range(n):
            out[i] = 0.0
    return total


class Photometry:
    """Extracts the port fluxes from detector frames with fixed weighted masks.

    Parameters
    ----------
    masks : ndarray, (nports, H, W)
        Photometry weights per port (e.g. `rtc.optics.spot_masks`). Weights below
        ``threshold`` times a mask's largest |weight| are dropped.
    """

    def __init__(self, masks: np.ndarray, threshold: float = 1e-3):
        masks = np.asarray(masks, np.float64)
        self.nports = masks.shape[0]
        self.frame_shape = masks.shape[1:]
        start = [0]
        index, weight = [], []
        for m in masks.reshape(self.nports, -1):
            keep = np.flatnonzero(np.abs(m) > threshold * np.abs(m).max())  # demixing weights can be < 0
            index.append(keep)
            weight.append(m[keep])
            start.append(start[-1] + keep.size)
        self.spots = Spots(np.asarray(start, np.int64), np.concatenate(index).astype(np.int64),
                           np.concatenate(weight).astype(np.float64))

    @classmethod
    def from_spots(cls, spots: Spots, frame_shape) -> Photometry:
        """The photometry of masks already sparse (a measured port map, `rtc.calib.ports`)."""
        self = cls.__new__(cls)
        self.nports = len(spots.start) - 1
        self.frame_shape = tuple(frame_shape)
        self.spots = Spots(np.asarray(spots.start, np.int64), np.asarray(spots.index, np.int64),
                           np.asarray(spots.weight, np.float64))
        return self

    def compute_into(self, frame: np.ndarray, dark: np.ndarray, ref: np.ndarray, out: np.ndarray) -> float:
        """Write the normalised, reference-subtracted signal into `out`; return the total flux.

        Parameters
        ----------
        frame : ndarray (H, W), uint16 or float32, ADU
        dark : ndarray (H, W) float32, ADU
        ref : ndarray (nports,) float32, normalised flux of the reference
        out : ndarray (nports,) float32, written in place
        """
        return extract(frame, dark, self.spots, ref, out)

    def warmup(self, dtype) -> None:
        """Compile the kernel for this frame dtype before the loop starts."""
        f = np.zeros(self.frame_shape, dtype)
        d = np.zeros(self.frame_shape, np.float32)
        r = np.zeros(self.nports, np.float32)
        self.compute_into(f, d, r, np.zeros(self.nports, np.float32))
