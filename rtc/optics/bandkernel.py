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

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from rtc.optics import detector
from rtc.optics.kernel import DET_NOISE, _frame, _gather, _ports, _sincos

__all__ = ["BandCamera", "Band", "merge_states", "exposure_weights", "band_render", "MAX_STATES"]

MAX_STATES = 64  # DM states one exposure can integrate (conf optics.exposure_samples is at most this)


class Band(NamedTuple):
    """The sub-bands' arrays (beside the kernel's `Camera` bundle, whose mr/mi hold the centre band)."""

    scales: np.ndarray        # float32 (K,): lambda0 / lambda_b, the DM phase's scale
    mr: np.ndarray            # float32 (K, nports, npup): Re M_b
    mi: np.ndarray            # float32 (K, nports, npup): Im M_b
    sbuf: np.ndarray          # float32 (npup,): the scaled phase
    flux: np.ndarray          # float64 (K,): photons per |a|^2 of each sub-band (0: source off)
    spot_of_band: np.ndarray  # int64 (K,): spectral channel of each sub-band


@nb.njit(nogil=True, cache=True)
def _accumulate(surface, tw, cam, band, spot_flux):
    """Add one DM state's photons (share tw of the exposure) to spot_flux, all sub-bands."""
    np.dot(surface, cam.bt, cam.tmp)
    np.dot(cam.b, cam.tmp, cam.phase)
    _gather(cam.phase_flat, cam.index, cam.buf)
    nports = cam.amps.shape[0]
    for b in range(band.scales.size):
        s = band.scales[b]
        if s == np.float32(1.0):
            _sincos(cam.buf, cam.er, cam.ei)
        else:
            for j in range(cam.buf.size):
                band.sbuf[j] = s * cam.buf[j]
            _sincos(band.sbuf, cam.er, cam.ei)
        _ports(band.mr[b], band.mi[b], cam.er, cam.ei, cam.amps)
        f = tw * band.flux[b]
        off = band.spot_of_band[b] * nports
        for k in range(nports):
            spot_flux[off + k] += f * (np.float64(cam.amps[k, 0]) ** 2 + np.float64(cam.amps[k, 1]) ** 2)


@nb.njit(nogil=True, cache=True)
def band_render(surfaces, tweights, nstates, cam, band, spot_flux, out):
    """Render one frame: ``nstates`` DM states (surfaces[i], share tweights[i]) -> ``out``.

    ``cam`` is the kernel's `Camera` bundle (buffers, footprints, noise), ``band`` the sub-bands;
    ``spot_flux`` (ports * channels,) receives the photons.
    """
    spot_flux[:] = 0.0
    for i in range(nstates):
        _accumulate(surfaces[i], tweights[i], cam, band, spot_flux)
    _frame(spot_flux, cam, out)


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
        from rtc.optics.kernel import CameraKernel

        det = conf.optics.detector
        self.model = band
        self.channels = int(det.spectral_channels)
        self.nsignals = band.nports * self.channels
        self.samples = int(conf.optics.exposure_samples)
        self.shape = (int(det.shape[0]), int(det.shape[1]))
        self.dtype = np.dtype(det.dtype)
        self.flux_photons = float(det.flux_photons)
        # the monochromatic kernel's bundle, with the footprints of all the spots
        mono = CameraKernel(band.mono, conf, windows=detector.spot_footprints(conf))
        self.camera = mono.camera
        npup = self.camera.index.size
        self.band = Band(band.phase_scale.astype(np.float32), np.empty((band.nbands, band.nports, npup), np.float32),
                         np.empty((band.nbands, band.nports, npup), np.float32), np.empty(npup, np.float32),
                         np.zeros(band.nbands), band.channel_of(self.channels).astype(np.int64))
        self._off = self.band._replace(flux=np.zeros(band.nbands))
        self.spot_flux = np.zeros(self.nsignals, dtype=np.float64)
        nact = band.dm_shape[0]
        self.surfaces = np.zeros((MAX_STATES, nact, nact), dtype=np.float32)  # DM states of one exposure
        self.tweights = np.zeros(MAX_STATES, dtype=np.float64)
        self.set_transfer(band._u0)

    @property
    def noise(self) -> bool:
        return bool(self.camera.det[DET_NOISE])

    def set_transfer(self, u0: np.ndarray) -> None:
        """Change the lantern's unitary at lambda0 (all sub-bands follow); not for the per-frame path."""
        self.model.set_transfer(u0)
        self.band.mr[...] = self.model.matrices.real
        self.band.mi[...] = self.model.matrices.imag
        self.band.flux[:] = self.model.weights * self.flux_photons / self.model.coupling_efficiency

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
        band_render(self.surfaces, self.tweights, n, self.camera, self.band if source_on else self._off,
                    self.spot_flux, out)

    def warmup(self) -> None:
        state = self.camera.state.copy()
        self.render(np.zeros(self.model.dm_shape, np.float32), np.empty(self.shape, self.dtype))
        self.camera.state[...] = state
