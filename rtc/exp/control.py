"""Control laws compared: integrator at its best gain, LQG, predictor, and the min-variance bound.

Under the paper's AR(1) disturbance (appendix A: t_c = 1000 frames, 0.05 rad RMS on Noll 2..8,
written by ``processes.disturb`` as in the dynamic experiment), the loop runs the leaky
integrator at a scan of gains; the pseudo-open loop of the best gain's run (`rtc.control.ident`,
pol = modeval - modecmd delayed by D frames) gives the disturbance model (AR(1) plus
measurement noise, Whittle fit), the LQG gains (Riccati) and the predictor (least squares on the
last ``--fit-seconds``), and the minimum-variance bound. Each law's residual, ``modeval`` RMS per
mode and in total, is set beside its model (`rtc.control.lawmodel`: the law's own filters on the
identified model) and its rejection |h_rej|^2 = PSD(modeval) / PSD(pol) (exact for every law
here: modeval = h_rej pol) beside the model's.

``--disturbance aores`` puts the first-stage AO residual in the paper's AR(1)'s place
(``processes.aores`` writing ``{loop}_pupphase``, which camsim adds inside the optical kernel;
the conf's ``aores`` section, every key with a default, so conf/dynamic.yaml serves as it is):
the loop then sees the residual's low-order modes, which are not AR(1). The identification fits
the ``--ar-order`` model (1 or 2) for LQG and the bound, and reports how well AR(1) and AR(2)
each fit every mode's pseudo-open loop (`ar_fits`: the RMS in dB, over log-spaced frequency
bins, of the measured PSD over the model's, and the bound each model gives). In ``--sim`` the
residual's Zernike coefficients (Noll 2..) are the disturbance, from `aores_series`.

Where the laws run: ``measured`` when ctrl has the live parameter ``law`` (the law is switched
on the running loop and its telemetry recorded); otherwise ``simulated``: the law runs in
`rtc.control.loopsim` on the identified model with the loop's delay, and the result says so.
``--sim`` does everything in process on the paper's AR(1) with ``--noise-rad`` of white
measurement noise (no loop needed). D is the latency experiment's ``loop_delay_frames``
(``{run_dir}/exp/latency/latency.json``), else floor(readout_latency_frames) + 1
(`rtc.control.lawstreams.loop_delay`; ``control.delay_frames`` overrides).
"""

from __future__ import annotations

import time

import numpy as np

from rtc.config import Section
from rtc.control import ident, lawmodel, laws, lawstreams, loopsim
from rtc.control.lawstreams import loop_delay
from rtc.control.psd import psd
from rtc.exp.common import ExperimentError, cli_parser, publish

__all__ = ["loop_delay", "aores_series", "ar_fits", "run_sim", "run_loop", "telemetry", "analyse", "plot", "summary", "main"]

NAME = "control"
GAINS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4)
ORDER = 12           # predictor order P when no predictor is given (unused weights)
NPERSEG = 2048
DISTURBANCES = ("ar1", "aores")


def _fit(series: dict, D: int, rate: float, fit_seconds: float, order: int, cache: dict | None = None,
         ar_order: int = 1):
    """Best integrator run, its pseudo-open loop, the fitted AR(``ar_order``) model and the laws' matrices
    (kept in ``cache``)."""
    if cache is not None and "fit" in cache:
        return cache["fit"]
    runs = {k: v for k, v in series.items() if k.startswith("integrator")}
    best = min(runs, key=lambda k: float(np.mean(runs[k][0] ** 2)))
    y, u = runs[best]
    pol = ident.pseudo_open_loop(y, u, D)
    model = ident.fit_ar(pol, order=ar_order)
    lqg = ident.lqg_gains(model, D)[:3]
    tail = pol[-int(fit_seconds * rate):] if fit_seconds > 0 else pol
    coef = ident.fit_predictor(tail, D, order)
    if cache is not None:
        cache["fit"] = (best, pol, model, lqg, coef)
    return best, pol, model, lqg, coef


def res_order(conf: Section) -> int:
    """The predictor order P: the conf's ``control.predictor_order`` (what ctrl's law stream holds)."""
    return int(conf.control.predictor_order)


