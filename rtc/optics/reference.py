"""A plain-numpy camera: the same computation as the numba kernel, for tests and the benchmark.

Vectorised numpy throughout (complex64 exp, one complex matrix-vector product, footprints added
into the frame, numpy's Poisson and normal generators for the noise). It allocates per frame,
as ordinary numpy code does; the benchmark times it beside `CameraKernel` in the same run.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rtc.optics import detector

__all__ = ["NumpyCamera"]


class NumpyCamera:
    """Plain-numpy reference of `rtc.optics.CameraKernel` (same conf, same model)."""

    def __init__(self, model: Any, conf: Any, seed: int | None = None):
        det = conf.optics.detector
        self.model = model
        self.shape = (int(det.shape[0]), int(det.shape[1]))
        self.dtype = np.dtype(det.dtype)
        self.noise = bool(det.noise)
        self.dark_e = float(det.dark_e)
        self.read_noise_e = float(det.read_noise_e)
        self.scale = float(det.flux_photons) / model.coupling_efficiency
        self.b = ((4 * np.pi / model.wavelength_um) * model.influence).astype(np.float32)
        self.bt = model.influence.T.astype(np.float32)
        self.matrix = model.matrix.astype(np.complex64)
        self.windows, self.origins = detector.spot_footprints(conf)
        self.rng = np.random.default_rng(conf.loop.seed if seed is None else seed)
        self.port_flux = np.zeros(model.nports)

    def render(self, surface_um: np.ndarray, out: np.ndarray, source_on: bool = True) -> None:
        """Render one frame into ``out`` (see CameraKernel.render)."""
        phase = self.b @ surface_um.astype(np.float32) @ self.bt
        field = np.exp(1j * phase.ravel()[self.model.pupil_index]).astype(np.complex64)
        amps = self.matrix @ field
        self.port_flux[:] = (self.scale if source_on else 0.0) * np.abs(amps.astype(np.complex128)) ** 2
        lam = np.full(self.shape, self.dark_e)
        n = self.windows.shape[1]
        for k, (r, c) in enumerate(self.origins):
            lam[r:r + n, c:c + n] += self.port_flux[k] * self.windows[k]
        if self.noise:
            lam = self.rng.poisson(lam) + self.read_noise_e * self.rng.standard_normal(self.shape)
        if self.dtype == np.uint16:
            lam = np.clip(np.rint(lam), 0, 65535)
        out[...] = lam
