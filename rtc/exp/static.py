"""Static scan (Lin et al., Fig. 2): closed-loop correction of static Zernikes vs injected amplitude.

For each of Noll 2..6, each amplitude from -2 to +2 rad RMS is injected on DM channel 02; the
integrator is zeroed and the loop closed, left to settle, and the correction it applies (channel
01, sign flipped) is sampled 20 times over 2 s. The correction is read in the loop's control basis
(`reading_basis`: every Zernike the loop controls, at least Noll 2..6), where it is exact; a
least-squares fit on fewer Zernike shapes over the actuators would fold the others into them (the
actuator-sampled Zernikes are far from orthogonal outside the pupil). Reported: the correction
fraction in the linear range (|a| <= 0.5 rad) beside g / (1 - l + g) and beside the leaky
integrator's fixed point on the loop's own matrices (`expected_static`: with SVD control modes
a Zernike is only partly in the kept modes' span), the amplitude range over which the loop stays
stable, and the cross-talk into the pair mode (tilt pair 2/3, astigmatism pair 5/6).

A point is unstable if the watchdog opened the loop, or the mean correction is off the line
y = f x (f: the mode's fixed-point fraction, else g / (1 - l + g)) by more than 25% of |x| + 0.05 rad.

``--reconstructor linear|nonlinear|both`` selects mvm's reconstructor for the scan (its live
parameter ``reconstructor``, `processes.mvm`); ``both`` runs the scan with each in turn on the
same loop and draws them side by side. mvm's setting is restored afterwards.
"""

from __future__ import annotations

import time

import numpy as np

from rtc.config import Section
from rtc.exp.common import (
    CALIB_DEFAULT,
    ExperimentError,
    Loop,
    add_calib_option,
    calibration_fields,
    cli_parser,
    expected_fraction,
    load_calibration,
    project,
    publish,
    save_figure,
    zero_channel,
)

__all__ = ["run_static", "analyse", "plot", "reading_basis", "expected_static", "PAIRS", "FULL_AMPLITUDES",
           "RECONSTRUCTORS"]

FULL_AMPLITUDES = tuple(np.round(np.linspace(-2.0, 2.0, 21), 3))
QUICK_AMPLITUDES = (-0.3, -0.15, 0.15, 0.3)
QUICK_BEYOND = 1.6  # rad: the quick comparison's point past the linear reconstructor's range (tilt: +1.0)
RECONSTRUCTORS = {"linear": 0, "nonlinear": 1}  # mvm's parameter ``reconstructor``
SWITCH_WAIT_S = 0.5  # mvm takes a parameter between frames, and sets a refused one back within this
PAIRS = {2: 3, 3: 2, 5: 6, 6: 5}
LINEAR_RAD = 0.5
OFF_LINE = 0.25


def scan_point(loop: Loop, conf: Section, surface: np.ndarray, basis: np.ndarray, settle_s: float,
               samples: int, sample_s: float, model, measure=None) -> dict:
    """Inject `surface` on channel 02, close the loop from zero, settle, sample the correction.

    `measure(correction_surface) -> coefficients` (default: least squares on `basis` over the
    actuators); the sign is flipped, so a perfect loop gives the injected amplitude.
    """
    measure = measure or (lambda s: project(s, basis))
    from rtc.control.inject import write_channel

    loop.open_loop(zero=True)
    write_channel(conf, 2, surface)
    loop.frames(10)
    trips0 = loop.watchdog_trips()
    loop.close_loop(zero=False)
    time.sleep(settle_s)
    corr, resid = [], []
    for _ in range(samples):
        time.sleep(sample_s / samples)
        corr.append(-np.atleast_1d(measure(loop.correction())))
        resid.append(model.phase_rms(loop.dm.read().data))
    tripped = loop.watchdog_trips() > trips0 or not loop.is_closed()
    loop.open_loop(zero=True)
    corr = np.array(corr)
    return {"mean": corr.mean(0), "std": corr.std(0), "residual_rad": float(np.mean(resid)), "tripped": tripped}


def reading_basis(conf: Section, model, modes) -> np.ndarray:
    """The Zernike shapes the correction is read on: the loop's control basis, at least Noll 2..max(6, modes).

    The loop's correction is a combination of its control modes, which span (all or some of) the
    control basis, so a least-squares fit on that basis returns its coefficients exactly; on a
    subset of it the others would leak in (Noll 8 coma and Noll 2 tilt correlate at 0.7 on the
    actuators, where the polynomials continue outside the pupil).
    """
    from rtc import optics

    return optics.modes.zernike(model, max(5, max(modes) - 1, int(conf.control.nmodes)))


