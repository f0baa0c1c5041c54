"""The DM flat: a FITS map loaded into channel 00 (conf ``dm.flat``), checked before anything is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtc.errors import RTCError

__all__ = ["flat_path", "load_flat"]


def flat_path(conf) -> Path | None:
    """The file conf ``dm.flat`` names (relative to the project's folder, as every conf path), or None."""
    from rtc.config import PROJECT_ROOT
    name = conf.dm.flat
    if not name:
        return None
    p = Path(name).expanduser()
    return p if p.is_absolute() else PROJECT_ROOT / p


def load_flat(conf) -> np.ndarray | None:
    """The DM flat of ``conf`` as float32 (actuators, actuators), um of surface; None without ``dm.flat``.

    Refused (RTCError naming the key, the file and the fault) if the file is missing or not FITS, or
    its first image is not the DM's shape, holds a non-finite value, or goes beyond the stroke
    (``optics.dm.stroke_um``).
    """
    p = flat_path(conf)
    if p is None:
        return None
    from astropy.io import fits
    where = f"dm.flat: {p}"
    try:
        with fits.open(p, memmap=False) as hdul:
            img = next((h for h in hdul if getattr(h, "is_image", False) and h.data is not None), None)
            if img is None:
                raise RTCError(f"{where}: no image HDU with data")
            flat = np.array(img.data, np.float64)
    except (OSError, ValueError) as exc:
        raise RTCError(f"{where}: cannot read it as FITS ({exc})") from None
    n, stroke = conf.optics.dm.actuators, conf.optics.dm.stroke_um
    if flat.shape != (n, n):
        raise RTCError(f"{where}: a map of shape {flat.shape}; the DM's is ({n}, {n}) (optics.dm.actuators)")
    bad = ~np.isfinite(flat)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise RTCError(f"{where}: {int(bad.sum())} non-finite values (the first at [{i}, {j}]: {flat[i, j]})")
    worst = float(np.abs(flat).max())
    if worst > stroke:
        i, j = np.unravel_index(int(np.abs(flat).argmax()), flat.shape)
        raise RTCError(f"{where}: {flat[i, j]:.4g} um at [{i}, {j}] is beyond the stroke, +-{stroke:g} um "
                       "(optics.dm.stroke_um)")
    return flat.astype(np.float32)
