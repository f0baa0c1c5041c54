"""Modal bases as DM surfaces (um), each normalised to 1 rad RMS of phase over the pupil.

- Zernike: hcipy's Zernike polynomials (Noll 2, 3, ...; piston excluded) over the pupil diameter,
  evaluated at the actuator positions (the DM is driven with the polynomial sampled on its
  actuators, as on the bench; outside the pupil the polynomial simply continues).
- LWE: per segment (the four regions between the spiders) a piston, a tip (x) and a tilt (y)
  about the segment's centroid, on the actuators that fall in the segment (actuators outside the
  pupil belong to the nearest segment): 12 modes, 11 degrees of freedom (their sum of pistons is
  a global piston).
- Hadamard: rows 1..n of the Sylvester-Hadamard matrix of order 4096, H[i, j] = (-1)^popcount(i & j),
  on the 2500 actuators (row 0, a piston, is skipped), each +-c with c setting 1 rad RMS.

The RMS is weighted by the open area of each pupil pixel with the mean (piston) removed, computed on
the model's own phase (influence functions included), so "1 rad" is what the lantern sees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rtc.optics import dm as _dm

__all__ = ["zernike", "zernike_on_actuators", "lwe", "hadamard", "basis", "normalise", "actuator_grid", "BASES"]

BASES = ("zernike", "lwe", "hadamard")


def actuator_grid(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """Actuator centres (x, y), m, each (50, 50), rows = y."""
    m = model.meta
    a = _dm.actuator_coordinates(m["actuators"], model.actuators_across_pupil, m["pupil_diameter_m"])
    x, y = np.meshgrid(a, a)
    return x, y


def normalise(model: Any, shapes: np.ndarray) -> np.ndarray:
    """Scale each DM shape to 1 rad RMS of pupil phase; returns float32 surfaces, um."""
    out = np.empty(shapes.shape, dtype=np.float32)
    for i, s in enumerate(shapes):
        rms = model.phase_rms(s)
        if not rms > 1e-12:
            raise ValueError(f"mode {i} makes no phase over the pupil; it cannot be normalised")
        out[i] = s / rms
    return out


def _check_count(n: int, most: int, name: str) -> int:
    if not isinstance(n, (int, np.integer)) or not 1 <= n <= most:
        raise ValueError(f"{name} basis: n = {n!r}; allowed 1 <= n <= {most}")
    return int(n)


def zernike_on_actuators(actuators: int, actuators_across_pupil: float, diameter_m: float, n: int) -> np.ndarray:
    """hcipy's Zernikes Noll 2 .. n+1 (no radial cutoff) at the actuator centres, (n, a, a)."""
    import hcipy

    a = _dm.actuator_coordinates(actuators, actuators_across_pupil, diameter_m)
    x, y = np.meshgrid(a, a)
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([x.ravel(), y.ravel()]))
    zb = hcipy.make_zernike_basis(n, diameter_m, grid, starting_mode=2, radial_cutoff=False)
    return np.asarray(zb.transformation_matrix).T.reshape(n, actuators, actuators)


def zernike(model: Any, n: int) -> np.ndarray:
    """The first ``n`` non-piston Zernikes (Noll 2 .. n+1) as DM surfaces, (n, 50, 50) um.

    Up to the model's cached count (100) this uses numpy only; beyond, hcipy is imported.
    """
    n = _check_count(n, 1000, "zernike")
    cached = model.zernike_actuators
    if n <= cached.shape[0]:
        shapes = cached[:n].astype(np.float64)
    else:
        m = model.meta
        shapes = zernike_on_actuators(m["actuators"], model.actuators_across_pupil, m["pupil_diameter_m"], n)
    return normalise(model, shapes)


def _actuator_segments(model: Any) -> np.ndarray:
    """Segment label 1..4 of every actuator (nearest segment pixel of the pupil grid)."""
    from scipy import ndimage

    seg = model.segments
    _, (iy, ix) = ndimage.distance_transform_edt(seg == 0, return_indices=True)
    nearest = seg[iy, ix]
    m = model.meta
    px = _dm.pupil_coordinates(m["pupil_samples"], m["pupil_diameter_m"])
    x, y = actuator_grid(model)
    step = px[1] - px[0]
    cols = np.clip(np.rint((x - px[0]) / step).astype(int), 0, px.size - 1)
    rows = np.clip(np.rint((y - px[0]) / step).astype(int), 0, px.size - 1)
    return nearest[rows, cols]


def lwe(model: Any) -> np.ndarray:
    """The 12 LWE modes: (piston, tip, tilt) of segments 1..4 in that order, (12, 50, 50) um."""
    m = model.meta
    px = _dm.pupil_coordinates(m["pupil_samples"], m["pupil_diameter_m"])
    gx, gy = np.meshgrid(px, px)
    labels = _actuator_segments(model)
    x, y = actuator_grid(model)
    shapes = np.zeros((12, *model.dm_shape))
    for k in range(1, 5):
        w = model.amplitude * (model.segments == k)
        xc, yc = np.sum(w * gx) / w.sum(), np.sum(w * gy) / w.sum()
        inside = labels == k
        shapes[3 * (k - 1)] = inside
        shapes[3 * (k - 1) + 1] = inside * (x - xc)
        shapes[3 * (k - 1) + 2] = inside * (y - yc)
    return normalise(model, shapes)


def hadamard(model: Any, n: int | None = None) -> np.ndarray:
    """``n`` Hadamard patterns on the actuators (default: one per actuator), (n, 50, 50) um."""
    nact = model.dm_shape[0] * model.dm_shape[1]
    order = 1 << int(np.ceil(np.log2(nact + 1)))
    n = _check_count(nact if n is None else n, order - 1, "hadamard")
    rows = np.arange(1, n + 1)[:, None]
    cols = np.arange(nact)[None, :]
    signs = 1.0 - 2.0 * (np.bitwise_count(rows & cols) & 1)
    return normalise(model, signs.reshape(n, *model.dm_shape))


def basis(model: Any, name: str, n: int) -> np.ndarray:
    """The first ``n`` modes of a named basis: "zernike", "lwe" (n <= 12) or "hadamard"."""
    if name == "zernike":
        return zernike(model, n)
    if name == "lwe":
        _check_count(n, 12, "lwe")
        return lwe(model)[:n]
    if name == "hadamard":
        return hadamard(model, n)
    raise ValueError(f"modal basis {name!r} unknown; choose one of {', '.join(BASES)}")
