"""A realistic lantern: the 19x19 transfer of a tapered 19-core structure from its local modes.

Geometry (conf ``optics.lantern.taper``, lengths at the single-mode end): 19 cores of diameter
``core_diameter_um`` on a hexagonal grid of pitch ``core_pitch_um`` (1 + 6 + 12, a row along x),
index n_core, in a cladding of index n_clad = 1.444 (fused silica) and radius R, inside a capillary
jacket of index n_jacket, out to ``jacket_ratio`` R (a zero field beyond: the jacket's outer
surface). The NA of the cores over the cladding and of the cladding over the jacket are both
``optics.lantern.core_na`` (the model's entrance NA). The whole cross-section shrinks by the factor
s(z) from 1 at the single-mode end to ``ratio`` at the multimode end, linearly over
``length_mm``; R = a / ratio with a the model's entrance radius (rtc.optics.lantern), so the
multimode end is the model's entrance: a step-index core of radius a and NA ``core_na`` (with the
cores, 10x smaller, inside it).

Local modes. In coordinates u = x / s the index map is the same at every station and the scalar
(weakly guiding) Helmholtz operator is H(s) = lap_u + (k s)^2 n^2(u), with H phi = (beta s)^2 phi.
It is discretised on a cell-centred tensor grid (cell ``grid_um`` in the cladding, growing cells
in the jacket; the index averaged over each cell's area), in the symmetric form of the grid's
energy functional, and solved with scipy's sparse eigsh in shift-invert about (k s n_core)^2 for
the ``modes_per_class`` largest beta in each of the four mirror-parity classes (even/odd in x and
y: the structure has both mirrors), each on a quarter of the plane.

Coupled local modes. With the field E = sum_k A_k psi_k(z) (psi_k the local modes, unit power),

    dA/dz = i (beta - k n_clad) A - C (ds/dz) A,   C_jk = <psi_j | d psi_k / ds>,

C real antisymmetric (power is conserved among the tracked modes), per parity class. In the scaled
coordinates C = C_HF - D / s: C_HF,jk = 2 k^2 s <phi_j|n^2|phi_k> / (lambda_k - lambda_j) for
j != k (Hellmann-Feynman; degenerate modes are first rotated to diagonalise <n^2>, degenerate
perturbation theory), and D_jk = <phi_j|(1 + u . grad)|phi_k>, the generator of the dilation.
Both come from one station's modes, no interpolation between grids. The taper is cut into one
segment per station; in a segment C is the station's and beta_k(s) its first-order expansion, and
A is integrated with exponential-midpoint substeps. Between segments the modes are matched by
their overlap in u (an assignment on |<phi_j(n), phi_k(n+1)>|, signs from the overlap).

The transfer. At the multimode end the light enters the local modes by their overlap with the
model's LP modes (hcipy's `make_lp_modes`, the ones `rtc.optics.build` couples the focal field
into): Q_kj = <psi_k(ratio), LP_j>. At the single-mode end port p is the fundamental mode of core p
alone (solved on the same grid, the other cores absent): P_pk = <core_p, psi_k(1)>. The ports'
amplitudes are a = P E Q c_LP, so T = P E Q (19 x 19) replaces the Haar unitary U. Its singular
values are <= 1: light left in cladding or jacket modes at the single-mode end (or in local modes
beyond the tracked ones, which this model drops) is lost, mode-dependently; T's departure from
unitary and from the adiabatic limit comes from the physics, not from a draw.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtc.optics import cache, lantern
from rtc.optics.broadband import CLADDING_INDEX

__all__ = ["TaperGeometry", "geometry", "check_conf", "core_centres", "half_edges",
           "local_modes", "coupling", "solve_stations", "load_stations", "propagate", "transfer_of",
           "realistic_transfer", "taper_key", "taper_path", "TAPER_VERSION",
           "PARITIES", "step_index_lp01", "grid_operator", "solve_modes"]

TAPER_VERSION = 1
PARITIES = ((0, 0), (1, 0), (0, 1), (1, 1))  # (x, y): 0 even, 1 odd
SUBSAMPLES = 4       # per cell and axis, for the area-averaged index
JACKET_GROWTH = 1.15  # cell-size growth per cell in the jacket, up to JACKET_MAX_CELLS x grid_um
JACKET_MAX_CELLS = 4.0
DEGENERATE = 1e-9     # relative eigenvalue difference below which modes are treated as degenerate


class TaperGeometry:
    """The taper's values from a conf, in um (single-mode end) and its indices."""

    def __init__(self, conf: Any):
        o = conf.optics
        t = o.lantern.taper
        self.wavelength_um = float(o.wavelength_um)
        self.k = 2 * np.pi / self.wavelength_um
        self.na = float(o.lantern.core_na)
        v, _, _ = lantern.v_number_for(o.lantern.ports)
        self.entrance_radius_um = lantern.core_radius_m(v, self.wavelength_um * 1e-6, self.na) * 1e6
        self.v_entrance = v
        self.ratio = float(t.ratio)
        self.cladding_radius_um = self.entrance_radius_um / self.ratio
        self.core_radius_um = 0.5 * float(t.core_diameter_um)
        self.pitch_um = float(t.core_pitch_um)
        self.jacket_radius_um = float(t.jacket_ratio) * self.cladding_radius_um
        self.length_mm = float(t.length_mm)
        self.stations = int(t.stations)
        self.grid_um = float(t.grid_um)
        self.modes_per_class = int(t.modes_per_class)
        self.n_clad = CLADDING_INDEX
        self.n_core = float(np.sqrt(self.n_clad ** 2 + self.na ** 2))
        self.n_jacket = float(np.sqrt(self.n_clad ** 2 - self.na ** 2))
        self.ports = int(o.lantern.ports)

    @property
    def core_v(self) -> float:
        """V number of one core at the single-mode end."""
        return self.k * self.core_radius_um * self.na

    def station_scales(self) -> np.ndarray:
        """Scales s of the stations, multimode end (ratio) to single-mode end (1), geometric."""
        return np.geomspace(self.ratio, 1.0, self.stations)

    def z_of_s(self, s: np.ndarray) -> np.ndarray:
        """Position along the taper, um, from the multimode end (s linear in z)."""
        return (np.asarray(s) - self.ratio) / (1.0 - self.ratio) * self.length_mm * 1e3


