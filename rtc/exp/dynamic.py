"""Dynamic aberrations (Lin et al., Fig. 3): the rejection transfer function from open/closed PSDs.

The loop controls 12 SVD control modes of 20 Zernikes (conf/dynamic.yaml). An AR(1) disturbance
(appendix A: t_c = 1000 frames, 0.05 rad RMS on each of Noll 2..8) runs on DM channel 03, written
by ``processes.disturb`` (started for the experiment and stopped after, if it was not running).
``{loop}_modeval`` is recorded at full rate with the loop open (the
disturbance as the sensor sees it) and closed at each gain; |h|^2 = PSD_closed / PSD_open (Welch)
is compared with the model of appendix B at Te = 1 / frame rate and tau = the loop's measured
latency: ``model_tau_ms`` of {run_dir}/exp/latency/latency.json (the latency experiment's loop delay
D frames as the model's tau = (D - 1/2) Te), else its mean poke-to-WFS delay; if that file is
absent, the conf's readout latency plus half a frame (the mean wait of a poke for the next DM
sample), and the result says so.

On a camera that integrates its exposure (``optics.camera: band`` with ``optics.exposure_samples``
S > 1) the model is appendix B as it stands, sinc(Te f) included, at tau = the latency
experiment's measured mean ``latency_ms`` (the quantity the paper measured with CACAO); the result
also gives, per gain, the model's 0 dB without the sinc factor (same phase) and the tau at which
the model's 0 dB meets the measured one (``tau_fit_ms``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from rtc import edges
from rtc.config import Section
from rtc.control.psd import psd
from rtc.control.tf import rejection, zero_db_frequency
from rtc.exp.common import (
    CALIB_DEFAULT,
    ExperimentError,
    Loop,
    add_calib_option,
    calibration_fields,
    cli_parser,
    exposure_samples,
    load_calibration,
    out_dir,
    publish,
    regular_series,
    save_figure,
)

__all__ = ["run_dynamic", "analyse", "plot", "loop_latency", "log_bins", "zero_db_crossing"]

GAINS = (0.03, 0.1, 0.2)
DIST_MODES = 7          # Noll 2..8
TC_FRAMES = 1000.0
AMPLITUDE_RAD = 0.05


def loop_latency(conf: Section, rate: tuple[float, str] | None = None) -> tuple[float, str]:
    """The loop latency tau, s, and where it came from (the latency experiment, or the conf at ``rate``:
    (Hz, source), by default `rtc.edges.loop_rate`).

    On a camera that samples one instant, the latency experiment's ``model_tau_ms`` (the loop's whole
    frames of delay as appendix B's tau) comes first; on one that integrates its exposure, the measured
    mean ``latency_ms``, as the paper took CACAO's measurement."""
    path = Path(conf.loop.run_dir) / "exp" / "latency" / "latency.json"
    if path.exists():
        data = json.loads(path.read_text())
        keys = ("model_tau_ms", "latency_ms") if exposure_samples(conf) == 1 else ("latency_ms",)
        for key in keys:
            if isinstance(data.get(key), (int, float)):
                return float(data[key]) * 1e-3, f"{path} ({key})"
    hz, src = rate if rate is not None else edges.loop_rate(conf)
    tau = (conf.loop.readout_latency_frames + 0.5) / hz
    return tau, f"conf: (loop.readout_latency_frames + 0.5) / {hz:g} Hz ({src}; no latency.json)"


