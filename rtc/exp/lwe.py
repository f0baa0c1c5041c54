"""Low-wind-effect modes (Lin et al., Fig. 4): LWE degrees of freedom sensed, segment-piston correction.

The loop controls the 12 LWE modes (piston, tip, tilt of each of the 4 segments; conf/lwe.yaml,
Tikhonov regularisation 0.1). Reported:

- the response of the 12 modes (the loop's response matrix: measured by push-pull, or the model's
  Jacobian with ``--calib synthetic``, labelled so; the model's is reported beside it) and the
  number of the 11 degrees of freedom sensed, by the criterion: singular values of the 12-mode
  response at or above ``threshold`` (default 0.1 = the regularisation) times the largest. Below
  it the regularised reconstructor damps the direction (it is not corrected); the 12th direction,
  the global piston, makes no signal at all.
- the closed-loop correction of each segment piston injected from -2 to +2 rad RMS on channel 02,
  measured as the projection of the loop's correction (channel 01) on the injected mode in pupil
  phase, piston removed (the global piston the lantern cannot see is left out of the comparison),
  with the stable range as in the static scan.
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
    publish,
    save_figure,
    zero_channel,
)
from rtc.exp.static import OFF_LINE, scan_point

__all__ = ["run_lwe", "dof_sensed", "phase_projection", "PISTONS"]

PISTONS = (0, 3, 6, 9)     # rows of the piston of segments 1..4 in the LWE basis
FULL_AMPLITUDES = tuple(np.round(np.linspace(-2.0, 2.0, 17), 3))
QUICK_AMPLITUDES = (-0.3, -0.15, 0.15, 0.3)
MAP_RAD = 0.5


def dof_sensed(rm: np.ndarray, threshold: float = 0.1) -> tuple[int, np.ndarray]:
    """Number of singular values of a response matrix >= threshold * the largest, and s / s_max."""
    s = np.linalg.svd(np.asarray(rm, np.float64), compute_uv=False)
    rel = s / s[0]
    return int(np.count_nonzero(rel >= threshold)), rel


def phase_projection(model, surface: np.ndarray, mode: np.ndarray) -> float:
    """Amplitude (rad RMS) of `mode` in `surface`: weighted least squares on the pupil phase, piston removed."""
    w = model.pupil_weight
    a = model.pupil_phase(np.asarray(surface, np.float64))
    b = model.pupil_phase(np.asarray(mode, np.float64))
    a = a - np.sum(w * a)
    b = b - np.sum(w * b)
    return float(np.sum(w * a * b) / np.sum(w * b * b))


def run_lwe(conf: Section, pistons=PISTONS, amplitudes=FULL_AMPLITUDES, threshold: float = 0.1,
            settle_s: float = 1.0, samples: int = 20, sample_s: float = 2.0, calib: str = CALIB_DEFAULT) -> dict:
    """Sensed DOF and the segment-piston scans on the running LWE loop of `conf`."""
    from rtc import optics
    from rtc.control.inject import write_channel

    if conf.control.basis != "lwe" or conf.control.nmodes != 12:
        raise ExperimentError(f"lwe: the loop must control the 12 LWE modes (control.basis lwe, nmodes 12); "
                              f"this conf has {conf.control.basis!r} {conf.control.nmodes} (use conf/lwe.yaml)")
    model = optics.load_model(conf)
    basis = optics.modes.lwe(model)
    cal = load_calibration(conf, model, calib, need=("cmat", "dmmodes", "rm"))  # the loop's own response
    rm_model = model.jacobian(basis)
    rm = np.asarray(cal.rm, np.float64)
    n_sensed, rel = dof_sensed(rm, threshold)
    n_model, rel_model = dof_sensed(rm_model, threshold)
    loop = Loop(conf)
    gain, leak = float(loop.ctrl.get("gain")), float(loop.ctrl.get("leak"))
    frac = expected_fraction(gain, leak)
    points, maps = [], {}
    try:
        zero_channel(conf, 3)
        for row in pistons:
            measure = (lambda s, m=basis[row]: phase_projection(model, s, m))
            for amp in amplitudes:
                surf = (amp * basis[row]).astype(np.float32)
                if np.abs(surf).max() > conf.optics.dm.stroke_um:
                    points.append({"mode": row, "amp": float(amp), "skipped": "beyond the DM stroke"})
                    continue
                p = scan_point(loop, conf, surf, basis, settle_s, samples, sample_s, model, measure)
                ok = not p["tripped"] and abs(p["mean"][0] - frac * amp) <= OFF_LINE * abs(amp) + 0.05
                points.append({"mode": row, "segment": row // 3 + 1, "amp": float(amp), "mean": float(p["mean"][0]),
                               "std": float(p["std"][0]), "tripped": p["tripped"], "stable": ok})
                print(f"lwe: segment {row // 3 + 1} piston {amp:+.2f} rad -> correction {p['mean'][0]:+.3f}", flush=True)
        # the paper's right panel: an injected piston and the correction the loop applies (0.5 rad:
        # inside the stable range of every segment on this bench)
        write_channel(conf, 2, (MAP_RAD * basis[pistons[0]]).astype(np.float32))
        loop.close_loop(zero=True)
        time.sleep(settle_s)
        maps = {"injected": model.phase_from_surface(basis[pistons[0]]),
                "correction": -model.phase_from_surface(loop.correction())}
    finally:
        zero_channel(conf, 2)
        loop.open_loop(zero=True)
        loop.close()
    per_segment = {}
    for row in pistons:
        pts = [p for p in points if p["mode"] == row and "skipped" not in p]
        lin = [p for p in pts if abs(p["amp"]) <= 0.5 and not p["tripped"]]
        x = np.array([p["amp"] for p in lin])
        y = np.array([p["mean"] for p in lin])
        stable = [p["amp"] for p in pts if p["stable"]]
        per_segment[str(row // 3 + 1)] = {
            "fraction": float(x @ y / (x @ x)) if len(x) else float("nan"),
            "under_correction": float(1 - (x @ y / (x @ x)) / frac) if len(x) else float("nan"),
            "stable_amplitudes": stable, "all_stable": len(stable) == len(pts)}
    return {"gain": gain, "leak": leak, "expected_fraction": frac, **calibration_fields(cal),
            "threshold": threshold, "dof_sensed": n_sensed, "dof_sensed_model": n_model,
            "dof_at_thresholds": {str(t): int(np.count_nonzero(rel >= t)) for t in (0.05, 0.1, 0.2, 0.3, 0.5)},
            "sv_relative": rel, "sv_relative_model": rel_model, "points": points, "per_segment": per_segment,
            "maps": {k: np.where(model.amplitude > 0, v, np.nan) for k, v in maps.items()}}


def plot(res: dict, path) -> None:
    """Piston correction vs injection, singular values with the threshold, injected vs corrected phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = {k: np.asarray(v, float) for k, v in (res.get("maps") or {}).items()}
    fig, ax = plt.subplots(1, 4 if maps else 2, figsize=(14 if maps else 7.5, 3.4))
    frac = res["expected_fraction"]
    ax[0].plot([-2, 2], [-2 * frac, 2 * frac], "--", color="grey", label=f"y = {frac:.3f} x")
    for seg in res["per_segment"]:
        pts = [p for p in res["points"] if p.get("segment") == int(seg)]
        ax[0].errorbar([p["amp"] for p in pts], [p["mean"] for p in pts], [p["std"] for p in pts],
                       fmt="o", ms=3, label=f"segment {seg} piston")
    ax[0].set_xlabel("injected, rad RMS")
    ax[0].set_ylabel("correction (sign flipped), rad RMS")
    ax[0].legend(fontsize=7)
    ax[0].grid(alpha=0.3)
    k = np.arange(1, len(res["sv_relative"]) + 1)
    ax[1].semilogy(k, res["sv_relative"], "o", label=f"loop's response ({res['calibration']})")
    ax[1].semilogy(k, np.maximum(res["sv_relative_model"], 1e-6), "x", label="model Jacobian")
    ax[1].axhline(res["threshold"], color="grey", ls="--", lw=0.8)
    ax[1].set_title(f"{res['dof_sensed']} of 11 DOF above {res['threshold']} s_max", fontsize=9)
    ax[1].set_xlabel("singular value #")
    ax[1].legend(fontsize=7)
    if maps:
        lim = np.nanmax(np.abs(maps["injected"]))
        for a, key in ((ax[2], "injected"), (ax[3], "correction")):
            im = a.imshow(maps[key], origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim)
            a.set_title(f"{key} (sign flipped)" if key == "correction" else f"injected: segment 1 piston, {MAP_RAD} rad",
                        fontsize=9)
            a.set_xticks([])
            a.set_yticks([])
        fig.colorbar(im, ax=ax[3], shrink=0.8, label="rad")
    fig.tight_layout()
    save_figure(fig, path, res)
    plt.close(fig)


def main(argv=None) -> int:
    """``rtc exp lwe --conf conf/lwe.yaml [--quick] [--threshold 0.1] [--calib ...]``."""
    from rtc import config

    ap = cli_parser("lwe", __doc__, quick="segment 1 only, 4 small amplitudes (tests)", conf="conf/lwe.yaml")
    ap.add_argument("--threshold", type=float, default=0.1, help="s/s_max above which a DOF counts as sensed")
    add_calib_option(ap)
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    if args.quick:
        res = run_lwe(conf, pistons=(0,), amplitudes=QUICK_AMPLITUDES, threshold=args.threshold, settle_s=0.4,
                      samples=10, sample_s=0.5, calib=args.calib)
    else:
        res = run_lwe(conf, threshold=args.threshold, calib=args.calib)
    publish(conf, "lwe", res, plot, [
        f"lwe: {res['dof_sensed']} of 11 DOF sensed (s/s_max >= {res['threshold']}; model {res['dof_sensed_model']})",
        *(f"  segment {seg} piston: fraction {m['fraction']:.3f} (under-correction {100 * m['under_correction']:.1f}%), "
          f"stable over the scan: {m['all_stable']}" for seg, m in res["per_segment"].items())])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
