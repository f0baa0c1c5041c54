"""Stability (Lin et al., section 3.3): selfRM in the closed loop after a drift of the lantern.

A0 is the loop's response matrix at t = 0 and A0+ its control matrix (11 SVD control modes of 20
Zernikes, conf/stability.yaml). The lantern then drifts (camsim ``drift_days``: U(t) = U0 expm(i r t
H), rtc/optics/drift.py), and selfRM measures A0+ An with the loop closed on the old calibration: each
control mode in turn is injected as a square wave of +-a on the probe channel 04, and the loop's
telemetry is recorded at full rate, the measured residual ``modeval`` (m) and the applied
correction ``modecmd`` (c), aligned by camera frame. Once the loop has settled on each half-period,
every frame obeys m[k] = A0+ An (p + c[k - L]) + b (p the probe, L the loop's delay, b the
offset a drifted reference leaves), so A0+ An follows by least squares over the settled frames.
The loop runs with a lower leak during selfRM (0.6 by default, gain unchanged): with the paper's
leak 0.99 the settled residual p + c is only (1 - l) / (1 - l + g) = 5% of the probe, and the fit
would amplify the sensor noise twenty-fold; at leak 0.6 it is 2/3 of it.

Reported: err = |A0+ An - I|_F beside the same quantity computed from the model at the drifted
transfer matrix (model.set_transfer; A0 the model's Jacobian of the loop's control modes at t = 0,
An its Jacobian at the drifted matrix, at the loop's operating point and at a flat DM), and the
model's An against the loop's own control matrix (which differs when the loop was calibrated on
the bench, whose camera and photometry the Jacobian leaves out). Use a measured calibration
(``--calib measured``) for the paper's procedure: then A0+ A0 = I on the bench itself.
"""

from __future__ import annotations

import threading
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
    load_calibration,
    publish,
    save_figure,
    zero_channel,
)

__all__ = ["run_stability", "selfrm", "fit_selfrm", "model_selfrm", "numerical_jacobian"]


def numerical_jacobian(model, modes: np.ndarray, surface: np.ndarray, step: float = 1e-3) -> np.ndarray:
    """d(normalised port flux)/d(mode amplitude, rad) at a DM surface, by central differences (19, n)."""
    def norm(s):
        p = model.ports(s)
        return p / p.sum()
    cols = [(norm(surface + step * m) - norm(surface - step * m)) / (2 * step) for m in modes]
    return np.stack(cols, axis=1)


def model_selfrm(model, dmmodes: np.ndarray, transfer: np.ndarray, surface: np.ndarray | None = None,
                 cmat: np.ndarray | None = None) -> np.ndarray:
    """A0+ An from the model alone.

    A0 is the model's response of the control modes at t = 0 (its Jacobian at a flat DM, the
    transfer matrix the model was built with) and A0+ its pseudo-inverse, or `cmat` if given (the
    loop's own control matrix); An is the response at `transfer`, at a flat DM or at `surface`
    (the loop's operating point, um).
    """
    u_old = model.transfer
    a0 = model.jacobian(dmmodes)
    model.set_transfer(transfer)
    try:
        if surface is None:
            an = model.jacobian(dmmodes)
        else:
            an = numerical_jacobian(model, dmmodes, np.asarray(surface, np.float64))
    finally:
        model.set_transfer(u_old)
    a0p = np.linalg.pinv(a0) if cmat is None else np.asarray(cmat, np.float64)
    return a0p @ an


