"""Latency: DM poke (probe channel 04) to WFS response, in frames and ms (the paper: 2.7 ms).

Each trial waits for a WFS frame, sleeps a random fraction of a frame (seeded), toggles a modal
poke on ``dm{NN}disp04`` and takes the delay from the poke's write time to the first
``{loop}_wfssig`` frame whose signal has moved more than half-way to the poked state (the
signal, projected on the measured poke response, goes from 0 to 1). The response is a clean
step, since the camera samples the DM at one instant per frame. A trial counts only if the frame
just before the response was seen unchanged (a skipped frame could hide the true first one).

Expected, for the simulated camera: the poke waits for the next DM sample, uniformly 0..1 frame,
then the frame is released ``readout_latency_frames`` L later, then wfsproc adds its processing,
so the delay is spread evenly over [L, L + 1] frames plus ~0.1 ms, mean ~L + 0.5 frames
(2.7 ms at 1 kHz with L = 2.2, as on the bench). The measured ``delay - ((1 - phase) + L) T``
(phase: of the poke within the camera's sampling grid) checks that model trial by trial.

For the rejection transfer function of appendix B (the ``dynamic`` experiment), the result also
gives ``model_tau_s``: in the closed loop, a command computed from the frame sampled at tick k
reaches the DM before tick k + D (D = floor(L + e2e/T) + 1 whole frames, e2e the camera-to-DM
processing time read from dmcomb), and a pure delay of D frames is the model's
``exp(-i pi f (Te + 2 tau))`` with tau = (D - 1/2) Te.

A camera that integrates its exposure (``optics.camera: band``, ``optics.exposure_samples`` S > 1:
S DM samples a period / S apart, the last at the frame's sample) answers a poke with a ramp over
two frames; the frame that has moved more than half-way is the first whose sub-sample floor(S/2)
periods / S before its sample saw the poke, so the trial model's L is L + floor(S/2) / S (a mean
of (L + 1) T for even S, as a response's centroid on an integrating camera). In the closed loop a
command landing at phase theta = frac(L + e2e/T) of frame k + D's exposure is seen by the fraction
w = (S - floor(theta S)) / S of its samples, and the rest the frame after: appendix B's
``sinc(Te f) exp(-i pi f (Te + 2 tau))`` has the same centroid with tau = (D + 1/2 - w) Te
(= (D - 1/2) Te for S = 1).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np

import streams
from rtc.exp.common import ExperimentError, cli_parser, exposure_samples, out_dir, save_figure
from rtc.exp.latency_figure import figure, report
from rtc.ops.record import record
from rtc.runtime.proc import dm_channel, dm_output, stream_name

__all__ = ["measure", "run", "figure", "load", "report", "main", "PAPER_MS"]

NAME = "latency"
PAPER_MS = 2.7  # Lin et al.: measured with CACAO on SCExAO at 1 kHz
PROBE = 4


def _stats(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {k: float("nan") for k in ("mean", "median", "std", "p5", "p95", "min", "max")}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std()),
            "p5": float(np.percentile(x, 5)), "p95": float(np.percentile(x, 95)),
            "min": float(x.min()), "max": float(x.max())}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _require_running(conf, procs) -> None:
    from rtc.params import StatusBlock

    missing = []
    for proc in procs:
        try:
            with StatusBlock.open(conf.loop.name, proc) as st:
                alive = st.snapshot()["alive"]
        except Exception:
            alive = False
        if not alive:
            missing.append(proc)
    if missing:
        raise ExperimentError(f"loop {conf.loop.name}: {', '.join(missing)} not running; start the loop first "
                              f"(scripts/start.sh {getattr(conf, 'path', 'CONF') if 'path' in conf else 'CONF'})")


@contextlib.contextmanager
def _loop_held(conf):
    """Loop open (ctrl.loop) and disturbance off (disturb.on) during the block; both restored after."""
    from rtc.params import ParamBlock

    saved = []
    try:
        for proc, name in (("ctrl", "loop"), ("disturb", "on")):
            try:
                pb = ParamBlock.open(conf.loop.name, proc)
            except Exception:  # not running: nothing to hold
                continue
            saved.append((pb, name, pb.get(name)))
            pb.set(name, False)
        yield
    finally:
        for pb, name, value in reversed(saved):
            try:
                pb.set(name, value)
            finally:
                pb.close()


def _poke_shape(conf, amplitude_rad: float, noll: int | None):
    """The poke: the Zernike (Noll 2..6 unless given) the lantern responds to most, at `amplitude_rad`."""
    from rtc import optics

    model = optics.load_model(conf)
    zern = optics.modes.zernike(model, 5 if noll is None else noll - 1)
    if noll is None:
        resp = np.linalg.norm(model.jacobian(zern), axis=0)
        k = int(np.argmax(resp))
    else:
        k = noll - 2
    surface = (amplitude_rad * zern[k]).astype(np.float32)
    stroke = conf.optics.dm.stroke_um
    if np.abs(surface).max() > stroke:
        raise ExperimentError(f"latency: a poke of {amplitude_rad} rad RMS of Noll {k + 2} reaches "
                       f"{np.abs(surface).max():.2f} um, beyond the stroke {stroke} um; lower --amplitude")
    return surface, k + 2


@contextlib.contextmanager
def _realtime(priority: int):
    """This thread at SCHED_FIFO `priority` for the block (a starved poker lands its pokes late)."""
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        old = None
    try:
        yield
    finally:
        if old is not None and priority:
            try:
                os.sched_setscheduler(0, old[0], old[1])
            except OSError:
                pass


class _Recording:
    """``record`` run in a thread for the duration of a `with` block (stopped at its end)."""

    def __init__(self, conf, names):
        self.conf, self.names = conf, names
        self.stop = threading.Event()
        self.box: dict = {}
        self.thread = threading.Thread(target=self._body, daemon=True)

    def _body(self):
        try:
            self.box["recs"] = record(self.conf, self.names, seconds=3600.0, stop=self.stop)
        except BaseException as exc:
            self.box["error"] = exc

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()

    def result(self):
        if "error" in self.box:
            raise ExperimentError(f"latency: recording failed: {self.box['error']}")
        return self.box["recs"]


def _camera(conf) -> tuple[float, str, float, float]:
    """(rate Hz, where the rate came from (`rtc.edges.loop_rate`), readout latency frames,
    camera -> DM processing s) of the running loop."""
    from rtc.edges import loop_rate
    from rtc.params import ParamBlock, StatusBlock

    with ParamBlock.open(conf.loop.name, "camsim") as cam:
        (rate, src), lat = loop_rate(conf, fallback=(float(cam.get("rate_hz")), "camsim parameter rate_hz")), \
            float(cam.get("latency_frames"))
    e2e = float("nan")
    try:
        with StatusBlock.open(conf.loop.name, "dmcomb") as st:
            e2e = float(st.snapshot()["extra"].get("latency_us_median", float("nan"))) * 1e-6
    except Exception:
        pass
    return rate, src, lat, e2e


def measure(conf, pokes: int = 100, amplitude_rad: float = 0.3, noll: int | None = None,
            seed: int | None = None, baseline_frames: int = 30) -> dict:
    """Measure the poke-to-response delay on a running loop (see the module doc).

    Parameters
    ----------
    conf : rtc.config.Section
    pokes : int
        Trials (each toggles the poke on or off).
    amplitude_rad : float
        Poke amplitude, rad RMS.
    noll : int, optional
        Zernike of the poke (default: the one of Noll 2..6 the lantern senses most).
    seed : int, optional
        Seed of the random poke phases (default conf.loop.seed).
    baseline_frames : int
        Frames averaged for the unpoked and poked signals.

    Returns
    -------
    dict
        The numbers of ``latency.json`` (delays in ms and frames, their spread, the model check).
    """
    if not 1 <= pokes <= 100000:
        raise ExperimentError(f"latency: pokes={pokes}; allowed 1..100000")
    _require_running(conf, ("camsim", "wfsproc", "dmcomb"))
    rng = np.random.default_rng(conf.loop.seed if seed is None else seed)
    poke, mode = _poke_shape(conf, amplitude_rad, noll)
    rate, rate_from, L, e2e_s = _camera(conf)
    T = 1.0 / rate
    T_ns = int(round(1e9 * T))
    settle = int(np.ceil(L)) + 3                  # frames for a DM change to show in every later frame
    period = settle + 2                           # frames between two pokes
    chan = streams.open(dm_channel(conf, PROBE), poke.shape, np.float32)
    saved = chan.read().data
    flat = np.zeros_like(poke)
    cam = streams.open(stream_name(conf, "wfsim"))
    clock = streams.Reader(cam)
    writes = []                                   # (t_write ns, frames released before it, state)

    def frames(n: int):
        """Wait n camera frames; return the stamp of the last (its write time is its release)."""
        for _ in range(n):
            res = clock.wait(1.0)
            if res.status != streams.OK:
                raise ExperimentError(f"latency: the camera stopped ({res.status.name}); is camsim running?")
        return cam.cnt, cam.write_time_ns

    def write(state: int) -> None:
        k = cam.cnt
        chan.write(poke if state else flat)
        writes.append((chan.write_time_ns, k, state))

    try:
        with _loop_held(conf), _realtime(conf.loop.rt_priority), \
                _Recording(conf, ["wfssig", dm_output(conf)]) as rec:
            frames(2)
            for state in (0, 1, 0):               # baselines: off, on, off
                write(state)
                frames(settle + baseline_frames)
            for _i in range(pokes):
                k, t_rel = frames(period)
                sample = t_rel - int(L * T_ns)    # when the camera sampled the DM for frame k
                target = sample + int((np.floor((time.monotonic_ns() + 200_000 - sample) / T_ns) + 1
                                       + rng.uniform()) * T_ns)
                delay = target - time.monotonic_ns()
                if delay > 0:
                    time.sleep(delay * 1e-9)
                write(1 - writes[-1][2])
            frames(period)
    finally:
        chan.write(saved)
        chan.close()
        clock.close()
        cam.close()
    recs = rec.result()
    res = _analyse(conf, recs[stream_name(conf, "wfssig")], recs[dm_output(conf)], poke, writes,
                   baseline_frames, settle, rate, L, e2e_s, mode, amplitude_rad)
    res["rate_from"] = rate_from
    return res


def _analyse(conf, sig, dm, poke, writes, nbase, settle, rate, L, e2e_s, mode, amp) -> dict:
    """Find each poke's first responding frame in the recordings; summarise."""
    T = 1.0 / rate
    src = sig.source_cnt
    x_all = np.asarray(sig.data, np.float64)

    def window(i):  # frames of state i that show it in full: after its write has settled, before the next
        k0 = writes[i][1] + settle
        k1 = writes[i + 1][1] if i + 1 < len(writes) else k0 + nbase
        return x_all[(src > k0) & (src <= k1)]

    s_off, s_on = window(0).mean(axis=0), window(1).mean(axis=0)
    d = s_on - s_off
    x = (x_all - s_off) @ d / float(d @ d)        # 0 unpoked, 1 poked
    noise = float(np.std((window(2) - s_off) @ d / float(d @ d)))
    if not noise < 0.1:
        raise ExperimentError(f"latency: the poke moves the signal only {1 / max(noise, 1e-12):.1f}x its noise; "
                              f"raise --amplitude (now {amp} rad)")
    dmx = np.asarray(dm.data, np.float64).reshape(len(dm), -1) @ poke.ravel().astype(np.float64)
    dmx = (dmx - dmx.min()) / max(np.ptp(dmx), 1e-30)
    trials, skipped, lost = [], 0, 0
    for i in range(3, len(writes)):
        t_p, k_p, state = writes[i]
        nxt = writes[i + 1][0] if i + 1 < len(writes) else np.iinfo(np.int64).max
        after = np.nonzero((src > k_p) & (sig.write_time_ns < nxt))[0]
        moved = after[(x[after] > 0.5) == bool(state)]
        hop = np.nonzero((dm.write_time_ns > t_p) & ((dmx > 0.5) == bool(state)))[0]  # the DM maps that show it
        if len(moved) == 0:
            # no response is a lost poke only if the DM showed it and frames late enough to show it were
            # recorded (the answer is frame k + floor(L) + 1 or + 2 of the camera at the DM's hop); a DM
            # or a camera late for the whole window, or a recording gap over it: skipped, not lost
            if len(hop) and dm.write_time_ns[hop[0]] < nxt and len(after):
                k_hop = int(src[sig.source_time_ns <= dm.write_time_ns[hop[0]]].max(initial=k_p))  # the camera at the hop
                if src[after].max() >= k_hop + math.floor(L) + 3:
                    lost += 1
                    continue
            skipped += 1
            continue
        j = moved[0]
        if j == 0 or src[j - 1] != src[j] - 1:    # the frame before the response was not recorded
            skipped += 1
            continue
        trials.append((sig.write_time_ns[j] - t_p, sig.source_time_ns[j] - t_p, src[j] - k_p,
                       _phase(t_p, writes, sig, L + _half_way(conf), T),
                       dm.write_time_ns[hop[0]] - t_p if len(hop) else -1))
    return _summary(conf, trials, len(writes) - 3, skipped, lost, rate, L, e2e_s, mode, amp, noise,
                    gaps={"wfssig": sig.gaps, "dm": dm.gaps})


