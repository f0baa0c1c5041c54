"""The camera kernel over the band, the exposure and the spectral channels (numba, nogil).

One frame integrates S DM states (the DM sampled within the exposure, each with its share of the
exposure time) and K sub-bands (each with its photon weight and its phase scale lambda0/lambda_b):

    n_{c,k} = flux / eta * sum_s t_s sum_{b in channel c} w_b |M_b exp(i s_b phi(S_s))_k|^2

then the frame is dark + sum over spots of n f + noise, exactly as `rtc.optics.kernel` (whose
gather, sincos, port product and frame functions this kernel calls). One sub-band at lambda0, one
DM state and one channel is `CameraKernel`'s computation, bit for bit (tests).

Cost: per DM state one phase (two BLAS products) and per sub-band one sincos and one 19 x npup
complex product; identical consecutive DM states are merged (`merge_states`), and the intensities
of the last `MEMO_STATES` states are kept (`Memo`): with the DM written once per frame an exposure
holds two states, the first of which is the frame before's last, so a frame costs one state.

The symmetric path (`Sym`, taken when the model has the structure, as the centred lantern has):
M_b = U_b L_b with L_b the pupil-plane projection on the LP modes at lambda_b. An LP mode is real
in the focal plane with parity (-1)^l, so its back-propagation to a centrally symmetric pupil is
L_bj(x) = e^{i theta_bj} R_bj(x), R real and R(-x) = +-R(x). Pairing each pupil pixel with its
mirror, the LP amplitudes are c_bj = e^{i theta_bj} sum_{x in half} R_bj(x) (E_b(x) +- E_b(-x)),
E_b = exp(i s_b phi): per sub-band 19 real rows of npup / 2 against two real vectors, a quarter
of the complex product's arithmetic, then a = (U_b diag(e^{i theta_b})) c (19 x 19). The rows are
held as 16-bit integers scaled by their largest value (1.1 MB for five sub-bands, an eighth of the
general path's float32 complex matrices, so they stay in the 2 MB L2 cache; rounding moves the
fluxes by < 1e-6).
Exact up to the model's own departure from the symmetry (hcipy's sampled modes: at most 4e-4 of
the band's matrix norm, in weakly coupled modes near cutoff; `SYM_TOL` refuses more: the fluxes
then agree with the general path to 3e-5); cut-off modes (zero rows) are skipped. A lantern off
the axis (``lantern.offset_lambda_over_d``) breaks the symmetry: the general path is used.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from rtc.optics import detector
from rtc.optics.kernel import _INV_TWO_PI, _TWO_PI, _TWO_PI_LO, DET_NOISE, NO_PHASE, _frame, _gather, _ports, _sincos, pupil_phase

__all__ = ["BandCamera", "make_camera", "stand_in_band", "Band", "merge_states", "exposure_weights", "band_render",
           "MAX_STATES", "symmetric_form", "SYM_TOL"]

MAX_STATES = 64  # DM states one exposure can integrate (conf optics.exposure_samples is at most this)
MEMO_STATES = 2  # DM states whose intensities are kept (an exposure's first is often the frame before's last)
SYM_TOL = 1e-3   # largest departure (norm) of a row of L_b from e^{i theta} x (real, even or odd), of L_b's norm


class Band(NamedTuple):
    """The sub-bands' arrays (beside the kernel's `Camera` bundle, whose mr/mi hold the centre band)."""

    scales: np.ndarray        # float32 (K,): lambda0 / lambda_b, the DM phase's scale
    mr: np.ndarray            # float32 (K, nports, npup): Re M_b
    mi: np.ndarray            # float32 (K, nports, npup): Im M_b
    sbuf: np.ndarray          # float32 (npup,): the scaled phase
    flux: np.ndarray          # float64 (K,): photons per |a|^2 of each sub-band (0: source off)
    spot_of_band: np.ndarray  # int64 (K,): spectral channel of each sub-band
    sym: Sym                  # the symmetric path (``sym.on[0] == 0``: the general path, M_b above)
    memo: Memo                # the intensities of the last DM states rendered


class Memo(NamedTuple):
    """The port intensities of recent DM states (`_state_intensities`); ``valid[:] = 0`` forgets them."""

    surfs: np.ndarray   # float32 (C, A, A)
    pups: np.ndarray    # float32 (C, N, N): the extra pupil phase rendered with it
    valid: np.ndarray   # int64 (C,): 0 empty, 1 without extra phase, 2 with
    unit: np.ndarray    # float64 (C, K, nports): |a_bk|^2
    next: np.ndarray    # int64 (1,): the slot to fill next


class Sym(NamedTuple):
    """The symmetric path's arrays (module docstring); size-0 stand-ins when it is off."""

    on: np.ndarray        # int64 (1,): 1 to use it
    index: np.ndarray     # int64 (npup,): pupil pixels, the half then their mirrors in the same order
    rows: np.ndarray      # int16 (K, nmodes, h): R_bj on the half pupil, in units of rscale (16-bit: half the bytes)
    rscale: np.ndarray    # float32 (K, nmodes): R_bj's largest |value| / 32767
    parity: np.ndarray    # int64 (K, nmodes): +1 even, -1 odd, 0 cut off (skipped)
    qr: np.ndarray        # float32 (K, nports, nmodes): Re U_b diag(e^{i theta_b})
    qi: np.ndarray        # float32 (K, nports, nmodes): Im
    ep: np.ndarray        # float32 (2, h): E(x) + E(-x), real and imaginary parts
    em: np.ndarray        # float32 (2, h): E(x) - E(-x)
    c: np.ndarray         # float32 (nmodes, 2): the LP amplitudes