def fit_selfrm(m: np.ndarray, c: np.ndarray, p: np.ndarray, valid: np.ndarray, lags=(3,)) -> dict:
    """Least-squares A0+ An from aligned telemetry, m = M (p + c[k - L]) + b (best of `lags`).

    L >= 1: the command after frame k holds frame k's noise, so c[k] itself would bias the fit.

    Parameters
    ----------
    m, c, p : ndarray (nframes, n)
        Measured residual, applied correction (integrator state after frame k) and probe, per
        consecutive camera frame, control-mode amplitudes (rad).
    valid : ndarray of bool (nframes,)
        Frames to use (a frame and the correction it needs both recorded, the probe known).
    """
    best = None
    for lag in lags:
        ok = valid[lag:] & valid[:-lag]
        r = p[lag:][ok] + c[:-lag][ok]
        y = m[lag:][ok]
        x = np.hstack([r, np.ones((len(r), 1))])
        coef, *_ = np.linalg.lstsq(x, y, rcond=None)
        rms = float(np.sqrt(np.mean((y - x @ coef) ** 2)))
        if best is None or rms < best["residual_rms"]:
            best = {"M": coef[:-1].T, "offset": coef[-1], "lag": lag, "residual_rms": rms, "frames": int(ok.sum())}
    return best


def _probe_mode(conf: Section, loop: Loop, dmmodes: np.ndarray, i: int, amplitude: float, half_period: int,
                cycles: int, settle_frames: int) -> dict:
    """Square-wave probe of control mode i on channel 04 while modeval and modecmd are recorded.

    Returns the telemetry on a camera-frame grid: m, c, p (frames, n), valid (frames,), gaps.
    """
    from rtc.control.inject import write_channel
    from rtc.ops.record import record

    n = len(dmmodes)
    rate = loop.rate_hz
    switches = []  # (monotonic ns just before and just after the write, probe vector)
    total_s = cycles * 2 * half_period / rate + 0.4
    stop = threading.Event()
    box = {}

    def rec():
        try:
            box["recs"] = record(conf, ["modeval", "modecmd"], seconds=total_s + 1.0, stop=stop)
        except Exception as exc:  # reported below, in the caller's thread
            box["error"] = exc

    th = threading.Thread(target=rec, daemon=True)
    th.start()
    time.sleep(0.2)
    try:
        for k in range(2 * cycles + 1):
            vec = np.zeros(n)
            if k < 2 * cycles:
                vec[i] = amplitude if k % 2 == 0 else -amplitude
            t_before = time.monotonic_ns()
            write_channel(conf, 4, (vec[i] * dmmodes[i]).astype(np.float32))
            switches.append((t_before, time.monotonic_ns(), vec))
            if k < 2 * cycles:
                loop.frames(half_period)
        time.sleep(0.1)
    finally:
        zero_channel(conf, 4)
        stop.set()
        th.join(total_s + 30)
    if "error" in box:
        raise ExperimentError(f"selfRM recording failed: {box['error']}")
    recs = box["recs"]
    mv, mc = recs[f"{conf.loop.name}_modeval"], recs[f"{conf.loop.name}_modecmd"]
    # index both by camera frame (source_cnt): the command row of frame k is the state after frame k
    k0 = int(max(mv.source_cnt.min(), mc.source_cnt.min()))
    k1 = int(min(mv.source_cnt.max(), mc.source_cnt.max()))
    nf = k1 - k0 + 1
    m, c = np.zeros((nf, n)), np.zeros((nf, n))
    t = np.zeros(nf, np.int64)
    have, have_c = np.zeros(nf, bool), np.zeros(nf, bool)
    sel = (mv.source_cnt >= k0) & (mv.source_cnt <= k1)
    idx = mv.source_cnt[sel] - k0
    m[idx], t[idx], have[idx] = mv.data[sel], mv.source_time_ns[sel], True
    sel = (mc.source_cnt >= k0) & (mc.source_cnt <= k1)
    c[mc.source_cnt[sel] - k0], have_c[mc.source_cnt[sel] - k0] = mc.data[sel], True
    # the probe in each frame's sample: the camera samples latency_frames before it writes the frame
    period = 1e9 / rate
    t_sample = t - float(loop.cam.get("latency_frames")) * period
    sw_t = np.array([s_[0] for s_ in switches], np.float64)
    sw_t1 = np.array([s_[1] for s_ in switches], np.float64)
    sw_p = np.array([s_[2] for s_ in switches])
    j = np.searchsorted(sw_t, t_sample) - 1
    p = np.where(j[:, None] >= 0, sw_p[np.clip(j, 0, None)], 0.0)
    near = np.zeros(nf, bool)
    for ts, ts1 in zip(sw_t, sw_t1):  # the write's time is known within [ts, ts1]; then the loop settles
        near |= (t_sample > ts - period) & (t_sample < ts1 + settle_frames * period)
    valid = have & have_c & ~near & (t_sample > sw_t[0]) & (t_sample < sw_t[-1])
    return {"m": m, "c": c, "p": p, "valid": valid, "gaps": mv.gaps + mc.gaps, "frames": nf}


