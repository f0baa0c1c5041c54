"""The ports figure: the averaged camera frame, every port's footprint outlined and numbered, bad pixels marked.

``python -m rtc.calib.portfig CALIB_DIR/ports.fits OUT.png`` draws it from a ports.fits
(`rtc calib ports` draws it at ``{run_dir}/ports.png`` after each measurement).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rtc.calib.ports import FOOTPRINT_SIGMAS, PortMap

__all__ = ["draw_ports", "main"]


def draw_ports(pm: PortMap, mean: np.ndarray, path: str | Path, title: str = "") -> Path:
    """Write the figure to `path` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    h, w = pm.shape
    fig, ax = plt.subplots(figsize=(min(12.0, 3.0 + w / 8), min(10.0, 2.0 + h / 8)))
    img = np.asarray(mean, np.float64) - pm.background
    vmax = float(np.percentile(img[~pm.bad], 99.9)) if (~pm.bad).any() else 1.0
    shown = np.where(pm.bad, np.nan, img)
    im = ax.imshow(shown, origin="lower", cmap="magma", vmin=0.0, vmax=max(vmax, 1e-9), interpolation="nearest")
    fig.colorbar(im, ax=ax, label="ADU above the background")
    for i, ((r, c), s) in enumerate(zip(pm.positions, pm.sigmas)):
        ax.add_patch(Circle((c, r), FOOTPRINT_SIGMAS * s, fill=False, color="cyan", lw=1.0))
        ax.text(c + FOOTPRINT_SIGMAS * s * 0.75, r + FOOTPRINT_SIGMAS * s * 0.75, str(i), color="white", fontsize=8)
    br = np.argwhere(pm.bad)
    if len(br):
        ax.plot(br[:, 1], br[:, 0], "x", color="lime", ms=6, mew=1.5, label=f"{len(br)} bad pixels")
        ax.legend(loc="upper right", fontsize=8)
    r0, c0, nr, nc = pm.roi
    if (nr, nc) != (h, w):
        ax.add_patch(Rectangle((c0 - 0.5, r0 - 0.5), nc, nr, fill=False, color="white", ls="--", lw=0.8))
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")
    res = f", layout residual {pm.layout_residual_px:.2f} px RMS" if pm.layout_residual_px is not None else ""
    ax.set_title(title or f"{pm.nports} ports, footprints of {FOOTPRINT_SIGMAS:g} sigma{res}", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    from rtc.calib.portmap import read_ports

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ports", help="a ports.fits")
    p.add_argument("out", help="the PNG to write")
    a = p.parse_args(argv)
    pm, mean, _ = read_ports(a.ports)
    print(draw_ports(pm, mean, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