@nb.njit(nogil=True, cache=True)
def _intensities(surface, pup, cam, band, unit):
    """One DM state's |a_bk|^2 (unit, (K, nports)): the general path."""
    pupil_phase(surface, pup, cam)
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
        for k in range(nports):
            unit[b, k] = np.float64(cam.amps[k, 0]) ** 2 + np.float64(cam.amps[k, 1]) ** 2


@nb.njit(nogil=True, cache=True, fastmath=True, inline="always")
def _sc(x):
    """cos, sin of a float32 (the kernel's `_sincos` polynomial, one value)."""
    k = np.float32(np.rint(x * _INV_TWO_PI))
    h = np.float32(0.5) * (x - k * _TWO_PI - k * _TWO_PI_LO)
    h2 = h * h
    sn = h * (np.float32(1.0) + h2 * (np.float32(-1 / 6) + h2 * (np.float32(1 / 120) + h2 * (
        np.float32(-1 / 5040) + h2 * (np.float32(1 / 362880) + h2 * np.float32(-1 / 39916800))))))
    cs = np.float32(1.0) + h2 * (np.float32(-0.5) + h2 * (np.float32(1 / 24) + h2 * (np.float32(-1 / 720) + h2 * (
        np.float32(1 / 40320) + h2 * (np.float32(-1 / 3628800) + h2 * np.float32(1 / 479001600))))))
    return cs * cs - sn * sn, np.float32(2.0) * sn * cs


@nb.njit(nogil=True, cache=True, fastmath=True)
def _sincos_pairs(buf, s, h, ep, em):
    """E = exp(i s buf) on the pixel pairs (x, -x) (buf[j], buf[j + h]): their sums and differences."""
    for j in range(h):
        x1 = s * buf[j]
        x2 = s * buf[j + h]
        c1, s1 = _sc(x1)
        c2, s2 = _sc(x2)
        ep[0, j] = c1 + c2
        ep[1, j] = s1 + s2
        em[0, j] = c1 - c2
        em[1, j] = s1 - s2


@nb.njit(nogil=True, cache=True, fastmath=True)
def _half_rows(rows, rscale, parity, ep, em, c):
    """c_j = sum_x R_j(x) (E(x) +- E(-x)) for the guided modes (parity 0: zero)."""
    for m in range(rows.shape[0]):
        p = parity[m]
        if p == 0:
            c[m, 0] = 0.0
            c[m, 1] = 0.0
            continue
        v = ep if p > 0 else em
        re = np.float32(0.0)
        im = np.float32(0.0)
        for j in range(rows.shape[1]):
            r = np.float32(rows[m, j])
            re += r * v[0, j]
            im += r * v[1, j]
        c[m, 0] = re * rscale[m]
        c[m, 1] = im * rscale[m]


