"""Broadband light and spectral dispersion: what the band does to the sensor, and what K channels recover.

Three parts, all on the model (`rtc.optics.broadband`) and the loop's chain in one process
(`rtc.optics.simloop` with the band camera `rtc.optics.bandkernel.BandCamera`, noise on):

1. static scan, monochromatic against the conf's band: correction fraction (|x| <= 0.4 rad) and
   stable range of Noll 2..6 (points every 0.4 rad to +-2, the static scan's criterion);
2. modes sensed (singular values >= 0.1 of the largest) of 20 Zernikes and of the 12 LWE modes,
   against the lantern's dispersion length L and the spectral channels K (model Jacobian);
3. more modes than ports: the loop controls ``--modes`` Zernikes (24 by default, > 19 ports) on a
   seeded static aberration; against K, the modes the chain senses and the residual after the
   loop settles, per mode (a mode is corrected when its residual is below 0.2 of its injection).
"""

from __future__ import annotations

import numpy as np

from rtc.exp.common import cli_parser, close_figure, publish

__all__ = ["run_band", "dispersed_conf"]

SCAN = (-2.0, -1.6, -1.2, -0.8, -0.4, 0.4, 0.8, 1.2, 1.6, 2.0)


def dispersed_conf(conf_path, channels: int, **more):
    """The conf with ``channels`` spectral channels and a detector window that holds the spectra."""
    from rtc.optics import simloop

    if channels == 1:
        return simloop.derived_conf(conf_path, **more)
    return simloop.derived_conf(conf_path, **{"detector.spectral_channels": channels,
                                              "detector.spot_pitch_px": 3.0 * channels + 3.0,
                                              "detector.shape": [16 * channels + 40, 20 * channels + 40], **more})


def _scan(chain, gain, leak, frames, amps, stroke):
    from rtc.exp.alignment import _stable_range
    from rtc.optics import simloop

    cmat = simloop.tikhonov(chain)
    lin = lambda: simloop.linear_reconstructor(cmat)  # noqa: E731
    out = {}
    for i in range(chain.modes.shape[0]):
        pts = [simloop.static_point(chain, lin, i, float(a), gain, leak, frames, stroke_um=stroke) for a in amps]
        lin_pts = [p for p in pts if abs(p["amp"]) <= 0.4 and "skipped" not in p]
        x = np.array([p["amp"] for p in lin_pts])
        y = np.array([p["correction"] for p in lin_pts])
        out[str(i + 2)] = {"stable_range_rad": _stable_range(pts), "fraction": float(x @ y / (x @ x))}
    return out


