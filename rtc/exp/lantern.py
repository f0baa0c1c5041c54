"""The realistic lantern against the ideal unitary: what a physical 19-core taper changes in the sensor.

On the model and the loop's chain in one process (`rtc.optics.simloop`, the camera kernel camsim runs,
noise on), for the ideal lantern (Haar unitary, the conf's) and the realistic one
(``optics.lantern.model: realistic``, `rtc.optics.taper`) at several taper lengths:

1. the transfer's singular values (1 for a unitary; below 1: mode-dependent loss) and the flat
   coupling efficiency;
2. the modes sensed (singular values of the normalised-flux response >= 0.1 of the largest) of 20
   Zernikes and of the 12 LWE modes (11 degrees of freedom);
3. the static correction of Noll 2..6 (loop on 5 Zernikes, points at +-0.2, +-0.4 rad): the correction
   fraction (expected g / (1 - l + g) = 0.952) and the cross-talk into the pair mode (tilt <-> tip,
   astigmatism 5 <-> 6) and into any other mode;
4. the static correction of the four segment pistons (loop on the 12 LWE modes, +-0.5 rad), of their
   differential part (the global piston is invisible to any sensor and is no aberration).

The taper's stations are solved once (minutes, cached); other lengths only re-integrate them.
"""

from __future__ import annotations

import numpy as np

from rtc.exp.common import cli_parser, close_figure, publish

__all__ = ["run_lantern", "plot", "main"]

PAIRS = {2: 3, 3: 2, 5: 6, 6: 5}
SEGMENT_PISTONS = (0, 3, 6, 9)  # rtc.optics.modes.lwe: (P, x, y) per segment


def _fit(x: np.ndarray, y: np.ndarray) -> float:
    return float(x @ y / (x @ x))


def _case(conf, frames: int, amps, piston_amps) -> dict:
    from rtc import optics
    from rtc.optics import simloop

    model = optics.load_model(conf, build=True)
    sv_t = np.linalg.svd(model.transfer, compute_uv=False)
    out = {"transfer_singular_values": sv_t.tolist(), "coupling": model.coupling_efficiency}
    z20, lwe = optics.modes.zernike(model, 20), optics.modes.lwe(model)
    for name, m in (("zernike20", z20), ("lwe12", lwe)):
        s = np.linalg.svd(model.jacobian(m), compute_uv=False)
        out[f"{name}_singular_values"] = (s / s[0]).tolist()
        out[f"{name}_sensed"] = int(np.sum(s >= 0.1 * s[0]))
    g, leak, reg = conf.control.gain, conf.control.leak, conf.control.regularisation
    z5 = optics.modes.zernike(model, 5)
    chain = simloop.Chain(conf, optics.CameraKernel(model, conf), z5)
    cmat = simloop.tikhonov(chain, reg)
    zern = {}
    for i in range(5):
        pts = [simloop.static_point(chain, lambda: simloop.linear_reconstructor(cmat), i, float(a), g, leak, frames)
               for a in amps]
        x = np.array([p["amp"] for p in pts])
        ys = np.array([p["all"] for p in pts])  # (points, 5)
        noll = i + 2
        others = [j for j in range(5) if j != i]
        zern[str(noll)] = {"fraction": _fit(x, ys[:, i]), "stable": all(p["stable"] for p in pts),
                           "crosstalk_max": float(max(abs(_fit(x, ys[:, j])) for j in others))}
        if noll in PAIRS:
            zern[str(noll)]["crosstalk_into"] = PAIRS[noll]
            zern[str(noll)]["crosstalk"] = _fit(x, ys[:, PAIRS[noll] - 2])
    out["zernike_static"] = zern
    chain = simloop.Chain(conf, optics.CameraKernel(model, conf), lwe)
    cmat = simloop.tikhonov(chain, reg)
    seg = {}
    n = np.zeros(12)
    n[list(SEGMENT_PISTONS)] = [1.0 / np.abs(lwe[i]).max() for i in SEGMENT_PISTONS]
    dpart = np.eye(12) - np.outer(n, n) / (n @ n)
    for i in SEGMENT_PISTONS:
        pts = [simloop.static_point(chain, lambda: simloop.linear_reconstructor(cmat), i, a, g, leak, frames)
               for a in piston_amps]
        # the global piston is invisible and no aberration: the fraction is that of the injection's part d
        # orthogonal to it, in the LWE coefficients (global piston: n_i = 1 / (segment i's piston height))
        y = np.array([np.array(p["all"]) @ dpart[i] / (dpart[i] @ dpart[i]) for p in pts])
        seg[f"P{i // 3 + 1}"] = _fit(np.array([p["amp"] for p in pts]), y)
    out["segment_piston_fraction"] = seg
    return out


