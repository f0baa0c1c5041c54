"""The latency experiment's figure and text report (the numbers come from `rtc.exp.latency`)."""

from __future__ import annotations

import numpy as np

__all__ = ["figure", "report"]


def figure(result: dict):
    """Histogram of the delays (ms) beside the delay against the poke's phase, with the model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    smp = result["samples"]
    delay = np.asarray(smp["delay_ms"], dtype=float)
    phase = np.asarray(smp["phase"], dtype=float)
    release = np.asarray(smp["release_ms"], dtype=float)
    T = result["frame_ms"]
    L = result["readout_latency_frames"] + result.get("half_way_frames", 0.0)  # + on an integrating camera
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    lo, hi = L * T, (L + 1) * T
    bins = np.linspace(lo - 0.3 * T, hi + 0.5 * T, 40)
    ax1.hist(delay, bins=bins, color="C0", alpha=0.8, label=f"measured ({len(delay)} pokes)")
    ax1.axvspan(lo, hi, color="C2", alpha=0.15, label=f"model: uniform over [L, L+1] frames, L = {L:g}")
    ax1.axvline(result["delay_ms"]["mean"], color="C0", ls="--",
                label=f"mean {result['delay_ms']['mean']:.2f} ms, median {result['delay_ms']['median']:.2f} ms")
    ax1.axvline(result["paper_ms"], color="C3", ls=":", label=f"SCExAO (paper): {result['paper_ms']} ms")
    ax1.set_xlabel("DM poke -> WFS signal (ms)")
    ax1.set_ylabel("pokes")
    ax1.legend(fontsize=8, loc="upper left")
    ax1.set_title(f"Latency at {result['rate_hz']:.0f} Hz")
    ph = np.linspace(0, 1, 400)
    hop = result["dm_hop_us"]["median"] * 1e-3 / T if np.isfinite(result["dm_hop_us"]["median"] or np.nan) else 0.0
    ax2.plot(phase, release, ".", ms=4, label="camera frame release")
    ax2.plot(phase, delay, ".", ms=4, label="WFS signal (after wfsproc)")
    ax2.plot(ph, ((1 - ph) + L + (ph + hop >= 1)) * T, "k-", lw=1,
             label=f"model ((1 - phase) + L) T, +T if the DM update ({1e3 * hop * T:.0f} us) misses the sample")
    ax2.set_xlabel("poke phase within the camera's sampling period")
    ax2.set_ylabel("delay (ms)")
    ax2.legend(fontsize=8, loc="lower left")
    ax2.set_title("Delay vs when the poke lands")
    fig.tight_layout()
    return fig


def report(res: dict) -> str:
    d, f = res["delay_ms"], res["delay_frames"]
    m = res["model"]
    return "\n".join([
        f"latency on loop {res['loop']} at {res['rate_hz']:.0f} Hz ({res.get('rate_from', 'camsim parameter rate_hz')}), "
        f"camera readout latency L = "
        f"{res['readout_latency_frames']:g} frames, {res.get('exposure_samples', 1)} DM sample(s) per exposure; "
        f"{res['valid']} of {res['pokes']} pokes valid "
        f"({res['skipped']} skipped, {res['no_response']} without response)",
        f"DM poke -> WFS signal: median {d['median']:.3f} ms, mean {d['mean']:.3f} ms, std {d['std']:.3f} ms, "
        f"range {d['min']:.3f}..{d['max']:.3f} ms",
        f"                       median {f['median']:.3f} frames, mean {f['mean']:.3f} frames "
        f"(model: L + {res.get('half_way_frames', 0.0):g} + 0.5 + processing = {m['expected_mean_frames']:.2f} frames)",
        f"processing: DM combine {res['dm_hop_us']['median']:.0f} us, wfsproc {res['wfsproc_us']['median']:.0f} us (medians); "
        f"model residual median {m['residual_frames']['median']:+.3f} frames, "
        f"{100 * m['fraction_within_0p1_frame']:.0f}% within 0.1 frame",
        f"closed-loop delay {res['loop_delay_frames']} frames -> model tau {res['model_tau_ms']:.2f} ms; "
        f"the paper measured {res['paper_ms']} ms",
    ])
