"""The per-frame camera kernel: DM surface -> pupil phase -> port intensities -> detector frame.

All in numba (``nogil=True``, ``cache=True``), into buffers allocated once by `CameraKernel`:

1. phase on the pupil grid P = B S B^T (B: 1-D influence functions scaled by 4 pi / lambda),
   two float32 BLAS products (np.dot inside numba);
2. exp(i phi) on the ~11 500 pupil pixels only: a float32 polynomial sincos (half-angle Taylor
   series after reduction to [-pi, pi], error < 2e-6 for |phi| < 50 rad) that LLVM vectorises;
3. port amplitudes a = M exp(i phi), M = U L split in real and imaginary float32 parts, and
   photons n_k = |a_k|^2 * flux / coupling (so a flat wavefront gives ``flux_photons`` in all);
4. the frame: dark + sum_k n_k f_k (f_k the spot footprints), then noise per pixel. Below
   `POISSON_NORMAL_ABOVE` expected e-, an exact Poisson deviate plus normal read noise; above,
   the normal approximation of Poisson + read noise, N(lam, lam + read_noise^2) (same mean and
   variance; the skewness 1/sqrt(lam) <= 0.32 is dropped). uint16 frames are rounded, clipped.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from rtc.optics import detector, rng

__all__ = ["CameraKernel", "POISSON_NORMAL_ABOVE"]

POISSON_NORMAL_ABOVE = 10.0  # e-: above this expected count, photon noise is drawn as a normal

_TWO_PI = np.float32(6.2831855)
_TWO_PI_LO = np.float32(-1.7484555e-07)  # 2 pi - float32(2 pi), for an exact-ish reduction
_INV_TWO_PI = np.float32(0.15915494309189535)


@nb.njit(nogil=True, cache=True)
def _gather(flat, index, buf):
    for j in range(index.size):
        buf[j] = flat[index[j]]


@nb.njit(nogil=True, cache=True, fastmath=True)
def _sincos(phase, cos_out, sin_out):
    for j in range(phase.size):
        x = phase[j]
        k = np.float32(np.rint(x * _INV_TWO_PI))
        h = np.float32(0.5) * (x - k * _TWO_PI - k * _TWO_PI_LO)  # |h| <= pi/2
        h2 = h * h
        s = h * (np.float32(1.0) + h2 * (np.float32(-1 / 6) + h2 * (np.float32(1 / 120) + h2 * (
            np.float32(-1 / 5040) + h2 * (np.float32(1 / 362880) + h2 * np.float32(-1 / 39916800))))))
        c = np.float32(1.0) + h2 * (np.float32(-0.5) + h2 * (np.float32(1 / 24) + h2 * (np.float32(-1 / 720) + h2 * (
            np.float32(1 / 40320) + h2 * (np.float32(-1 / 3628800) + h2 * np.float32(1 / 479001600))))))
        cos_out[j] = c * c - s * s
        sin_out[j] = np.float32(2.0) * s * c


@nb.njit(nogil=True, cache=True, fastmath=True)
def _ports(mr, mi, er, ei, amps):
    for k in range(mr.shape[0]):
        rr = np.float32(0.0)
        ri = np.float32(0.0)
        ir = np.float32(0.0)
        ii = np.float32(0.0)
        for j in range(er.size):
            rr += mr[k, j] * er[j]
            ri += mr[k, j] * ei[j]
            ir += mi[k, j] * er[j]
            ii += mi[k, j] * ei[j]
        amps[k, 0] = rr - ii
        amps[k, 1] = ri + ir


@nb.njit(nogil=True, cache=True)
def _frame(port_flux, windows, origins, dark, read_noise, noise, is_int, state, lam, out):
    h, w = out.shape
    lam[:, :] = dark
    n = windows.shape[1]
    for k in range(windows.shape[0]):
        r0 = origins[k, 0]
        c0 = origins[k, 1]
        for r in range(n):
            for c in range(n):
                lam[r0 + r, c0 + c] += port_flux[k] * windows[k, r, c]
    rn2 = read_noise * read_noise
    spare = 0.0
    have_spare = False
    for r in range(h):
        for c in range(w):
            v = lam[r, c]
            if noise:
                if have_spare:
                    z = spare
                    have_spare = False
                else:
                    z, spare = rng.normal_pair(state)
                    have_spare = True
                if v >= POISSON_NORMAL_ABOVE:
                    v = v + np.sqrt(v + rn2) * z
                else:
                    v = rng.poisson_small(state, v) + read_noise * z
            if is_int:
                v = min(max(np.floor(v + 0.5), 0.0), 65535.0)
            out[r, c] = v


@nb.njit(nogil=True, cache=True)
def _render(surface, b, bt, tmp, phase, phase_flat, index, buf, er, ei, mr, mi, amps, scale, port_flux,
            windows, origins, dark, read_noise, noise, is_int, state, lam, out):
    np.dot(surface, bt, tmp)
    np.dot(b, tmp, phase)
    _gather(phase_flat, index, buf)  # phase_flat: 1-D view of phase (ravel() would copy in numba)
    _sincos(buf, er, ei)
    _ports(mr, mi, er, ei, amps)
    for k in range(port_flux.size):
        port_flux[k] = scale * (np.float64(amps[k, 0]) ** 2 + np.float64(amps[k, 1]) ** 2)
    _frame(port_flux, windows, origins, dark, read_noise, noise, is_int, state, lam, out)


class CameraKernel:
    """The WFS camera simulator of one model and conf, with every buffer allocated once.

    Parameters
    ----------
    model : OpticalModel
        The loaded optical model (`rtc.optics.load_model`).
    conf : rtc.config.Section
        The loop conf: optics.detector values and loop.seed (noise seed) are read here.
    """

    def __init__(self, model: Any, conf: Any):
        det = conf.optics.detector
        if int(det.spectral_channels) != 1:
            raise ValueError(f"optics.detector.spectral_channels = {det.spectral_channels}: a dispersing camera "
                             "is rtc.optics.bandkernel.BandCamera (CameraKernel renders one channel per port)")
        self.model = model
        self.shape = (int(det.shape[0]), int(det.shape[1]))
        self.dtype = np.dtype(det.dtype)
        self.flux_photons = float(det.flux_photons)
        self.dark_e = float(det.dark_e)
        self.read_noise_e = float(det.read_noise_e)
        self.noise = bool(det.noise)
        self.spot_positions = detector.spot_positions(conf)
        self._windows, self._origins = detector.spot_footprints(conf)
        self._state = rng.seed_state(conf.loop.seed)

        # phase = (4 pi / lambda) B S B^T; the factor goes on the left B only. Entries below
        # 1e-30 are zeroed: float32 denormals would slow BLAS down by an order of magnitude.
        b = np.where(model.influence > 1e-30, model.influence, 0.0)
        self._b = np.ascontiguousarray((4 * np.pi / model.wavelength_um) * b, dtype=np.float32)
        self._bt = np.ascontiguousarray(b.T, dtype=np.float32)
        n, nact = self._b.shape
        self._surface = np.zeros((nact, nact), dtype=np.float32)
        self._tmp = np.empty((nact, n), dtype=np.float32)
        self._phase = np.empty((n, n), dtype=np.float32)
        self._phase_flat = self._phase.reshape(-1)
        self._index = np.ascontiguousarray(model.pupil_index, dtype=np.int64)
        npup = self._index.size
        self._buf = np.empty(npup, dtype=np.float32)
        self._er = np.empty(npup, dtype=np.float32)
        self._ei = np.empty(npup, dtype=np.float32)
        self._mr = np.empty((model.nports, npup), dtype=np.float32)
        self._mi = np.empty((model.nports, npup), dtype=np.float32)
        self._amps = np.empty((model.nports, 2), dtype=np.float32)
        self._lam = np.empty(self.shape, dtype=np.float64)
        self.port_flux = np.zeros(model.nports, dtype=np.float64)
        self.set_transfer(model.transfer)

    def set_transfer(self, u: np.ndarray) -> None:
        """Change the lantern's unitary (model and kernel); not for the per-frame path."""
        self.model.set_transfer(u)
        self._mr[...] = self.model.matrix.real
        self._mi[...] = self.model.matrix.imag
        self._scale = self.flux_photons / self.model.coupling_efficiency
        self._args_on, self._args_off = self.kernel_args(True), self.kernel_args(False)

    def warmup(self) -> None:
        """Compile (or load from numba's cache) the kernels, and run them once."""
        out = np.empty(self.shape, dtype=self.dtype)
        state = self._state.copy()
        self.render(self._surface, out)
        self._state[...] = state  # warm-up does not consume the noise sequence

    def render(self, surface_um: np.ndarray, out: np.ndarray, source_on: bool = True) -> None:
        """Render one detector frame of the DM surface into ``out`` (no allocation).

        Parameters
        ----------
        surface_um : ndarray (50, 50) float32, um
            DM surface (dm00disp).
        out : ndarray (H, W) of the detector dtype
            The frame, e- (float32) or ADU = e- (uint16).
        source_on : bool
            False renders a dark frame (no photons from the source).
        """
        if surface_um.dtype != np.float32 or surface_um.shape != self._surface.shape:
            raise ValueError(f"surface must be float32 {self._surface.shape}; got {surface_um.dtype} {surface_um.shape}")
        if out.dtype != self.dtype or out.shape != self.shape:
            raise ValueError(f"out must be {self.dtype} {self.shape}; got {out.dtype} {out.shape}")
        _render(surface_um, *(self._args_on if source_on else self._args_off), out)

    def kernel_args(self, source_on: bool = True) -> tuple:
        """The arguments of the numba kernel after the surface and before the frame (for tests)."""
        return (self._b, self._bt, self._tmp, self._phase, self._phase_flat, self._index, self._buf, self._er,
                self._ei, self._mr, self._mi, self._amps, self._scale if source_on else 0.0, self.port_flux,
                self._windows, self._origins, self.dark_e, self.read_noise_e, self.noise,
                self.dtype == np.uint16, self._state, self._lam)