@nb.njit(nogil=True, cache=True)
def _intensities_sym(surface, pup, cam, band, unit):
    """`_intensities` on the symmetric path."""
    sy = band.sym
    pupil_phase(surface, pup, cam)
    _gather(cam.phase_flat, sy.index, cam.buf)
    h = sy.rows.shape[2]
    nports = cam.amps.shape[0]
    for b in range(band.scales.size):
        _sincos_pairs(cam.buf, band.scales[b], h, sy.ep, sy.em)
        _half_rows(sy.rows[b], sy.rscale[b], sy.parity[b], sy.ep, sy.em, sy.c)
        qr, qi, c = sy.qr[b], sy.qi[b], sy.c
        for k in range(nports):
            ar = np.float32(0.0)
            ai = np.float32(0.0)
            for m in range(c.shape[0]):
                ar += qr[k, m] * c[m, 0] - qi[k, m] * c[m, 1]
                ai += qr[k, m] * c[m, 1] + qi[k, m] * c[m, 0]
            unit[b, k] = np.float64(ar) ** 2 + np.float64(ai) ** 2


@nb.njit(nogil=True, cache=True)
def band_render(surfaces, tweights, nstates, pup, cam, band, spot_flux, out):
    """Render one frame: ``nstates`` DM states (surfaces[i], share tweights[i]) -> ``out``.

    ``pup`` is an extra pupil-plane phase at lambda0 (rad, on the phase grid, the same for every
    state; `rtc.optics.kernel.NO_PHASE` for none), scaled with the DM's phase in each sub-band.
    ``cam`` is the kernel's `Camera` bundle (buffers, footprints, noise), ``band`` the sub-bands;
    ``spot_flux`` (ports * channels,) receives the photons.
    """
    spot_flux[:] = 0.0
    nports = cam.amps.shape[0]
    for i in range(nstates):
        unit = _state_intensities(surfaces[i], pup, cam, band)
        for b in range(band.scales.size):
            f = tweights[i] * band.flux[b]
            off = band.spot_of_band[b] * nports
            for k in range(nports):
                spot_flux[off + k] += f * unit[b, k]
    _frame(spot_flux, cam, out)


