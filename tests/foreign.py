"""A lantern the project's model does not know, for tests: its own geometry and detector, rendered with numpy.

`ForeignLantern` places ``nports`` spots on a hexagonal lattice that is rotated, scaled, shifted,
jittered off the lattice and permuted (port k of its own physics lands on spot ``perm[k]``), each
spot with its own width, on a frame of its own size, with a bias, hot pixels, a pixel-to-pixel
gain and read noise. `render` turns port powers (photons) into one camera frame of the chosen dtype.
Nothing here imports the project's optics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr


def _hex(count: int) -> np.ndarray:
    pts = []
    ring = 0
    while len(pts) < count:
        for q in range(-ring, ring + 1):
            for r in range(-ring, ring + 1):
                if max(abs(q), abs(r), abs(q + r)) == ring:
                    pts.append((r * math.sqrt(3) / 2, q + r / 2))
        ring += 1
    pts = np.array(pts)
    return pts[np.argsort(np.hypot(pts[:, 0], pts[:, 1]), kind="stable")][:count]


@dataclass
class ForeignLantern:
    """Geometry and detector of a foreign lantern (every choice from `seed`)."""

    shape: tuple = (64, 80)
    nports: int = 19
    pitch: float = 8.0
    rotation_deg: float = 17.0
    centre: tuple = (30.0, 44.0)
    jitter_px: float = 0.4
    sigma_range: tuple = (0.8, 1.2)
    bias: float = 100.0
    hot: int = 6
    gain_rms: float = 0.03
    read_noise: float = 1.0
    seed: int = 5

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        a = math.radians(self.rotation_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        lattice = _hex(self.nports) * self.pitch @ rot.T
        self.perm = rng.permutation(self.nports)
        self.positions = np.empty((self.nports, 2))
        self.positions[self.perm] = lattice + np.asarray(self.centre) + rng.normal(0, self.jitter_px, lattice.shape)
        self.sigmas = np.empty(self.nports)
        self.sigmas[self.perm] = rng.uniform(*self.sigma_range, self.nports)
        self.gain = 1.0 + rng.normal(0, self.gain_rms, self.shape)
        flat = rng.choice(self.shape[0] * self.shape[1], self.hot, replace=False)
        self.hot_pixels = np.column_stack(np.unravel_index(flat, self.shape))
        self.hot_level = rng.uniform(2000.0, 5000.0, self.hot)
        self.rng = np.random.default_rng(self.seed + 1)
        self.footprints = self._footprints()

    def _footprints(self) -> np.ndarray:
        """(nports, H, W): the fraction of port k's light on each pixel (pixel-integrated Gaussians)."""
        h, w = self.shape
        ey, ex = np.arange(h + 1) - 0.5, np.arange(w + 1) - 0.5
        out = np.empty((self.nports, h, w))
        for k, ((r, c), s) in enumerate(zip(self.positions, self.sigmas)):
            out[k] = np.diff(ndtr((ey - r) / s))[:, None] * np.diff(ndtr((ex - c) / s))[None, :]
        return out

    def render(self, powers: np.ndarray, dtype="uint16", noise: bool = True, covered=(), source: bool = True):
        """One camera frame of port powers (photons; ports in `covered` get none, `source` off: none at all)."""
        p = np.asarray(powers, np.float64).copy()
        p[list(covered)] = 0.0
        if not source:
            p[:] = 0.0
        light = np.tensordot(p, self.footprints, axes=1)
        if noise:
            light = self.rng.poisson(np.maximum(light, 0)).astype(np.float64)
            light += self.rng.normal(0, self.read_noise, self.shape)
        frame = light * self.gain + self.bias
        frame[self.hot_pixels[:, 0], self.hot_pixels[:, 1]] += self.hot_level
        dt = np.dtype(dtype)
        if dt.kind in "iu":
            info = np.iinfo(dt)
            frame = np.clip(np.rint(frame), info.min, info.max)
        return frame.astype(dt)


@dataclass
class ForeignOptics:
    """DM surface -> port powers by physics of its own: a pupil disc on the DM grid, its own 19-mode set
    (orthonormalised random mixtures of low-order polynomials) and its own Haar unitary (from `seed`).

    ``powers(surface) = flux * |U M^H (A exp(i 4 pi surface / wavelength))|^2 / |M^H A|^2``
    """

    actuators: int = 50
    nports: int = 19
    wavelength_um: float = 1.55
    flux: float = 1.0e6
    seed: int = 3

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        n = self.actuators
        y, x = (np.mgrid[0:n, 0:n] - (n - 1) / 2) / (n / 2)
        self.pupil = (x * x + y * y) <= 1.0
        xs, ys = x[self.pupil], y[self.pupil]
        polys = np.array([xs ** a * ys ** b for a in range(6) for b in range(6 - a)])  # 21 polynomials, degree <= 5
        mix = polys.T @ rng.normal(size=(len(polys), self.nports))
        q, _ = np.linalg.qr(mix)  # orthonormal over the pupil's samples
        self.modes = q.T.astype(np.complex128) * np.exp(1j * rng.uniform(0, 2 * np.pi, (self.nports, 1)))
        z = (rng.normal(size=(self.nports,) * 2) + 1j * rng.normal(size=(self.nports,) * 2)) / np.sqrt(2)
        qq, r = np.linalg.qr(z)
        self.unitary = qq * (np.diag(r) / np.abs(np.diag(r)))  # Haar
        self._norm = float(np.sum(np.abs(self.modes.conj() @ np.ones(self.pupil.sum())) ** 2))

    def powers(self, surface_um: np.ndarray) -> np.ndarray:
        phase = 4 * np.pi / self.wavelength_um * np.asarray(surface_um, np.float64)[self.pupil]
        c = self.unitary @ (self.modes.conj() @ np.exp(1j * phase))
        return self.flux * np.abs(c) ** 2 / self._norm

    def phase_rms(self, surface_um: np.ndarray) -> float:
        """RMS phase (rad) over this pupil, piston removed: the truth a residual is judged by."""
        ph = 4 * np.pi / self.wavelength_um * np.asarray(surface_um, np.float64)[self.pupil]
        return float(np.std(ph))
