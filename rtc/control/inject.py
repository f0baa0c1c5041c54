"""Modal shapes written into a DM channel: static injections for scans, tests and the smoke loop."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

import streams
from rtc.config import Section
from rtc.runtime.proc import dm_channel

__all__ = ["modal_surface", "write_channel", "parse_modes"]


def parse_modes(text: str) -> dict[int, float]:
    """Parse ``"2:0.21,4:0.21"`` (Noll index or mode number : rad RMS) into a dict."""
    out: dict[int, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            k, v = part.split(":")
            out[int(k)] = float(v)
        except ValueError:
            raise ValueError(f"mode amplitude {part!r} is not INDEX:RAD (e.g. 2:0.21)") from None
        if not np.isfinite(out[int(k)]):
            raise ValueError(f"mode amplitude {part!r} is not finite")
    return out


def modal_surface(modes: np.ndarray, amplitudes: Mapping[int, float], first_index: int = 0) -> np.ndarray:
    """Sum of ``amplitude * mode`` (rad RMS each) as a DM surface, um.

    Parameters
    ----------
    modes : ndarray (n, ny, nx)
        Basis as DM surfaces, um per rad RMS.
    amplitudes : mapping index -> rad RMS
        `index - first_index` is the row of `modes` (``first_index=2`` for Noll-indexed Zernikes).
    """
    surf = np.zeros(modes.shape[1:], np.float64)
    for idx, amp in amplitudes.items():
        row = idx - first_index
        if not 0 <= row < modes.shape[0]:
            raise ValueError(f"mode {idx} is outside the basis ({first_index}..{first_index + modes.shape[0] - 1})")
        surf += amp * modes[row]
    return surf.astype(np.float32)


def write_channel(conf: Section, channel: int, surface: np.ndarray) -> None:
    """Write a surface (um) into DM channel `channel` of the loop's DM (created if missing)."""
    stroke = conf.optics.dm.stroke_um
    surface = np.asarray(surface, np.float32)
    if not np.isfinite(surface).all():
        raise ValueError("the surface holds non-finite values; nothing was written")
    if np.abs(surface).max(initial=0.0) > stroke:
        raise ValueError(f"the surface reaches {np.abs(surface).max():.3f} um, beyond the stroke {stroke} um; nothing was written")
    name = dm_channel(conf, channel)
    try:
        s = streams.open(name, shape=surface.shape, dtype=np.float32)
    except streams.StreamNotFoundError:
        s = streams.create(name, surface.shape, np.float32)
    with s:
        s.write(surface)
