"""The PLWFS behind a first-stage AO loop: low-order residual and Strehl against the first stage's level.

The loop's chain runs in one process (`rtc.optics.simloop.Chain`: camsim's camera kernel with its
noise, wfsproc's photometry, the Tikhonov control matrix of the chain's own noiseless push-pull
response, the leaky integrator of the conf, 3 frames of delay) with the first-stage AO residual of
`rtc.atmo.AOResidual` (the conf's ``aores`` section: von Karman frozen-flow layers through the
first-stage modal loop, plus the NCPA drift) added to the DM's phase inside the camera kernel, as
camsim adds ``{loop}_pupphase``. The first stage's level is scanned two ways:

- ``scale``: the turbulence residual times s (variance x s^2: the same first stage under a seeing
  of r0 x s^(-6/5)), s chosen so that exp(-s^2 var1) hits the target Strehls, var1 the residual's
  variance measured on the run's own frames at s = 1; the NCPA drift is not scaled;
- ``modes``: the number of modes the first stage corrects (its control radius), scale 1.

The x axis is the first-stage Strehl at the model's wavelength, measured on the turbulence residual
itself (mean over frames of |sum w e^{i phi}|^2). At each level five runs see the same frames:

- ``open``: no PLWFS loop (the Strehl of the first stage plus NCPA);
- ``lantern``: the linear reconstructor on the lantern's signals, photon/read/dark noise on;
- ``noiseless``: the same, noise off;
- ``reref``: the noiseless lantern on a reference taken under the level's turbulence residual with its
  controlled modes projected out (DM flat, no NCPA; `residual_reference`): the high orders' mean
  effect on the signals removed;
- ``ideal``: a perfect low-order sensor in the same loop: the true modal projection of the pupil
  phase (least squares over the pupil pixels) on the controlled modes, noiseless.

Measured over the frames after ``settle``: the low-order residual (the true projection of the
residual phase on the controlled modes, sqrt of the mean over frames of the sum over modes of
its square, split into its static part (time mean) and its fluctuation) and the mean Strehl. The
aliasing/nonlinearity floor is sqrt(noiseless^2 - ideal^2): what the lantern's linear
reconstruction adds because the high-order residual, which it cannot separate from the low
orders, moves its signals (a fluctuation: aliasing) and its operating point (a bias: the
reference was taken on a flat wavefront); sqrt(reref^2 - ideal^2) is what is left of it when the
reference is taken under the residual (the aliasing, mostly).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtc.exp.common import cli_parser, publish

__all__ = ["run_firststage", "Bench", "level", "summarise", "crossing", "plot", "main", "RUNS", "STREHLS", "MODES", "QUICK"]

NAME = "firststage"
RUNS = ("open", "lantern", "noiseless", "reref", "ideal")
STREHLS = (0.95, 0.9, 0.8, 0.7, 0.6, 0.5)          # targets of the scale scan (with s = 0 and s = 1)
QUICK = {"strehls": (0.6,), "modes": (100,), "frames": 300, "settle": 100, "var_frames": 100,
         "screen_px": (512, 160)}                   # --quick: one level per scan besides s = 0 and 1 (tests)
MODES = (800, 400, 200, 100, 50, 30)   # first-stage corrected modes of the modes scan (the conf's 1590 is s = 1)


class Bench:
    """What every level shares: the conf, model, controlled modes, their projector and the chains."""

    def __init__(self, conf_path=None, screen_px: tuple[int, int] | None = None, ncpa: str = "controlled"):
        from rtc import optics
        from rtc.atmo import params_from_conf
        from rtc.optics import simloop

        self.conf = simloop.derived_conf(conf_path)
        self.model = optics.load_model(self.conf, build=True)
        c = self.conf.control
        self.modes = optics.modes.zernike(self.model, c.nmodes)
        z = np.stack([self.model.pupil_phase(m) for m in self.modes])           # (n, npup) rad per rad
        w = self.model.pupil_weight
        self.weight = w
        self.projector = np.linalg.solve((z * w) @ z.T, z * w)                   # phase -> true coefficients
        self.mode_phase = z.astype(np.float32)
        self.chain = simloop.Chain(self.conf, optics.CameraKernel(self.model, self.conf), self.modes)
        quiet = simloop.derived_conf(conf_path, **{"detector.noise": False})
        self.quiet = simloop.Chain(quiet, optics.CameraKernel(self.model, quiet), self.modes)
        self.cmat = simloop.tikhonov(self.chain, c.regularisation)
        self.gain, self.leak, self.divergence = c.gain, c.leak, c.divergence_rad
        p = params_from_conf(self.conf)
        if screen_px is not None:
            p = dataclasses.replace(p, length_px=int(screen_px[0]), width_px=int(screen_px[1]))
        self.params = dataclasses.replace(p, **ncpa_choice(p, ncpa, c.nmodes))
        self.ncpa = ncpa

    def generator(self, fs_modes: int | None = None):
        """The seeded `AOResidual` of the conf, with ``fs_modes`` first-stage modes if given."""
        from rtc.atmo import AOResidual

        p = self.params if fs_modes is None else dataclasses.replace(
            self.params, stage=self.params.stage._replace(modes=int(fs_modes)))
        m, conf = self.model, self.conf
        gen = AOResidual(p, m.amplitude, conf.optics.pupil_diameter_m, m.wavelength_um, conf.loop.rate_hz,
                         conf.loop.seed)
        if not np.array_equal(gen.index, m.pupil_index):
            raise ValueError("AOResidual's pupil pixels are not the optical model's")
        return gen

    def sequence(self, fs_modes: int | None, frames: int) -> tuple[np.ndarray, np.ndarray]:
        """The first ``frames`` frames of the seeded residual on the pupil pixels: (turbulence, NCPA), each
        (frames, npup) float32 rad, recorded once and replayed to every run of a level (the same frames)."""
        gen = self.generator(fs_modes)
        out = np.zeros(gen.shape, np.float32)
        turb = np.empty((frames, gen.index.size), np.float32)
        ncpa = np.empty_like(turb)
        for k in range(frames):
            gen.step(out)
            ncpa[k] = gen.ncpa_phase
            np.subtract(gen.pupil_phase, gen.ncpa_phase, out=turb[k])
        return turb, ncpa

    def first_stage(self, turb: np.ndarray, scale: float, chunk: int = 256) -> tuple[float, float]:
        """Mean Strehl and mean pupil variance of the turbulence residual times ``scale``, over ``turb``'s frames."""
        from rtc.atmo import pupil_rms, strehl

        sr, var = [], []
        for i in range(0, len(turb), chunk):
            t = np.float32(scale) * turb[i:i + chunk]
            sr.append(strehl(t, self.weight))
            var.append(pupil_rms(t, self.weight) ** 2)
        return float(np.mean(np.concatenate(sr))), float(np.mean(np.concatenate(var)))


