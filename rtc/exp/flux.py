"""Light and noise: closed-loop residual against the photon flux, beside the noise-propagation model.

For each flux (photons per frame into the lantern, all ports, flat wavefront; 1e2..1e6) the loop's
chain runs in one process (`rtc.optics.simloop`: camsim's kernel with photon, read and dark noise,
wfsproc's photometry, the Tikhonov cmat of the chain's own noiseless push-pull response, the leaky
integrator, 3 frames of delay) on a static aberration of ``--inject`` rad of each controlled
Zernike. Measured over the last frames: the residual RMS (sum over modes of the mean residual^2 +
its variance) and its noise part (the variance). Model: the signal noise covariance C_s measured on
open-loop frames at a flat DM (and predicted from photon + read + dark noise through the masks and
the normalisation), propagated as trace(R C_s R^T) * noise_gain(g, l, delay). The limiting flux is
the lowest at which the loop still corrects (closed-loop residual below half the injected RMS and
no watchdog trip); its stellar magnitude follows from the photon rate of a zero-magnitude star in
the band, the telescope's area and the throughput to the lantern (options, with their sources).
"""

from __future__ import annotations

import numpy as np

from rtc.exp.common import cli_parser, close_figure, publish

__all__ = ["run_flux", "signal_noise_model", "magnitude_of", "H_ZERO_PHOTONS"]

# H band zero point (2MASS, Cohen et al. 2003): F_lambda = 1.133e-13 W cm^-2 um^-1 at 1.662 um; at
# 1.55 um one photon is hc / lambda = 1.282e-19 J, so 1.133e-9 W m^-2 um^-1 / 1.282e-19 J:
H_ZERO_PHOTONS = 8.84e9  # photons s^-1 m^-2 um^-1 of a zero-magnitude star, taken flat over the filter


def magnitude_of(photons_per_frame: float, frame_s: float, band_um: float, area_m2: float, throughput: float) -> float:
    """Stellar magnitude giving ``photons_per_frame`` at the lantern."""
    zero = H_ZERO_PHOTONS * band_um * area_m2 * throughput * frame_s
    return float(-2.5 * np.log10(photons_per_frame / zero))


def signal_noise_model(chain, flux: float) -> np.ndarray:
    """Predicted covariance of wfssig at a flat DM: per-pixel variance (photons + dark + read^2)
    through the masks, then the normalisation s = N / sum N linearised (C = P C_N P^T / T^2)."""
    from rtc.optics import spot_masks

    det = chain.conf.optics.detector
    masks = spot_masks(chain.conf).astype(np.float64).reshape(chain.nsig, -1)
    chain.mean_signal(np.zeros(chain.modes.shape[1:], np.float32), 1, noise=False)
    cam = chain.cam
    n = np.asarray(cam.port_flux if hasattr(cam, "port_flux") else cam.spot_flux, dtype=np.float64)
    lam = np.asarray(cam.camera.lam, dtype=np.float64).ravel()  # expected e- per pixel of the last frame
    var_px = lam + det.read_noise_e ** 2
    c_n = (masks * var_px[None, :]) @ masks.T
    total = n.sum()
    f = n / total
    p = np.eye(chain.nsig) - f[:, None] * np.ones((1, chain.nsig))
    return p @ c_n @ p.T / total ** 2