def run_band(conf_path=None, lengths=(0.0, 3.0, 10.0, 30.0), channels=(1, 2, 3, 5), modes: int = 24,
             frames: int = 150, settle: int = 400, amps=SCAN, inject_rad: float = 0.05) -> dict:
    from rtc import optics
    from rtc.control.cmat import tikhonov_pinv
    from rtc.optics import broadband, simloop
    from rtc.optics.bandkernel import BandCamera

    base = simloop.derived_conf(conf_path)
    mono = optics.load_model(base, build=True)
    band = broadband.load_band(base, build=True, mono=mono)
    z5 = optics.modes.zernike(mono, 5)
    g, leak, stroke = base.control.gain, base.control.leak, base.optics.dm.stroke_um
    res = {"band_um": list(band.wavelengths_um), "weights": list(band.weights),
           "dispersion_length_mm": band.length_mm, "guided_per_band": band.meta["guided"]}

    # 1. static scan, monochromatic vs the band
    mono_conf = simloop.derived_conf(conf_path, band_um=[base.optics.wavelength_um], band_weights=[1.0])
    mono_band = broadband.load_band(mono_conf, build=True, mono=mono)
    res["static"] = {}
    for name, bm, c in (("monochromatic", mono_band, mono_conf), ("band", band, base)):
        chain = simloop.Chain(c, BandCamera(bm, c), z5)
        res["static"][name] = _scan(chain, g, leak, frames, amps, stroke)
        print(f"static, {name}: " + ", ".join(f"Z{k} {m['stable_range_rad']} f={m['fraction']:.3f}"
                                             for k, m in res["static"][name].items()), flush=True)

    # 2. sensed modes against L and K
    z20, lwe = optics.modes.zernike(mono, 20), optics.modes.lwe(mono)
    res["sensed"] = []
    for length in lengths:
        c = simloop.derived_conf(conf_path, **{"lantern.dispersion_length_mm": float(length)})
        bm = broadband.load_band(c, build=True, mono=mono)
        for k in channels:
            counts = {}
            for name, m in (("zernike20", z20), ("lwe12", lwe)):
                s = np.linalg.svd(bm.jacobian(m, channels=k), compute_uv=False)
                counts[name] = int(np.sum(s >= 0.1 * s[0]))
            res["sensed"].append({"length_mm": float(length), "channels": k, **counts})
            print(f"L {length:5.1f} mm, K {k}: sensed {counts['zernike20']}/20 Zernikes, {counts['lwe12']}/11 LWE",
                  flush=True)
    for m, s in (("zernike20", z20), ("lwe12", lwe)):
        sv = np.linalg.svd(mono.jacobian(s), compute_uv=False)
        res[f"mono_{m}"] = int(np.sum(sv >= 0.1 * sv[0]))

    # 3. more modes than ports: closed loop on `modes` Zernikes against K
    zm = optics.modes.zernike(mono, modes)
    rng = np.random.default_rng(np.random.SeedSequence([base.loop.seed, 0xD15]))
    coeffs = inject_rad * rng.choice([-1.0, 1.0], modes)
    inject = np.tensordot(coeffs, zm, axes=1).astype(np.float32)
    res["many_modes"] = {"modes": modes, "inject_rad": coeffs.tolist(), "points": []}
    for k in channels:
        c = dispersed_conf(conf_path, k)
        chain = simloop.Chain(c, BandCamera(band, c), zm)
        resp = chain.response()
        s = np.linalg.svd(resp, compute_uv=False)
        cmat = tikhonov_pinv(resp, c.control.regularisation)
        out = chain.run(inject, simloop.linear_reconstructor(cmat), settle, g, leak, record=100)
        resid = coeffs + out["cmd"].mean(0)
        frac = np.abs(resid) / np.abs(coeffs)
        p = {"channels": k, "signals": chain.nsig, "sensed": int(np.sum(s >= 0.1 * s[0])),
             "corrected": int(np.sum(frac < 0.2)), "residual_fraction_rms": float(np.linalg.norm(resid) /
                                                                                 np.linalg.norm(coeffs)),
             "per_mode_fraction": frac.tolist(), "tripped": out["tripped"]}
        res["many_modes"]["points"].append(p)
        print(f"{modes} modes, K {k} ({chain.nsig} signals): sensed {p['sensed']}, corrected {p['corrected']}, "
              f"residual {p['residual_fraction_rms']:.3f} of the injection", flush=True)
    return res


def plot(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    for j, (name, st) in enumerate(res["static"].items()):
        noll = [int(k) for k in st]
        lo = [st[k]["stable_range_rad"][0] for k in st]
        hi = [st[k]["stable_range_rad"][1] for k in st]
        x = np.array(noll) + (j - 0.5) * 0.25
        ax.bar(x, np.array(hi) - np.array(lo), bottom=lo, width=0.25, label=name)
    ax.set_xlabel("Noll")
    ax.set_ylabel("stable range, rad RMS")
    ax.set_title("static scan (linear reconstructor)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    for length in sorted({p["length_mm"] for p in res["sensed"]}):
        pts = [p for p in res["sensed"] if p["length_mm"] == length]
        ax.plot([p["channels"] for p in pts], [p["zernike20"] for p in pts], "o-", label=f"Zernikes, L {length:g} mm")
        ax.plot([p["channels"] for p in pts], [p["lwe12"] for p in pts], "x--", label=f"LWE, L {length:g} mm")
    ax.axhline(res["mono_zernike20"], color="grey", ls=":", label="monochromatic, Zernikes")
    ax.set_xlabel("spectral channels K")
    ax.set_ylabel("modes sensed (s >= 0.1 s_max)")
    ax.legend(fontsize=6)
    ax = axes[2]
    mm = res["many_modes"]
    for p in mm["points"]:
        ax.semilogy(np.arange(2, 2 + mm["modes"]), p["per_mode_fraction"], "o-", ms=3,
                    label=f"K {p['channels']}: {p['corrected']} corrected")
    ax.axhline(0.2, color="grey", ls=":")
    ax.set_xlabel("Noll")
    ax.set_ylabel("residual / injected, per mode")
    ax.set_title(f"{mm['modes']} Zernikes controlled, 19 ports", fontsize=9)
    ax.legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    close_figure(fig, path)


def main(argv=None) -> int:
    """``rtc exp band --conf FILE [--quick] [--modes N]``."""
    from rtc import config

    ap = cli_parser("band", __doc__, quick="few points (tests)")
    ap.add_argument("--modes", type=int, default=24, help="Zernikes the loop controls in part 3")
    args = ap.parse_args(argv)
    kw = {"lengths": (10.0,), "channels": (1, 5), "frames": 100, "settle": 200, "amps": (-0.4, 0.4, 1.2)} \
        if args.quick else {}
    res = run_band(args.conf, modes=args.modes, **kw)
    publish(config.load(args.conf), "band", res, plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