NCPA = ("controlled", "conf", "none")


def ncpa_choice(p, ncpa: str, nmodes: int) -> dict:
    """The NCPA drift's modes and RMS: ``conf`` as the conf says; ``controlled`` on the controlled modes only
    (Noll 2..nmodes+1), at the conf's RMS per mode; ``none``."""
    if ncpa not in NCPA:
        raise ValueError(f"ncpa = {ncpa!r}; allowed {', '.join(NCPA)}")
    if ncpa == "none" or p.ncpa_modes == 0:
        return {"ncpa_modes": 0, "ncpa_rms_nm": 0.0}
    if ncpa == "controlled":
        return {"ncpa_modes": nmodes, "ncpa_rms_nm": p.ncpa_rms_nm * float(np.sqrt(nmodes / p.ncpa_modes))}
    return {}


def residual_reference(bench: Bench, turb: np.ndarray, scale: float, step: int = 4) -> np.ndarray:
    """The noiseless lantern's mean raw signal (wfssig + reference) under the turbulence residual's high
    orders (its controlled modes projected out, DM flat, no NCPA), over every ``step``-th frame: the reference
    that removes the high orders' mean effect on the signals (the ``reref`` run). Projecting the controlled
    modes out keeps the few seconds' mean of the residual's own low orders out of the reference."""
    chain = bench.quiet
    phase = np.zeros(bench.model.amplitude.shape, np.float32)
    flat, idx = phase.reshape(-1), bench.model.pupil_index
    flat_dm = np.zeros(bench.modes.shape[1:], np.float32)
    acc = np.zeros(chain.nsig)
    frames = range(0, len(turb), step)
    for k in frames:
        t = turb[k] - (bench.projector @ turb[k]).astype(np.float32) @ bench.mode_phase
        flat[idx] = np.float32(scale) * t
        acc += chain.signal(flat_dm, phase)
    return chain.ref + acc / len(frames)