def selfrm(conf: Section, loop: Loop, dmmodes: np.ndarray, amplitude: float, half_period: int,
           cycles: int, settle_frames: int = 20, max_gap_fraction: float = 0.05, tries: int = 3) -> dict:
    """Inject each control mode in turn in the closed loop; fit A0+ An from all the settled frames.

    A mode whose recording lost more than `max_gap_fraction` of its frames (the recorder starved on
    a loaded machine) is probed again, up to `tries` times.
    """
    chunks, retried, gaps = [], 0, 0
    for i in range(len(dmmodes)):
        for _attempt in range(tries):
            ch = _probe_mode(conf, loop, dmmodes, i, amplitude, half_period, cycles, settle_frames)
            if ch["gaps"] <= max_gap_fraction * 2 * ch["frames"]:
                break
            retried += 1
        gaps += ch["gaps"]
        chunks.append(ch)
    lag = int(np.floor(float(loop.cam.get("latency_frames")))) + 1
    for ch in chunks:  # no frame may reach back into the previous chunk
        ch["valid"][:lag] = False
    cat = {k: np.concatenate([ch[k] for ch in chunks]) for k in ("m", "c", "p", "valid")}
    fit = fit_selfrm(cat["m"], cat["c"], cat["p"], cat["valid"], lags=(lag,))
    fit["gaps"] = gaps
    fit["retried_modes"] = retried
    fit["operating_point"] = cat["c"].mean(axis=0)  # the loop's mean correction, control-mode rad
    return fit


def run_stability(conf: Section, days=(0.0, 1.0, 3.0, 7.0), amplitude: float = 0.1, half_period: int = 50,
                  cycles: int = 4, settle_s: float = 1.0, selfrm_leak: float = 0.6, calib: str = CALIB_DEFAULT) -> dict:
    """selfRM at each simulated drift time; measured and modelled err = |A0+ An - I|_F."""
    from rtc import optics
    from rtc.optics.drift import drifted_transfer

    model = optics.load_model(conf)
    cal = load_calibration(conf, model, calib)
    loop = Loop(conf)
    cmat, dmmodes = np.asarray(cal.cmat, np.float64), np.asarray(cal.dmmodes, np.float64)
    n = len(cmat)
    u0 = model.transfer
    rate_per_day = conf.optics.lantern.drift_per_day
    rows = []
    try:
        from rtc.ops.record import record

        record(conf, ["modeval", "modecmd"], seconds=1.0)  # warm-up: the first recording of a process misses frames
        for d in days:
            loop.open_loop(zero=True)
            loop.cam.set("drift_days", float(d))
            time.sleep(0.3)
            loop.close_loop(leak=selfrm_leak, zero=True)
            time.sleep(settle_s)
            fit = selfrm(conf, loop, dmmodes, amplitude, half_period, cycles)
            if not loop.is_closed():
                raise ExperimentError(f"stability: the watchdog opened the loop at {d} days")
            u = drifted_transfer(u0, rate_per_day, d, conf.loop.seed)
            surf = np.tensordot(fit["operating_point"], dmmodes, axes=1)
            m_flat = model_selfrm(model, dmmodes, u)
            m_op = model_selfrm(model, dmmodes, u, surf)
            m_cmat = model_selfrm(model, dmmodes, u, surf, cmat=cmat)
            eye = np.eye(n)
            row = {"days": float(d), "err_measured": float(np.linalg.norm(fit["M"] - eye)),
                   "err_model": float(np.linalg.norm(m_op - eye)),
                   "err_model_flat": float(np.linalg.norm(m_flat - eye)),
                   "err_model_loop_cmat": float(np.linalg.norm(m_cmat - eye)),
                   "diff_measured_model": float(np.linalg.norm(fit["M"] - m_op)),
                   "lag_frames": fit["lag"], "fit_residual_rms": fit["residual_rms"], "frames": fit["frames"],
                   "gaps": fit["gaps"], "retried_modes": fit["retried_modes"], "M_measured": fit["M"], "M_model": m_op,
                   "operating_point_rms": float(np.sqrt(np.mean(fit["operating_point"] ** 2)))}
            rows.append(row)
            print(f"stability: {d:g} days: err measured {row['err_measured']:.3f}, model {row['err_model']:.3f} "
                  f"(at flat {row['err_model_flat']:.3f}), lag {fit['lag']} frames", flush=True)
    finally:
        zero_channel(conf, 4)
        loop.open_loop(zero=True)
        loop.cam.set("drift_days", 0.0)
        loop.ctrl.set("leak", conf.control.leak)
        loop.close()
    return {"nmodes": n, **calibration_fields(cal), "drift_per_day": rate_per_day,
            "amplitude_rad": amplitude, "half_period_frames": half_period, "cycles": cycles,
            "gain": conf.control.gain, "selfrm_leak": selfrm_leak, "rows": rows}