def _law_state(n: int, D: int, law: str, gain: float, leak: float, lqg, coef):
    order = ORDER if coef is None else coef.shape[1]
    st = laws.make_law(n, D, order=order, gain=gain, leak=leak, law=law, ramp=0)
    if lqg is not None:
        laws.load_lqg(st, *lqg)
    if coef is not None:
        laws.load_predictor(st, coef)
    return st


def aores_series(conf: Section, frames: int, modes: int) -> np.ndarray:
    """The first ``frames`` frames of the conf's seeded first-stage residual (`rtc.atmo.AOResidual`, NCPA
    drift included) as Zernike coefficients Noll 2..modes+1 (least squares over the pupil), (frames, modes) rad."""
    from rtc import optics
    from rtc.atmo import AOResidual, params_from_conf
    from rtc.atmo.residual import _zernikes

    model = optics.load_model(conf, build=True)
    gen = AOResidual(params_from_conf(conf), model.amplitude, conf.optics.pupil_diameter_m, model.wavelength_um,
                     conf.loop.rate_hz, conf.loop.seed)
    z = _zernikes(gen.shape[0], conf.optics.pupil_diameter_m, modes, gen.index, gen.weight).astype(np.float64)
    proj = np.linalg.solve((z * gen.weight) @ z.T, z * gen.weight)  # (modes, npup): phase -> coefficients
    out = np.zeros(gen.shape, np.float32)
    x = np.empty((frames, modes))
    for k in range(frames):
        gen.step(out)
        x[k] = proj @ gen.pupil_phase
    return x


def run_sim(conf: Section, seconds: float = 60.0, noise_rad: float = 0.01, modes: int = 7, gains=GAINS,
            leak: float = 0.99, fit_seconds: float = 30.0, seed: int | None = None, disturbance: str = "ar1",
            ar_order: int = 1) -> dict:
    """Everything in process (`rtc.control.loopsim`): the paper's AR(1) on ``modes`` modes (a new seeded
    realisation per run), or the conf's AO residual's first ``modes`` Zernikes (the same frames for every run)."""
    from rtc.exp.dynamic import AMPLITUDE_RAD, TC_FRAMES

    rate = conf.loop.rate_hz
    D, d_from = loop_delay(conf)
    frames = int(seconds * rate)
    true = ident.ARModel.ar1(TC_FRAMES, AMPLITUDE_RAD, noise_rad, modes)
    seed = conf.loop.seed if seed is None else seed
    if disturbance == "aores":
        xa = aores_series(conf, frames, modes)
        what = f"AO residual (conf aores), Noll 2..{modes + 1}, noise {noise_rad} rad"
    else:
        what = f"AR(1) t_c {TC_FRAMES:g} frames, {AMPLITUDE_RAD} rad RMS x {modes} modes, noise {noise_rad} rad"

    def series_for(key):
        if disturbance == "aores":
            return xa, np.random.default_rng([seed, key]).standard_normal((frames, modes)) * noise_rad
        return loopsim.ar_series(true, frames, [seed, key])

    series = {}
    for i, g in enumerate(gains):
        run = loopsim.simulate(_law_state(modes, D, "integrator", g, leak, None, None), *series_for(i))
        series[f"integrator {g:g}"] = (run.modeval, run.modecmd)
    cache: dict = {}
    best, _, model, lqg, coef = _fit(series, D, rate, fit_seconds, res_order(conf), cache, ar_order)
    for j, law in enumerate(("lqg", "predictive")):
        run = loopsim.simulate(_law_state(modes, D, law, 0.0, leak, lqg, coef), *series_for(100 + j))
        series[law] = (run.modeval, run.modecmd)
    return {"mode": "sim", "how": {"integrator": "simulated", "lqg": "simulated", "predictive": "simulated"},
            "disturbance": what, "disturbance_kind": disturbance, "ar_order": ar_order,
            "true_model": true._asdict() if disturbance == "ar1" else None,
            "rate_hz": rate, "delay_frames": D, "delay_from": d_from, "leak": leak, "gains": list(gains),
            "seconds": seconds, "fit_seconds": fit_seconds, "order": res_order(conf), "series": series,
            "_cache": cache}