def _run(bench: Bench, seq: tuple[np.ndarray, np.ndarray], scale: float, run: str, settle: int,
         ref: np.ndarray | None = None) -> dict:
    """One closed (or open) loop over the level's frames; the true low-order residual and Strehl per frame."""
    chain = bench.chain if run == "lantern" else bench.quiet
    if run == "reref":  # the noiseless lantern on the reference taken under the residual, then restored
        saved = chain.ref.copy()
        chain.ref[:] = ref
        try:
            return _run(bench, seq, scale, "noiseless", settle)
        finally:
            chain.ref[:] = saved
    from rtc.optics import simloop

    cam = chain.cam.camera                   # after a frame: buf the phase the sensor saw, er/ei its cos/sin
    turb, ncpa = seq
    frames, n = len(turb), len(bench.modes)
    keep = frames - settle
    coef, sr = np.zeros((keep, n)), np.zeros(keep)
    phase = np.zeros(bench.model.amplitude.shape, np.float32)
    flat = phase.reshape(-1)
    idx, w, sc = bench.model.pupil_index, bench.weight, np.float32(scale)

    def pupil_phase(k: int) -> np.ndarray:
        flat[idx] = sc * turb[k] + ncpa[k]
        return phase

    def observe(k: int) -> None:
        if k >= settle:
            coef[k - settle] = bench.projector @ cam.buf
            sr[k - settle] = (cam.er @ w) ** 2 + (cam.ei @ w) ** 2   # rtc.atmo.strehl, on the kernel's sincos

    if run == "ideal":
        recon = lambda s: bench.projector @ cam.buf  # noqa: E731 - the true projection, noiseless
    else:
        recon = simloop.linear_reconstructor(bench.cmat)
    gain = 0.0 if run == "open" else bench.gain
    out = chain.run(np.zeros(bench.modes.shape[1:], np.float32), recon, frames, gain, bench.leak,
                    divergence_rad=bench.divergence, pupil_phase=pupil_phase, observe=observe)
    if out["tripped"]:
        return {"tripped": True}
    mean = coef.mean(0)
    return {"tripped": False, "lo_rad": float(np.sqrt(np.mean(np.sum(coef ** 2, axis=1)))),
            "lo_static_rad": float(np.sqrt(np.sum(mean ** 2))), "lo_dynamic_rad": float(np.sqrt(np.sum(coef.var(0)))),
            "lo_per_mode_rad": np.sqrt(np.mean(coef ** 2, axis=0)), "strehl": float(sr.mean())}