def geometry(conf: Any) -> TaperGeometry:
    return TaperGeometry(conf)


def check_conf(conf: Any) -> list[tuple[str, str]]:
    """Problems of a realistic-lantern conf: (dotted key, message) pairs; empty when it is valid."""
    o = conf.optics
    out = []
    if o.lantern.transfer != "haar":
        out.append(("optics.lantern.transfer", f"optics.lantern.transfer = {o.lantern.transfer!r} but "
                    "optics.lantern.model = realistic computes the transfer; use transfer: haar or model: ideal"))
    g = TaperGeometry(conf)
    reach = 2 * g.pitch_um + g.core_radius_um
    if reach >= g.cladding_radius_um:
        out.append(("optics.lantern.taper.core_pitch_um",
                    f"optics.lantern.taper.core_pitch_um = {g.pitch_um:g}: the outer cores reach {reach:.1f} um "
                    f"(2 pitches + a core radius) but the cladding radius is {g.cladding_radius_um:.1f} um (entrance "
                    f"radius {g.entrance_radius_um:.2f} um / optics.lantern.taper.ratio {g.ratio:g}); lower one of them"))
    if g.core_v >= 2.405:
        out.append(("optics.lantern.taper.core_diameter_um",
                    f"optics.lantern.taper.core_diameter_um = {2 * g.core_radius_um:g}: the cores' V number "
                    f"{g.core_v:.2f} is >= 2.405, they are not single-mode at {g.wavelength_um:g} um"))
    if g.grid_um > g.core_radius_um:
        out.append(("optics.lantern.taper.grid_um",
                    f"optics.lantern.taper.grid_um = {g.grid_um:g} is coarser than the core radius "
                    f"{g.core_radius_um:g} um; the cores would not be resolved"))
    return out


def core_centres(pitch: float) -> np.ndarray:
    """The 19 core centres (1 + 6 + 12 on a hexagonal grid, a row along x), um; port order as the detector's:
    centre, inner ring, outer ring, each by angle counter-clockwise from +x."""
    pts = [(pitch * (i + j / 2), pitch * j * np.sqrt(3) / 2)
           for i in range(-2, 3) for j in range(-2, 3) if abs(i + j) <= 2]
    pts = np.array(pts)
    r = np.round(np.hypot(pts[:, 0], pts[:, 1]) / pitch, 6)
    ang = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi)
    return pts[np.lexsort((np.round(ang, 9), r))]