def plot(res: dict, path) -> None:
    """err vs simulated days (measured and model), and A0+ An - I at the longest drift."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    fig, ax = plt.subplots(1, 3, figsize=(11, 3.5))
    d = [r["days"] for r in rows]
    ax[0].plot(d, [r["err_model"] for r in rows], "s--", label="model (operating point)")
    ax[0].plot(d, [r["err_model_flat"] for r in rows], ":", color="grey", label="model (flat DM)")
    if "err_model_loop_cmat" in rows[0]:
        ax[0].plot(d, [r["err_model_loop_cmat"] for r in rows], "^:", color="C2", ms=4,
                   label="model An, the loop's A0+")
    ax[0].plot(d, [r["err_measured"] for r in rows], "o", label="selfRM, closed loop")
    ax[0].set_xlabel("simulated drift, days")
    ax[0].set_ylabel("err = |A0+ An - I|_F")
    ax[0].legend(fontsize=7)
    ax[0].grid(alpha=0.3)
    last = rows[-1]
    eye = np.eye(res["nmodes"])
    lim = max(np.abs(np.asarray(last["M_model"]) - eye).max(), 1e-3)
    for a, key, title in ((ax[1], "M_measured", "selfRM"), (ax[2], "M_model", "model")):
        im = a.imshow(np.asarray(last[key]) - eye, cmap="RdBu_r", vmin=-lim, vmax=lim)
        a.set_title(f"A0+ An - I, {title}, {last['days']:g} days", fontsize=9)
        a.set_xlabel("injected control mode")
    ax[1].set_ylabel("measured control mode")
    fig.colorbar(im, ax=ax[1:], shrink=0.8)
    save_figure(fig, path, res, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    """``rtc exp stability --conf conf/stability.yaml [--quick] [--days 0,1,3,7] [--calib ...]``."""
    from rtc import config

    ap = cli_parser("stability", __doc__, quick="7 days only, 2 probe cycles (tests)", conf="conf/stability.yaml")
    ap.add_argument("--days", default="0,1,3,7", help="simulated drift times, days, comma separated")
    add_calib_option(ap)
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    if args.quick:
        res = run_stability(conf, days=(7.0,), cycles=2, calib=args.calib)
    else:
        res = run_stability(conf, days=tuple(float(x) for x in args.days.split(",")), calib=args.calib)
    publish(conf, "stability", res, plot,
            [f"  {r['days']:g} days: err selfRM {r['err_measured']:.3f}, model {r['err_model']:.3f}" for r in res["rows"]])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
