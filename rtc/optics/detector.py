"""The WFS camera's geometry: the 19 output spots on a hexagonal grid, their footprints, masks.

The lantern's single-mode outputs are a hexagonal multicore array (1 + 6 + 12 cores) imaged onto
the camera: spot k is a pixel-integrated Gaussian (sigma ``spot_sigma_px``) centred on the
hexagonal lattice point k (pitch ``spot_pitch_px``) about the frame centre. Port order: the centre,
then the inner ring, then the outer ring, each ring counter-clockwise from +x (columns).
Numpy only: wfsproc uses `spot_positions` and `spot_masks` without building the model.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["hex_points", "spot_positions", "spot_footprints", "spot_masks", "FOOTPRINT_SIGMAS"]

FOOTPRINT_SIGMAS = 4.0  # a spot's footprint window reaches this many sigma (beyond: < 4e-5 of its flux)


def hex_points(count: int) -> np.ndarray:
    """The ``count`` lattice points of a unit hexagonal grid nearest the origin, (count, 2) (y, x)."""
    pts = []
    for ring in range(0, 8):
        ring_pts = []
        for q in range(-ring, ring + 1):
            for r in range(-ring, ring + 1):
                if max(abs(q), abs(r), abs(q + r)) == ring:
                    ring_pts.append((r * math.sqrt(3) / 2, q + r / 2))
        ring_pts.sort(key=lambda p: math.atan2(p[0], p[1]) % (2 * math.pi) - 1e-9)
        pts.extend(ring_pts)
        if len(pts) >= count:
            break
    return np.array(pts[:count], dtype=np.float64)


def _geometry(conf: Any) -> tuple[int, int, float, float, int]:
    det = conf.optics.detector
    h, w = (int(v) for v in det.shape)
    return h, w, float(det.spot_pitch_px), float(det.spot_sigma_px), int(conf.optics.lantern.ports)


def spot_positions(conf: Any) -> np.ndarray:
    """Pixel centres (row, col) of the output spots, (ports * channels, 2) float64.

    With ``optics.detector.spectral_channels`` K > 1 each port is dispersed along x (columns)
    into K spots ``channel_pitch_px`` apart, centred on the port's position; spot index
    c * ports + k (channel c of port k), channel 0 the bluest.

    Raises
    ------
    ValueError
        If a spot's footprint would leave the frame (names optics.detector.shape/spot_pitch_px).
    """
    h, w, pitch, sigma, ports = _geometry(conf)
    pos = hex_points(ports) * pitch + np.array([(h - 1) / 2, (w - 1) / 2])
    det = conf.optics.detector
    nch = int(det.spectral_channels)
    if nch > 1:
        cp = float(det.channel_pitch_px)
        pos = np.concatenate([pos + np.array([0.0, (c - (nch - 1) / 2) * cp]) for c in range(nch)])
        dist = np.sqrt(((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)) + np.eye(len(pos)) * 1e9
        if dist.min() < 3 * sigma:
            raise ValueError(f"optics.detector: {nch} spectral channels {cp} px apart overlap the neighbouring "
                             f"port's spectrum (spots {dist.min():.2f} px apart < 3 spot_sigma_px = {3 * sigma}); "
                             f"raise spot_pitch_px to at least {nch * cp + 3 * sigma:.1f}")
    half = math.ceil(FOOTPRINT_SIGMAS * sigma + 0.5)
    lo = np.rint(pos).min(axis=0) - half
    hi = np.rint(pos).max(axis=0) + half
    if lo.min() < 0 or hi[0] > h - 1 or hi[1] > w - 1:
        raise ValueError(f"optics.detector: {ports} spots at spot_pitch_px = {pitch} with spot_sigma_px = "
                         f"{sigma} need a frame of at least {int(hi[0] - lo[0] + 1)} x {int(hi[1] - lo[1] + 1)} px; "
                         f"optics.detector.shape = [{h}, {w}]")
    return pos


def spot_footprints(conf: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each spot's pixel-integrated Gaussian on a small window around it.

    Returns
    -------
    windows : ndarray (ports, n, n) float32
        Fraction of the spot's photons on each pixel of its window (sums to ~1).
    origins : ndarray (ports, 2) int64
        Frame pixel (row, col) of each window's corner.
    """
    from scipy.special import ndtr

    _, _, _, sigma, _ = _geometry(conf)
    pos = spot_positions(conf)
    half = math.ceil(FOOTPRINT_SIGMAS * sigma + 0.5)
    n = 2 * half + 1
    origins = np.rint(pos).astype(np.int64) - half
    windows = np.empty((len(pos), n, n), dtype=np.float64)
    for k in range(len(pos)):
        edges_y = origins[k, 0] + np.arange(n + 1) - 0.5
        edges_x = origins[k, 1] + np.arange(n + 1) - 0.5
        py = np.diff(ndtr((edges_y - pos[k, 0]) / sigma))
        px = np.diff(ndtr((edges_x - pos[k, 1]) / sigma))
        windows[k] = py[:, None] * px[None, :]
    return windows.astype(np.float32), origins


def spot_masks(conf: Any) -> np.ndarray:
    """Photometry weights (spots, H, W) float32: flux_k = sum(mask_k * (frame - dark)).

    The weights are the matched filter w_k = f_k / sum(f_k^2) of the footprint f_k, so a
    noiseless isolated spot of N photons gives exactly N; it is also the minimum-variance linear
    estimate of N under uniform (read/dark) noise. Dispersed spots (spectral_channels > 1) whose
    footprints overlap get the least-squares demixing weights instead (the pseudo-inverse of the
    footprints), which still recover every spot's N exactly from a noiseless frame.
    """
    h, w, _, _, _ = _geometry(conf)
    windows, origins = spot_footprints(conf)
    n = windows.shape[1]
    nspots = windows.shape[0]
    foot = np.zeros((nspots, h, w), dtype=np.float64)
    for k in range(nspots):
        r, c = origins[k]
        foot[k, r:r + n, c:c + n] = windows[k]
    if int(conf.optics.detector.spectral_channels) == 1:
        masks = foot / np.sum(foot * foot, axis=(1, 2))[:, None, None]
    else:
        masks = np.linalg.pinv(foot.reshape(nspots, -1).T).reshape(nspots, h, w)
    return masks.astype(np.float32)