def half_edges(fine_um: float, fine_to: float, outer: float) -> np.ndarray:
    """Cell edges on [0, outer]: cells of ``fine_um`` up to ``fine_to``, then growing in the jacket."""
    e = list(np.arange(0.0, fine_to + fine_um, fine_um))
    d = fine_um
    while e[-1] < outer:
        d = min(d * JACKET_GROWTH, JACKET_MAX_CELLS * fine_um)
        e.append(e[-1] + d)
    return np.array(e)


def _line_operator(edges: np.ndarray, parity: int | None) -> tuple[np.ndarray, np.ndarray, Any]:
    """1-D stiffness of cell-centred values: sum (f_{i+1} - f_i)^2 / g_i. ``parity`` 0/1: the half line
    x > 0 of an even/odd function; None: the whole line. The field is zero beyond the last edge(s)."""
    import scipy.sparse as sp

    x = 0.5 * (edges[1:] + edges[:-1])
    d = np.diff(edges)
    g = np.diff(x)
    main = np.zeros(x.size)
    main[:-1] += 1 / g
    main[1:] += 1 / g
    main[-1] += 2 / d[-1]
    if parity is None:
        main[0] += 2 / d[0]
    elif parity == 1:  # f(-x0) = -f(x0): half of the flux term (2 f0)^2 / (2 x0)
        main[0] += 1 / x[0]
    return x, d, sp.diags([-1 / g, main, -1 / g], [-1, 0, 1], format="csr")


def grid_operator(edges_x: np.ndarray, edges_y: np.ndarray, px: int | None, py: int | None):
    """The 2-D Laplacian (symmetric form, unit-mass basis) on the tensor grid, and the cells' centres and areas.

    Returns (minus_lap, x, y, area): ``minus_lap`` sparse (ny nx, ny nx), positive semi-definite, acting on
    phi = sqrt(area) psi; index iy * nx + ix.
    """
    import scipy.sparse as sp

    x, dx, kx = _line_operator(edges_x, px)
    y, dy, ky = _line_operator(edges_y, py)
    k2 = sp.kron(sp.diags(dy), kx) + sp.kron(ky, sp.diags(dx))
    area = np.outer(dy, dx).ravel()
    w = sp.diags(1 / np.sqrt(area))
    return (w @ k2 @ w).tocsc(), x, y, area


def index_map(edges_x: np.ndarray, edges_y: np.ndarray, geom: TaperGeometry, cores: np.ndarray | None = None,
              cladding: bool = True) -> np.ndarray:
    """n^2 averaged over each cell (ny, nx): cores (``cores`` centres, default all 19) in the cladding in the jacket."""
    t = (np.arange(SUBSAMPLES) + 0.5) / SUBSAMPLES
    xs = (edges_x[:-1, None] + np.diff(edges_x)[:, None] * t[None, :]).ravel()
    ys = (edges_y[:-1, None] + np.diff(edges_y)[:, None] * t[None, :]).ravel()
    xx, yy = np.meshgrid(xs, ys)
    inside = np.hypot(xx, yy) < geom.cladding_radius_um if cladding else np.ones(xx.shape, bool)
    n2 = np.where(inside, geom.n_clad ** 2, geom.n_jacket ** 2)
    rc = geom.core_radius_um
    for cx, cy in (core_centres(geom.pitch_um) if cores is None else cores):
        if cx + rc < xs[0] or cx - rc > xs[-1] or cy + rc < ys[0] or cy - rc > ys[-1]:
            continue
        n2[(xx - cx) ** 2 + (yy - cy) ** 2 < rc * rc] = geom.n_core ** 2
    return n2.reshape(edges_y.size - 1, SUBSAMPLES, edges_x.size - 1, SUBSAMPLES).mean(axis=(1, 3))