def _aores(conf: Section, scale: float):
    """Drive processes.aores (the paper's AR(1) off if processes.disturb runs); returns (how, stop)."""
    from rtc.exp.dynamic import drive
    from rtc.params import ParamBlock
    from rtc.runtime import runctl

    if "disturb" in runctl.loop_pids(conf):
        pb = ParamBlock.open(conf.loop.name, "disturb")
        pb.set("on", False)
        pb.close()
    how, stop = drive(conf, "aores", {"scale": float(scale), "restart": True})
    return f"{how}, scale {scale:g}", stop


def run_loop(conf: Section, seconds: float = 30.0, gains=GAINS, fit_seconds: float = 20.0, settle_s: float = 2.0,
             calib: str = "auto", disturbance: str = "ar1", ar_order: int = 1, scale: float = 1.0) -> dict:
    """On the running loop: the integrator's gain scan measured; lqg/predictive measured if ctrl has ``law``.

    ``disturbance``: ``ar1`` (processes.disturb, the paper's) or ``aores`` (processes.aores, ``scale``)."""
    from rtc import optics
    from rtc.exp.common import Loop, load_calibration
    from rtc.exp.dynamic import _disturbance

    model = optics.load_model(conf)
    cal = load_calibration(conf, model, calib)
    loop = Loop(conf)
    rate = loop.rate_hz
    leak = float(loop.ctrl.get("leak"))
    D, d_from = loop_delay(conf)
    has_law = "law" in loop.ctrl.names
    series, how = {}, {}
    if disturbance not in DISTURBANCES:
        raise ExperimentError(f"control: disturbance {disturbance!r}; expected one of {', '.join(DISTURBANCES)}")
    dist, stop = _aores(conf, scale) if disturbance == "aores" else _disturbance(conf)

    filled = {}

    def take(label: str):
        y, u, nfill = telemetry(conf, seconds)
        if nfill > 0.1 * len(y):
            raise ExperimentError(f"control: {label}: {nfill} of {len(y)} frames missing from modeval in "
                                  f"{seconds} s (the loop or the recorder dropped them)")
        series[label], filled[label] = (y, u), nfill

    try:
        for g in gains:
            loop.close_loop(gain=g, leak=leak, zero=True)
            time.sleep(settle_s)
            print(f"control: integrator gain {g}: recording {seconds:g} s", flush=True)
            take(f"integrator {g:g}")
            if not loop.is_closed():
                raise ExperimentError(f"control: the watchdog opened the loop at gain {g}")
        how["integrator"] = "measured"
        cache: dict = {}
        best, _, fitted, lqg, coef = _fit(series, D, rate, fit_seconds, res_order(conf), cache, ar_order)
        if has_law:  # phase 2: the laws on the running loop (matrices through laws.publish)
            lawstreams.publish(conf, lqg, coef)
            for law in ("lqg", "predictive"):
                loop.ctrl.set("law", laws.law_id(law))
                time.sleep(settle_s)
                print(f"control: {law}: recording {seconds:g} s", flush=True)
                take(law)
                how[law] = "measured"
            loop.ctrl.set("law", laws.law_id("integrator"))
        else:
            n = series[best][0].shape[1]
            frames = int(seconds * rate)
            for j, law in enumerate(("lqg", "predictive")):
                x, v = loopsim.ar_series(fitted, frames, [conf.loop.seed, 200 + j])
                run = loopsim.simulate(_law_state(n, D, law, 0.0, leak, lqg, coef), x, v)
                series[law] = (run.modeval, run.modecmd)
                how[law] = "simulated on the identified model (ctrl has no 'law' parameter yet)"
    finally:
        stop()
        loop.ctrl.set("gain", conf.control.gain)
        loop.open_loop(zero=True)
        loop.close()
    return {"mode": "loop", "how": how, "disturbance": dist, "disturbance_kind": disturbance, "ar_order": ar_order,
            "calibration": cal.meta.get("source"),
            "filled_frames": filled,
            "rate_hz": rate, "rate_from": loop.rate_from, "delay_frames": D, "delay_from": d_from, "leak": leak, "gains": list(gains),
            "seconds": seconds, "fit_seconds": fit_seconds, "order": res_order(conf), "series": series,
            "_cache": cache}


