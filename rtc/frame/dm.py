"""The DM's per-frame math: classify a channel, sum the enabled ones, clip to the stroke.

The one home of the stroke clip: ctrl's loop channel (`rtc.control.integrator`) and dmcomb's sum
both clip here, so nothing beyond the stroke reaches ``dm{NN}disp``.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["clip_stroke", "kind_of", "sum_channels", "ZERO", "NONZERO", "NONFINITE"]

ZERO, NONZERO, NONFINITE = 0, 1, 2  # what a channel holds (`kind_of`)


@numba.njit(nogil=True, cache=True)
def clip_stroke(out, stroke):
    """Clip ``out`` in place to [-stroke, stroke]; return the number of values clipped."""
    n = 0
    flat = out.reshape(-1)
    for i in range(flat.shape[0]):
        v = flat[i]
        if v > stroke:
            flat[i] = stroke
            n += 1
        elif v < -stroke:
            flat[i] = -stroke
            n += 1
    return n


@numba.njit(nogil=True, cache=True)
def kind_of(x):
    """ZERO (all zeros), NONZERO (finite) or NONFINITE (a NaN or inf somewhere) of a flat array."""
    k = ZERO
    for i in range(x.shape[0]):
        v = x[i]
        if not np.isfinite(v):
            return NONFINITE
        if v != 0.0:
            k = NONZERO
    return k


@numba.njit(nogil=True, cache=True)
def sum_channels(buf, kinds, enabled, stroke, out):
    """``out`` = the sum of the enabled channels of ``buf`` (nchan, npix), clipped to +-stroke.

    ``kinds[c]`` says what channel c holds (`kind_of`): all-zero channels are skipped, and a
    channel holding a non-finite value is left out of the sum and reported. Returns (bit mask
    of the enabled channels left out as non-finite, number of actuators clipped).
    """
    out[:] = 0.0
    bad = 0
    for c in range(buf.shape[0]):
        if not (enabled >> c) & 1:
            continue
        if kinds[c] == NONFINITE:
            bad |= 1 << c
        elif kinds[c] == NONZERO:
            row = buf[c]
            for i in range(out.shape[0]):
                out[i] += row[i]
    return bad, clip_stroke(out, stroke)
