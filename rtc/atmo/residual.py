"""The first-stage AO residual as the lantern sees it: one pupil phase per camera frame, in real time.

`AOResidual` holds one precomputed residual screen per layer (`rtc.atmo.screens.strip_screen`:
von Karman turbulence through the first-stage loop) and, per frame, interpolates each layer at
its frozen-flow position (bilinear, sub-pixel, in one numba kernel over the pupil pixels), sums
the layers and adds slow NCPA drifts (AR(1) Zernike coefficients, `rtc.control.ar1.AR1`, with a
decorrelation time of seconds). The output is the pupil-plane phase (N, N) float32, rad at the
optical model's wavelength, on the model's pupil grid (zeros outside the pupil pixels): what
camsim adds to the DM's phase before exp(i phi), and psfcam to its field.

Everything is seeded from ``loop.seed``: the same conf gives the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from rtc.atmo.screens import FirstStage, layer_r0, strip_spectrum, synthesize
from rtc.control.ar1 import AR1

__all__ = ["AtmoParams", "AOResidual", "params_from_conf", "strehl", "pupil_rms"]

_SEED_TAG = 0xA7A0  # keeps these draws apart from the other users of loop.seed
SUBSHIFTS = 4       # exact sub-pixel copies of each layer (positions 1/4 pixel apart)


@dataclass(frozen=True)
class AtmoParams:
    """The conf's ``aores`` section, checked (units in the names)."""

    r0_m: float              # Fried parameter at 500 nm, all layers
    L0_m: float              # outer scale
    heights_m: tuple         # layer heights (kept for reference: no propagation between layers)
    cn2_weights: tuple       # relative Cn2 of each layer
    wind_mps: tuple          # wind speed of each layer
    wind_deg: tuple          # wind direction of each layer (0 = +x, counter-clockwise)
    stage: FirstStage
    ncpa_modes: int          # Zernikes (Noll 2..) drifting
    ncpa_rms_nm: float       # total RMS of the NCPA drift, nm of wavefront
    ncpa_tc_s: float         # its decorrelation time
    length_px: int           # screen length along the wind
    width_px: int            # screen width across it

    def check(self, pupil_samples: int) -> None:
        n = len(self.cn2_weights)
        for key in ("heights_m", "wind_mps", "wind_deg"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"aores.{key} has {len(getattr(self, key))} values but aores.cn2_weights has {n}")
        if self.width_px < pupil_samples:
            raise ValueError(f"aores.screen_width_px = {self.width_px} is narrower than the pupil "
                             f"({pupil_samples} samples)")
        bad = [d for d in self.wind_deg if abs(d / 90.0 - round(d / 90.0)) > 1e-9]
        if bad:
            raise ValueError(f"aores.wind_deg = {list(self.wind_deg)}: each direction must be a multiple of 90 deg "
                             f"(the flow runs along the pupil grid; {bad[0]} is not)")
        if self.length_px < 2 * pupil_samples:
            raise ValueError(f"aores.screen_length_px = {self.length_px} must be >= {2 * pupil_samples}")


def params_from_conf(conf) -> AtmoParams:
    """`AtmoParams` of a loop conf (its ``aores`` section)."""
    a = conf.aores
    stage = FirstStage(a.fs_modes, a.fs_rate_hz, a.fs_gain, a.fs_leak, a.fs_delay_frames,
                       conf.optics.pupil_diameter_m)
    p = AtmoParams(a.r0_m, a.L0_m, tuple(a.heights_m), tuple(a.cn2_weights), tuple(a.wind_mps), tuple(a.wind_deg),
                   stage, a.ncpa_modes, a.ncpa_rms_nm, a.ncpa_tc_s, a.screen_length_px, a.screen_width_px)
    p.check(conf.optics.pupil_samples)
    return p


@njit(nogil=True, cache=True, fastmath=True)
def _sample(screens, iu, iw, order, shift, extra, buf):
    """buf[order[l, j]] += S_l(iu[l, j] - shift[l], iw[l, j]) over layers l and pixels j, from buf = extra.

    ``screens`` (layers, K, length, width): screen k of a layer is the layer moved by k / K pixel
    along u (exactly, in Fourier space), so a frozen-flow position u - s is a blend of two of them
    at one integer index, with one weight for every pixel: no spatial interpolation, no smoothing
    (the blend between positions 1/K pixel apart is a time interpolation). Each layer's pixels
    come sorted by (u, w) (``order`` maps them back), so the reads run along memory.
    ``shift`` in [0, length).
    """
    nl, K, length, _ = screens.shape
    for j in range(buf.shape[0]):
        buf[j] = extra[j]
    for l in range(nl):
        si = np.int64(shift[l])
        x = (shift[l] - si) * K
        k = np.int64(x)
        if k >= K:
            k = K - 1
        beta = np.float32(x - k)
        a = screens[l, k]
        if k + 1 < K:
            b = screens[l, k + 1]
            back = 0
        else:  # S_K(m) = S_0(m - 1)
            b = screens[l, 0]
            back = 1
        for j in range(buf.shape[0]):
            m = iu[l, j] - si
            if m < 0:
                m += length
            mb = m - back
            if mb < 0:
                mb += length
            r = iw[l, j]
            va = a[m, r]
            buf[order[l, j]] += va + beta * (b[mb, r] - va)


