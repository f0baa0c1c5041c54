"""Alignment: the sensor and the loop against the lantern's lateral offset and defocus.

For each lantern position in the focal plane (``optics.lantern.offset_lambda_over_d``, x, in
lambda/D; each a model build) and each defocus of the lantern (the lantern out of the focal plane,
modelled as a fixed defocus phase in the pupil of ``d`` rad RMS that the DM does not see: the
loop's reference is taken there, so it is the operating point), reported from the model:

- the linear range of Noll 2..6 (`rtc.optics.response.linear_range`, the single-mode estimate
  within 10 %), the Zernikes of 20 and the LWE modes sensed (singular values >= 0.1 of the largest);
- from the loop's chain in one process (`rtc.optics.simloop`, noise on): the correction fraction
  (|x| <= 0.3 rad) and the stable range of each mode (static points every 0.4 rad to +-2, the
  static scan's criterion), linear reconstructor of the chain's own push-pull response.

The best position maximises the smallest stable half-range over the modes (ties: the summed
linear range).
"""

from __future__ import annotations

import copy

import numpy as np

from rtc.exp.common import cli_parser, close_figure, publish

__all__ = ["run_alignment", "defocused", "best_position"]

AMPS = (-2.0, -1.6, -1.2, -0.8, -0.4, 0.4, 0.8, 1.2, 1.6, 2.0)


def defocused(model, defocus_rad: float):
    """A copy of ``model`` whose lantern sits out of focus by ``defocus_rad`` rad RMS of pupil defocus."""
    from rtc import optics

    if defocus_rad == 0:
        return model
    z4 = optics.modes.zernike(model, 3)[2]
    m = copy.copy(model)
    m.lp_matrix = model.lp_matrix * np.exp(1j * defocus_rad * model.pupil_phase(z4))[None, :]
    m.set_transfer(model.transfer)
    return m


def _stable_range(points: list[dict]) -> list[float]:
    """The run of stable points around 0 (0 is stable by construction), as [lo, hi]."""
    neg = sorted((p for p in points if p["amp"] < 0), key=lambda p: -p["amp"])
    pos = sorted((p for p in points if p["amp"] > 0), key=lambda p: p["amp"])
    lo = hi = 0.0
    for p in neg:
        if not p.get("stable"):
            break
        lo = p["amp"]
    for p in pos:
        if not p.get("stable"):
            break
        hi = p["amp"]
    return [lo, hi]


def _point(conf, model, modes_n: int, frames: int, amps) -> dict:
    from rtc import optics
    from rtc.optics import response, simloop

    z = optics.modes.zernike(model, modes_n)
    z20 = optics.modes.zernike(model, 20)
    s20 = np.linalg.svd(model.jacobian(z20), compute_uv=False)
    slwe = np.linalg.svd(model.jacobian(optics.modes.lwe(model)), compute_uv=False)
    chain = simloop.Chain(conf, optics.CameraKernel(model, conf), z)
    cmat = simloop.tikhonov(chain, conf.control.regularisation)
    lin = lambda: simloop.linear_reconstructor(cmat)  # noqa: E731
    per_mode = {}
    for i in range(modes_n):
        pts = [simloop.static_point(chain, lin, i, float(a), frames=frames, stroke_um=conf.optics.dm.stroke_um)
               for a in amps]
        small = [simloop.static_point(chain, lin, i, a, frames=frames) for a in (-0.3, 0.3)]
        x = np.array([p["amp"] for p in small])
        y = np.array([p["correction"] for p in small])
        per_mode[str(i + 2)] = {"linear_range_rad": response.linear_range(model, z[i]),
                                "stable_range_rad": _stable_range(pts), "fraction": float(x @ y / (x @ x)),
                                "crosstalk_max": float(max(abs(np.array(p["all"])[np.arange(modes_n) != i]).max()
                                                           / abs(p["amp"]) for p in small))}
    return {"coupling": model.coupling_efficiency, "zernikes_sensed_of_20": int(np.sum(s20 >= 0.1 * s20[0])),
            "lwe_sensed_of_11": int(np.sum(slwe >= 0.1 * slwe[0])), "per_mode": per_mode}


