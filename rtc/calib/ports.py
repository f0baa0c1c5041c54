"""The port map, measured: where the lantern's outputs fall on the camera, and their photometry masks.

From the statistics of N camera frames (`FrameStats`: mean, temporal std, per-pixel max) taken with
the source on and the DM flat, `find_ports`:

1. marks bad pixels (`bad_pixels`): hot or dead in the dark's statistics, stuck (no temporal
   variance where the frame has some), and, with no dark, isolated pixels far above all their 8
   neighbours (hot pixels of the averaged frame), and pixels far above the fitted spots (step 4:
   a hot pixel inside a spot; the spots are then found and fitted again without it). They are left out of everything below;
2. estimates the background: the dark if one is given, then a sigma-clipped level
   (`astropy.stats.sigma_clipped_stats`) of what is left;
3. detects the spots: local maxima (`scipy.ndimage.maximum_filter`) of the frame filtered by a 3x3
   median (no single hot pixel survives it) and smoothed by a Gaussian of 1 px
   (`scipy.ndimage.gaussian_filter`), above `DETECT_SIGMAS` of the averaged frame's noise (the
   frames' temporal std over sqrt(N)) and `FLOOR` of the brightest;
   exactly ``ports * spectral_channels`` must be found;
4. fits each spot with a pixel-integrated circular Gaussian (`scipy.optimize.least_squares`), in two
   passes, the second with the other spots' fitted light subtracted: centroid (row, col), sigma, flux;
5. orders the ports (`order_ports`): by ring about the pattern's centroid, then by angle
   counter-clockwise from +x (columns); or, with ``optics.lantern.port_layout``, by the Hungarian
   assignment (`scipy.optimize.linear_sum_assignment`) to the nominal layout after a similarity fit;
6. refuses, naming what it saw: a saturated camera (before the spots are counted), the wrong number
   of spots, two footprints that overlap, a saturated port, a port too faint to trust;
7. builds each port's mask: matched-filter weights ``w = p / sum(p^2)`` of its measured,
   background-subtracted profile ``p`` (normalised to sum 1) on the good pixels within
   `FOOTPRINT_SIGMAS` fitted sigma of its centroid, so ``sum(w * frame)`` is the port's flux in ADU.

With a ROI (``camera.roi``) only the window is searched; positions and mask indices are of the full
frame, so wfsproc reads the frame in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtc.errors import CalibrationError

__all__ = ["FrameStats", "PortMap", "find_ports", "bad_pixels", "order_ports", "hex_layout",
           "FOOTPRINT_SIGMAS", "DETECT_SIGMAS", "MIN_SNR", "saturation_level"]

FOOTPRINT_SIGMAS = 3.0  # a mask reaches this many fitted sigma from its centroid (99 % of a Gaussian's flux)
DETECT_SIGMAS = 10.0    # a spot's smoothed peak stands this many sigma of the averaged frame's noise above the background
FLOOR = 1e-3            # ... and at least this share of the brightest spot's smoothed peak
MIN_SNR = 5.0           # per frame: a port whose flux is known worse than this is refused
MIN_SIGMA_PX = 0.45     # px: the narrowest spot fitted (narrower light is a hot pixel, and undersampled)
BAD_SIGMAS = 8.0        # a dark pixel this many robust sigma from the dark's median is hot or dead
HOT_FRACTION = 0.9      # no dark: a pixel this share of whose excess over the background its brightest neighbour lacks
#                         (a Gaussian spot's peak has a neighbour of > 0.1 of it down to sigma 0.45 px)


def saturation_level(dtype) -> float | None:
    """The largest value a camera of this dtype can report (None for a float camera)."""
    dt = np.dtype(dtype)
    return float(np.iinfo(dt).max) if dt.kind in "iu" else None


@dataclass
class FrameStats:
    """Per-pixel statistics of camera frames: mean, temporal std and max (ADU), over `nframes`."""

    mean: np.ndarray
    std: np.ndarray
    peak: np.ndarray
    nframes: int
    dtype: np.dtype

    @classmethod
    def of(cls, frames, dtype) -> FrameStats:
        """Accumulate an iterable of frames (each read once; the buffer may be reused)."""
        acc = acc2 = peak = None
        n = 0
        for f in frames:
            f = np.asarray(f, np.float64)
            if acc is None:
                acc, acc2, peak = np.zeros_like(f), np.zeros_like(f), np.full_like(f, -np.inf)
            if not np.isfinite(f).all():
                raise CalibrationError(f"ports: camera frame {n} holds non-finite values (NaN or inf); "
                                       "the camera is faulty: nothing was written or loaded")
            acc += f
            acc2 += f * f
            np.maximum(peak, f, out=peak)
            n += 1
        if n == 0:
            raise CalibrationError("ports: no camera frame to average")
        mean = acc / n
        std = np.sqrt(np.maximum(acc2 / n - mean * mean, 0.0))
        return cls(mean, std, peak, n, np.dtype(dtype))


@dataclass
class PortMap:
    """The measured port map of a camera: positions, widths, masks (sparse rows), bad pixels.

    Positions are (row, col) of the full frame; ``index[start[i]:start[i + 1]]`` are port i's flat
    pixel indices in the full frame and ``weight`` their matched-filter weights.
    """

    positions: np.ndarray        # (n, 2) float64, px
    sigmas: np.ndarray           # (n,) float64, px
    fluxes: np.ndarray           # (n,) float64, ADU per frame
    peaks: np.ndarray            # (n,) float64, ADU: the largest raw value of the port's footprint over the frames
    snr: np.ndarray              # (n,) float64, per frame
    start: np.ndarray            # (n + 1,) int64
    index: np.ndarray            # int64
    weight: np.ndarray           # float64
    bad: np.ndarray              # (H, W) bool
    background: float            # ADU, after the dark
    noise: float                 # ADU, the averaged frame's typical noise per pixel
    shape: tuple
    roi: tuple                   # (row0, col0, rows, cols)
    layout_residual_px: float | None = None
    meta: dict = field(default_factory=dict)

    @property
    def nports(self) -> int:
        return len(self.positions)

    def dense(self) -> np.ndarray:
        """(2, H, W) float32: plane 0 the port number + 1 of each pixel (0: none), plane 1 its weight."""
        out = np.zeros((2, *self.shape), np.float32)
        lab, wt = out[0].reshape(-1), out[1].reshape(-1)
        for i in range(self.nports):
            sl = slice(self.start[i], self.start[i + 1])
            lab[self.index[sl]] = i + 1
            wt[self.index[sl]] = self.weight[sl]
        return out


def sparse_from_dense(dense: np.ndarray, nports: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start, index, weight) of the (2, H, W) map `PortMap.dense` wrote; a port with no pixel has none."""
    lab = np.rint(np.asarray(dense[0]).reshape(-1)).astype(np.int64)
    wt = np.asarray(dense[1], np.float64).reshape(-1)
    keep = np.flatnonzero((lab > 0) & (lab <= nports))
    order = keep[np.argsort(lab[keep], kind="stable")]
    counts = np.bincount(lab[order] - 1, minlength=nports)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return start, order.astype(np.int64), wt[order]