def log_bins(f: np.ndarray, p: np.ndarray, nbins: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Average a PSD (rows = frequency) in logarithmic frequency bins; returns (centres, means)."""
    edges = np.geomspace(f[0], f[-1] * 1.0001, nbins + 1)
    idx = np.digitize(f, edges) - 1
    fc, pc = [], []
    for b in range(nbins):
        sel = idx == b
        if sel.any():
            fc.append(f[sel].mean())
            pc.append(p[sel].mean(axis=0))
    return np.array(fc), np.array(pc)


def zero_db_crossing(f: np.ndarray, ratio: np.ndarray, fmin: float = 1.0) -> float:
    """First frequency above `fmin` where a (smoothed) |h|^2 goes from below 1 to >= 1 (log interpolation)."""
    lr = np.log(ratio)
    for i in range(1, len(f)):
        if f[i] > fmin and lr[i - 1] < 0 <= lr[i]:
            t = -lr[i - 1] / (lr[i] - lr[i - 1])
            return float(np.exp(np.log(f[i - 1]) + t * (np.log(f[i]) - np.log(f[i - 1]))))
    return float("nan")


def drive(conf: Section, proc: str, values: dict) -> tuple[str, object]:
    """Start the helper ``proc`` (processes.disturb, processes.aores) if it is not running, set its parameters
    ``values`` and ``on``; returns (how, stop function: ``on`` false, and the process stopped if started here)."""
    from rtc.params import ParamBlock
    from rtc.runtime import runctl

    started = ()
    if proc not in runctl.loop_pids(conf):
        started = tuple(runctl.start(conf, (proc,)))
    pb = ParamBlock.open(conf.loop.name, proc)
    for k, v in values.items():
        pb.set(k, v)
    pb.set("on", True)

    def stop():
        pb.set("on", False)
        pb.close()
        if started:
            runctl.stop(conf, procs=started, quiet=True)
    return f"processes.{proc}" + (" (started by the experiment)" if started else ""), stop


def _disturbance(conf: Section):
    """Drive processes.disturb with the paper's AR(1) (started here if it is not running); returns (how, stop)."""
    n = conf.disturb.nmodes
    if conf.disturb.basis != "zernike" or n < DIST_MODES:
        raise ExperimentError(f"dynamic: disturb must drive >= {DIST_MODES} Zernikes (conf disturb.basis "
                              f"{conf.disturb.basis!r}, nmodes {n})")
    amp = np.zeros(n)
    amp[:DIST_MODES] = AMPLITUDE_RAD
    return drive(conf, "disturb", {"tc_frames": TC_FRAMES, "amplitude": amp, "static": np.zeros(n)})


def _record(conf: Section, seconds: float) -> tuple[np.ndarray, int]:
    """Every modeval frame written during `seconds`, on a regular frame grid (gaps filled, counted)."""
    from rtc.ops.record import record

    rec = record(conf, ["modeval"], seconds=seconds)[f"{conf.loop.name}_modeval"]
    return regular_series(rec)


def run_dynamic(conf: Section, gains=GAINS, seconds: float = 60.0, nperseg: int = 4096,
                settle_s: float = 2.0, calib: str = CALIB_DEFAULT) -> dict:
    """Open- and closed-loop modal telemetry under the AR(1) disturbance; returns raw PSDs and analysis."""
    from rtc import optics

    model = optics.load_model(conf)
    cal = load_calibration(conf, model, calib)
    loop = Loop(conf)
    rate = loop.rate_hz
    leak = float(loop.ctrl.get("leak"))
    frames = int(seconds * rate)
    if frames < 2 * nperseg:
        raise ExperimentError(f"dynamic: {seconds} s is {frames} frames, fewer than 2 Welch segments of {nperseg}")
    series, filled = {}, {}
    how, stop = _disturbance(conf)
    try:
        loop.open_loop(zero=True)
        time.sleep(settle_s)
        print(f"dynamic: disturbance by {how}; recording {seconds:g} s open loop", flush=True)
        series["open"], filled["open"] = _record(conf, seconds)
        for g in gains:
            loop.close_loop(gain=g, leak=leak, zero=True)
            time.sleep(settle_s)
            print(f"dynamic: recording {seconds:g} s closed loop, gain {g}", flush=True)
            series[g], filled[g] = _record(conf, seconds)
            if not loop.is_closed():
                raise ExperimentError(f"dynamic: the watchdog opened the loop at gain {g}")
            loop.open_loop(zero=True)
    finally:
        stop()
        loop.ctrl.set("gain", conf.control.gain)
        loop.open_loop(zero=True)
        loop.close()
    tau, tau_from = loop_latency(conf, (rate, loop.rate_from))
    res = {"rate_hz": rate, "rate_from": loop.rate_from, "Te_s": 1.0 / rate, "tau_s": tau, "tau_from": tau_from, "leak": leak,
           "camera": conf.optics.camera, "exposure_samples": exposure_samples(conf),
           "gains": list(gains), "seconds": seconds, "nperseg": nperseg, "disturbance": how,
           **calibration_fields(cal), "nmodes": int(series["open"].shape[1]),
           "filled_frames": {str(k): v for k, v in filled.items()},
           "open_rms_rad": np.sqrt(np.mean(series["open"] ** 2, axis=0))}
    f, p_open = psd(series["open"], rate, nperseg)
    res["f_hz"] = f[1:]
    res["psd_open"] = p_open[1:]
    res["psd_closed"] = {str(g): psd(series[g], rate, nperseg)[1][1:] for g in gains}
    res.update(analyse(res))
    return res


def fit_tau(zero_db_hz: float, gain: float, leak: float, Te: float) -> float:
    """The tau, s, at which appendix B's 0 dB frequency (sinc included) is ``zero_db_hz``; nan if none in 0..10 Te."""
    from scipy.optimize import brentq

    if not np.isfinite(zero_db_hz):
        return float("nan")

    def excess(tau: float) -> float:
        try:
            return zero_db_frequency(gain, leak, Te, tau) - zero_db_hz
        except ValueError:  # |h_rej| < 1 up to Nyquist (a short tau): the 0 dB is past it
            return 0.5 / Te - zero_db_hz
    try:
        return float(brentq(excess, 0.0, 10.0 * Te, xtol=1e-7))
    except ValueError:  # no sign change (or no crossing below Nyquist)
        return float("nan")


def analyse(res: dict) -> dict:
    """Measured |h|^2 (first control mode, and all modes' summed PSDs), 0 dB, 1 Hz rejection, model.

    Beside appendix B's model: its 0 dB without the sinc(Te f) factor (the phase kept) and the tau
    that fits the measured 0 dB (first mode)."""
    f = np.asarray(res["f_hz"])
    p_open = np.asarray(res["psd_open"])
    out = {"per_gain": {}}
    for g in res["gains"]:
        pc = np.asarray(res["psd_closed"][str(g)])
        fb, ob = log_bins(f, p_open)
        _, cb = log_bins(f, pc)
        ratio_first = cb[:, 0] / ob[:, 0]
        ratio_all = cb.sum(1) / ob.sum(1)
        model = np.abs(rejection(fb, g, res["leak"], res["Te_s"], res["tau_s"])) ** 2
        r1 = float(np.exp(np.interp(0.0, np.log(fb), np.log(ratio_first))))
        out["per_gain"][str(g)] = {
            "f_hz": fb, "ratio_first_mode": ratio_first, "ratio_all_modes": ratio_all, "model": model,
            "zero_db_hz": zero_db_crossing(fb, ratio_first),
            "zero_db_hz_all_modes": zero_db_crossing(fb, ratio_all),
            "zero_db_hz_model": zero_db_frequency(g, res["leak"], res["Te_s"], res["tau_s"]),
            "rejection_1hz_power": 1.0 / r1,
            "rejection_1hz_amplitude": 1.0 / np.sqrt(r1),
            "rejection_1hz_model_amplitude": 1.0 / abs(rejection(1.0, g, res["leak"], res["Te_s"], res["tau_s"])),
            # appendix B without its sinc(Te f): exposure factor 1, its phase exp(-i pi f Te) moved into tau
            "zero_db_hz_model_no_sinc": zero_db_frequency(g, res["leak"], res["Te_s"],
                                                          res["tau_s"] + 0.5 * res["Te_s"], samples=1),
        }
        out["per_gain"][str(g)]["tau_fit_ms"] = 1e3 * fit_tau(out["per_gain"][str(g)]["zero_db_hz"], g,
                                                              res["leak"], res["Te_s"])
    return out


def plot(res: dict, path) -> None:
    """|h|^2 measured (first control mode) per gain, with the appendix-B model dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    f = np.geomspace(0.1, res["rate_hz"] / 2, 500)
    for i, g in enumerate(res["gains"]):
        pg = res["per_gain"][str(g)]
        ax.loglog(pg["f_hz"], pg["ratio_first_mode"], "-", color=f"C{i}",
                  label=f"g = {g}: 0 dB at {pg['zero_db_hz']:.1f} Hz")
        ax.loglog(f, np.abs(rejection(f, g, res["leak"], res["Te_s"], res["tau_s"])) ** 2, "--", color="k", lw=0.8)
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xlabel("frequency, Hz")
    ax.set_ylabel("|h_rej|^2 = PSD closed / PSD open")
    ax.set_title(f"first control mode; model (dashed): Te = {1e3 * res['Te_s']:.2f} ms, "
                 f"tau = {1e3 * res['tau_s']:.2f} ms, leak {res['leak']}", fontsize=8)
    ax.set_xlim(0.2, res["rate_hz"] / 2)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, res)
    plt.close(fig)


def summary(res: dict) -> str:
    lines = [f"dynamic: rate {res['rate_hz']:g} Hz ({res.get('rate_from', 'not recorded')}), "
             f"tau {1e3 * res['tau_s']:.2f} ms ({res['tau_from']}), disturbance by {res['disturbance']}"]
    for g in res["gains"]:
        pg = res["per_gain"][str(g)]
        lines.append(f"  gain {g}: 0 dB {pg['zero_db_hz']:.1f} Hz (model {pg['zero_db_hz_model']:.1f}, "
                     f"without sinc {pg.get('zero_db_hz_model_no_sinc', float('nan')):.1f}; "
                     f"tau fitting it {pg.get('tau_fit_ms', float('nan')):.2f} ms), "
                     f"1 Hz rejection x{pg['rejection_1hz_amplitude']:.1f} amplitude "
                     f"(model x{pg['rejection_1hz_model_amplitude']:.1f}), x{pg['rejection_1hz_power']:.0f} power")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``rtc exp dynamic --conf conf/dynamic.yaml [--quick] [--seconds S] [--calib ...]``."""
    from rtc import config

    ap = cli_parser("dynamic", __doc__, quick="gain 0.2 only, 20 s, 2048-frame segments (tests)", conf="conf/dynamic.yaml")
    ap.add_argument("--seconds", type=float, default=60.0, help="s of recording per loop state")
    add_calib_option(ap)
    ap.add_argument("--reanalyse", action="store_true",
                    help="no new recording: redo the analysis of the last result.json (e.g. with a new latency.json)")
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    if args.reanalyse:
        res = json.loads((out_dir(conf, "dynamic") / "result.json").read_text())
        res["tau_s"], res["tau_from"] = loop_latency(conf, (res["rate_hz"], res.get("rate_from", "result.json")))
        res.update(analyse(res))
    elif args.quick:
        res = run_dynamic(conf, gains=(0.2,), seconds=20.0, nperseg=2048, calib=args.calib)
    else:
        res = run_dynamic(conf, seconds=args.seconds, calib=args.calib)
    publish(conf, "dynamic", res, plot, [summary(res)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
