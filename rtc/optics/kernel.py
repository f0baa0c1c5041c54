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

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from rtc.optics import detector, rng

__all__ = ["CameraKernel", "Camera", "render", "POISSON_NORMAL_ABOVE"]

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


class Camera(NamedTuple):
    """The kernel's arrays, allocated once (`CameraKernel.camera`): what a frame is rendered with."""

    b: np.ndarray           # float32 (n, nact): 1-D influence functions x 4 pi / lambda
    bt: np.ndarray          # float32 (nact, n)
    tmp: np.ndarray         # float32 (nact, n) scratch
    phase: np.ndarray       # float32 (n, n): pupil phase, rad
    phase_flat: np.ndarray  # its flat view
    index: np.ndarray       # int64: flat pupil pixels
    buf: np.ndarray         # float32 (npup,): phase on the pupil pixels
    er: np.ndarray          # float32 (npup,): cos
    ei: np.ndarray          # float32 (npup,): sin
    mr: np.ndarray          # float32 (nports, npup): Re M
    mi: np.ndarray          # float32 (nports, npup): Im M
    amps: np.ndarray        # float32 (nports, 2): port amplitudes
    windows: np.ndarray     # float32 (nports, w, w): spot footprints
    origins: np.ndarray     # int64 (nports, 2): their corners on the frame
    lam: np.ndarray         # float64 (H, W): expected e- per pixel
    state: np.ndarray       # uint64: the noise generator's state
    det: np.ndarray         # float64 (4,): dark e-, read noise e-, noise on, integer frame (`DET_*`)


DET_DARK, DET_READ_NOISE, DET_NOISE, DET_INT = range(4)
NO_PHASE = np.zeros((0, 0), np.float32)  # `render`'s ``pup`` when there is no extra pupil phase


@nb.njit(nogil=True, cache=True)
def _frame(port_flux, cam, out):
    h, w = out.shape
    lam, windows, origins, state = cam.lam, cam.windows, cam.origins, cam.state
    lam[:, :] = cam.det[DET_DARK]
    read_noise = cam.det[DET_READ_NOISE]
    noise = cam.det[DET_NOISE] != 0.0
    is_int = cam.det[DET_INT] != 0.0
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
def pupil_phase(surface, pup, cam):
    """The pupil phase of a DM state at lambda0 (rad, into cam.phase), plus the extra pupil phase ``pup``
    (first-stage residuals, finer than the DM) if it has the pupil's size; an empty array adds nothing."""
    np.dot(surface, cam.bt, cam.tmp)
    np.dot(cam.b, cam.tmp, cam.phase)
    if pup.size == cam.phase.size:
        ph, extra = cam.phase_flat, pup.reshape(-1)
        for i in range(ph.size):
            ph[i] += extra[i]


@nb.njit(nogil=True, cache=True)
def render(surface, pup, cam, scale, port_flux, out):
    """One detector frame ``out`` of DM surface ``surface`` (um); ``scale`` photons per |a|^2 (0: source off).

    ``pup`` is an extra pupil-plane phase (rad, on the phase grid: first-stage AO residuals, finer
    than the DM), added to the DM's phase; an empty array adds nothing. ``port_flux`` gets the
    ports' photons of the frame.
    """
    pupil_phase(surface, pup, cam)
    _gather(cam.phase_flat, cam.index, cam.buf)  # phase_flat: 1-D view of phase (ravel() would copy in numba)
    _sincos(cam.buf, cam.er, cam.ei)
    _ports(cam.mr, cam.mi, cam.er, cam.ei, cam.amps)
    for k in range(port_flux.size):
        port_flux[k] = scale * (np.float64(cam.amps[k, 0]) ** 2 + np.float64(cam.amps[k, 1]) ** 2)
    _frame(port_flux, cam, out)