def _half_way(conf) -> float:
    """Frames before a frame's DM sample at which its exposure's half-way sub-sample is (0 for one sample)."""
    S = exposure_samples(conf)
    return (S // 2) / S


def _phase(t_p: int, writes, sig, L: float, T: float) -> float:
    """Phase (0..1) of a write within the camera's sampling period, from the nearest frame's release."""
    j = int(np.argmin(np.abs(sig.source_time_ns - t_p)))
    return float((((t_p - sig.source_time_ns[j]) * 1e-9 / T) + L) % 1.0)


def _summary(conf, trials, pokes, skipped, lost, rate, L, e2e_s, mode, amp, noise, gaps) -> dict:
    T = 1.0 / rate
    S = exposure_samples(conf)
    L_loop, L = L, L + _half_way(conf)   # the loop's readout latency; the trials' (at the half-way sub-sample)
    a = np.array(trials, dtype=np.float64).reshape(-1, 5)
    delay_s, release_s, nframes, phase, hop_ns = a.T
    delay_s, release_s = 1e-9 * delay_s, 1e-9 * release_s
    hops = hop_ns[hop_ns >= 0]
    hop_med = float(np.median(hops)) * 1e-9 if len(hops) else 0.0
    hop_s = np.where(hop_ns >= 0, hop_ns * 1e-9, hop_med)
    # the poke reaches the DM hop_s after its write; if that is past the next sample, it waits a frame more
    missed = (phase + hop_s / T) >= 1.0
    model_release_s = ((1.0 - phase) + L + missed) * T
    resid_frames = (release_s - model_release_s) / T
    proc_s = float(np.median(delay_s - release_s)) if len(a) else 0.0
    lag = L_loop + (e2e_s / T if np.isfinite(e2e_s) else 0.0)   # frames from a DM sample to its command on the DM
    D = int(np.floor(lag)) + 1
    w = (S - np.floor((lag % 1.0) * S)) / S   # the share of frame k + D's samples that see the command
    tau_model = (D + 0.5 - w) * T
    counts = {int(k): int(v) for k, v in zip(*np.unique(nframes.astype(int), return_counts=True))}
    return {
        "experiment": NAME, "loop": conf.loop.name,
        "rate_hz": rate, "frame_ms": 1e3 * T, "readout_latency_frames": L_loop, "exposure_samples": S,
        "half_way_frames": L - L_loop,
        "poke": {"channel": PROBE, "noll": mode, "amplitude_rad": amp, "noise_fraction": noise},
        "pokes": pokes, "valid": len(a), "skipped": skipped, "no_response": lost, "recording_gaps": gaps,
        "delay_ms": _stats(1e3 * delay_s),
        "delay_frames": _stats(delay_s / T),
        "camera_release_ms": _stats(1e3 * release_s),
        "wfsproc_us": _stats(1e6 * (delay_s - release_s)),
        "dm_hop_us": _stats(1e-3 * hops),
        "frames_to_response": counts,
        "model": {
            "expected_mean_frames": L + 0.5 + (hop_med + proc_s) / T,
            "expected_mean_ms": 1e3 * ((L + 0.5) * T + hop_med + proc_s),
            "expected_range_frames": [L + (hop_med + proc_s) / T, L + 1.0 + (hop_med + proc_s) / T],
            "waited_a_frame_more": int(np.sum(missed)),
            "residual_frames": _stats(resid_frames),
            "fraction_within_0p1_frame": float(np.mean(np.abs(resid_frames) < 0.1)) if len(a) else float("nan"),
        },
        "e2e_camera_to_dm_s": e2e_s,
        "loop_delay_frames": D,
        "loop_delay_seen_first_frame": float(w),
        "model_tau_s": tau_model,
        "latency_s": float(np.mean(delay_s)) if len(a) else float("nan"),
        "latency_ms": 1e3 * float(np.mean(delay_s)) if len(a) else float("nan"),
        "model_tau_ms": 1e3 * tau_model,
        "paper_ms": PAPER_MS,
        "samples": {"delay_ms": 1e3 * delay_s, "phase": phase, "frames": nframes.astype(int),
                    "release_ms": 1e3 * release_s},
    }


def run(conf, pokes: int = 100, amplitude_rad: float = 0.3, noll: int | None = None, seed: int | None = None,
        plot: bool = True) -> dict:
    """Measure, then write latency.json (and latency.png) under {run_dir}/exp/latency/; return the result."""
    res = measure(conf, pokes=pokes, amplitude_rad=amplitude_rad, noll=noll, seed=seed)
    res["calibration"] = "not used (the loop is open; the delay is read off wfssig changes)"
    d = out_dir(conf, NAME)
    res["files"] = {"json": str(d / f"{NAME}.json")}
    if plot and res["valid"]:
        import matplotlib.pyplot as plt

        fig = figure(res)
        res["files"]["png"] = str(d / f"{NAME}.png")
        save_figure(fig, res["files"]["png"], res)
        plt.close(fig)
    (d / f"{NAME}.json").write_text(json.dumps(_jsonable(res), indent=1))
    return res


def load(conf) -> dict | None:
    """The last latency result of this conf's run folder (``latency_ms``, ``model_tau_ms``, ...), or None."""
    p = Path(conf.loop.run_dir) / "exp" / NAME / f"{NAME}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def main(argv=None) -> int:
    """``rtc exp latency --conf FILE [--pokes N] [--amplitude RAD] [--noll K] [--seed S] [--json]``."""
    from rtc import config

    ap = cli_parser("latency", __doc__)
    ap.add_argument("--pokes", type=int, default=100, help="trials (default 100)")
    ap.add_argument("--amplitude", type=float, default=0.3, help="poke amplitude, rad RMS (default 0.3)")
    ap.add_argument("--noll", type=int, default=None, help="Zernike of the poke (default: the best sensed of 2..6)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the random offsets (default loop.seed)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    res = run(conf, pokes=args.pokes, amplitude_rad=args.amplitude, noll=args.noll, seed=args.seed)
    if args.json:
        print(json.dumps(_jsonable({k: v for k, v in res.items() if k != "samples"}), indent=1))
    else:
        print(report(res))
        print(f"wrote {', '.join(res['files'].values())}")
    return 0 if res["valid"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