def run_lantern(conf_path=None, lengths=(5.0, 20.0, 80.0), frames: int = 150, amps=(-0.4, -0.2, 0.2, 0.4),
                piston_amps=(-0.5, 0.5)) -> dict:
    from rtc.optics import simloop, taper

    base = simloop.derived_conf(conf_path)
    g, leak = base.control.gain, base.control.leak
    res = {"expected_fraction": g / (1 - leak + g), "cases": {}}
    res["cases"]["ideal"] = _case(simloop.derived_conf(conf_path, **{"lantern.model": "ideal"}), frames, amps,
                                    piston_amps)
    for length in lengths:
        c = simloop.derived_conf(conf_path, **{"lantern.model": "realistic", "lantern.taper.length_mm": float(length)})
        if "taper" not in res:
            st, meta = taper.load_stations(c, log=lambda m: print(m, flush=True))
            geom = taper.TaperGeometry(c)
            res["taper"] = {k: meta[k] for k in ("build_s", "cells_per_class", "stations", "modes_per_class",
                                                 "worst_match", "entrance_power", "core_v", "cladding_radius_um")}
            res["taper"].update(scales=st["scales"].tolist(), neff_minus_nclad=(st["beta"] / geom.k - geom.n_clad).tolist(),
                                jacket_minus_nclad=geom.n_jacket - geom.n_clad)
        res["cases"][f"realistic, L = {length:g} mm"] = _case(c, frames, amps, piston_amps)
    for name, case in res["cases"].items():
        z = case["zernike_static"]
        print(f"{name}: transfer s_min {min(case['transfer_singular_values']):.3f}, coupling {case['coupling']:.3f}, "
              f"sensed {case['zernike20_sensed']}/20 Zernikes, {case['lwe12_sensed']}/11 LWE; fraction "
              + " ".join(f"Z{k} {m['fraction']:.3f}" for k, m in z.items())
              + f"; cross-talk Z5->Z6 {z['5']['crosstalk']:+.3f}, Z6->Z5 {z['6']['crosstalk']:+.3f}, "
              f"Z2->Z3 {z['2']['crosstalk']:+.3f}; segment pistons "
              + " ".join(f"{k} {v:.3f}" for k, v in case["segment_piston_fraction"].items()), flush=True)
    return res


def plot(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = res["cases"]
    fig, axes = plt.subplots(1, 5, figsize=(20, 3.8))
    if "taper" in res:
        ax = axes[4]
        neff = np.array(res["taper"]["neff_minus_nclad"]) * 1e4  # (class, station, mode)
        labels = ("even-even", "odd x", "odd y", "odd-odd")
        for c in range(neff.shape[0]):
            for j in range(neff.shape[2]):
                ax.plot(res["taper"]["scales"], neff[c, :, j], color=f"C{c}", lw=0.8,
                        label=labels[c] if j == 0 else None)
        ax.axhline(res["taper"]["jacket_minus_nclad"] * 1e4, color="grey", ls=":", lw=0.8)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_xscale("log")
        ax.set_xlabel("taper scale s (1: single-mode end)")
        ax.set_ylabel("n_eff - n_clad, 1e-4")
        ax.set_title("local modes along the taper (dotted: jacket)", fontsize=9)
    axes = axes[:4]
    for name, c in cases.items():
        style = "k:" if name == "ideal" else "o-"
        axes[0].plot(np.arange(1, 20), c["transfer_singular_values"], style, ms=3, label=name)
        axes[1].semilogy(np.arange(1, 13), np.maximum(c["lwe12_singular_values"], 1e-6), style, ms=3,
                         label=f"{name}: {c['lwe12_sensed']}/11")
    axes[0].set_xlabel("index")
    axes[0].set_ylabel("singular value of the transfer T")
    axes[0].set_title("lantern transfer (1: lossless)", fontsize=9)
    axes[1].axhline(0.1, color="grey", ls=":")
    axes[1].set_xlabel("index")
    axes[1].set_ylabel("s / s_max")
    axes[1].set_title("LWE response (sensed: s >= 0.1 s_max)", fontsize=9)
    names = list(cases)
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        z = cases[name]["zernike_static"]
        noll = [int(k) for k in z]
        axes[2].bar(np.array(noll) + (j - len(names) / 2 + 0.5) * width, [z[k]["fraction"] for k in z], width,
                    label=name)
        seg = cases[name]["segment_piston_fraction"]
        axes[3].bar(np.arange(4) + (j - len(names) / 2 + 0.5) * width, list(seg.values()), width, label=name)
        axes[3].set_xticks(np.arange(4), list(seg))
    for ax in axes[2:]:
        ax.axhline(res["expected_fraction"], color="grey", ls="--", lw=0.8)
        ax.set_ylim(0.0, 1.1)
        ax.set_ylabel("correction fraction")
    axes[2].set_xlabel("Noll")
    axes[2].set_title("static correction, Zernikes (dashed: g/(1-l+g))", fontsize=9)
    axes[3].set_title("static correction, segment pistons", fontsize=9)
    for ax in fig.axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    close_figure(fig, path)


def main(argv=None) -> int:
    """``rtc exp lantern --conf FILE [--lengths MM ...] [--quick]``."""
    from rtc import config

    ap = cli_parser("lantern", __doc__, quick="few frames and points (tests)")
    ap.add_argument("--lengths", type=float, nargs="+", default=[5.0, 20.0, 80.0], help="taper lengths, mm")
    args = ap.parse_args(argv)
    kw = {"frames": 40, "amps": (0.3,), "piston_amps": (0.5,)} if args.quick else {}
    res = run_lantern(args.conf, lengths=tuple(args.lengths), **kw)
    publish(config.load(args.conf), "lantern", res, plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