def level(bench: Bench, seq: tuple[np.ndarray, np.ndarray], scale: float, settle: int, **label) -> dict:
    """The five runs at one first-stage level (the same frames for each); the floor from their difference."""
    ref = residual_reference(bench, seq[0], scale)
    runs = {r: _run(bench, seq, scale, r, settle, ref) for r in RUNS}
    fs, var = bench.first_stage(seq[0][settle:], scale)
    o = {"fs_strehl": fs, "fs_strehl_from_variance": float(np.exp(-var))}
    p = {**label, "scale": float(scale), "fs_strehl": fs, "fs_variance_rad2": var,
         "fs_strehl_from_variance": o["fs_strehl_from_variance"], "runs": runs}
    ok = not any(runs[r]["tripped"] for r in RUNS)
    if ok:
        nl, idl = runs["noiseless"]["lo_rad"], runs["ideal"]["lo_rad"]
        p["floor_rad"] = float(np.sqrt(max(nl ** 2 - idl ** 2, 0.0)))
        rr = runs["reref"]["lo_rad"]
        p["floor_reref_rad"] = float(np.sqrt(max(rr ** 2 - idl ** 2, 0.0)))  # what re-referencing leaves
        p["noise_rad"] = float(np.sqrt(max(runs["lantern"]["lo_rad"] ** 2 - nl ** 2, 0.0)))
        p["floor_dominates"] = bool(p["floor_rad"] > idl)
    line = "  ".join(f"{r} " + ("tripped" if runs[r]["tripped"] else
                                f"LO {runs[r]['lo_rad']:.4f} S {runs[r]['strehl']:.3f}") for r in RUNS)
    print(f"{label} s {scale:.3f}: first-stage S {o['fs_strehl']:.3f} (exp(-var) {o['fs_strehl_from_variance']:.3f})"
          f"  {line}" + (f"  floor {p['floor_rad']:.4f}" if ok else ""), flush=True)
    return p


def crossing(points: list[dict]) -> float | None:
    """The first-stage Strehl where floor / ideal crosses 1, interpolated (None when it does not cross)."""
    pts = sorted((p for p in points if "floor_rad" in p), key=lambda p: -p["fs_strehl"])
    for a, b in zip(pts, pts[1:]):
        ra = a["floor_rad"] / a["runs"]["ideal"]["lo_rad"]
        rb = b["floor_rad"] / b["runs"]["ideal"]["lo_rad"]
        if (ra - 1) * (rb - 1) <= 0 and ra != rb:
            return float(a["fs_strehl"] + (1 - ra) / (rb - ra) * (b["fs_strehl"] - a["fs_strehl"]))
    return None


def summarise(points: list[dict]) -> dict:
    """Where the floor dominates the ideal sensor's residual, and where the PLWFS loop lowers the Strehl."""
    ok = [p for p in points if "floor_rad" in p]
    dom = [p["fs_strehl"] for p in ok if p["floor_dominates"]]
    hurts = [p["fs_strehl"] for p in ok if p["runs"]["lantern"]["strehl"] < p["runs"]["open"]["strehl"]]
    slopes = {}
    grow = [p for p in ok if p["fs_variance_rad2"] > 0 and p["floor_rad"] > 0]
    if len(grow) >= 2:  # log-log slope against the first-stage RMS: 1 = linear (aliasing), 2 = quadratic
        x = np.log(np.sqrt([p["fs_variance_rad2"] for p in grow]))
        for key in ("lo_static_rad", "lo_dynamic_rad"):
            slopes[key] = float(np.polyfit(x, np.log([p["runs"]["noiseless"][key] for p in grow]), 1)[0])
        slopes["floor_rad"] = float(np.polyfit(x, np.log([p["floor_rad"] for p in grow]), 1)[0])
    return {"floor_equals_ideal_at_fs_strehl": crossing(points), "noiseless_slope_vs_fs_rms": slopes,
            "floor_dominates_at_fs_strehl": dom, "highest_fs_strehl_floor_dominates": max(dom) if dom else None,
            "lantern_lowers_strehl_at_fs_strehl": hurts,
            "tripped_at_fs_strehl": [p["fs_strehl"] for p in points if "floor_rad" not in p]}