def best_position(points: list[dict]) -> dict:
    def score(p):
        half = min(min(-m["stable_range_rad"][0], m["stable_range_rad"][1]) for m in p["per_mode"].values())
        return (half, sum(m["linear_range_rad"] for m in p["per_mode"].values()))
    return max(points, key=score)


def run_alignment(conf_path=None, offsets=(0.0, 0.25, 0.5, 0.75, 1.0), defocus=(0.0, 0.5, 1.0), frames: int = 150,
                  amps=AMPS) -> dict:
    from rtc import optics
    from rtc.optics import simloop

    points = []
    for off in offsets:
        conf = simloop.derived_conf(conf_path, **{"lantern.offset_lambda_over_d": [float(off), 0.0]})
        base = optics.load_model(conf, build=True)
        for d in defocus:
            p = {"offset_lambda_over_d": float(off), "defocus_rad": float(d),
                 **_point(conf, defocused(base, d), conf.control.nmodes, frames, amps)}
            points.append(p)
            print(f"offset {off:.2f} lambda/D, defocus {d:.2f} rad: coupling {p['coupling']:.3f}, sensed "
                  f"{p['zernikes_sensed_of_20']}/20 Zernikes, {p['lwe_sensed_of_11']}/11 LWE; stable "
                  + ", ".join(f"Z{k} {m['stable_range_rad']}" for k, m in p["per_mode"].items()), flush=True)
    best = best_position(points)
    return {"offsets": list(offsets), "defocus": list(defocus), "points": points,
            "best": {"offset_lambda_over_d": best["offset_lambda_over_d"], "defocus_rad": best["defocus_rad"]}}


def plot(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for d in res["defocus"]:
        pts = [p for p in res["points"] if p["defocus_rad"] == d]
        x = [p["offset_lambda_over_d"] for p in pts]
        half = [min(min(-m["stable_range_rad"][0], m["stable_range_rad"][1]) for m in p["per_mode"].values())
                for p in pts]
        lin = [min(m["linear_range_rad"] for m in p["per_mode"].values()) for p in pts]
        axes[0].plot(x, half, "o-", label=f"defocus {d} rad")
        axes[1].plot(x, lin, "o-", label=f"defocus {d} rad")
        axes[2].plot(x, [p["zernikes_sensed_of_20"] for p in pts], "o-", label=f"Zernikes, defocus {d}")
        axes[2].plot(x, [p["lwe_sensed_of_11"] for p in pts], "x--", label=f"LWE, defocus {d}")
    axes[0].set_ylabel("smallest stable half-range, rad RMS")
    axes[1].set_ylabel("smallest linear range (10 %), rad RMS")
    axes[2].set_ylabel("modes sensed (s >= 0.1 s_max)")
    b = res["best"]
    axes[0].set_title(f"best: offset {b['offset_lambda_over_d']} lambda/D, defocus {b['defocus_rad']} rad", fontsize=9)
    for ax in axes:
        ax.set_xlabel("lantern offset, lambda/D")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    close_figure(fig, path)


def main(argv=None) -> int:
    """``rtc exp alignment --conf FILE [--quick]``."""
    from rtc import config

    args = cli_parser("alignment", __doc__, quick="2 offsets, 2 defocus values, few amplitudes (tests)").parse_args(argv)
    kw = {"offsets": (0.0, 0.5), "defocus": (0.0, 1.0), "frames": 100, "amps": (-1.2, 1.2)} if args.quick else {}
    res = run_alignment(args.conf, **kw)
    publish(config.load(args.conf), "alignment", res, plot, [f"best position: {res['best']}"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
