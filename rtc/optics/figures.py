"""Figures and numbers of docs/model.md: ``python -m rtc.optics figures [--out docs/figures]``.

Writes model_pupil.png, model_principal_modes.png, model_frame.png, model_response.png and
model_singular_values.png, and prints the numbers quoted in docs/model.md as JSON (coupling,
linear range per Zernike, singular values of the Zernike and LWE responses, sampling study).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rtc.optics import detector, modes
from rtc.optics.response import linear_range, singular_values

__all__ = ["make_figures"]


def _pupil(model, ax) -> None:
    seg = np.where(model.amplitude > 0, model.segments, np.nan)
    d = model.meta["pupil_diameter_m"]
    ax.imshow(seg, origin="lower", cmap="Pastel1", extent=[-d / 2, d / 2, -d / 2, d / 2])
    ax.imshow(np.where(model.amplitude > 0, model.amplitude, np.nan), origin="lower", cmap="gray",
              alpha=0.35, extent=[-d / 2, d / 2, -d / 2, d / 2])
    x, y = modes.actuator_grid(model)
    ax.plot(x.ravel(), y.ravel(), ".", ms=1.2, color="k")
    for k in range(1, 5):
        yy, xx = np.nonzero(model.segments == k)
        n = model.pupil_samples
        ax.text((xx.mean() - (n - 1) / 2) * d / n, (yy.mean() - (n - 1) / 2) * d / n, str(k), fontsize=14,
                ha="center", va="center")
    ax.set_title("SCExAO pupil, segments 1-4, DM actuators")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def make_figures(model: Any, conf: Any, out: Path) -> dict:
    """Draw every figure into ``out`` and return the numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rtc.optics.kernel import CameraKernel

    out.mkdir(parents=True, exist_ok=True)
    numbers: dict[str, Any] = {"coupling_efficiency": model.coupling_efficiency, **model.meta}

    fig, ax = plt.subplots(figsize=(5.5, 5))
    _pupil(model, ax)
    fig.tight_layout()
    fig.savefig(out / "model_pupil.png", dpi=120)
    plt.close(fig)

    # principal modes: |U psi|^2 in the focal plane, and the flat focal field for scale
    ny, nx = model.meta["focal_shape"]
    q = model.meta["focal_q"]
    pm = (model.transfer @ model.lp_modes.astype(np.complex128)).reshape(-1, ny, nx)
    half = 4.0  # lambda/D shown each side
    c = nx // 2
    pm = pm[:, c - int(half * q):c + int(half * q), c - int(half * q):c + int(half * q)]
    psf = model.psf(np.zeros(model.dm_shape))
    hp, wp = psf.shape
    qp = conf.psfcam.pixels_per_lambda_over_d
    psf = psf[hp // 2 - int(half * qp):hp // 2 + int(half * qp), wp // 2 - int(half * qp):wp // 2 + int(half * qp)]
    fig, axes = plt.subplots(4, 5, figsize=(10, 8.4))
    for k, ax in enumerate(axes.ravel()):
        ax.set_xticks([])
        ax.set_yticks([])
        if k < pm.shape[0]:
            ax.imshow(np.abs(pm[k]) ** 2, origin="lower", cmap="magma", extent=[-half, half, -half, half])
            ax.set_title(f"port {k}", fontsize=9)
            ax.add_patch(plt.Circle((0, 0), model.meta["core_radius_um"] / model.meta["lambda_over_d_um"],
                                    fill=False, color="w", lw=0.6, ls="--"))
        else:
            ax.imshow(np.log10(psf + 1e-4), origin="lower", cmap="gray", extent=[-half, half, -half, half])
            ax.set_title("flat PSF (log)", fontsize=9)
    fig.suptitle(f"principal modes |U psi_LP|^2, +-{half:g} lambda/D; dashed: core "
                 f"(radius {model.meta['core_radius_um']:.1f} um at F/{model.meta['f_number']:g})")
    fig.tight_layout()
    fig.savefig(out / "model_principal_modes.png", dpi=110)
    plt.close(fig)

    kern = CameraKernel(model, conf)
    frame = np.empty(kern.shape, np.float32)
    kern.render(np.zeros(model.dm_shape, np.float32), frame)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    im = ax.imshow(frame, origin="lower", cmap="viridis")
    pos = detector.spot_positions(conf)
    for k, (r, c) in enumerate(pos):
        ax.text(c, r + 2.2, str(k), color="w", fontsize=7, ha="center")
    fig.colorbar(im, ax=ax, label="e- per pixel")
    ax.set_title(f"WFS frame, flat DM, {conf.optics.detector.flux_photons:.0e} photons, noise on")
    fig.tight_layout()
    fig.savefig(out / "model_frame.png", dpi=120)
    plt.close(fig)

    # response curves of Noll 2..7
    zern = modes.zernike(model, 10).astype(np.float64)
    amps = np.linspace(-2.5, 2.5, 101)
    p0 = model.ports(np.zeros(model.dm_shape))
    p0 /= p0.sum()
    fig, axes = plt.subplots(2, 3, figsize=(12, 7), sharex=True)
    ranges, strict = {}, {}
    for j in range(10):
        ranges[f"noll_{j + 2}"] = linear_range(model, zern[j])
        strict[f"noll_{j + 2}"] = linear_range(model, zern[j], kind="response")
    for j, ax in enumerate(axes.ravel()):
        jac = model.jacobian(zern[j][None])[:, 0]
        curves = np.array([model.ports(a * zern[j]) for a in amps])
        curves = curves / curves.sum(axis=1, keepdims=True) - p0
        top = np.argsort(np.abs(jac))[::-1][:4]
        for k in top:
            line, = ax.plot(amps, curves[:, k], lw=1.2, label=f"port {k}")
            ax.plot(amps, jac[k] * amps, ls=":", color=line.get_color(), lw=1)
        r = ranges[f"noll_{j + 2}"]
        ax.axvspan(-r, r, color="0.9", zorder=0)
        ax.axvspan(-strict[f"noll_{j + 2}"], strict[f"noll_{j + 2}"], color="0.8", zorder=0)
        ax.set_title(f"Noll {j + 2}: estimate within 10% to +-{r:.2f} rad", fontsize=10)
        ax.set_ylim(-0.08, 0.08)
        ax.legend(fontsize=7, loc="upper left")
    for ax in axes[1]:
        ax.set_xlabel("mode amplitude [rad RMS]")
    for ax in axes[:, 0]:
        ax.set_ylabel("normalised flux - flat")
    fig.suptitle("port response (solid) and its linear model (dotted); light grey: range where the\n"
                 "single-mode linear estimate is within 10%; dark grey: where every port is within 10% of linear")
    fig.tight_layout()
    fig.savefig(out / "model_response.png", dpi=110)
    plt.close(fig)
    numbers["linear_range_rad_estimate"] = ranges
    numbers["linear_range_rad_response"] = strict

    sz = singular_values(model, modes.zernike(model, 20))
    sl = singular_values(model, modes.lwe(model))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(np.arange(1, sz.size + 1), sz / sz[0], "o-", label="20 Zernikes (Noll 2-21)")
    ax.semilogy(np.arange(1, sl.size + 1), sl / sl[0], "s-", label="12 LWE modes")
    ax.axhline(0.1, color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("singular value index")
    ax.set_ylabel("s / s_max")
    ax.set_ylim(1e-8, 2)
    ax.legend()
    ax.set_title("singular values of the normalised-flux response")
    fig.tight_layout()
    fig.savefig(out / "model_singular_values.png", dpi=120)
    plt.close(fig)
    numbers["zernike20_singular_values"] = (sz / sz[0]).round(4).tolist()
    numbers["lwe_singular_values"] = (sl / sl[0]).round(6).tolist()
    for t in (0.1, 0.05, 0.01):
        numbers[f"sensed_above_{t:g}"] = {"zernike20": int(np.sum(sz > t * sz[0])), "lwe": int(np.sum(sl > t * sl[0]))}
    return numbers


def main(conf_path: str | None, out: str) -> int:
    """Build or load the model of the conf, draw the figures, print the numbers."""
    from rtc import config
    from rtc.optics import load_model

    conf = config.load(conf_path)
    numbers = make_figures(load_model(conf, build=True), conf, Path(out))
    print(json.dumps(numbers, indent=1, default=float))
    return 0
