"""The optical model over the source's band: per-sub-band lantern matrices from the fibre's physics.

The bench's filter is 1550 +- 50 nm (Lin et al.); conf ``optics.band_um`` lists the sub-band
centres and ``optics.band_weights`` their photon weights (normalised here). For each sub-band at
lambda_b the whole chain of `rtc.optics.build` is recomputed at that wavelength:

- the DM's phase is 4 pi S / lambda_b = (lambda0 / lambda_b) phi, phi the phase at lambda0
  (``optics.wavelength_um``): the kernel scales the phase by s_b = lambda0 / lambda_b;
- the focal plane scales with lambda_b F (hcipy's Fraunhofer propagation at lambda_b) while the
  lantern's core radius a is fixed in metres, so its V number is V_b = 2 pi a NA / lambda_b;
- the LP modes are solved at V_b (hcipy `make_lp_modes`, with their propagation constants). The
  lantern's 19 modes are those of the design wavelength, followed in wavelength by overlap; a mode
  cut off at lambda_b (V_b below its cutoff: the LP32 pair beyond ~1.57 um for this fibre) is not
  guided and its light is lost; modes guided at lambda_b beyond the 19 (LP13 below ~1.53 um) have
  no port and their light is lost too (the 19-mode V interval is only 2.8 % wide, narrower than
  the +-3.2 % band);
- the transfer is U(lambda) = U0 diag(exp(i (beta_j(lambda) - beta_j(lambda0)) L)): the LP modes
  dephase over the multimode length L (``optics.lantern.dispersion_length_mm``) with their own
  propagation constants beta_j = sqrt(k^2 n_cl^2 + w_j^2 / a^2) (step-index dispersion, w_j the
  cladding parameter of the mode, material dispersion common to all modes and dropped), then the
  lantern's monochromatic unitary U0 maps them to the ports. At lambda0, U = U0: one sub-band at
  lambda0 is today's monochromatic model exactly.

Port intensities for unit pupil power are p = sum_b w_b |M_b exp(i s_b phi)|^2, M_b = U_b L_b.
The cache is ``optics_band_{key}.npz`` beside the monochromatic one; its key adds the band, the
weights and L to the monochromatic key.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from rtc.optics import cache, lantern
from rtc.optics.cache import ModelCacheError

__all__ = ["band_of", "band_key", "band_path", "build_band", "load_band", "BandModel", "CLADDING_INDEX",
           "BAND_VERSION", "dephasing"]

BAND_VERSION = 1
CLADDING_INDEX = 1.444  # fused silica at 1550 nm (the common part of beta; only w_j / a differs between modes)


def band_of(conf: Any) -> tuple[np.ndarray, np.ndarray]:
    """The sub-band wavelengths (um) and normalised weights of the conf, validated."""
    lam = np.asarray(conf.optics.band_um, dtype=np.float64)
    w = np.asarray(conf.optics.band_weights, dtype=np.float64)
    if lam.size == 0 or lam.size != w.size:
        raise ValueError(f"optics.band_um has {lam.size} wavelengths and optics.band_weights {w.size} weights; "
                         "they must be non-empty and of the same length")
    if not (np.all(w >= 0) and w.sum() > 0):
        raise ValueError(f"optics.band_weights = {list(w)}: weights must be >= 0 and not all 0")
    return lam, w / w.sum()


def band_key(conf: Any) -> str:
    """Key of the band model: the monochromatic key, the band, the weights, L, the format."""
    lam, w = band_of(conf)
    parts = [cache.cache_key(conf), f"b{BAND_VERSION}", json.dumps([list(lam), list(w)]),
             repr(float(conf.optics.lantern.dispersion_length_mm))]
    return hashlib.sha256("/".join(parts).encode()).hexdigest()[:16]


def band_path(conf: Any, cache_dir: str | Path | None = None) -> Path:
    folder = Path(cache_dir) if cache_dir is not None else Path(conf.loop.cache_dir)
    return folder / f"optics_band_{band_key(conf)}.npz"


def dephasing(w_over_a: np.ndarray, wavelength_um: float, length_mm: float) -> np.ndarray:
    """Phase (beta_j - k n_cl) L, rad, of modes with cladding parameters w_j / a (1/um)."""
    k = 2 * np.pi / wavelength_um
    beta = np.sqrt((k * CLADDING_INDEX) ** 2 + w_over_a ** 2)
    return (beta - k * CLADDING_INDEX) * length_mm * 1e3


def _band_arrays(conf: Any, mono: Any) -> tuple[dict, dict]:
    """Per-band LP matrices and dephasings (hcipy)."""
    import hcipy

    from rtc.optics import pupil
    from rtc.optics.build import _focal_grid

    o = conf.optics
    lam_b, w_b = band_of(conf)
    n, d = o.pupil_samples, o.pupil_diameter_m
    lam0 = o.wavelength_um
    radius = mono.meta["core_radius_um"] * 1e-6
    v0 = mono.meta["v_number"]
    grid, amplitude, _ = pupil.make_pupil(n, d)
    flat = amplitude.ravel() / np.sqrt(np.sum(amplitude.ravel()) * grid.weights)
    fgrid, offset, _ = _focal_grid(conf, radius)
    sgrid = fgrid.shifted(-offset)
    ref_modes, ref_w = hcipy.make_lp_modes(sgrid, v0, radius, return_betas=True)
    ref = np.asarray(ref_modes.transformation_matrix)  # (focal, 19), real, unit power
    ports = mono.nports
    index = mono.pupil_index
    lp = np.zeros((lam_b.size, ports, index.size), dtype=np.complex128)
    w_over_a = np.zeros((lam_b.size, ports))
    guided = np.zeros((lam_b.size, ports), dtype=bool)
    for b, lam in enumerate(lam_b):
        modes_b, wa_b = hcipy.make_lp_modes(sgrid, v0 * lam0 / lam, radius, return_betas=True)
        mb = np.asarray(modes_b.transformation_matrix)
        overlap = (ref * np.broadcast_to(fgrid.weights, (ref.shape[0],))[:, None]).T @ mb  # (19, n_b): <psi_j(lambda0), psi_i(lambda)>
        prop = hcipy.FraunhoferPropagator(grid, fgrid, focal_length=o.lantern.f_number * d)
        for j in range(ports):
            i = int(np.argmax(np.abs(overlap[j])))
            if abs(overlap[j, i]) < 0.8:  # the design's mode j is not guided at this wavelength
                continue
            field = mb[:, i] * np.sign(overlap[j, i])
            back = prop.backward(hcipy.Wavefront(hcipy.Field(field.astype(complex), fgrid), lam * 1e-6))
            lp[b, j] = np.conj(np.asarray(back.electric_field)[index]) * (grid.weights * flat[index])
            w_over_a[b, j] = wa_b[i] * 1e-6  # hcipy's "beta" is w / a in 1/m
            guided[b, j] = True
    arrays = {"w0_over_a": np.asarray(ref_w) * 1e-6, "band_lp": lp, "band_w_over_a": w_over_a, "band_guided": guided,
              "band_um": lam_b, "band_weights": w_b}
    meta = {"band_version": BAND_VERSION, "band_key": band_key(conf), "mono_key": mono.meta["key"],
            "dispersion_length_mm": float(o.lantern.dispersion_length_mm), "wavelength0_um": lam0,
            "v_numbers": [float(v0 * lam0 / lam) for lam in lam_b], "guided": [int(g.sum()) for g in guided],
            "v_interval": mono.meta["v_interval"]}
    return arrays, meta


def build_band(conf: Any, cache_dir: str | Path | None = None, mono: Any = None) -> BandModel:
    """Build (hcipy) and cache the band model of ``conf``; the monochromatic model is loaded or built."""
    from rtc import optics

    mono = mono if mono is not None else optics.load_model(conf, build=True, cache_dir=cache_dir)
    arrays, meta = _band_arrays(conf, mono)
    path = band_path(conf, cache_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    tmp.replace(path)
    return BandModel(mono, arrays, meta)


def load_band(conf: Any, build: bool = False, cache_dir: str | Path | None = None, mono: Any = None) -> BandModel:
    """Load the cached band model (numpy only); ``build=True`` builds it when missing or stale."""
    from rtc import optics

    path = band_path(conf, cache_dir)
    try:
        if not path.is_file():
            raise ModelCacheError(f"no band-model cache {path}; run: rtc model build --conf FILE")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("band_key") != band_key(conf):
            raise ModelCacheError(f"band-model cache {path} is stale; run: rtc model build --conf FILE")
    except ModelCacheError:
        if not build:
            raise
        return build_band(conf, cache_dir, mono)
    mono = mono if mono is not None else optics.load_model(conf, build=build, cache_dir=cache_dir)
    return BandModel(mono, arrays, meta)


class BandModel:
    """The model over the band: per-sub-band matrices M_b = U_b L_b, weights, phase scales.

    Wraps the monochromatic `OpticalModel` (``mono``: DM, pupil, bases, PSF at lambda0). Signals
    may be dispersed into ``channels`` spectral channels: contiguous groups of sub-bands
    (`channel_of`), signal index c * ports + k.
    """

    def __init__(self, mono: Any, arrays: dict, meta: dict):
        self.mono = mono
        self.meta = dict(meta)
        self.nports = mono.nports
        self.dm_shape = mono.dm_shape
        self.wavelengths_um = np.asarray(arrays["band_um"], dtype=np.float64)
        self.weights = np.asarray(arrays["band_weights"], dtype=np.float64)
        self.lp = np.asarray(arrays["band_lp"])
        self.w_over_a = np.asarray(arrays["band_w_over_a"])
        self.guided = np.asarray(arrays["band_guided"])
        self.w0_over_a = np.asarray(arrays["w0_over_a"])  # w_j / a at lambda0, 1/um
        self.length_mm = float(meta["dispersion_length_mm"])
        self.phase_scale = mono.wavelength_um / self.wavelengths_um  # s_b = lambda0 / lambda_b
        self.nbands = self.wavelengths_um.size
        self.set_transfer(mono.transfer)

    def transfer_at(self, b: int, u0: np.ndarray | None = None) -> np.ndarray:
        """U(lambda_b) = U0 diag(exp(i (beta_j(lambda_b) - beta_j(lambda0)) L))."""
        u0 = self._u0 if u0 is None else u0
        lam0 = self.mono.wavelength_um
        w0 = self.w0_over_a
        ph = dephasing(self.w_over_a[b], self.wavelengths_um[b], self.length_mm) - dephasing(w0, lam0, self.length_mm)
        ph = np.where(self.guided[b], ph, 0.0)
        return u0 * np.exp(1j * ph)[None, :]

    def set_transfer(self, u0: np.ndarray) -> None:
        """Set the lantern's monochromatic unitary U0 (at lambda0) and recompute M_b."""
        self._u0 = lantern.check_transfer(u0, self.nports, "BandModel.set_transfer", self.mono.lossy)
        self.matrices = np.stack([self.transfer_at(b) @ self.lp[b] for b in range(self.nbands)])
        flat = np.abs(self.matrices.sum(axis=2)) ** 2  # (K, 19)
        self.coupling_efficiency = float(np.sum(self.weights[:, None] * flat))

    # -- forward model ---------------------------------------------------------------------
    def band_ports(self, surface_um: np.ndarray) -> np.ndarray:
        """(K, ports) intensities per sub-band, each weighted by its photon weight."""
        phi = self.mono.pupil_phase(surface_um)
        out = np.empty((self.nbands, self.nports))
        for b in range(self.nbands):
            a = self.matrices[b] @ np.exp(1j * self.phase_scale[b] * phi)
            out[b] = self.weights[b] * np.abs(a) ** 2
        return out

    def channel_of(self, channels: int) -> np.ndarray:
        """Spectral channel of each sub-band: contiguous groups, ``channels`` of them."""
        if not 1 <= channels <= self.nbands:
            raise ValueError(f"optics.detector.spectral_channels = {channels}; allowed 1..{self.nbands} "
                             f"(the {self.nbands} sub-bands of optics.band_um)")
        return np.minimum((np.arange(self.nbands) * channels) // self.nbands, channels - 1)

    def signals(self, surface_um: np.ndarray, channels: int = 1) -> np.ndarray:
        """Fluxes per spectral channel and port, (channels * ports,), index c * ports + k."""
        bp = self.band_ports(surface_um)
        out = np.zeros((channels, self.nports))
        np.add.at(out, self.channel_of(channels), bp)
        return out.ravel()

    def ports(self, surface_um: np.ndarray) -> np.ndarray:
        """Broadband port intensities (ports,): the camera's sum over the band."""
        return self.band_ports(surface_um).sum(axis=0)

    def jacobian(self, modes: np.ndarray, channels: int = 1, normalise: bool = True) -> np.ndarray:
        """d(signals)/d(mode amplitudes) at a flat DM, (channels * ports, n); normalised by the total flux."""
        modes = np.asarray(modes, dtype=np.float64)
        phis = np.stack([self.mono.pupil_phase(m) for m in modes], axis=1)  # (npup, n) at lambda0
        chan = self.channel_of(channels)
        dp = np.zeros((channels, self.nports, len(modes)))
        p0 = np.zeros((channels, self.nports))
        for b in range(self.nbands):
            c0 = self.matrices[b].sum(axis=1)
            dc = self.matrices[b] @ (1j * self.phase_scale[b] * phis)
            dp[chan[b]] += self.weights[b] * 2 * np.real(np.conj(c0)[:, None] * dc)
            p0[chan[b]] += self.weights[b] * np.abs(c0) ** 2
        dp = dp.reshape(channels * self.nports, -1)
        p0 = p0.ravel()
        if not normalise:
            return dp
        total = p0.sum()
        return (dp - (p0 / total)[:, None] * dp.sum(axis=0)[None, :]) / total