def telemetry(conf: Section, seconds: float) -> tuple[np.ndarray, np.ndarray, int]:
    """modeval and modecmd on the camera's frame grid, and the number of frames filled in.

    Frames the loop (or the recorder) missed are filled: modecmd by the command last written
    (ctrl held it: that is what the DM had), modeval by linear interpolation (as
    `rtc.exp.common.regular_series` does for the PSDs).
    """
    from rtc.ops.record import record

    recs = record(conf, ["modeval", "modecmd"], seconds=seconds)
    y, u = recs[f"{conf.loop.name}_modeval"], recs[f"{conf.loop.name}_modecmd"]
    cy, cu = np.asarray(y.source_cnt, np.int64), np.asarray(u.source_cnt, np.int64)
    if len(cy) < 2 or len(cu) < 2:
        raise ExperimentError("control: no modeval/modecmd frames recorded")
    grid = np.arange(max(cy[0], cu[0]), min(cy[-1], cu[-1]) + 1)
    yd = np.asarray(y.data, float).reshape(len(cy), -1)
    ud = np.asarray(u.data, float).reshape(len(cu), -1)
    yg = np.stack([np.interp(grid, cy, yd[:, j]) for j in range(yd.shape[1])], axis=1)
    last = np.searchsorted(cu, grid, side="right") - 1  # the command in place at each frame
    return yg, ud[last], int(len(grid) - np.isin(grid, cy).sum())


def _bins(f, p, nbins=30):
    from rtc.exp.dynamic import log_bins

    return log_bins(f, p, nbins)


def model_psd(model: ident.ARModel, f_hz: np.ndarray, rate: float) -> np.ndarray:
    """One-sided PSD (rad^2/Hz, as `rtc.control.psd.psd`) of an `ARModel`'s x + v: (len(f), modes)."""
    return np.stack([2.0 / rate * (model.q[i] * lawmodel.rejection_power(([1.0], [1.0, -model.a1[i], -model.a2[i]]),
                                                                          f_hz, rate) + model.r[i])
                     for i in range(len(model.a1))], axis=1)