class CameraKernel:
    """The WFS camera simulator of one model and conf, with every buffer allocated once.

    Parameters
    ----------
    model : OpticalModel
        The loaded optical model (`rtc.optics.load_model`).
    conf : rtc.config.Section
        The loop conf: optics.detector values and loop.seed (noise seed) are read here.
    windows : (windows, origins), optional
        The spots' footprints (`detector.spot_footprints`), for a camera with more spots than ports
        (`rtc.optics.bandkernel.BandCamera` renders the dispersed spots with this bundle).
    """

    def __init__(self, model: Any, conf: Any, windows: tuple | None = None):
        det = conf.optics.detector
        if int(det.spectral_channels) != 1 and windows is None:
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

        # phase = (4 pi / lambda) B S B^T; the factor goes on the left B only. Entries below
        # 1e-30 are zeroed: float32 denormals would slow BLAS down by an order of magnitude.
        b = np.where(model.influence > 1e-30, model.influence, 0.0)
        bt = np.ascontiguousarray(b.T, dtype=np.float32)
        b = np.ascontiguousarray((4 * np.pi / model.wavelength_um) * b, dtype=np.float32)
        n, nact = b.shape
        phase = np.empty((n, n), dtype=np.float32)
        index = np.ascontiguousarray(model.pupil_index, dtype=np.int64)
        npup = index.size
        windows, origins = detector.spot_footprints(conf) if windows is None else windows
        e = np.empty
        self.camera = Camera(b, bt, e((nact, n), np.float32), phase, phase.reshape(-1), index,
                             e(npup, np.float32), e(npup, np.float32), e(npup, np.float32),
                             e((model.nports, npup), np.float32), e((model.nports, npup), np.float32),
                             e((model.nports, 2), np.float32), windows, origins, e(self.shape, np.float64),
                             rng.seed_state(conf.loop.seed),
                             np.array([self.dark_e, self.read_noise_e, float(self.noise),
                                       float(self.dtype == np.uint16)], np.float64))
        self._surface_shape = (nact, nact)
        self.port_flux = np.zeros(model.nports, dtype=np.float64)
        self.set_transfer(model.transfer)

    def set_transfer(self, u: np.ndarray) -> None:
        """Change the lantern's unitary (model and kernel); not for the per-frame path."""
        self.model.set_transfer(u)
        self.camera.mr[...] = self.model.matrix.real
        self.camera.mi[...] = self.model.matrix.imag
        self.scale = self.flux_photons / self.model.coupling_efficiency

    def warmup(self) -> None:
        """Compile (or load from numba's cache) the kernels, and run them once."""
        out = np.empty(self.shape, dtype=self.dtype)
        state = self.camera.state.copy()
        self.render(np.zeros(self._surface_shape, np.float32), out)
        self.camera.state[...] = state  # warm-up does not consume the noise sequence

    def render(self, surface_um: np.ndarray, out: np.ndarray, source_on: bool = True,
               pupil_phase: np.ndarray | None = None) -> None:
        """Render one detector frame of the DM surface into ``out`` (no allocation).

        Parameters
        ----------
        surface_um : ndarray (50, 50) float32, um
            DM surface (dm00disp).
        out : ndarray (H, W) of the detector dtype
            The frame, e- (float32) or ADU = e- (uint16).
        source_on : bool
            False renders a dark frame (no photons from the source).
        pupil_phase : ndarray (N, N) float32, rad, optional
            An extra pupil-plane phase added to the DM's (camsim's ``{loop}_pupphase``: first-stage
            AO residuals); after the call ``camera.buf`` holds the total phase on the pupil pixels.
        """
        if surface_um.dtype != np.float32 or surface_um.shape != self._surface_shape:
            raise ValueError(f"surface must be float32 {self._surface_shape}; "
                             f"got {surface_um.dtype} {surface_um.shape}")
        if out.dtype != self.dtype or out.shape != self.shape:
            raise ValueError(f"out must be {self.dtype} {self.shape}; got {out.dtype} {out.shape}")
        if pupil_phase is None:
            pupil_phase = NO_PHASE
        elif pupil_phase.dtype != np.float32 or pupil_phase.shape != self.camera.phase.shape:
            raise ValueError(f"pupil_phase must be float32 {self.camera.phase.shape}; "
                             f"got {pupil_phase.dtype} {pupil_phase.shape}")
        render(surface_um, pupil_phase, self.camera, self.scale if source_on else 0.0, self.port_flux, out)
