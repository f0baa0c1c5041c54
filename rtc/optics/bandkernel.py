"""The camera kernel over the band, the exposure and the spectral channels (numba, nogil).

One frame integrates S DM states (the DM sampled within the exposure, each with its share of the
exposure time) and K sub-bands (each with its photon weight and its phase scale lambda0/lambda_b):

    n_{c,k} = flux / eta * sum_s t_s sum_{b in channel c} w_b |M_b exp(i s_b phi(S_s))_k|^2

then the frame is dark + sum over spots of n f + noise, exactly as `rtc.optics.kernel` (whose
gather, sincos, port product and frame functions this kernel calls). One sub-band at lambda0, one
DM state and one channel is `CameraKernel`'s computation, bit for bit (tests).

Cost: per DM state one phase (two BLAS products) and per sub-band one sincos and one 19 x npup
complex product; identical consecutive DM states are merged (`merge_states`), so an exposure
costs what its distinct DM states cost: a DM written once per frame gives at most two.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from rtc.optics import detector, rng
from rtc.optics.kernel import _frame, _gather, _ports, _sincos

__all__ = ["BandCamera", "merge_states", "exposure_weights", "band_render", "MAX_STATES"]

MAX_STATES = 64  # DM states one exposure can integrate (conf optics.exposure_samples is at most this)


@nb.njit(nogil=True, cache=True)
def _accumulate(surface, tw, b, bt, tmp, phase, phase_flat, index, buf, sbuf, er, ei, scales, mr, mi, amps,
                band_flux, spot_of_band, nports, spot_flux):
    """Add one DM state's photons (weight tw of the exposure) to spot_flux, all sub-bands."""
    np.dot(surface, bt, tmp)
    np.dot(b, tmp, phase)
    _gather(phase_flat, index, buf)
    for band in range(scales.size):
        s = scales[band]
        if s == np.float32(1.0):
            _sincos(buf, er, ei)
        else:
            for j in range(buf.size):
                sbuf[j] = s * buf[j]
            _sincos(sbuf, er, ei)
        _ports(mr[band], mi[band], er, ei, amps)
        f = tw * band_flux[band]
        off = spot_of_band[band] * nports
        for k in range(nports):
            spot_flux[off + k] += f * (np.float64(amps[k, 0]) ** 2 + np.float64(amps[k, 1]) ** 2)


@nb.njit(nogil=True, cache=True)
def band_render(surfaces, tweights, nstates, optics_args, frame_args, spot_flux, out):
    """Render one frame: ``nstates`` DM states (surfaces[i], share tweights[i]) -> ``out``.

    ``optics_args`` and ``frame_args`` are the tuples `BandCamera.kernel_args` gives (buffers,
    matrices, footprints, noise state); ``spot_flux`` (ports * channels,) receives the photons.
    """
    b, bt, tmp, phase, phase_flat, index, buf, sbuf, er, ei, scales, mr, mi, amps, band_flux, spot_of_band, \
        nports = optics_args
    windows, origins, dark, read_noise, noise, is_int, state, lam = frame_args
    spot_flux[:] = 0.0
    for i in range(nstates):
        _accumulate(surfaces[i], tweights[i], b, bt, tmp, phase, phase_flat, index, buf, sbuf, er, ei, scales, mr,
                    mi, amps, band_flux, spot_of_band, nports, spot_flux)
    _frame(spot_flux, windows, origins, dark, read_noise, noise, is_int, state, lam, out)


@nb.njit(nogil=True, cache=True)
def merge_states(surfaces, tweights, n):
    """Merge identical consecutive DM states in place (their shares add); returns the count left."""
    m = 0
    for i in range(n):
        if m > 0:
            same = True
            a = surfaces[m - 1].ravel()
            c = surfaces[i].ravel()
            for j in range(a.size):
                if a[j] != c[j]:
                    same = False
                    break
            if same:
                tweights[m - 1] += tweights[i]
                continue
        if m != i:
            surfaces[m][:, :] = surfaces[i]
        tweights[m] = tweights[i]
        m += 1
    return m


def exposure_weights(write_times_ns: np.ndarray, t_start_ns: int, t_end_ns: int, samples: int) -> np.ndarray:
    """Share of the exposure [t_start, t_end) each DM state gets when the camera samples it S times.

    ``write_times_ns`` (sorted): when each DM state was written (the first may precede t_start).
    The S sample instants are the midpoints of S equal slices of the exposure; a state holds from
    its write to the next. Returns (len(write_times),) weights summing to 1.
    """
    t = t_start_ns + (np.arange(samples) + 0.5) * (t_end_ns - t_start_ns) / samples
    which = np.searchsorted(np.asarray(write_times_ns), t, side="right") - 1
    if which.min() < 0:
        raise ValueError("exposure_weights: the first DM state is written after the exposure's first sample")
    return np.bincount(which, minlength=len(write_times_ns)) / samples


