"""The optical model at run time: numpy only, loaded from the cache (never imports hcipy).

Conventions: a DM surface is (50, 50) float, um, rows = y; the pupil phase is
phi = 4 pi surface / lambda (reflection doubles the surface) on the pupil grid; port amplitudes
are a = U @ L @ exp(i phi[pupil]) where L (`lp_matrix`) carries the pupil amplitude and the
LP-mode overlaps, so that sum |a|^2 is the power coupled into the lantern for unit power in the
pupil (the coupling efficiency, 1 would be perfect).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rtc.optics import lantern

__all__ = ["OpticalModel"]


class OpticalModel:
    """Pupil, DM, lantern and PSF camera of one conf, as precomputed matrices.

    Build it with `rtc.optics.build_model` or load it with `rtc.optics.load_model`.
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict[str, Any], path: Path | None = None):
        self.meta = dict(meta)
        self.path = path
        self.amplitude = np.asarray(arrays["amplitude"], dtype=np.float64)   # (N, N) transmission
        self.segments = np.asarray(arrays["segments"])                       # (N, N) 0, 1..4
        self.pupil_index = np.asarray(arrays["pupil_index"], dtype=np.int64)  # flat pupil pixels
        self.influence = np.asarray(arrays["influence"], dtype=np.float64)   # (N, nact) 1-D Gaussians
        self.lp_matrix = np.asarray(arrays["lp_matrix"], dtype=np.complex128)  # (ports, npup)
        self.lp_modes = np.asarray(arrays["lp_modes"])                       # (ports, focal samples)
        self.psf_my = np.asarray(arrays["psf_my"])
        self.psf_mx = np.asarray(arrays["psf_mx"])
        self.zernike_actuators = np.asarray(arrays["zernike_actuators"])   # (nz, 50, 50) raw Noll 2..
        self.wavelength_um = float(meta["wavelength_um"])
        self.nports = int(meta["ports"])
        self.dm_shape = (int(meta["actuators"]),) * 2
        self.stroke_um = float(meta["stroke_um"])
        self.actuators_across_pupil = float(meta["actuators_across_pupil"])
        self.pupil_samples = int(meta["pupil_samples"])
        w = self.amplitude.ravel()[self.pupil_index]
        self.pupil_weight = w / w.sum()  # open-area weights of pupil pixels, for RMS over the pupil
        self._flat_psf_peak = float(np.abs(self.amplitude.sum()) ** 2)
        self.lossy = meta.get("lantern_model") == "realistic"  # a realistic lantern's transfer is a contraction
        self.set_transfer(arrays["transfer"])

    # -- lantern --------------------------------------------------------------------------
    @property
    def transfer(self) -> np.ndarray:
        """The 19x19 complex matrix mixing LP modes into ports (a copy): unitary, or lossy (realistic lantern)."""
        return self._transfer.copy()

    def set_transfer(self, u: np.ndarray) -> None:
        """Replace the lantern's transfer matrix (validated unitary, or a contraction for a realistic lantern)."""
        self._transfer = lantern.check_transfer(u, self.nports, "OpticalModel.set_transfer", self.lossy)
        self.matrix = self._transfer @ self.lp_matrix  # (ports, npup): pupil exp(i phi) -> ports
        self.coupling_efficiency = float(np.sum(np.abs(self.matrix.sum(axis=1)) ** 2))

    # -- DM -> phase ----------------------------------------------------------------------
    def _check_surface(self, surface_um: np.ndarray) -> np.ndarray:
        s = np.asarray(surface_um, dtype=np.float64)
        if s.shape != self.dm_shape:
            raise ValueError(f"DM surface has shape {s.shape}; expected {self.dm_shape}")
        if not np.all(np.isfinite(s)):
            raise ValueError("DM surface has non-finite values")
        return s

    def phase_from_surface(self, surface_um: np.ndarray) -> np.ndarray:
        """Pupil phase, rad, (N, N), of a DM surface: 4 pi (B S B^T) / lambda.

        Parameters
        ----------
        surface_um : ndarray (50, 50), um
            Actuator heights (the dm00disp stream).
        """
        s = self._check_surface(surface_um)
        return (4 * np.pi / self.wavelength_um) * (self.influence @ s @ self.influence.T)

    def pupil_phase(self, surface_um: np.ndarray) -> np.ndarray:
        """Phase, rad, at the pupil pixels only (npup,)."""
        return self.phase_from_surface(surface_um).ravel()[self.pupil_index]

    def phase_rms(self, surface_um: np.ndarray) -> float:
        """RMS phase over the pupil, rad (weighted by open area, piston removed)."""
        ph = self.pupil_phase(surface_um)
        mean = np.sum(self.pupil_weight * ph)
        return float(np.sqrt(np.sum(self.pupil_weight * (ph - mean) ** 2)))

    # -- ports ----------------------------------------------------------------------------
    def amplitudes(self, surface_um: np.ndarray) -> np.ndarray:
        """Complex port amplitudes (ports,) for unit power in the pupil."""
        return self.matrix @ np.exp(1j * self.pupil_phase(surface_um))

    def ports(self, surface_um: np.ndarray) -> np.ndarray:
        """Port intensities (ports,), fraction of the pupil power; the flat sum is the coupling."""
        return np.abs(self.amplitudes(surface_um)) ** 2

    def jacobian(self, modes: np.ndarray, normalise: bool = True) -> np.ndarray:
        """Response of the ports to the modes at a flat DM, per rad of mode amplitude.

        Parameters
        ----------
        modes : ndarray (n, 50, 50), um
            DM surfaces of one rad of each mode (the modal bases of rtc.optics.modes).
        normalise : bool
            True: d(p / sum p)/da, the normalised fluxes wfsproc outputs; False: d p / d a.

        Returns
        -------
        ndarray (ports, n)
        """
        modes = np.asarray(modes, dtype=np.float64)
        if modes.ndim != 3 or modes.shape[1:] != self.dm_shape:
            raise ValueError(f"modes have shape {modes.shape}; expected (n, {self.dm_shape[0]}, {self.dm_shape[1]})")
        c0 = self.matrix.sum(axis=1)                                   # flat amplitudes
        phis = np.stack([self.pupil_phase(m) for m in modes], axis=1)  # (npup, n)
        dc = self.matrix @ (1j * phis)                                 # (ports, n)
        dp = 2 * np.real(np.conj(c0)[:, None] * dc)
        if not normalise:
            return dp
        p0 = np.abs(c0) ** 2
        total = p0.sum()
        return (dp - (p0 / total)[:, None] * dp.sum(axis=0)[None, :]) / total

    # -- PSF camera -----------------------------------------------------------------------
    def psf(self, surface_um: np.ndarray, out: np.ndarray | None = None,
            extra_phase: np.ndarray | None = None) -> np.ndarray:
        """Focal-plane image for the PSF camera, in units of the flat PSF's peak.

        Shape conf.psfcam.shape, sampled at conf.psfcam.pixels_per_lambda_over_d, the optical
        axis on pixel (H//2, W//2). ``extra_phase`` (N, N) rad is added to the DM's phase (the
        first-stage AO residuals of ``{loop}_pupphase``).
        """
        phase = self.phase_from_surface(surface_um)
        if extra_phase is not None:
            phase = phase + extra_phase
        field = self.amplitude * np.exp(1j * phase)
        img = np.abs(self.psf_my @ field.astype(np.complex64) @ self.psf_mx.T) ** 2 / self._flat_psf_peak
        if out is None:
            return img.astype(np.float32)
        out[...] = img
        return out

    def strehl(self, surface_um: np.ndarray) -> float:
        """Strehl ratio: peak of the PSF image over the flat PSF's peak."""
        return float(self.psf(surface_um).max())

    def __repr__(self) -> str:
        return (f"OpticalModel(key={self.meta.get('key')}, ports={self.nports}, V={self.meta['v_number']:.3f}, "
                f"coupling={self.coupling_efficiency:.3f})")