def expected_static(gain: float, leak: float, cal, basis: np.ndarray, modes) -> dict:
    """Per scanned Noll mode: the leaky integrator's fixed point on the loop's own matrices (`static_residual`).

    ``fraction``: the part of the mode the loop corrects; ``crosstalk``: what it puts into the pair
    mode (both per unit of the mode, in the control basis). The control modes are read as
    combinations of the basis modes ``cal.rm`` responds to (its columns: the first of ``basis``),
    so SVD control modes that keep part of a Zernike give a fraction below g / (1 - l + g).
    Modes beyond ``cal.rm``'s columns are left out.
    """
    from rtc.control import static_residual

    rm, cmat = np.asarray(cal.rm, np.float64), np.asarray(cal.cmat, np.float64)
    n = rm.shape[1]
    coeffs = np.stack([project(m, basis[:n]) for m in cal.dmmodes])
    out = {}
    for noll in modes:
        j = noll - 2
        if j >= n:
            continue
        a = np.zeros(n)
        a[j] = 1.0
        corr = a - static_residual(gain, leak, cmat, rm, a, coefficients=coeffs)
        e = {"fraction": float(corr[j])}
        if noll in PAIRS and PAIRS[noll] - 2 < n:
            e["crosstalk"] = float(corr[PAIRS[noll] - 2])
        out[str(noll)] = e
    return out


class _Reconstructor:
    """mvm's reconstructor set to ``name`` for the scan (checked: mvm refuses one it cannot build), then restored."""

    def __init__(self, conf: Section, name: str):
        from rtc.params import ParamBlock

        if name not in RECONSTRUCTORS:
            raise ExperimentError(f"static scan: reconstructor {name!r}; allowed: {', '.join(RECONSTRUCTORS)}")
        self.name, self.want = name, RECONSTRUCTORS[name]
        try:
            self.mvm = ParamBlock.open(conf.loop.name, "mvm")
        except Exception as exc:
            raise ExperimentError(f"static scan: mvm of loop {conf.loop.name} is not running ({exc})") from None
        self.before = int(self.mvm.get("reconstructor"))

    def __enter__(self):
        try:
            self.mvm.set("reconstructor", self.want)
            time.sleep(SWITCH_WAIT_S)
            got = int(self.mvm.get("reconstructor"))
        except BaseException:
            self.__exit__()
            raise
        if got != self.want:
            self.__exit__()
            raise ExperimentError(f"static scan: mvm refused reconstructor = {self.want} ({self.name}); it is {got}: "
                                  "see mvm's log (the nonlinear one needs the model cache, the conf's control basis "
                                  "without svd_modes, the mono camera (optics.camera: mono), undispersed)")
        return self

    def __exit__(self, *exc):
        try:
            self.mvm.set("reconstructor", self.before)
        finally:
            self.mvm.close()


def run_static(conf: Section, modes=(2, 3, 4, 5, 6), amplitudes=FULL_AMPLITUDES, settle_s: float = 1.0,
               samples: int = 20, sample_s: float = 2.0, calib: str = CALIB_DEFAULT,
               reconstructor: str = "linear") -> dict:
    """Run the scan on the running loop of `conf` with mvm's ``reconstructor``; the raw points and the analysis."""
    from rtc import optics
    from rtc.control.inject import modal_surface

    if conf.control.basis != "zernike":
        raise ExperimentError(f"static scan: control.basis is {conf.control.basis!r}; it needs a zernike loop")
    model = optics.load_model(conf)
    basis = reading_basis(conf, model, modes)
    cal = load_calibration(conf, model, calib)
    loop = Loop(conf)
    gain, leak = float(loop.ctrl.get("gain")), float(loop.ctrl.get("leak"))
    # the nonlinear reconstructor solves for the basis modes themselves: its fixed point is g / (1 - l + g)
    expected = expected_static(gain, leak, cal, basis, modes) if reconstructor == "linear" else {}
    points = []
    try:
        with _Reconstructor(conf, reconstructor):
            zero_channel(conf, 3)
            for noll in modes:
                for amp in amplitudes:
                    surf = modal_surface(basis, {noll: float(amp)}, first_index=2)
                    if np.abs(surf).max() > conf.optics.dm.stroke_um:
                        points.append({"noll": noll, "amp": float(amp), "skipped": "beyond the DM stroke"})
                        continue
                    p = scan_point(loop, conf, surf, basis, settle_s, samples, sample_s, model)
                    points.append({"noll": noll, "amp": float(amp), **p})
                    print(f"static ({reconstructor}): Noll {noll} {amp:+.2f} rad -> correction "
                          f"{p['mean'][noll - 2]:+.3f} +- {p['std'][noll - 2]:.3f}"
                          f"{'  (watchdog)' if p['tripped'] else ''}", flush=True)
    finally:
        zero_channel(conf, 2)
        loop.open_loop(zero=True)
        loop.close()
    res = {"reconstructor": reconstructor, "gain": gain, "leak": leak,
           "expected_fraction": expected_fraction(gain, leak), "expected": expected,
           "svd_modes": int(conf.control.svd_modes), "nbasis": int(conf.control.nmodes),
           **calibration_fields(cal), "modes": list(modes), "amplitudes": list(amplitudes),
           "settle_s": settle_s, "samples": samples, "sample_s": sample_s, "points": points}
    res.update(analyse(res))
    return res


