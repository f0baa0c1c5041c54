"""The calibration page's figures, measured on a private loop (docs/calibration.md).

``python -m rtc.calib.report [--out docs/figures] [--hadamard]`` starts a private loop on the
paper's control set-up (20 Zernikes, 12 SVD control modes), runs the full measured calibration
(dark, reference, response matrix, control matrix) with the conf's settings and times it; then
measures the LWE response matrix (12 modes) on the same loop, and with ``--hadamard`` the
Hadamard (zonal) one. It writes ``calib_sv.png`` (singular values of the measured 20-Zernike and
LWE matrices, with the synthetic ones for comparison) and ``calib.json`` (times, frames, counts).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

__all__ = ["main"]


def _conf_variant(conf, tmp: Path, name: str, control: dict):
    """The same loop (name, DM, streams) with another control section: to measure another basis."""
    from rtc import config

    data = conf.to_dict()
    data.pop("path", None)
    data["control"].update(control)
    path = tmp / f"{conf.loop.name}_{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def _free_dm() -> int:
    """A DM index no stream in /dev/shm uses (other loops may run on this machine)."""
    import streams

    used = {i.name[2:4] for i in streams.list_streams() if i.name.startswith("dm")}
    return next(k for k in range(99, 0, -1) if f"{k:02d}" not in used)


def _frames(conf) -> int:
    from rtc.params import StatusBlock

    return StatusBlock.open(conf.loop.name, "camsim").snapshot()["loop_count"]


def _timed(conf, fn, *args, **kw):
    """Run a step; its wall time and camera frames, and those of its acquisition alone (meta)."""
    f0, t0 = _frames(conf), time.monotonic()
    out = fn(*args, **kw)
    t = {"seconds": time.monotonic() - t0, "frames": _frames(conf) - f0}
    if "frames" in out.meta:
        t.update(acq_seconds=out.meta["seconds"], acq_frames=out.meta["frames"])
    return out, t


def run(tmp: Path, hadamard: bool = False) -> dict:
    """Measure everything on a private loop; return the figures (and the singular values)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    from looptools import make_conf, running_loop

    from rtc import optics
    from rtc.calib import measured
    from rtc.calib.acquire import Settings

    conf = make_conf(tmp, "calrep", {"control.nmodes": 20, "control.svd_modes": 12, "loop.dm_index": _free_dm()})
    res: dict = {"rate_hz": conf.loop.rate_hz, "calibration": conf.calibration.to_dict()}
    with running_loop(tmp, conf=conf, procs=("dmcomb", "camsim", "wfsproc", "mvm", "ctrl")):
        model = optics.load_model(conf)
        st = Settings.from_conf(conf)
        steps = {}
        _, steps["dark"] = _timed(conf, measured.run_dark, conf)
        _, steps["ref"] = _timed(conf, measured.run_ref, conf)
        rm_z, steps["rm"] = _timed(conf, measured.run_rm, conf, st, model=model, quiet=True)
        cm_z, steps["cm"] = _timed(conf, measured.run_cm, conf, model=model)
        res["zernike20"] = {"steps": steps, "sv": rm_z.sv.tolist(), "kept": int(cm_z.cmat.shape[0]),
                            "sv_synthetic": np.linalg.svd(model.jacobian(measured.basis_modes(conf, model)),
                                                          compute_uv=False).tolist()}
        variants = [("lwe", {"basis": "lwe", "nmodes": 12, "svd_modes": 0})]
        if hadamard:
            variants.append(("hadamard", {"basis": "hadamard", "nmodes": 20, "svd_modes": 0}))
        for name, control in variants:
            vc = _conf_variant(conf, tmp, name, control)
            rm, t = _timed(conf, measured.run_rm, vc, st, folder=tmp / name, model=model, quiet=True)
            res[name] = {"steps": {"rm": t}, "sv": rm.sv.tolist(),
                         "sv_synthetic": np.linalg.svd(model.jacobian(measured.basis_modes(vc, model)),
                                                       compute_uv=False).tolist()}
    for key in ("zernike20", "lwe", "hadamard"):
        if key in res:
            sv = np.asarray(res[key]["sv"])
            res[key]["above_0.1"] = int((sv >= 0.1 * sv[0]).sum())
            res[key]["above_0.05"] = int((sv >= 0.05 * sv[0]).sum())
    z = res["zernike20"]["steps"]
    res["full_calibration"] = {"seconds": sum(v["seconds"] for v in z.values()),
                               "frames": sum(v["frames"] for v in z.values()),
                               "acq_seconds": sum(v.get("acq_seconds", 0) for v in z.values()),
                               "acq_frames": sum(v.get("acq_frames", 0) for v in z.values())}
    return res


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    styles = {"zernike20": ("C0", "20 Zernikes"), "lwe": ("C1", "LWE (12)"), "hadamard": ("C2", "Hadamard (20)")}
    for key, (color, label) in styles.items():
        if key not in res:
            continue
        sv = np.asarray(res[key]["sv"])
        syn = np.asarray(res[key]["sv_synthetic"])
        ax.semilogy(np.arange(1, sv.size + 1), sv / sv[0], "o-", color=color, label=f"{label}, measured")
        ax.semilogy(np.arange(1, syn.size + 1), syn / syn[0], "x:", color=color, label=f"{label}, model")
    kept = res["zernike20"]["kept"]
    ax.axvline(kept + 0.5, color="0.5", lw=0.8)
    ax.text(kept + 0.7, 0.3, f"{kept} control modes kept", color="0.3", fontsize=8)
    ax.axhline(0.1, color="0.5", lw=0.8, ls="--")
    ax.set_ylim(1e-4, 1.5)
    ax.text(1, 1.5e-4, "the 19th singular value (off the scale) is null: the normalised fluxes sum to 1",
            fontsize=7, color="0.3")
    ax.set_xlabel("singular value index")
    ax.set_ylabel("singular value / largest")
    ax.set_title("Measured push-pull response matrices (1 kHz loop)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    import tempfile

    ap = argparse.ArgumentParser(prog="python -m rtc.calib.report", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures", help="folder for calib_sv.png and calib.json")
    ap.add_argument("--hadamard", action="store_true", help="also measure the Hadamard (zonal) matrix (~2048 probes)")
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from OUT/calib.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        figure(json.loads((out / "calib.json").read_text()), out / "calib_sv.png")
        return 0
    with tempfile.TemporaryDirectory(prefix="calrep") as tmp:
        res = run(Path(tmp), args.hadamard)
    figure(res, out / "calib_sv.png")
    (out / "calib.json").write_text(json.dumps(res, indent=1))
    fc = res["full_calibration"]
    print(f"full calibration (20 Zernikes): {fc['seconds']:.1f} s wall, {fc['frames']} camera frames; "
          f"acquisitions {fc['acq_seconds']:.1f} s, {fc['acq_frames']} frames")
    for key in ("zernike20", "lwe", "hadamard"):
        if key in res:
            r = res[key]
            rm = r["steps"]["rm"]
            print(f"{key}: rm {rm['seconds']:.1f} s / {rm['frames']} frames (acquisition {rm['acq_seconds']:.1f} s / "
                  f"{rm['acq_frames']} frames); "
                  f"sv >= 0.1 max: {r['above_0.1']}, >= 0.05 max: {r['above_0.05']}")
    print(f"figure {out / 'calib_sv.png'}, figures {out / 'calib.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
