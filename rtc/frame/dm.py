"""The DM channel combiner's math: sum the enabled channels, drop bad ones, clip to the stroke."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["ChannelSum", "combine_into"]


@numba.njit(nogil=True, cache=True)
def combine_into(chans, enabled, stroke, out):
    """Sum the enabled, finite channels of `chans` (nchan, ny, nx) into `out`, clipped to +-stroke.

    Returns (bit mask of the enabled channels left out for holding non-finite values,
    number of actuators clipped).
    """
    nchan = chans.shape[0]
    flat_out = out.ravel()
    flat_out[:] = 0.0
    bad = 0
    for c in range(nchan):
        if not (enabled >> c) & 1:
            continue
        ch = chans[c].ravel()
        finite = True
        for i in range(ch.size):
            if not np.isfinite(ch[i]):
                finite = False
                break
        if not finite:
            bad |= 1 << c
            continue
        for i in range(ch.size):
            flat_out[i] += ch[i]
    clipped = 0
    for i in range(flat_out.size):
        v = flat_out[i]
        if v > stroke:
            flat_out[i] = stroke
            clipped += 1
        elif v < -stroke:
            flat_out[i] = -stroke
            clipped += 1
    return bad, clipped


class ChannelSum:
    """Holds the buffers of the combiner; `combine` reads every channel (never torn) and sums.

    Parameters
    ----------
    nchan : int
        Number of channels.
    shape : tuple
        DM shape (actuators, actuators).
    stroke : float, um
        Largest |surface| written.
    """

    def __init__(self, nchan: int, shape: tuple[int, int], stroke: float):
        self.buf = np.zeros((nchan, *shape), np.float32)
        self.out = np.zeros(shape, np.float32)
        self.stroke = float(stroke)
        self.bad_channels = 0
        self.clipped = 0

    def combine(self, chans, enabled: int) -> np.ndarray:
        """Read every channel stream and return the clipped sum (a reused buffer)."""
        for c, s in enumerate(chans):
            s.read_into(self.buf[c])
        self.bad_channels, self.clipped = combine_into(self.buf, int(enabled), self.stroke, self.out)
        return self.out

    def warmup(self) -> None:
        combine_into(self.buf, 255, self.stroke, self.out)