def run_firststage(conf_path=None, strehls=STREHLS, modes=MODES, frames: int = 3000, settle: int = 300,
                   var_frames: int = 1000, screen_px: tuple[int, int] | None = None, ncpa: str = "controlled") -> dict:
    """Both scans (``strehls`` for the scale scan, ``modes`` for the first-stage modes; either may be empty)."""
    bench = Bench(conf_path, screen_px, ncpa)
    out = {"scan_scale": [], "scan_modes": []}
    var1 = None
    if strehls:
        seq = bench.sequence(None, frames)
        var1 = bench.first_stage(seq[0][:var_frames], 1.0)[1]
        for s in sorted({0.0, 1.0, *(float(np.sqrt(-np.log(s) / var1)) for s in strehls)}):
            out["scan_scale"].append(level(bench, seq, s, settle, scan="scale"))
    for n in modes:
        seq = None  # one level's frames at a time
        seq = bench.sequence(n, frames)
        out["scan_modes"].append(level(bench, seq, 1.0, settle, scan="modes", fs_modes=int(n)))
    c, st = bench.conf, bench.params.stage
    return {**out, "summary_scale": summarise(out["scan_scale"]), "summary_modes": summarise(out["scan_modes"]),
            "turbulence_variance_s1_rad2": var1, "frames": frames, "settle": settle,
            "controlled_modes": f"Zernike Noll 2..{c.control.nmodes + 1}", "gain": bench.gain, "leak": bench.leak,
            "delay_frames": 3, "regularisation": c.control.regularisation, "wavelength_um": bench.model.wavelength_um,
            "flux_photons": c.optics.detector.flux_photons,
            "first_stage": {"modes": st.modes, "rate_hz": st.rate_hz, "gain": st.gain, "leak": st.leak,
                            "delay_frames": st.delay_frames},
            "atmosphere": {"r0_m_500nm": bench.params.r0_m, "L0_m": bench.params.L0_m,
                           "wind_mps": list(bench.params.wind_mps), "cn2_weights": list(bench.params.cn2_weights)},
            "ncpa": {"choice": ncpa, "modes": bench.params.ncpa_modes, "rms_nm": bench.params.ncpa_rms_nm,
                     "tc_s": bench.params.ncpa_tc_s},
            "screen_px": [bench.params.length_px, bench.params.width_px], "seed": c.loop.seed}


