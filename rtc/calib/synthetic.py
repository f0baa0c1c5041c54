"""Synthetic calibration: the response matrix as the optical model's Jacobian.

Lets the loop close before a measured calibration exists. The response matrix is
``R[i, j] = d(normalised flux of port i) / d(amplitude of mode j, rad)`` at a flat DM, the same
quantity the push-pull measurement estimates; the control matrix is its Tikhonov-regularised
pseudo-inverse, or the SVD control modes when ``control.svd_modes`` is set.
"""

from __future__ import annotations

import numpy as np

from rtc.calib.products import Calibration
from rtc.config import Section
from rtc.control.cmat import svd_control_modes, tikhonov_pinv

__all__ = ["synthetic_calibration", "control_from_rm"]


def control_from_rm(conf: Section, rm: np.ndarray, modes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Control matrix, control modes (DM shapes) and singular values from a response matrix.

    Parameters
    ----------
    rm : ndarray (19, nbasis)
        Response matrix, per rad of each basis mode.
    modes : ndarray (nbasis, ny, nx)
        The basis as DM surfaces, um (1 rad RMS each).
    """
    c = conf.control
    sv = np.linalg.svd(rm, compute_uv=False)
    if c.svd_modes:
        cm = svd_control_modes(rm, modes, keep=c.svd_modes)
        return cm.cmat, cm.dmmodes, cm.singular_values
    return tikhonov_pinv(rm, c.regularisation), modes, sv


def synthetic_calibration(conf: Section, model=None) -> Calibration:
    """Dark, reference, response and control matrices computed from the optical model."""
    from rtc import optics

    model = model if model is not None else optics.load_model(conf)
    modes = optics.modes.basis(model, conf.control.basis, conf.control.nmodes).astype(np.float32)
    rm = np.asarray(model.jacobian(modes), np.float64)
    cmat, dmmodes, sv = control_from_rm(conf, rm, modes)
    flat = model.ports(np.zeros(model.dm_shape, np.float32))
    ref = (flat / flat.sum()).astype(np.float32)
    dark = np.full(tuple(conf.optics.detector.shape), conf.optics.detector.dark_e, np.float32)
    return Calibration(
        dark=dark, ref=ref, rm=rm.astype(np.float32), cmat=np.asarray(cmat, np.float32),
        dmmodes=np.asarray(dmmodes, np.float32), sv=np.asarray(sv, np.float32),
        meta={"kind": "synthetic", "basis": conf.control.basis, "nbasis": conf.control.nmodes,
              "nmodes": int(np.asarray(cmat).shape[0])},
    )