# ----------------------------------------------------------------------------- bad pixels
def bad_pixels(stats: FrameStats, dark: np.ndarray | None = None) -> np.ndarray:
    """Bad pixels (H, W) bool: hot or dead in the dark, stuck across the frames, or (no dark) hot in the mean."""
    from astropy.stats import mad_std
    from scipy import ndimage

    bad = np.zeros(stats.mean.shape, bool)
    if dark is not None:
        d = np.asarray(dark, np.float64)
        med, s = float(np.median(d)), float(mad_std(d))
        if s > 0:
            bad |= np.abs(d - med) > BAD_SIGMAS * s
    if stats.nframes > 1:
        typical = float(np.median(stats.std))
        if typical > 0:
            bad |= stats.std == 0
    if dark is None:
        m = stats.mean
        level = float(np.median(m))
        ring = np.ones((3, 3), bool)
        ring[1, 1] = False
        brightest_neighbour = ndimage.maximum_filter(m, footprint=ring, mode="constant", cval=-np.inf)
        excess = m - level
        noise = max(float(mad_std(m)), 1e-12)
        bad |= ((m - brightest_neighbour) > HOT_FRACTION * excess) & (excess > BAD_SIGMAS * noise)
    return bad


# ----------------------------------------------------------------------------- spots
def _background(img: np.ndarray, bad: np.ndarray) -> float:
    """The sigma-clipped median level of the good pixels (ADU)."""
    from astropy.stats import sigma_clipped_stats

    _, med, _ = sigma_clipped_stats(img, mask=bad, sigma=3.0, maxiters=10)
    return float(med)