@nb.njit(nogil=True, cache=True)
def _same(a, b):
    """Two 2-D arrays equal, element by element."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != b[i, j]:
                return False
    return True


@nb.njit(nogil=True, cache=True)
def _state_intensities(surface, pup, cam, band):
    """|a_bk|^2 of a DM state (with ``pup``): from the cache when it holds that state, else computed and cached.

    The cache holds the last `Memo` slots' states: an exposure's first state is the last one of the
    frame before when the DM is written once per frame, so consecutive frames share it.
    """
    m = band.memo
    has_pup = pup.size == cam.phase.size
    for c in range(m.valid.size):
        if m.valid[c] == 0 or (m.valid[c] == 2) != has_pup or not _same(m.surfs[c], surface):
            continue
        if has_pup and not _same(m.pups[c], pup):
            continue
        return m.unit[c]
    c = m.next[0]
    m.next[0] = (c + 1) % m.valid.size
    if band.sym.on[0] != 0:
        _intensities_sym(surface, pup, cam, band, m.unit[c])
    else:
        _intensities(surface, pup, cam, band, m.unit[c])
    m.surfs[c][:, :] = surface
    if has_pup:
        m.pups[c][:, :] = pup
    m.valid[c] = 2 if has_pup else 1
    return m.unit[c]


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


def _off_sym(nbands: int, nports: int) -> Sym:
    z = np.zeros
    return Sym(z(1, np.int64), z(0, np.int64), z((nbands, 0, 0), np.int16), z((nbands, 0), np.float32),
               z((nbands, 0), np.int64),
               z((nbands, nports, 0), np.float32), z((nbands, nports, 0), np.float32), z((2, 0), np.float32),
               z((2, 0), np.float32), z((0, 2), np.float32))


def symmetric_form(band: Any, pupil_index: np.ndarray, n: int, tol: float = SYM_TOL):
    """The symmetric path's arrays of a band model, or None with the reason if it lacks the structure.

    Returns (index, rows, parity, theta): the pupil pixels (half, then mirrors), R_bj on the half
    (K, 19, h), the parities (0: cut off) and the row phases theta_bj (K, 19).
    """
    idx = np.asarray(pupil_index, np.int64)
    r, c = np.divmod(idx, n)
    mirror = (n - 1 - r) * n + (n - 1 - c)
    where = np.full(n * n, -1, np.int64)
    where[idx] = np.arange(idx.size)
    mj = where[mirror]
    if np.any(mj < 0) or np.any(mj == np.arange(idx.size)):
        return None, "the pupil is not centrally symmetric on its grid"
    half = np.flatnonzero(idx < mirror)
    order = idx[np.concatenate([half, mj[half]])]  # flat pixels of the phase grid
    k, modes = band.lp.shape[:2]
    rows = np.zeros((k, modes, half.size), np.float32)
    parity = np.zeros((k, modes), np.int64)
    theta = np.zeros((k, modes))
    for b in range(k):
        norm = np.linalg.norm(band.lp[b])
        for j in range(modes):
            row = band.lp[b, j]
            if not band.guided[b, j] or not np.any(row):
                continue
            theta[b, j] = np.angle(row[np.argmax(np.abs(row))])
            x = row * np.exp(-1j * theta[b, j])
            a, m = x[half], x[mj[half]]
            p = 1 if np.linalg.norm(a - m) <= np.linalg.norm(a + m) else -1
            err = np.sqrt(np.sum(x.imag ** 2) + 0.5 * np.sum(np.abs(a - p * m) ** 2)) / norm
            if err > tol:
                return None, (f"sub-band {b}, LP mode {j}: the projection departs from a real {'even' if p > 0 else 'odd'} "
                              f"function by {err:.1e} of the band's matrix norm (> {tol:g}; a lantern off the axis?)")
            rows[b, j] = 0.5 * (a.real + p * m.real)  # the symmetric part: exact where the model is
            parity[b, j] = p
    return (order, rows, parity, theta), ""


class BandCamera:
    """The WFS camera over the band, the exposure and the spectral channels, buffers allocated once.

    Parameters
    ----------
    band : rtc.optics.broadband.BandModel
    conf : rtc.config.Section
        optics.detector (flux, noise, spots, ``spectral_channels``), optics.exposure_samples, loop.seed.
    symmetric : bool
        Use the symmetric path when the model has its structure (`symmetric_form`; ``sym_reason``
        says why not); False: always the general path (the monochromatic kernel's products).
    """

    def __init__(self, band: Any, conf: Any, symmetric: bool = True):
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
        form, self.sym_reason = symmetric_form(band, band.mono.pupil_index, int(conf.optics.pupil_samples)) \
            if symmetric else (None, "not asked for")
        self._theta = None
        k, nports = band.nbands, band.nports
        if form is None:
            sym = _off_sym(k, nports)
            mat = (k, nports, npup)
        else:
            index, rows, parity, self._theta = form
            h, e = rows.shape[2], np.empty
            big = np.abs(rows).max(axis=2)
            rscale = (np.where(big > 0, big, 1.0) / 32767).astype(np.float32)
            rows_q = np.rint(rows / rscale[..., None]).astype(np.int16)
            sym = Sym(np.ones(1, np.int64), index, rows_q, rscale, parity, e((k, nports, rows.shape[1]), np.float32),
                      e((k, nports, rows.shape[1]), np.float32), e((2, h), np.float32), e((2, h), np.float32),
                      e((rows.shape[1], 2), np.float32))
            mat = (k, nports, 0)  # the general path's matrices are not kept
        nact, n = band.dm_shape[0], self.camera.phase.shape[0]
        memo = Memo(np.zeros((MEMO_STATES, nact, nact), np.float32), np.zeros((MEMO_STATES, n, n), np.float32),
                    np.zeros(MEMO_STATES, np.int64), np.zeros((MEMO_STATES, k, nports)), np.zeros(1, np.int64))
        self.band = Band(band.phase_scale.astype(np.float32), np.empty(mat, np.float32), np.empty(mat, np.float32),
                         np.empty(npup, np.float32), np.zeros(k), band.channel_of(self.channels).astype(np.int64), sym,
                         memo)
        self._off = self.band._replace(flux=np.zeros(k))
        self.spot_flux = np.zeros(self.nsignals, dtype=np.float64)
        nact = band.dm_shape[0]
        self.surfaces = np.zeros((MAX_STATES, nact, nact), dtype=np.float32)  # DM states of one exposure
        self.tweights = np.zeros(MAX_STATES, dtype=np.float64)
        self.set_transfer(band._u0)

    @property
    def noise(self) -> bool:
        return bool(self.camera.det[DET_NOISE])

    @property
    def symmetric(self) -> bool:
        return bool(self.band.sym.on[0])

    def set_transfer(self, u0: np.ndarray) -> None:
        """Change the lantern's unitary at lambda0 (all sub-bands follow); not for the per-frame path."""
        self.model.set_transfer(u0)
        if self.symmetric:
            for b in range(self.model.nbands):
                q = self.model.transfer_at(b) * np.exp(1j * self._theta[b])[None, :]
                self.band.sym.qr[b] = q.real
                self.band.sym.qi[b] = q.imag
        else:
            self.band.mr[...] = self.model.matrices.real
            self.band.mi[...] = self.model.matrices.imag
        self.band.flux[:] = self.model.weights * self.flux_photons / self.model.coupling_efficiency
        self.band.memo.valid[:] = 0  # the cached intensities were of the old transfer

    def render(self, surface_um: np.ndarray, out: np.ndarray, source_on: bool = True,
               pup: np.ndarray = NO_PHASE) -> None:
        """One frame of one DM state (the whole exposure); ``pup``: an extra pupil phase (rad at lambda0)."""
        self.surfaces[0] = surface_um
        self.tweights[0] = 1.0
        self.render_states(1, out, source_on, pup)

    def render_states(self, nstates: int, out: np.ndarray, source_on: bool = True,
                      pup: np.ndarray = NO_PHASE) -> None:
        """One frame integrating the first ``nstates`` of ``self.surfaces`` with shares ``self.tweights``."""
        if out.dtype != self.dtype or out.shape != self.shape:
            raise ValueError(f"out must be {self.dtype} {self.shape}; got {out.dtype} {out.shape}")
        if pup.size and pup.shape != self.camera.phase.shape:
            raise ValueError(f"pup must be float32 {self.camera.phase.shape} (the phase grid); got {pup.shape}")
        n = merge_states(self.surfaces, self.tweights, nstates)
        band_render(self.surfaces, self.tweights, n, np.asarray(pup, np.float32), self.camera,
                    self.band if source_on else self._off, self.spot_flux, out)

    def warmup(self) -> None:
        state = self.camera.state.copy()
        self.render(np.zeros(self.model.dm_shape, np.float32), np.empty(self.shape, self.dtype))
        self.camera.state[...] = state


def make_camera(conf: Any, model: Any):
    """The camera of ``conf`` (``optics.camera``): `CameraKernel` (mono) or `BandCamera` (band) of the model.

    The band model comes from its cache (`rtc model build --band`). Raises ValueError naming the key
    when the conf asks the monochromatic camera for what only the band camera does.
    """
    from rtc.optics import broadband
    from rtc.optics.kernel import CameraKernel

    o = conf.optics
    if o.camera == "mono":
        for key, value in (("exposure_samples", o.exposure_samples), ("detector.spectral_channels",
                                                                       o.detector.spectral_channels)):
            if int(value) != 1:
                raise ValueError(f"optics.{key} = {value} needs the band camera: set optics.camera: band "
                                 "(the mono camera samples one DM state and one channel per port)")
        return CameraKernel(model, conf)
    return BandCamera(broadband.load_band(conf, mono=model), conf)


def stand_in_band(nports: int, dm_shape: tuple, phase_shape: tuple) -> Band:
    """A `Band` of size-0 arrays with the real one's types (a mono camera's bundles carry it, unused)."""
    z = np.zeros
    memo = Memo(z((0, *dm_shape), np.float32), z((0, *phase_shape), np.float32), z(0, np.int64),
                z((0, 0, nports)), z(1, np.int64))
    return Band(z(0, np.float32), z((0, nports, 0), np.float32), z((0, nports, 0), np.float32), z(0, np.float32),
                z(0), z(0, np.int64), _off_sym(0, nports), memo)