def _zernikes(samples: int, diameter_m: float, n: int, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Noll 2..n+1 on the pupil pixels (n, npup), unit RMS over the pupil (hcipy)."""
    import hcipy

    grid = hcipy.make_pupil_grid(samples, diameter_m)
    z = np.asarray(hcipy.make_zernike_basis(n, diameter_m, grid, starting_mode=2).transformation_matrix).T
    z = z[:, index]
    z -= (z * weight).sum(axis=1, keepdims=True)
    z /= np.sqrt((z ** 2 * weight).sum(axis=1, keepdims=True))
    return np.ascontiguousarray(z, np.float32)


class AOResidual:
    """The seeded first-stage residual plus NCPA drift, one pupil phase per camera frame.

    Parameters
    ----------
    params : AtmoParams
    amplitude : ndarray (N, N)
        Pupil transmission (the optical model's ``amplitude``); pixels > 0 are computed.
    diameter_m, wavelength_um, rate_hz : float
        Pupil diameter (the grid spans it), science wavelength, camera frame rate.
    seed : int
        Master seed (loop.seed).
    """

    def __init__(self, params: AtmoParams, amplitude: np.ndarray, diameter_m: float, wavelength_um: float,
                 rate_hz: float, seed: int):
        amplitude = np.asarray(amplitude, float)
        N = amplitude.shape[0]
        if amplitude.shape != (N, N):
            raise ValueError(f"AOResidual: pupil amplitude has shape {amplitude.shape}; expected square")
        params.check(N)
        self.params, self.shape, self.rate_hz = params, (N, N), float(rate_hz)
        self.pixel_m = diameter_m / N
        self.index = np.flatnonzero(amplitude.ravel() > 0).astype(np.int64)
        w = amplitude.ravel()[self.index]
        self.weight = w / w.sum()
        self.amplitude = amplitude
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, _SEED_TAG])
        self.r0 = layer_r0(params.r0_m, params.cn2_weights, wavelength_um)
        nl, L, W = len(self.r0), params.length_px, params.width_px
        self.screens = np.zeros((nl, SUBSHIFTS, L, W), np.float32)  # (layer, k/K pixel, u, w): see _sample
        for l in range(nl):
            if np.isfinite(self.r0[l]):
                c = strip_spectrum(rng, L, W, self.pixel_m, self.r0[l], params.L0_m, params.wind_mps[l],
                                   params.stage if params.stage.modes > 0 else None)
                for k in range(SUBSHIFTS):
                    self.screens[l, k] = synthesize(c, k / SUBSHIFTS)
        # pupil pixel -> strip pixel, per layer: u along the wind (a grid axis), w across
        iy, ix = np.divmod(self.index, N)
        start = rng.integers(0, L, nl)
        self._iu = np.zeros((nl, self.index.size), np.int64)
        self._iw = np.zeros((nl, self.index.size), np.int64)
        self._order = np.zeros((nl, self.index.size), np.int64)
        for l, deg in enumerate(params.wind_deg):
            q = int(round(deg / 90.0)) % 4  # 0: +x, 1: +y, 2: -x, 3: -y
            along, across = (ix, iy) if q % 2 == 0 else (iy, ix)
            sign = 1 if q < 2 else -1
            iu = (sign * along + start[l]) % L
            iw = across + (W - N) // 2
            self._order[l] = np.lexsort((iw, iu))  # by u, then w: along memory
            self._iu[l], self._iw[l] = iu[self._order[l]], iw[self._order[l]]
        self._step_px = np.asarray(params.wind_mps, float) / (self.pixel_m * self.rate_hz)
        self._length = L
        self._shift = np.zeros(nl)
        self._buf = np.zeros(self.index.size, np.float32)
        # NCPA drift: AR(1) Zernike coefficients, equal RMS per mode, total ncpa_rms_nm
        self._nz = params.ncpa_modes
        rad_per_nm = 2 * np.pi / (wavelength_um * 1e3)
        if self._nz > 0:
            self._zern = _zernikes(N, diameter_m, self._nz, self.index, self.weight)
            self._ncpa_amp = params.ncpa_rms_nm * rad_per_nm / np.sqrt(self._nz)
        self._coef = np.zeros(max(self._nz, 1), np.float32)
        self._extra = np.zeros(self.index.size, np.float32)
        self.restart()

    def restart(self) -> None:
        """Back to frame 0: the same sequence as a fresh generator (flow and NCPA drift)."""
        self.frame = 0
        if self._nz > 0:
            self._ncpa = AR1(self._nz, self.params.ncpa_tc_s * self.rate_hz, self._ncpa_amp,
                             [self.seed, _SEED_TAG, 1])

    def step(self, out: np.ndarray) -> None:
        """Write the next frame's pupil phase (N, N) float32 rad into ``out``; advance one camera frame."""
        if out.shape != self.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"AOResidual.step: out must be C-contiguous float32 {self.shape}")
        np.multiply(self._step_px, self.frame, out=self._shift)  # the pupil sees S(u - v t)
        np.remainder(self._shift, self._length, out=self._shift)
        if self._nz > 0:
            self._coef[:] = self._ncpa.z
            np.dot(self._coef, self._zern, out=self._extra)
            self._ncpa.step()
        _sample(self.screens, self._iu, self._iw, self._order, self._shift, self._extra, self._buf)
        flat = out.reshape(-1)
        flat[:] = 0.0
        flat[self.index] = self._buf
        self.frame += 1

    def skip(self, frames: int) -> None:
        """Advance ``frames`` camera frames without computing them (frames the caller missed)."""
        for _ in range(max(int(frames), 0)):
            if self._nz > 0:
                self._ncpa.step()
        self.frame += max(int(frames), 0)

    @property
    def pupil_phase(self) -> np.ndarray:
        """The last frame's phase on the pupil pixels (npup,), rad (a view: copy to keep)."""
        return self._buf

    @property
    def ncpa_phase(self) -> np.ndarray:
        """The last frame's NCPA drift on the pupil pixels (npup,), rad, part of `pupil_phase` (a view;
        zeros without NCPA): ``pupil_phase - ncpa_phase`` is the turbulence residual alone."""
        return self._extra

    def run(self, frames: int) -> np.ndarray:
        """The next ``frames`` pupil phases on the pupil pixels only (frames, npup), rad (tests, experiments)."""
        out = np.zeros(self.shape, np.float32)
        res = np.empty((frames, self.index.size), np.float32)
        for k in range(frames):
            self.step(out)
            res[k] = self._buf
        return res

    def expected_variance(self, sampled: bool = True) -> float:
        """The turbulence residual's variance (rad^2) from theory (`rtc.atmo.screens.theory_variance`).

        ``sampled``: within the frequencies the screens hold (|f| <= 1 / (2 pixel) per axis);
        False: all of it (what a finer pupil sampling would add). The NCPA drift adds
        `ncpa_variance`.
        """
        from rtc.atmo.screens import theory_variance

        p = self.params
        return theory_variance(self.r0, p.L0_m, p.wind_mps, p.stage if p.stage.modes > 0 else None,
                               nyquist=0.5 / self.pixel_m if sampled else None)

    @property
    def ncpa_variance(self) -> float:
        """Stationary variance (rad^2) of the NCPA drift over the pupil."""
        return float(np.sum(self._ncpa.amplitude ** 2)) if self._nz > 0 else 0.0


def strehl(phase_pupil: np.ndarray, weight: np.ndarray):
    """On-axis Strehl |sum w e^{i phi}|^2 / |sum w|^2 of a phase on the pupil pixels (weights w).

    A stack of phases (..., npup) gives one Strehl per phase (an array); one phase, a float.
    """
    w = np.asarray(weight, float)
    ph = np.asarray(phase_pupil)
    s = ((np.cos(ph) @ w) ** 2 + (np.sin(ph) @ w) ** 2) / np.sum(w) ** 2
    return float(s) if np.ndim(s) == 0 else s


def pupil_rms(phase_pupil: np.ndarray, weight: np.ndarray):
    """RMS (rad) over the pupil pixels, piston removed, weights summing to 1 (a stack: one per phase)."""
    w = np.asarray(weight, float)
    ph = np.asarray(phase_pupil, float)
    m = ph @ w
    r = np.sqrt(((ph - np.expand_dims(m, -1)) ** 2) @ w)
    return float(r) if np.ndim(r) == 0 else r