def solve_modes(minus_lap, n2: np.ndarray, ks: float, n_top: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` largest eigenpairs of -minus_lap + ks^2 n^2 (shift-invert about (ks n_top)^2), sorted
    descending: (lambda (count,), phi (cells, count)), phi orthonormal."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import LinearOperator, eigsh, splu

    a = (sp.diags(ks * ks * n2.ravel()) - minus_lap).tocsc()
    sigma = (ks * n_top) ** 2 * (1 + 1e-6)
    lu = splu((a - sigma * sp.identity(a.shape[0], format="csc")).tocsc(), permc_spec="MMD_AT_PLUS_A")
    inv = LinearOperator(a.shape, matvec=lu.solve, dtype=np.float64)
    vals, vecs = eigsh(a, k=count, sigma=sigma, which="LM", OPinv=inv, v0=np.ones(a.shape[0]))
    order = np.argsort(vals)[::-1]
    return vals[order], vecs[:, order]


class _Class:
    """One mirror-parity class on the quarter grid: operator, index, coordinates."""

    def __init__(self, geom: TaperGeometry, parity: tuple[int, int], edges: np.ndarray, n2: np.ndarray):
        self.parity = parity
        self.minus_lap, self.x, self.y, self.area = grid_operator(edges, edges, parity[0], parity[1])
        self.n2 = n2
        self.shape = (self.y.size, self.x.size)


def _grids(geom: TaperGeometry):
    edges = half_edges(geom.grid_um, geom.cladding_radius_um * 1.02, geom.jacket_radius_um)
    n2 = index_map(edges, edges, geom)
    return edges, [_Class(geom, p, edges, n2) for p in PARITIES]


def _gradient(psi: np.ndarray, coords: np.ndarray, parity: int, axis: int) -> np.ndarray:
    """d psi / d coord on the quarter grid, with the mirror ghost across the axis (parity 0 even, 1 odd)."""
    first = np.take(psi, [0], axis=axis) * (1.0 if parity == 0 else -1.0)
    ext = np.concatenate([first, psi], axis=axis)
    c = np.concatenate([[-coords[0]], coords])
    return np.delete(np.gradient(ext, c, axis=axis), 0, axis=axis)


def _rotate_degenerate(lam: np.ndarray, phi: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Within groups of degenerate eigenvalues, rotate the modes to diagonalise <n^2> (degenerate perturbation)."""
    i = 0
    phi = phi.copy()
    while i < lam.size:
        j = i + 1
        while j < lam.size and abs(lam[j] - lam[i]) <= DEGENERATE * abs(lam[i]):
            j += 1
        if j - i > 1:
            block = phi[:, i:j]
            m = block.T @ (n2.ravel()[:, None] * block)
            _, v = np.linalg.eigh(m)
            phi[:, i:j] = block @ v[:, ::-1]
        i = j
    return phi


def coupling(cls: _Class, s: float, k: float, lam: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C = <psi_j | d psi_k / ds> (antisymmetric) and d beta / ds of one class's modes at scale s."""
    n2 = cls.n2.ravel()
    nmat = 2 * k * k * s * (phi.T @ (n2[:, None] * phi))  # d lambda / ds operator's matrix elements
    dl = lam[None, :] - lam[:, None]                      # lambda_k - lambda_j
    with np.errstate(divide="ignore", invalid="ignore"):
        c_hf = np.where(np.abs(dl) > DEGENERATE * np.abs(lam).max(), nmat / dl, 0.0)
    np.fill_diagonal(c_hf, 0.0)
    psi = (phi / np.sqrt(cls.area)[:, None]).T.reshape(-1, *cls.shape)  # (m, ny, nx)
    xx, yy = np.meshgrid(cls.x, cls.y)
    gx = _gradient(psi, cls.x, cls.parity[0], 2)
    gy = _gradient(psi, cls.y, cls.parity[1], 1)
    dil = psi + xx * gx + yy * gy
    d = (psi.reshape(psi.shape[0], -1) * cls.area) @ dil.reshape(psi.shape[0], -1).T  # D_jk = <psi_j|(1+u.grad) psi_k>
    d = 0.5 * (d - d.T)
    beta = np.sqrt(lam) / s
    dbeta = np.diag(nmat) / (2 * s * np.sqrt(lam)) - np.sqrt(lam) / s ** 2
    return c_hf - d / s, dbeta, beta


def local_modes(geom: TaperGeometry, cls: _Class, s: float) -> dict:
    """Local modes of one class at scale s: lambda, phi (quarter grid, unit norm), beta, d beta/ds, C."""
    lam, phi = solve_modes(cls.minus_lap, cls.n2, geom.k * s, geom.n_core, geom.modes_per_class)
    phi = _rotate_degenerate(lam, phi, cls.n2)
    c, dbeta, beta = coupling(cls, s, geom.k, lam, phi)
    return {"lam": lam, "phi": phi, "beta": beta, "dbeta": dbeta, "C": c}


def _match(prev: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, float]:
    """Signed assignment matrix R (m x m) taking amplitudes on ``prev`` modes to ``new`` modes, and the
    worst matched overlap."""
    from scipy.optimize import linear_sum_assignment

    s = prev.T @ new  # (m_prev, m_new)
    rows, cols = linear_sum_assignment(-np.abs(s))
    r = np.zeros((new.shape[1], prev.shape[1]))
    r[cols, rows] = np.sign(s[rows, cols])
    return r, float(np.abs(s[rows, cols]).min())


def _segment(a: np.ndarray, beta: np.ndarray, dbeta: np.ndarray, c: np.ndarray, s0: float, s1: float, s_st: float,
             dz_ds: float, ref: float, substeps: int = 8) -> np.ndarray:
    """Integrate the amplitudes over s in [s0, s1] with the station's C and its linearised beta (exponential
    midpoint substeps; exact for constant coefficients). The generator i B dz - C ds is anti-Hermitian, so
    each step is exp(i H) = V exp(i w) V^H with H Hermitian (eigh): unitary to rounding."""
    edges = np.linspace(s0, s1, substeps + 1)
    ds = np.diff(edges)
    mid = 0.5 * (edges[1:] + edges[:-1])
    b = beta[None, :] + dbeta[None, :] * (mid - s_st)[:, None] - ref             # (substeps, m)
    h = np.zeros((substeps,) + c.shape, dtype=np.complex128)
    idx = np.arange(c.shape[0])
    h[:, idx, idx] = b * (dz_ds * ds)[:, None]
    h += 1j * c[None] * ds[:, None, None]                                        # H = B dz + i C ds
    w, v = np.linalg.eigh(h)
    steps = np.einsum("sij,sj,skj->sik", v, np.exp(1j * w), v.conj())
    for step in steps:
        a = step @ a
    return a


def propagate(stations: dict[str, np.ndarray], geom: TaperGeometry, length_mm: float | None = None) -> np.ndarray:
    """E: the tracked local modes' amplitudes at the single-mode end per unit amplitude at the multimode end,
    block-diagonal over the parity classes (4 m, 4 m). Cheap: the solved stations do not depend on L."""
    length = geom.length_mm if length_mm is None else float(length_mm)
    scales = stations["scales"]
    bounds = np.concatenate([[scales[0]], 0.5 * (scales[1:] + scales[:-1]), [scales[-1]]])
    dz_ds = length * 1e3 / (1.0 - geom.ratio)
    ncls, _, m = stations["beta"].shape
    e = np.zeros((ncls * m, ncls * m), dtype=np.complex128)
    for c in range(ncls):
        a = np.eye(m, dtype=np.complex128)
        for n, sc in enumerate(scales):
            a = stations["match"][c, n] @ a
            a = _segment(a, stations["beta"][c, n], stations["dbeta"][c, n], stations["C"][c, n], bounds[n],
                         bounds[n + 1], float(sc), dz_ds, geom.k * geom.n_clad)
        e[c * m:(c + 1) * m, c * m:(c + 1) * m] = a
    return e


def transfer_of(stations: dict[str, np.ndarray], geom: TaperGeometry, length_mm: float | None = None) -> np.ndarray:
    """T = P E Q (ports x LP modes) for the taper length ``length_mm`` (default the conf's)."""
    return stations["ports"] @ propagate(stations, geom, length_mm) @ stations["entrance"]


def _full_field(phi: np.ndarray, cls: _Class) -> np.ndarray:
    """Quarter-grid modes (cells, m), unit norm, to the whole plane (m, 2 ny, 2 nx), unit norm."""
    psi = (phi / np.sqrt(cls.area)[:, None]).T.reshape(-1, *cls.shape)
    sx = 1.0 if cls.parity[0] == 0 else -1.0
    sy = 1.0 if cls.parity[1] == 0 else -1.0
    top = np.concatenate([sx * psi[:, :, ::-1], psi], axis=2)
    return 0.5 * np.concatenate([sy * top[:, ::-1, :], top], axis=1)


def _core_modes(geom: TaperGeometry, edges: np.ndarray) -> np.ndarray:
    """The fundamental mode of each core alone (the other cores absent), on the whole plane, unit norm (19, ...)."""
    full = np.concatenate([-edges[::-1], edges[1:]])
    x = 0.5 * (full[1:] + full[:-1])
    out = np.zeros((len(core_centres(geom.pitch_um)), x.size, x.size))
    half = 0.45 * geom.pitch_um
    for p, (cx, cy) in enumerate(core_centres(geom.pitch_um)):
        ix = np.flatnonzero(np.abs(x - cx) < half)
        iy = np.flatnonzero(np.abs(x - cy) < half)
        ex = full[ix[0]:ix[-1] + 2]
        ey = full[iy[0]:iy[-1] + 2]
        n2 = index_map(ex, ey, geom, cores=np.array([[cx, cy]]))
        lap, _, _, area = grid_operator(ex, ey, None, None)
        _, phi = solve_modes(lap, n2, geom.k, geom.n_core, 1)
        mode = (phi[:, 0] / np.sqrt(area)).reshape(iy.size, ix.size)
        out[p][np.ix_(iy, ix)] = mode * np.sign(mode.sum())
    return out


def _lp_on_grid(geom: TaperGeometry, full_edges: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """hcipy's LP modes of the model's entrance on the whole-plane grid at scale s (physical um), unit norm,
    and the cells' physical areas."""
    import hcipy

    xs = 0.5 * (full_edges[1:] + full_edges[:-1]) * s
    xx, yy = np.meshgrid(xs, xs)
    w = np.outer(np.diff(full_edges), np.diff(full_edges)).ravel() * s * s
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([xx.ravel() * 1e-6, yy.ravel() * 1e-6]), weights=w * 1e-12)
    modes = hcipy.make_lp_modes(grid, geom.v_entrance, geom.entrance_radius_um * 1e-6)
    lp = np.asarray(modes.transformation_matrix).T  # (19, cells)
    # orthonormal on this grid (symmetric, Loewdin: the nearest orthonormal set), so that Q is a contraction
    vals, vecs = np.linalg.eigh((lp * w) @ lp.T)
    return (vecs / np.sqrt(vals)) @ vecs.T @ lp, w


def solve_stations(conf: Any, log: Any = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Solve the taper's local modes at its stations (the minutes of the build; independent of its length).

    Returns arrays per class c and station n: beta, dbeta (d beta/ds), C (coupling per unit s), match (the
    signed assignment from station n-1's modes to n's; the identity at n = 0); the entrance overlaps
    ``entrance`` Q (4 m, 19) with the model's LP modes, the port projections ``ports`` P (19, 4 m), the
    station scales and the core modes' Gram matrix; and meta (timings, diagnostics).
    """
    t0 = time.perf_counter()
    geom = TaperGeometry(conf)
    problems = check_conf(conf)
    if problems:
        raise ValueError(problems[0][1])
    edges, classes = _grids(geom)
    scales = geom.station_scales()
    m = geom.modes_per_class
    shape = (len(classes), scales.size, m)
    beta, dbeta = np.zeros(shape), np.zeros(shape)
    cmat, match = np.zeros(shape + (m,)), np.zeros(shape + (m,))
    worst = np.ones((len(classes), scales.size))
    first, last = [], []
    for c, cls in enumerate(classes):
        prev = None
        for n, sc in enumerate(scales):
            st = local_modes(geom, cls, float(sc))
            if prev is None:
                first.append(_full_field(st["phi"], cls))
                match[c, n] = np.eye(m)
            else:
                match[c, n], worst[c, n] = _match(prev, st["phi"])
            beta[c, n], dbeta[c, n], cmat[c, n] = st["beta"], st["dbeta"], st["C"]
            prev = st["phi"]
            if log:
                log(f"class {cls.parity} station {n + 1}/{scales.size} s = {sc:.3f}: n_eff - n_clad = "
                    f"{np.round((st['beta'] / geom.k - geom.n_clad) * 1e4, 2).tolist()} e-4 "
                    f"({time.perf_counter() - t0:.0f} s)")
        last.append(_full_field(prev, cls))
    full_edges = np.concatenate([-edges[::-1], edges[1:]])
    area_u = np.outer(np.diff(full_edges), np.diff(full_edges)).ravel()
    psi_in = np.concatenate([f.reshape(f.shape[0], -1) for f in first])   # (4m, cells), unit norm in u
    psi_out = np.concatenate([f.reshape(f.shape[0], -1) for f in last])
    lp, w_phys = _lp_on_grid(geom, full_edges, geom.ratio)
    # psi_phys(x) = psi_u(x / s) / s on cells of physical area s^2 area_u
    q = (psi_in / geom.ratio) @ (lp * w_phys).T                            # (4m, 19) = <psi_k, LP_j>
    cores = _core_modes(geom, edges).reshape(len(core_centres(geom.pitch_um)), -1)
    p = (cores * area_u) @ psi_out.T                                        # (19, 4m) = <core_p, psi_k>
    arrays = {"beta": beta, "dbeta": dbeta, "C": cmat, "match": match, "entrance": q, "ports": p,
              "scales": scales, "core_gram": (cores * area_u) @ cores.T, "worst_match": worst}
    meta = {"taper_version": TAPER_VERSION, "taper_key": taper_key(conf), "build_s": time.perf_counter() - t0,
            "cells_per_class": int(classes[0].minus_lap.shape[0]), "stations": int(scales.size),
            "modes_per_class": m, "worst_match": float(worst.min()),
            "entrance_power": (np.abs(q) ** 2).sum(axis=0).tolist(),
            "core_v": geom.core_v, "cladding_radius_um": geom.cladding_radius_um,
            "entrance_radius_um": geom.entrance_radius_um}
    return arrays, meta


# what the solved stations depend on (not the length: `propagate` applies it; not the pupil, DM or seed)
TAPER_KEYS = ("optics.wavelength_um", "optics.lantern.ports", "optics.lantern.core_na",
              *(f"optics.lantern.taper.{k}" for k in ("core_diameter_um", "core_pitch_um", "ratio", "jacket_ratio",
                                                      "grid_um", "stations", "modes_per_class")))


def taper_key(conf: Any) -> str:
    """Key of the solved stations: the values they depend on and the format version."""
    from rtc.config import section_hash

    parts = [section_hash(conf, *TAPER_KEYS), f"t{TAPER_VERSION}", f"j{JACKET_GROWTH},{JACKET_MAX_CELLS}",
             f"sub{SUBSAMPLES}"]
    return hashlib.sha256("/".join(parts).encode()).hexdigest()[:16]


def taper_path(conf: Any, cache_dir: str | Path | None = None) -> Path:
    folder = Path(cache_dir) if cache_dir is not None else Path(conf.loop.cache_dir)
    return folder / f"optics_taper_{taper_key(conf)}.npz"


def load_stations(conf: Any, build: bool = True, cache_dir: str | Path | None = None,
                  log: Any = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The solved stations from their cache (``optics_taper_{key}.npz``), solved and cached when missing or stale."""
    path = taper_path(conf, cache_dir)
    if path.is_file():
        try:
            arrays, meta = cache.read_npz(path)
            if meta.get("taper_key") == taper_key(conf):
                return arrays, meta
        except cache.ModelCacheError:
            pass
    if not build:
        raise cache.ModelCacheError(f"no realistic-lantern cache {path} for this conf; run: rtc model build --conf FILE")
    arrays, meta = solve_stations(conf, log)
    cache.save_arrays(path, arrays, meta)
    return arrays, meta


def realistic_transfer(conf: Any, cache_dir: str | Path | None = None, log: Any = None) -> np.ndarray:
    """The realistic lantern's 19 x 19 transfer for ``conf`` (stations loaded or solved, then propagated)."""
    stations, _ = load_stations(conf, cache_dir=cache_dir, log=log)
    return transfer_of(stations, TaperGeometry(conf))


def step_index_lp01(v: float) -> tuple[float, float]:
    """(u, w) of the LP01 mode of a step-index fibre of V number ``v``: u J1(u)/J0(u) = w K1(w)/K0(w), u^2 + w^2 = V^2."""
    from scipy import special
    from scipy.optimize import brentq

    def f(u):
        w = np.sqrt(v * v - u * u)
        return u * special.j1(u) / special.j0(u) - w * special.k1(w) / special.k0(w)

    u = brentq(f, 1e-6, min(v, 2.404825557695773) - 1e-9)
    return u, float(np.sqrt(v * v - u * u))