def _detect(img: np.ndarray, bad: np.ndarray, noise: float) -> np.ndarray:
    """Spot peaks (k, 2) int (row, col) of the background-subtracted window `img`, brightest first.

    `noise` is the averaged frame's typical noise per pixel (ADU); the threshold is `DETECT_SIGMAS` of
    it, and never below `FLOOR` of the brightest spot (a noiseless frame)."""
    from scipy import ndimage

    filled = ndimage.median_filter(np.where(bad, 0.0, img), size=3, mode="nearest")  # no single hot pixel survives
    smooth = ndimage.gaussian_filter(filled, 1.0, mode="constant")
    level = max(DETECT_SIGMAS * noise, FLOOR * float(smooth.max(initial=0.0)), 1e-12)
    peaks = (smooth == ndimage.maximum_filter(smooth, size=3, mode="constant", cval=-np.inf)) & (smooth > level)
    lab, n = ndimage.label(peaks, structure=np.ones((3, 3)))  # a flat top (equal neighbours) is one peak
    if n == 0:
        return np.zeros((0, 2), np.int64)
    rc = np.array([np.argwhere(lab == k + 1)[0] for k in range(n)])
    return rc[np.argsort(-smooth[rc[:, 0], rc[:, 1]], kind="stable")]


def _gauss(p, rr, cc):
    """Pixel-integrated circular Gaussian of flux p[0] at (p[1], p[2]), sigma p[3], on pixels (rr, cc)."""
    from scipy.special import ndtr

    f, r0, c0, s = p
    s = max(abs(s), MIN_SIGMA_PX)
    gy = ndtr((rr + 0.5 - r0) / s) - ndtr((rr - 0.5 - r0) / s)
    gx = ndtr((cc + 0.5 - c0) / s) - ndtr((cc - 0.5 - c0) / s)
    return f * gy * gx


def _fit_one(img, good, r, c, s0, half):
    from scipy.optimize import least_squares

    h, w = img.shape
    r0, r1 = max(0, int(round(r)) - half), min(h, int(round(r)) + half + 1)
    c0, c1 = max(0, int(round(c)) - half), min(w, int(round(c)) + half + 1)
    rr, cc = np.mgrid[r0:r1, c0:c1]
    ok = good[r0:r1, c0:c1]
    data = img[r0:r1, c0:c1][ok]
    rr, cc = rr[ok].astype(np.float64), cc[ok].astype(np.float64)
    f0 = max(float(data.sum()), 1e-9)
    third = float(np.sort(data)[-3]) if data.size >= 3 else float(data.max(initial=0.0))
    scale = 0.1 * max(third, 1e-12)  # robust loss on a tenth of the spot's level: a hot pixel or two barely pull
    res = least_squares(lambda p: _gauss(p, rr, cc) - data, (f0, r, c, s0), x_scale=(f0, 1.0, 1.0, s0),
                        loss="soft_l1", f_scale=scale)
    f, rf, cf, sf = res.x
    return float(f), float(rf), float(cf), max(abs(float(sf)), MIN_SIGMA_PX)