def _expected(res: dict, noll: int) -> dict:
    """The fixed point of mode ``noll`` (`expected_static`), or g / (1 - l + g) and no cross-talk."""
    return (res.get("expected") or {}).get(str(noll)) or {"fraction": res["expected_fraction"]}


def _stable(p: dict, frac: float) -> bool:
    if "skipped" in p or p["tripped"]:
        return False
    x, y = p["amp"], p["mean"][p["noll"] - 2]
    return abs(y - frac * x) <= OFF_LINE * abs(x) + 0.05


def analyse(res: dict) -> dict:
    """Correction fraction (linear range), stable range and pair cross-talk per mode, beside their fixed point."""
    per_mode = {}
    for noll in res["modes"]:
        exp = _expected(res, noll)
        frac = exp["fraction"]
        pts = sorted((p for p in res["points"] if p["noll"] == noll), key=lambda p: p["amp"])
        lin = [p for p in pts if "skipped" not in p and abs(p["amp"]) <= LINEAR_RAD and not p["tripped"]]
        x = np.array([p["amp"] for p in lin])
        out = {"expected_fraction": frac}
        if "crosstalk" in exp:
            out["expected_crosstalk"] = exp["crosstalk"]
        if len(x):
            y = np.array([p["mean"][noll - 2] for p in lin])
            out["fraction"] = float(x @ y / (x @ x))
            if noll in PAIRS and PAIRS[noll] - 2 < len(lin[0]["mean"]):
                yp = np.array([p["mean"][PAIRS[noll] - 2] for p in lin])
                out["crosstalk_into"] = PAIRS[noll]
                out["crosstalk"] = float(x @ yp / (x @ x))
        ok = [_stable(p, frac) for p in pts]
        amps = [p["amp"] for p in pts]
        if ok and any(ok):
            i0 = int(np.argmin(np.abs(amps)))
            lo = hi = i0
            while lo > 0 and ok[lo - 1]:
                lo -= 1
            while hi < len(ok) - 1 and ok[hi + 1]:
                hi += 1
            out["stable_range_rad"] = [amps[lo], amps[hi]] if ok[i0] else None
        out["unstable_amplitudes"] = [a for a, s in zip(amps, ok) if not s]
        per_mode[str(noll)] = out
    fr = [m["fraction"] for m in per_mode.values() if "fraction" in m]
    return {"per_mode": per_mode, "mean_fraction": float(np.mean(fr)) if fr else float("nan")}


def plot(res: dict, path) -> None:
    """Correction vs injection per mode, the line y = f x, unstable points hatched."""
    plot_runs({res.get("reconstructor", "linear"): res}, path)