def plot(res: dict, path) -> None:
    """Left: the low-order residual of each run and the floor; right: each run's Strehl gain over no PLWFS loop."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 4.3))
    colors = {"open": ("k", "no PLWFS loop"), "lantern": ("C0", "lantern, linear reconstructor"),
              "noiseless": ("C2", "lantern, noiseless"), "reref": ("C4", "lantern, noiseless, ref. under residual"),
              "ideal": ("C3", "ideal low-order sensor (noiseless)")}
    scans = {"scan_scale": ("o", "-", "scale on the residual (seeing)"),
             "scan_modes": ("s", "--", "first-stage corrected modes")}
    for scan, (mk, ls, _) in scans.items():
        pts = sorted((p for p in res[scan] if "floor_rad" in p), key=lambda p: p["fs_strehl"])
        if not pts:
            continue
        x = np.array([p["fs_strehl"] for p in pts])
        for r, (col, _) in colors.items():
            a1.semilogy(x, [p["runs"][r]["lo_rad"] for p in pts], mk + ls, color=col, ms=4)
            if r != "open":
                a2.plot(x, [p["runs"][r]["strehl"] - p["runs"]["open"]["strehl"] for p in pts], mk + ls, color=col,
                        ms=4)
        fl = [(p["fs_strehl"], p["floor_rad"]) for p in pts if p["floor_rad"] > 0]
        if fl:
            a1.semilogy(*zip(*fl), mk + ":", color="C1", ms=6, mfc="none")
    handles = [Line2D([], [], color=c, label=lab) for c, lab in colors.values()]
    handles.append(Line2D([], [], color="C1", ls=":", marker="o", mfc="none", label="floor sqrt(noiseless^2 - ideal^2)"))
    handles += [Line2D([], [], color="0.4", ls=ls, marker=mk, label=lab) for mk, ls, lab in scans.values()]
    a1.legend(handles=handles, fontsize=6.5)
    a1.set_xlabel(f"first-stage Strehl at {res['wavelength_um']:.2f} um (turbulence residual)")
    a1.set_ylabel(f"low-order residual, {res['controlled_modes']}, rad RMS")
    a1.grid(alpha=0.3, which="both")
    a2.axhline(0.0, color="k", lw=0.8)
    a2.set_xlabel(f"first-stage Strehl at {res['wavelength_um']:.2f} um")
    a2.set_ylabel("Strehl with the loop - without (turbulence + NCPA)")
    a2.grid(alpha=0.3)
    a2.set_title(f"{res['frames'] - res['settle']} frames per run, flux {res['flux_photons']:.3g} ph/frame, "
                 f"gain {res['gain']}, leak {res['leak']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _split(run: dict) -> str:
    return "tripped" if run["tripped"] else f"{run['lo_static_rad']:.4f} / {run['lo_dynamic_rad']:.4f}"


def _table(points: list[dict], key: str) -> str:
    rows = []
    for p in sorted(points, key=lambda p: -p["fs_strehl"]):
        r = p["runs"]
        lab = f"{p[key]:.3g}" if key in p else "-"
        cells = [f"{r[k]['lo_rad']:.4f} / {r[k]['strehl']:.3f}" if not r[k]["tripped"] else "tripped" for k in RUNS]
        rows.append(f"| {lab} | {p['fs_strehl']:.3f} | {p['fs_strehl_from_variance']:.3f} | " + " | ".join(cells)
                    + f" | {p.get('floor_rad', float('nan')):.4f} | {p.get('floor_reref_rad', float('nan')):.4f} | "
                    f"{_split(r['noiseless'])} |")
    head = (f"| {key} | first-stage S | exp(-var) | " + " | ".join(f"{k}: LO rad / S" for k in RUNS)
            + " | floor rad | floor, reref, rad | noiseless lantern: static / fluctuating rad |\n"
            + "| --- " * (6 + len(RUNS)) + "|")
    return head + "\n" + "\n".join(rows)


def main(argv=None) -> int:
    """``rtc exp firststage --conf FILE [--quick] [--frames N] [--scan scale|modes|both]``."""
    from rtc import config

    ap = cli_parser(NAME, __doc__, quick="2 levels per scan, short runs, small screens (tests)")
    ap.add_argument("--frames", type=int, default=3000, help="frames per run (the first 300 are not measured)")
    ap.add_argument("--scan", choices=("scale", "modes", "both"), default="both")
    ap.add_argument("--ncpa", choices=NCPA, default="controlled",
                    help="the NCPA drift: on the controlled modes at the conf's RMS per mode (default), as in the "
                         "conf's aores section (uncontrolled modes too), or none")
    args = ap.parse_args(argv)
    if args.frames < 400:
        ap.error(f"--frames {args.frames}: at least 400 (300 settle)")
    conf = config.load(args.conf)
    kw = {"frames": args.frames, "ncpa": args.ncpa}
    if args.quick:
        kw = {**QUICK, "ncpa": args.ncpa}
    if args.scan == "scale":
        kw["modes"] = ()
    elif args.scan == "modes":
        kw["strehls"] = ()
    res = run_firststage(args.conf, **kw)
    lines = [line for scan, key in (("scan_scale", "scale"), ("scan_modes", "fs_modes")) if res[scan]
             for line in (_table(res[scan], key), f"{scan}: {res['summary_' + scan.split('_')[1]]}")]
    publish(conf, NAME, res, plot, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