def ar_fits(pol: np.ndarray, rate: float, D: int, fitted: ident.ARModel | None = None, fitted_order: int = 1,
            nbins: int = 30) -> dict:
    """How well AR(1) and AR(2) plus white noise describe each mode of a pseudo-open loop.

    Per order: the Whittle fit, ``misfit_db`` per mode (RMS over log-spaced frequency bins of
    10 log10(measured PSD / model PSD)), and the min-variance bound that model gives with delay D.
    ``fitted`` (of order ``fitted_order``) is reused rather than fitted again.
    """
    f, p = psd(pol, rate, min(NPERSEG, len(pol) // 4))
    fb, pb = _bins(f[1:], p[1:], nbins)
    out = {"f_hz": fb, "psd_pol": pb}
    for order in (1, 2):
        m = fitted if fitted is not None and order == fitted_order else ident.fit_ar(pol, order=order)
        pm = model_psd(m, fb, rate)
        err = 10 * np.log10(pb / pm)
        out[f"ar{order}"] = {"model": {k: np.asarray(v) for k, v in m._asdict().items()}, "psd_model": pm,
                             "misfit_db": np.sqrt(np.mean(err ** 2, axis=0)),
                             "bound_total_rad": float(np.sqrt(np.sum(ident.min_variance(m, D) + m.r)))}
    return out


def analyse(res: dict) -> dict:
    """Per law: modeval RMS per mode and total, measured and modelled; rejection curves; the bound; AR fits."""
    series, D, rate, leak = res["series"], res["delay_frames"], res["rate_hz"], res["leak"]
    ar_order = res.get("ar_order", 1)
    best, pol, model, lqg, coef = _fit(series, D, rate, res["fit_seconds"], res["order"], res.get("_cache"),
                                       ar_order)
    n = pol.shape[1]
    bound = ident.min_variance(model, D)
    out = {"best_integrator": best, "model": {k: np.asarray(v) for k, v in model._asdict().items()},
           "ar_fits": ar_fits(pol, rate, D, model, ar_order),
           "bound_rms_rad": np.sqrt(bound + model.r), "bound_residual_rms_rad": np.sqrt(bound),
           "bound_total_rad": float(np.sqrt(np.sum(bound + model.r))), "laws": {}}
    g_model, _ = lawmodel.best_integrator_gain(model, D, leak=leak)
    out["best_gain_model"] = g_model
    for label, (y, u) in series.items():
        law = label.split()[0]
        gain = float(label.split()[1]) if law == "integrator" else 0.0
        st = _law_state(n, D, law, gain, leak, lqg, coef)
        model_var = np.array([lawmodel.residual_variance(lawmodel.law_tfs(st, i), model, i) for i in range(n)])
        meas = np.asarray(y[D:], float)
        rms = np.sqrt(np.mean(meas ** 2, axis=0))
        mrms = np.sqrt(model_var + model.r)
        p_pol = ident.pseudo_open_loop(y, u, D)
        f, py = psd(meas, rate, min(NPERSEG, len(meas) // 4))
        _, pp = psd(p_pol, rate, min(NPERSEG, len(meas) // 4))
        fb, ratio = _bins(f[1:], (py[1:].sum(1) / pp[1:].sum(1))[:, None])
        hrej = lawmodel.law_tfs(st, 0)[0]
        out["laws"][label] = {
            "law": law, "gain": gain, "how": res["how"].get(law, "?"),
            "rms_rad": rms, "model_rms_rad": mrms, "total_rad": float(np.sqrt(np.sum(rms ** 2))),
            "model_total_rad": float(np.sqrt(np.sum(mrms ** 2))),
            "ratio_to_model": float(np.sqrt(np.sum(rms ** 2) / np.sum(mrms ** 2))),
            "ratio_to_bound": float(np.sqrt(np.sum(rms ** 2) / np.sum(bound + model.r))),
            # the noise-free residual e = modeval - v: its variance is var(modeval) - r
            "residual_total_rad": float(np.sqrt(max(np.sum(rms ** 2 - model.r), 0.0))),
            "residual_ratio_to_bound": float(np.sqrt(max(np.sum(rms ** 2 - model.r), 0.0) / np.sum(bound))),
            "f_hz": fb, "rejection": ratio[:, 0], "rejection_model_mode0": lawmodel.rejection_power(hrej, fb, rate)}
    return out


def plot(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    an = res["analysis"]
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.2))
    labels = list(an["laws"])
    x = np.arange(len(labels))
    a1.bar(x, [an["laws"][k]["total_rad"] for k in labels], color="C0", alpha=0.7, label="measured")
    top = 1.6 * max(max(an["laws"][k]["total_rad"] for k in labels), an["bound_total_rad"])
    models = np.array([an["laws"][k]["model_total_rad"] for k in labels])
    a1.plot(x, np.minimum(models, 0.97 * top), "kd", label="model (value written: off the scale)")
    for xi, m in zip(x, models):
        if m > 0.97 * top:
            a1.annotate(f"{m:.3g}", (xi, 0.97 * top), xytext=(4, -2), textcoords="offset points", fontsize=6)
    a1.axhline(an["bound_total_rad"], color="C3", ls="--", label="min-variance bound")
    a1.set_xticks(x, [k + ("*" if an["laws"][k]["how"] != "measured" else "") for k in labels], rotation=30,
                  fontsize=7)
    a1.set_ylabel("modeval RMS, all modes, rad")
    a1.set_ylim(0.9 * min(an["bound_total_rad"], min(an["laws"][k]["total_rad"] for k in labels)), top)
    a1.set_title(f"{res['mode']}, {res.get('disturbance_kind', 'ar1')}: D = {res['delay_frames']} frames "
                 f"(* simulated); LQG on AR({res.get('ar_order', 1)})", fontsize=8)
    a1.legend(fontsize=7)
    for i, k in enumerate([best for best in [an["best_integrator"]]] + ["lqg", "predictive"]):
        if k not in an["laws"]:
            continue
        L = an["laws"][k]
        a2.loglog(L["f_hz"], L["rejection"], "-", color=f"C{i}", label=f"{k} measured")
        a2.loglog(L["f_hz"], L["rejection_model_mode0"], "--", color=f"C{i}", lw=0.8)
    a2.axhline(1.0, color="grey", lw=0.5)
    a2.set_xlabel("frequency, Hz")
    a2.set_ylabel("|h_rej|^2 = PSD(modeval) / PSD(pol)")
    a2.legend(fontsize=7)
    a2.grid(alpha=0.3, which="both")
    fits = an["ar_fits"]
    worst = int(np.argmax(fits["ar1"]["misfit_db"]))
    for j, ls in ((0, "-"), (worst, ":")):
        a3.loglog(fits["f_hz"], fits["psd_pol"][:, j], "k" + ls, label=f"pol, mode {j}")
        for order, c in ((1, "C0"), (2, "C1")):
            F = fits[f"ar{order}"]
            a3.loglog(fits["f_hz"], F["psd_model"][:, j], ls, color=c, lw=0.9,
                      label=f"AR({order}) fit, mode {j}: {F['misfit_db'][j]:.1f} dB RMS")
        if worst == 0:
            break
    a3.set_xlabel("frequency, Hz")
    a3.set_ylabel("PSD of the pseudo-open loop, rad^2/Hz")
    a3.set_title("identification: AR(1), AR(2) + white noise against the pol", fontsize=8)
    a3.legend(fontsize=6)
    a3.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(res: dict) -> str:
    an = res["analysis"]
    noise = float(np.sqrt(np.sum(an["model"]["r"])))
    lines = [f"control ({res['mode']}): rate {res['rate_hz']:g} Hz ({res.get('rate_from', 'conf loop.rate_hz')}); "
             f"D = {res['delay_frames']} frames ({res['delay_from']}); "
             f"min-variance bound {an['bound_total_rad']:.5f} rad (all modes, modeval), "
             f"{float(np.sqrt(np.sum(an['bound_residual_rms_rad'] ** 2))):.5f} rad without the "
             f"measurement noise ({noise:.5f} rad identified)"]
    for order in (1, 2):
        F = an["ar_fits"][f"ar{order}"]
        lines.append(f"  AR({order}) fit of the pol: misfit {np.median(F['misfit_db']):.1f} dB RMS (median over modes, "
                     f"worst {np.max(F['misfit_db']):.1f}); its bound {F['bound_total_rad']:.5f} rad")
    for k, L in an["laws"].items():
        lines.append(f"  {k:16s} modeval {L['total_rad']:.5f} rad  model {L['model_total_rad']:.5f} "
                     f"(x{L['ratio_to_model']:.3f})  bound x{L['ratio_to_bound']:.3f}; noise-free residual "
                     f"{L['residual_total_rad']:.5f} = bound x{L['residual_ratio_to_bound']:.3f}  [{L['how']}]")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``rtc exp control --conf CONF [--sim] [--disturbance ar1|aores] [--seconds S] [--ar-order 1|2] ...``."""
    from rtc import config

    ap = cli_parser(NAME, __doc__, conf="conf/dynamic.yaml")
    ap.add_argument("--sim", action="store_true", help="in process, no loop: the paper's AR(1) through loopsim")
    ap.add_argument("--seconds", type=float, default=None, help="s per law (default 60 sim, 30 loop)")
    ap.add_argument("--noise-rad", type=float, default=0.01, help="--sim: white measurement noise, rad RMS")
    ap.add_argument("--fit-seconds", type=float, default=20.0, help="s of pseudo-open loop for the predictor fit")
    ap.add_argument("--calib", default="auto", help="auto | synthetic | measured | a calibration folder")
    ap.add_argument("--disturbance", choices=DISTURBANCES, default="ar1",
                    help="ar1: the paper's (processes.disturb); aores: the first-stage AO residual (processes.aores)")
    ap.add_argument("--scale", type=float, default=1.0, help="aores: multiplier of the residual phase")
    ap.add_argument("--ar-order", type=int, choices=(1, 2), default=1, help="AR model order for LQG and the bound")
    ap.add_argument("--modes", type=int, default=7, help="--sim: modes (Noll 2..)")
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    if args.sim:
        res = run_sim(conf, seconds=args.seconds or 60.0, noise_rad=args.noise_rad, fit_seconds=args.fit_seconds,
                      modes=args.modes, disturbance=args.disturbance, ar_order=args.ar_order)
    else:
        res = run_loop(conf, seconds=args.seconds or 30.0, fit_seconds=args.fit_seconds, calib=args.calib,
                       disturbance=args.disturbance, ar_order=args.ar_order, scale=args.scale)
    res["analysis"] = analyse(res)
    series = res.pop("series")
    res.pop("_cache", None)
    res["frames"] = {k: int(len(v[0])) for k, v in series.items()}
    publish(conf, NAME, res, plot, [summary(res)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
