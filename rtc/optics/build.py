"""Build the optical model of a conf with hcipy and write its cache.

The chain pupil field -> focal plane -> LP-mode overlap is linear in the pupil field, so it is one
complex matrix. With E0 the flat pupil field (SCExAO amplitude, total power 1), F the Fraunhofer
propagation to the lantern's focal plane at the injection's focal ratio, and psi_k the LP modes
(unit power) centred on the lantern position:

    c_k = <psi_k, F (E0 exp(i phi))> = sum_p conj((F^H psi_k)[p]) w_p E0[p] exp(i phi[p])

F^H psi_k is hcipy's backward Fraunhofer propagation of the mode (the exact adjoint), so the
matrix costs 19 propagations. It is stored over the pupil pixels only (amplitude > 0) as
``lp_matrix`` (19 x npup); the unitary U is stored apart (ports = U @ lp_matrix @ exp(i phi)),
so the drift experiment can change U at run time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rtc.optics import cache, dm, lantern, pupil
from rtc.optics.model import OpticalModel

__all__ = ["build_model", "build_arrays", "FOCAL_Q", "FOCAL_MARGIN", "CACHED_ZERNIKES"]

CACHED_ZERNIKES = 100  # Noll 2..101 sampled on the actuators, so modes.zernike needs no hcipy
FOCAL_Q, FOCAL_MARGIN = cache.FOCAL_Q, cache.FOCAL_MARGIN  # numerical choices of the build, in the cache key


def _focal_grid(conf: Any, core_radius_m: float):
    """The focal-plane grid (m) around the lantern, and the lantern position (m)."""
    import hcipy

    o = conf.optics
    res_m = o.wavelength_um * 1e-6 * o.lantern.f_number  # lambda/D in the focal plane = lambda F
    offset = np.array(o.lantern.offset_lambda_over_d, dtype=float) * res_m
    half = FOCAL_MARGIN * core_radius_m / res_m + float(np.abs(offset / res_m).max())
    grid = hcipy.make_focal_grid(FOCAL_Q, int(np.ceil(half)), spatial_resolution=res_m)
    return grid, offset, res_m


def psf_matrices(samples: int, shape: tuple[int, int], q: float) -> tuple[np.ndarray, np.ndarray]:
    """1-D matrix Fourier transforms pupil -> psfcam image, PSF = |My @ E @ Mx.T|^2.

    Pupil coordinates are in units of D, image coordinates in lambda/D with the origin on pixel
    (H//2, W//2); the sign convention is hcipy's (exp(-2 pi i u x)). Tests compare with hcipy.
    """
    x = (np.arange(samples) - (samples - 1) / 2) / samples
    uy = (np.arange(shape[0]) - shape[0] // 2) / q
    ux = (np.arange(shape[1]) - shape[1] // 2) / q
    my = np.exp(-2j * np.pi * uy[:, None] * x[None, :])
    mx = np.exp(-2j * np.pi * ux[:, None] * x[None, :])
    return my, mx


def build_arrays(conf: Any, cache_dir: str | Path | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Compute every cached array of the model (uses hcipy).

    Returns
    -------
    arrays : dict of ndarray
        amplitude, segments, pupil_index, influence, lp_matrix, transfer, lp_modes, psf_my, psf_mx.
    meta : dict
        Scalars: version, key, wavelength_um, V, core radius, focal sampling, coupling ...
    """
    import hcipy

    o = conf.optics
    n, d, lam = o.pupil_samples, o.pupil_diameter_m, o.wavelength_um * 1e-6
    ports = o.lantern.ports

    grid, amplitude, segments = pupil.make_pupil(n, d)
    influence = dm.influence_matrix(n, d, o.dm.actuators, o.dm.actuators_across_pupil, o.dm.coupling)

    v, v_lo, v_hi = lantern.v_number_for(ports)
    radius = lantern.core_radius_m(v, lam, o.lantern.core_na)
    fgrid, offset, res_m = _focal_grid(conf, radius)
    modes = hcipy.make_lp_modes(fgrid.shifted(-offset), v, radius)
    if len(modes) != ports:
        raise RuntimeError(f"hcipy found {len(modes)} LP modes at V = {v:.4f}, expected {ports}")
    lp_modes = np.asarray(modes.transformation_matrix).T  # (ports, focal samples), real

    # unit power in the pupil: a grey pixel (area fraction A) carries field A and power A, so the
    # power is the open area sum(A) w, not sum(A^2) w (which would bias the coupling by O(1/N))
    flat = amplitude.ravel() / np.sqrt(np.sum(amplitude.ravel()) * grid.weights)
    prop = hcipy.FraunhoferPropagator(grid, fgrid, focal_length=o.lantern.f_number * d)
    index = np.flatnonzero(amplitude.ravel() > 0)
    lp_matrix = np.empty((ports, index.size), dtype=np.complex128)
    for k in range(ports):
        back = prop.backward(hcipy.Wavefront(hcipy.Field(lp_modes[k].astype(complex), fgrid), lam))
        lp_matrix[k] = np.conj(np.asarray(back.electric_field)[index]) * (grid.weights * flat[index])

    tp = cache.transfer_path(conf)
    realistic = o.lantern.model == "realistic"
    if realistic:
        from rtc.optics import taper

        transfer = taper.realistic_transfer(conf, cache_dir)
    else:
        transfer = lantern.haar_unitary(ports, conf.loop.seed) if tp is None else lantern.load_unitary(tp, ports)
    from rtc.optics.modes import zernike_on_actuators

    zern = zernike_on_actuators(o.dm.actuators, o.dm.actuators_across_pupil, d, CACHED_ZERNIKES)
    my, mx = psf_matrices(n, tuple(conf.psfcam.shape), conf.psfcam.pixels_per_lambda_over_d)

    arrays = {
        "amplitude": amplitude.astype(np.float32),
        "segments": segments,
        "pupil_index": index.astype(np.int64),
        "influence": influence,
        "lp_matrix": lp_matrix,
        "transfer": transfer,
        "lp_modes": lp_modes.astype(np.float32),
        "psf_my": my.astype(np.complex64),
        "psf_mx": mx.astype(np.complex64),
        "zernike_actuators": zern,
    }
    meta = {
        "version": cache.MODEL_VERSION,
        "key": cache.cache_key(conf),
        "wavelength_um": o.wavelength_um,
        "pupil_samples": n,
        "pupil_diameter_m": d,
        "actuators": o.dm.actuators,
        "stroke_um": o.dm.stroke_um,
        "actuators_across_pupil": o.dm.actuators_across_pupil,
        "ports": ports,
        "v_number": v,
        "v_interval": [v_lo, v_hi],
        "core_radius_um": radius * 1e6,
        "core_na": o.lantern.core_na,
        "f_number": o.lantern.f_number,
        "lambda_over_d_um": res_m * 1e6,
        "offset_lambda_over_d": list(o.lantern.offset_lambda_over_d),
        "focal_q": FOCAL_Q,
        "focal_shape": [int(s) for s in fgrid.shape],
        "transfer_source": "realistic" if realistic else "haar" if tp is None else str(tp),
        "lantern_model": o.lantern.model,
        "seed": conf.loop.seed,
    }
    return arrays, meta


def build_model(conf: Any, cache_dir: str | Path | None = None) -> OpticalModel:
    """Build the optical model of ``conf`` with hcipy, write its cache, and return it.

    Parameters
    ----------
    conf : rtc.config.Section
        The loop conf (its ``optics``, ``psfcam`` and ``loop.seed`` values are used).
    cache_dir : str or Path, optional
        Overrides ``conf.loop.cache_dir``.
    """
    arrays, meta = build_arrays(conf, cache_dir)
    path = cache.cache_path(conf, cache_dir)
    cache.save_arrays(path, arrays, meta)
    return OpticalModel(arrays, meta, path)