def _fit_spots(img: np.ndarray, good: np.ndarray, peaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 4) flux, row, col, sigma of every spot, in two passes (the second without the neighbours' light),
    and the fitted light of all of them (the window's shape)."""
    h, w = img.shape
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    fits = []
    for r, c in peaks:  # width guess: the peak's share of the 5x5 sum, for a Gaussian
        win = img[max(0, r - 2):r + 3, max(0, c - 2):c + 3]
        share = img[r, c] / max(float(win.sum()), 1e-12)
        fits.append((float(win.sum()), float(r), float(c), max(0.3, math.sqrt(1.0 / (2 * math.pi * max(share, 1e-3))))))
    fits = np.array(fits, np.float64)
    for _ in range(2):
        models = np.array([_gauss(p, rr, cc) for p in fits])
        total = models.sum(axis=0)
        new = []
        for k, p in enumerate(fits):
            half = int(math.ceil(3.0 * p[3])) + 1
            new.append(_fit_one(img - (total - models[k]), good, p[1], p[2], p[3], half))
        fits = np.array(new)
    return fits, np.array([_gauss(p, rr, cc) for p in fits]).sum(axis=0)


# ----------------------------------------------------------------------------- order
def hex_layout(count: int) -> np.ndarray:
    """The nominal (row, col) of a 1 + 6 + 12 hexagonal lantern's ports, unit pitch (the model's order)."""
    from rtc.optics.detector import hex_points

    return hex_points(count)


def _ring_angle_order(pos: np.ndarray) -> np.ndarray:
    """Ring by ring about the centroid (a gap of > 0.35 of the typical spacing starts a ring), then by angle
    counter-clockwise from +x, each ring's angles starting half a step below 0 (so jitter never wraps)."""
    d = pos - pos.mean(axis=0)
    rad = np.hypot(d[:, 0], d[:, 1])
    ang = np.arctan2(d[:, 0], d[:, 1])
    nn = np.sort(np.sqrt(((pos[:, None] - pos[None]) ** 2).sum(-1)), axis=1)[:, 1] if len(pos) > 1 else np.ones(1)
    gap = 0.35 * float(np.median(nn))
    by_r = np.argsort(rad, kind="stable")
    rings, cur = [], [by_r[0]]
    for a, b in zip(by_r[:-1], by_r[1:]):
        if rad[b] - rad[a] > gap:
            rings.append(cur)
            cur = []
        cur.append(b)
    rings.append(cur)
    order = []
    for ring in rings:
        ring = np.array(ring)
        off = math.pi / len(ring)
        order.extend(ring[np.argsort((ang[ring] + off) % (2 * math.pi), kind="stable")])
    return np.array(order, np.int64)


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares scale, rotation (rad) and shift taking `src` to `dst` (Umeyama), as complex numbers."""
    zs, zd = src[:, 1] + 1j * src[:, 0], dst[:, 1] + 1j * dst[:, 0]
    ms, md = zs.mean(), zd.mean()
    a = np.vdot(zs - ms, zd - md) / max(np.vdot(zs - ms, zs - ms).real, 1e-300)
    t = md - a * ms
    return a, t


def _apply(a, t, pts):
    z = a * (pts[:, 1] + 1j * pts[:, 0]) + t
    return np.stack([z.imag, z.real], axis=1)


def order_ports(pos: np.ndarray, layout: np.ndarray | None = None) -> tuple[np.ndarray, float | None]:
    """The order of the measured spots `pos` (k, 2): port i is spot ``order[i]``; and the layout fit's RMS residual (px).

    With a `layout` (k, 2), a similarity transform (shift, rotation, scale) of the layout is fitted
    to the spots by alternating the Hungarian assignment and the fit, from 24 starting rotations;
    among fits of equal residual (a symmetric layout) the one of smallest rotation wins.
    """
    from scipy.optimize import linear_sum_assignment

    if layout is None:
        return _ring_angle_order(pos), None
    layout = np.asarray(layout, np.float64)
    if layout.shape != pos.shape:
        raise CalibrationError(f"ports: optics.lantern.port_layout has {len(layout)} positions for {len(pos)} spots")
    lc, pc = layout - layout.mean(0), pos - pos.mean(0)
    scale = math.sqrt((pc ** 2).sum() / max((lc ** 2).sum(), 1e-300))
    best = None
    for k in range(24):
        a, t = scale * np.exp(1j * 2 * math.pi * k / 24), complex(pos[:, 1].mean(), pos[:, 0].mean())
        for _ in range(20):
            pred = _apply(a, t, lc)
            cost = ((pred[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
            _, assign = linear_sum_assignment(cost)
            a2, t2 = _similarity(lc, pos[assign])
            if abs(a2 - a) < 1e-9 * scale and abs(t2 - t) < 1e-9:
                break
            a, t = a2, t2
        resid = math.sqrt(float(((_apply(a, t, lc) - pos[assign]) ** 2).sum(-1).mean()))
        rot = abs(math.remainder(float(np.angle(a)), 2 * math.pi))
        key = (round(resid, 6), rot)
        if best is None or key < best[0]:
            best = (key, assign.copy(), resid)
    return best[1].astype(np.int64), best[2]


# ----------------------------------------------------------------------------- the whole search
def _window(shape, roi) -> tuple[int, int, int, int]:
    h, w = shape
    if roi is None or len(roi) == 0:
        return 0, 0, h, w
    r0, c0, nr, nc = (int(v) for v in roi)
    if r0 < 0 or c0 < 0 or nr < 1 or nc < 1 or r0 + nr > h or c0 + nc > w:
        raise CalibrationError(f"camera.roi = [{r0}, {c0}, {nr}, {nc}] does not fit in the {h} x {w} camera frame; "
                               f"allowed row0 + rows <= {h}, col0 + cols <= {w}")
    return r0, c0, nr, nc


def _where(pts) -> str:
    return ", ".join(f"({r:.1f}, {c:.1f})" for r, c in pts[:40]) or "nowhere"


def find_ports(stats: FrameStats, nports: int, *, dark: np.ndarray | None = None, roi=None,
               layout: np.ndarray | None = None, min_snr: float = MIN_SNR) -> PortMap:
    """The port map of the frames summarised by `stats` (module doc); CalibrationError on a refusal.

    Parameters
    ----------
    stats : FrameStats, ADU
    nports : int
        Spots to find (``optics.lantern.ports * optics.detector.spectral_channels``).
    dark : ndarray (H, W) or None, ADU
    roi : (row0, col0, rows, cols) or None
    layout : ndarray (nports, 2) or None
        Nominal positions to match the spots to (any unit).
    min_snr : float
        Smallest per-frame SNR of a port's flux.
    """
    shape = stats.mean.shape
    r0, c0, nr, nc = _window(shape, roi)
    win = (slice(r0, r0 + nr), slice(c0, c0 + nc))
    bad = bad_pixels(stats, dark)
    img = stats.mean - (np.asarray(dark, np.float64) if dark is not None else 0.0)
    sub, wbad = img[win], bad[win]
    bkg = _background(sub, wbad)
    sub = sub - bkg
    _check_saturation(stats, win, wbad, (r0, c0))
    sem = stats.std[win] / math.sqrt(stats.nframes)  # ADU: the averaged frame's noise per pixel
    noise = float(np.median(sem[~wbad])) if (~wbad).any() else 0.0
    for _ in range(3):  # a hot pixel in a spot is found by the fit's residual: marked, then found and fitted again
        peaks = _detect(sub, wbad, noise)
        if len(peaks) != nports:
            hint = ("no light: is the source on and the camera's window on the lantern?" if len(peaks) == 0 else
                    "a port covered, two spots merged or a stray light source?")
            raise CalibrationError(f"ports: found {len(peaks)} spots where {nports} were expected, at (row, col) "
                                   f"{_where(peaks + np.array([r0, c0]))} ({hint}); nothing was written or loaded")
        fits, model = _fit_spots(sub, ~wbad, peaks)
        hot = (sub - model > BAD_SIGMAS * (sem + noise) + 0.5 * model) & ~wbad
        if not hot.any():
            break
        wbad = wbad | hot
        bad[win] |= hot
    pos = fits[:, 1:3] + np.array([r0, c0])
    order, resid = order_ports(pos, layout)
    fits, pos = fits[order], pos[order]
    sig = fits[:, 3]
    _check_overlap(pos, sig)
    pm = _masks(stats, sub, wbad, pos, sig, (r0, c0, nr, nc), bad, bkg, noise, min_snr)
    pm.layout_residual_px = resid
    return pm


def _check_saturation(stats: FrameStats, win, wbad: np.ndarray, origin) -> None:
    """Refuse a window in which the camera reached its dtype's limit (before the spots are counted: a clipped
    spot's flat top is no spot to fit)."""
    limit = saturation_level(stats.dtype)
    if limit is None:
        return
    hit = (stats.peak[win] >= limit) & ~(wbad & (stats.std[win] == 0) & (stats.mean[win] < limit))
    if hit.any():
        rc = np.argwhere(hit) + np.asarray(origin)
        r, c = rc.mean(axis=0)
        raise CalibrationError(f"ports: the camera is saturated: {len(rc)} pixels about ({r:.1f}, {c:.1f}) reach "
                               f"the {stats.dtype} camera's limit {limit:.0f} ADU (peak {stats.peak[win].max():.0f}); "
                               "lower the exposure, gain or source; nothing was written or loaded")


def _check_overlap(pos: np.ndarray, sig: np.ndarray) -> None:
    n = len(pos)
    for i in range(n):
        for j in range(i + 1, n):
            d = float(np.hypot(*(pos[i] - pos[j])))
            reach = FOOTPRINT_SIGMAS * (sig[i] + sig[j])
            if d < reach:
                raise CalibrationError(
                    f"ports: the footprints of ports {i} at ({pos[i][0]:.1f}, {pos[i][1]:.1f}) and {j} at "
                    f"({pos[j][0]:.1f}, {pos[j][1]:.1f}) overlap: {d:.2f} px apart, their {FOOTPRINT_SIGMAS:g}-sigma "
                    f"footprints reach {reach:.2f} px (sigmas {sig[i]:.2f}, {sig[j]:.2f} px); refocus or "
                    "realign so the spots are separate; nothing was written or loaded")


def _masks(stats, sub, wbad, pos, sig, roi, bad, bkg, noise, min_snr) -> PortMap:
    """Every port's matched-filter mask, flux, SNR and raw peak; refuses a saturated or faint port."""
    r0, c0, nr, nc = roi
    H, W = stats.mean.shape
    rr, cc = np.mgrid[0:nr, 0:nc]
    limit = saturation_level(stats.dtype)
    start, index, weight, flux, peaks, snr = [0], [], [], [], [], []
    for i, ((pr, pc), s) in enumerate(zip(pos, sig)):
        near = np.hypot(rr + r0 - pr, cc + c0 - pc) <= FOOTPRINT_SIGMAS * s
        foot = near & ~wbad
        prof = np.maximum(sub[foot], 0.0)
        total = float(prof.sum())
        flat = ((rr[foot] + r0) * W + cc[foot] + c0).astype(np.int64)
        peak = float(stats.peak[r0:r0 + nr, c0:c0 + nc][near].max(initial=-np.inf))  # bad pixels too: a clipped one is stuck
        if limit is not None and peak >= limit:
            raise CalibrationError(f"ports: port {i} at ({pr:.1f}, {pc:.1f}) is saturated: its peak {peak:.0f} ADU "
                                   f"reaches the {stats.dtype} camera's limit {limit:.0f}; lower the exposure, gain "
                                   "or source; nothing was written or loaded")
        if total <= 0:
            raise CalibrationError(f"ports: port {i} at ({pr:.1f}, {pc:.1f}) has no flux above the background")
        p = prof / total
        w = p / float((p * p).sum())
        var = float((w * w * stats.std.reshape(-1)[flat] ** 2).sum())
        snr_i = float(np.dot(w, sub[foot])) / math.sqrt(var) if var > 0 else math.inf
        if snr_i < min_snr:
            raise CalibrationError(f"ports: port {i} at ({pr:.1f}, {pc:.1f}) is too faint to trust: SNR {snr_i:.1f} "
                                   f"per frame, at least {min_snr:g} needed; more light or a longer exposure; "
                                   "nothing was written or loaded")
        start.append(start[-1] + flat.size)
        index.append(flat)
        weight.append(w)
        flux.append(float(np.dot(w, sub[foot])))
        peaks.append(peak)
        snr.append(snr_i)
    return PortMap(pos, sig, np.array(flux), np.array(peaks), np.array(snr), np.asarray(start, np.int64),
                   np.concatenate(index), np.concatenate(weight), bad, bkg, noise, (H, W), (r0, c0, nr, nc))