class BandCamera:
    """The WFS camera over the band, the exposure and the spectral channels, buffers allocated once.

    Parameters
    ----------
    band : rtc.optics.broadband.BandModel
    conf : rtc.config.Section
        optics.detector (flux, noise, spots, ``spectral_channels``), optics.exposure_samples, loop.seed.
    """

    def __init__(self, band: Any, conf: Any):
        det = conf.optics.detector
        mono = band.mono
        self.band = band
        self.channels = int(det.spectral_channels)
        self.nsignals = band.nports * self.channels
        self.samples = int(conf.optics.exposure_samples)
        self.shape = (int(det.shape[0]), int(det.shape[1]))
        self.dtype = np.dtype(det.dtype)
        self.flux_photons = float(det.flux_photons)
        self._windows, self._origins = detector.spot_footprints(conf)
        self._state = rng.seed_state(conf.loop.seed)
        b = np.where(mono.influence > 1e-30, mono.influence, 0.0)
        self._b = np.ascontiguousarray((4 * np.pi / mono.wavelength_um) * b, dtype=np.float32)
        self._bt = np.ascontiguousarray(b.T, dtype=np.float32)
        n, nact = self._b.shape
        self._tmp = np.empty((nact, n), dtype=np.float32)
        self._phase = np.empty((n, n), dtype=np.float32)
        npup = mono.pupil_index.size
        self._index = np.ascontiguousarray(mono.pupil_index, dtype=np.int64)
        self._buf, self._sbuf, self._er, self._ei = (np.empty(npup, dtype=np.float32) for _ in range(4))
        self._scales = band.phase_scale.astype(np.float32)
        self._mr = np.empty((band.nbands, band.nports, npup), dtype=np.float32)
        self._mi = np.empty_like(self._mr)
        self._amps = np.empty((band.nports, 2), dtype=np.float32)
        self._spot_of_band = band.channel_of(self.channels).astype(np.int64)
        self._lam = np.empty(self.shape, dtype=np.float64)
        self.spot_flux = np.zeros(self.nsignals, dtype=np.float64)
        self.surfaces = np.zeros((MAX_STATES, nact, nact), dtype=np.float32)  # DM states of one exposure
        self.tweights = np.zeros(MAX_STATES, dtype=np.float64)
        self._frame_consts = (float(det.dark_e), float(det.read_noise_e), bool(det.noise), self.dtype == np.uint16)
        self.set_transfer(band._u0)

    def set_transfer(self, u0: np.ndarray) -> None:
        """Change the lantern's unitary at lambda0 (all sub-bands follow); not for the per-frame path."""
        self.band.set_transfer(u0)
        self._mr[...] = self.band.matrices.real
        self._mi[...] = self.band.matrices.imag
        self._band_flux = self.band.weights * self.flux_photons / self.band.coupling_efficiency

    def kernel_args(self, source_on: bool = True) -> tuple:
        """(optics_args, frame_args) of `band_render`."""
        flux = self._band_flux if source_on else np.zeros_like(self._band_flux)
        optics_args = (self._b, self._bt, self._tmp, self._phase, self._phase.reshape(-1), self._index, self._buf,
                       self._sbuf, self._er, self._ei, self._scales, self._mr, self._mi, self._amps, flux,
                       self._spot_of_band, self.band.nports)
        dark, rn, noise, is_int = self._frame_consts
        return optics_args, (self._windows, self._origins, dark, rn, noise, is_int, self._state, self._lam)

    def render(self, surface_um: np.ndarray, out: np.ndarray, source_on: bool = True) -> None:
        """One frame of one DM state (the whole exposure)."""
        self.surfaces[0] = surface_um
        self.tweights[0] = 1.0
        self.render_states(1, out, source_on)

    def render_states(self, nstates: int, out: np.ndarray, source_on: bool = True) -> None:
        """One frame integrating the first ``nstates`` of ``self.surfaces`` with shares ``self.tweights``."""
        if out.dtype != self.dtype or out.shape != self.shape:
            raise ValueError(f"out must be {self.dtype} {self.shape}; got {out.dtype} {out.shape}")
        n = merge_states(self.surfaces, self.tweights, nstates)
        band_render(self.surfaces, self.tweights, n, *self.kernel_args(source_on), self.spot_flux, out)

    def warmup(self) -> None:
        state = self._state.copy()
        self.render(np.zeros(self.band.dm_shape, np.float32), np.empty(self.shape, self.dtype))
        self._state[...] = state