def plot_runs(runs: dict, path) -> None:
    """`plot` of one or more scans (by reconstructor) side by side on the same axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(runs.values()))
    modes = first["modes"]
    names = {2: "tilt (Z2)", 3: "tip (Z3)", 4: "defocus (Z4)", 5: "astig. (Z5)", 6: "astig. (Z6)"}
    fig, axes = plt.subplots(1, len(modes), figsize=(3.2 * len(modes), 3.4), sharey=True, squeeze=False)
    many = len(runs) > 1
    for ax, noll in zip(axes[0], modes):
        frac = _expected(first, noll)["fraction"]
        lim = 2.0
        for i, (label, res) in enumerate(runs.items()):
            pts = [p for p in res["points"] if p["noll"] == noll and "skipped" not in p]
            x = np.array([p["amp"] for p in pts])
            y = np.array([p["mean"][noll - 2] for p in pts])
            e = np.array([p["std"][noll - 2] for p in pts])
            lim = max(lim, float(np.abs(x).max(initial=0)))
            ax.errorbar(x + 0.03 * i * many, y, e, fmt="os"[i % 2], ms=3, color=f"C{i}",
                        label=label if many else "measured")
            if noll in PAIRS and len(pts) and PAIRS[noll] - 2 < len(pts[0]["mean"]):
                yp = np.array([p["mean"][PAIRS[noll] - 2] for p in pts])
                ax.plot(x, yp, "x+"[i % 2], ms=4, color=f"C{i + 2}", label=f"into Z{PAIRS[noll]}" +
                        (f" ({label})" if many else ""))
            for a in res["per_mode"][str(noll)]["unstable_amplitudes"]:
                y0, y1 = (0.5 * i, 0.5 * (i + 1)) if many else (0.0, 1.0)
                ax.axvspan(a - 0.1, a + 0.1, y0, y1, facecolor="none", hatch=("//", "\\\\")[i % 2],
                           edgecolor=f"C{i}" if many else "0.6", lw=0, alpha=0.6)
        ax.plot([-lim, lim], [-frac * lim, frac * lim], "--", color="grey", label=f"y = {frac:.3f} x")
        ax.set_title(names.get(noll, f"Z{noll}"))
        ax.set_xlabel("injected, rad RMS")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("correction applied (sign flipped), rad RMS")
    axes[0][0].legend(fontsize=7, loc="upper left")
    if many:
        fig.suptitle("static scan, " + " vs ".join(runs) + " reconstructor (hatched: unstable; lower half "
                     f"{list(runs)[0]}, upper half {list(runs)[-1]})", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, first)
    plt.close(fig)


def summary(res: dict) -> str:
    lines = [f"static scan ({res.get('reconstructor', 'linear')} reconstructor): gain {res['gain']}, leak "
             f"{res['leak']}: expected fraction {res['expected_fraction']:.4f}"]
    if res.get("svd_modes"):
        lines.append(f"  {res['svd_modes']} SVD control modes of {res['nbasis']} Zernikes: a Zernike is corrected only "
                     "as far as it lies in their span (the fixed point per mode, on the loop's own matrices)")
    for noll, m in res["per_mode"].items():
        ct = f", cross-talk into Z{m['crosstalk_into']} {m['crosstalk']:+.3f}" if "crosstalk" in m else ""
        if "expected_crosstalk" in m:
            ct += f" (fixed point {m['expected_crosstalk']:+.3f})"
        lines.append(f"  Z{noll}: fraction {m.get('fraction', float('nan')):.4f} (fixed point "
                     f"{m.get('expected_fraction', float('nan')):.4f}), stable {m.get('stable_range_rad')}{ct}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``rtc exp static --conf FILE [--quick] [--calib ...] [--reconstructor linear|nonlinear|both]``."""
    from rtc import config

    ap = cli_parser("static", __doc__, quick="tilt only, 4 small amplitudes (and +1.6 rad when the nonlinear "
                    "reconstructor is scanned), short samples (tests)")
    ap.add_argument("--reconstructor", choices=(*RECONSTRUCTORS, "both"), default="linear",
                    help="mvm's reconstructor for the scan; both: one scan with each, on the same loop")
    ap.add_argument("--modes", type=int, nargs="+", default=None, help="Noll indices (default 2 3 4 5 6)")
    add_calib_option(ap)
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    names = list(RECONSTRUCTORS) if args.reconstructor == "both" else [args.reconstructor]
    if args.quick:
        amps = QUICK_AMPLITUDES + ((QUICK_BEYOND,) if "nonlinear" in names else ())
        kw = dict(modes=tuple(args.modes or (2,)), amplitudes=amps, settle_s=0.4, samples=10, sample_s=0.5)
    else:
        kw = dict(modes=tuple(args.modes or (2, 3, 4, 5, 6)))
    runs = {}
    calib = args.calib
    for name in names:
        runs[name] = run_static(conf, calib=calib, reconstructor=name, **kw)
        calib = CALIB_DEFAULT if calib == "measured" else calib  # measured once, then the stored one
    tag = "static" if names == ["linear"] else "static_" + "_".join(names)
    publish(conf, tag, runs[names[0]] if len(names) == 1 else {"runs": runs}, lambda _, path: plot_runs(runs, path),
            [summary(res) for res in runs.values()], figure="static.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