def run_flux(conf_path=None, fluxes=None, inject: float = 0.3, frames: int = 300, record: int = 150,
             noise_frames: int = 300, area_m2: float = 45.0, throughput: float = 0.1, seed_offset: int = 0) -> dict:
    """The scan over the flux; returns the points and the limiting flux."""
    from rtc import optics
    from rtc.control.cmat import tikhonov_pinv
    from rtc.optics import simloop

    fluxes = list(fluxes) if fluxes is not None else [float(f) for f in np.logspace(2, 6, 9)]
    base = simloop.derived_conf(conf_path)
    model = optics.load_model(base, build=True)
    n = base.control.nmodes
    z = optics.modes.zernike(model, n)
    gain, leak = base.control.gain, base.control.leak
    ng = simloop.noise_gain(gain, leak)
    # the calibration (at the conf's own flux, noiseless push-pull): the loop's cmat, whatever the flux
    cal = simloop.Chain(base, optics.CameraKernel(model, base), z)
    cmat = tikhonov_pinv(cal.response(), base.control.regularisation)
    inj = inject * z.sum(axis=0)
    inj_rms = inject * np.sqrt(n)
    points = []
    for flux in fluxes:
        conf = simloop.derived_conf(conf_path, **{"detector.flux_photons": float(flux)})
        chain = simloop.Chain(conf, optics.CameraKernel(model, conf), z)
        sigs = np.array([chain.signal(np.zeros(model.dm_shape, np.float32)).copy() for _ in range(noise_frames)])
        c_meas = np.cov(sigs.T)
        c_model = signal_noise_model(chain, flux)
        out = chain.run(inj.astype(np.float32), simloop.linear_reconstructor(cmat), frames, gain, leak,
                        divergence_rad=base.control.divergence_rad, record=record)
        res = inject + out["cmd"]  # residual per mode (the injection is inject on each mode)
        mean2 = float(np.sum(res.mean(0) ** 2))
        var = float(np.sum(res.var(0)))
        pred_var = float(np.trace(cmat @ c_model @ cmat.T)) * ng
        meas_prop = float(np.trace(cmat @ c_meas @ cmat.T)) * ng
        corrects = (not out["tripped"]) and np.sqrt(mean2 + var) < 0.5 * inj_rms
        points.append({"flux": flux, "tripped": out["tripped"], "residual_rad": float(np.sqrt(mean2 + var)),
                       "noise_rad": float(np.sqrt(var)), "static_rad": float(np.sqrt(mean2)),
                       "model_noise_rad": float(np.sqrt(pred_var)), "measured_cs_noise_rad": float(np.sqrt(meas_prop)),
                       "signal_var_measured": float(np.trace(c_meas)), "signal_var_model": float(np.trace(c_model)),
                       "corrects": bool(corrects)})
        p = points[-1]
        print(f"flux {flux:9.3g} ph/frame: residual {p['residual_rad']:.4f} rad (noise {p['noise_rad']:.4f}, model "
              f"{p['model_noise_rad']:.4f}); wfssig variance measured/model "
              f"{p['signal_var_measured'] / p['signal_var_model']:.3f}{'' if corrects else '  (does not correct)'}",
              flush=True)
    ok = [p["flux"] for p in points if p["corrects"]]
    limit = min(ok) if ok else None
    frame_s = 1.0 / base.loop.rate_hz
    band_um = float(max(base.optics.band_um) - min(base.optics.band_um)) + 0.02 if len(base.optics.band_um) > 1 else 0.1
    res = {"inject_rad_per_mode": inject, "injected_rms_rad": inj_rms, "gain": gain, "leak": leak, "noise_gain": ng,
           "points": points, "limiting_flux": limit, "frame_s": frame_s, "area_m2": area_m2, "throughput": throughput,
           "band_um": band_um, "zero_mag_photons_per_s_m2_um": H_ZERO_PHOTONS,
           "limiting_magnitude_H": magnitude_of(limit, frame_s, band_um, area_m2, throughput) if limit else None}
    return res


def plot(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = res["points"]
    f = np.array([p["flux"] for p in pts])
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.loglog(f, [p["residual_rad"] for p in pts], "o-", label="closed-loop residual")
    ax.loglog(f, [p["noise_rad"] for p in pts], "s-", label="its noise part (measured)")
    ax.loglog(f, [p["model_noise_rad"] for p in pts], "--", label="noise propagation model")
    ax.axhline(0.5 * res["injected_rms_rad"], color="grey", ls=":", label="half the injected RMS")
    if res["limiting_flux"]:
        ax.axvline(res["limiting_flux"], color="C3", ls=":",
                   label=f"limit {res['limiting_flux']:.3g} ph/frame (H = {res['limiting_magnitude_H']:.1f})")
    ax.set_xlabel("photons per frame into the lantern")
    ax.set_ylabel("rad RMS (sum over modes)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    close_figure(fig, path)


def main(argv=None) -> int:
    """``rtc exp flux --conf FILE [--quick] [--throughput T] [--area M2]``."""
    from rtc import config

    ap = cli_parser("flux", __doc__, quick="3 fluxes, short runs (tests)")
    ap.add_argument("--inject", type=float, default=0.3, help="rad of each controlled Zernike (static)")
    ap.add_argument("--throughput", type=float, default=0.1,
                    help="sky to lantern, before coupling (assumption: telescope + AO188 + SCExAO + the 90%% split; "
                         "the paper gives none)")
    ap.add_argument("--area", type=float, default=45.0, help="m^2, Subaru's collecting area less the obstruction")
    args = ap.parse_args(argv)
    kw = {"fluxes": [1e2, 1e4, 1e6], "frames": 200, "record": 100, "noise_frames": 200} if args.quick else {}
    res = run_flux(args.conf, inject=args.inject, throughput=args.throughput, area_m2=args.area, **kw)
    lim = res["limiting_flux"]
    publish(config.load(args.conf), "flux", res, plot,
            [f"limiting flux: {lim} photons/frame" + (f" = H {res['limiting_magnitude_H']:.1f} at throughput "
                                                      f"{args.throughput}" if lim else "")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
