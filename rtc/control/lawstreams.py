"""The identified law matrices as streams, so a running ctrl takes them up between frames.

``{loop}_lawlqg`` (n, 6) float64: per mode ``[a1, a2, K0, K1, G0, G1]`` (A = [[a1, a2], [1, 0]]);
``{loop}_lawpred`` (n, P, n) float64: predictor weights. Written by whoever fits (``rtc exp
control``, a re-fit on demand); ctrl compares the streams' frame counters with the last it
loaded, as for ``{loop}_dmmodes``, and calls `rtc.control.laws.load_lqg` / `load_predictor`
between frames: a re-fit never stops the loop.

A ctrl started with ``control.law: lqg | predictive`` whose law streams hold no matrices yet
writes `conf_laws` into them first (the conf's AR(1), ``disturb.tc_frames`` and
``disturb.amplitude_rad`` on every controlled mode, with ``control.law_noise_rad`` of noise), so
the conf alone gives a working law until an identification publishes better ones.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LQG_STREAM", "PRED_STREAM", "pack_lqg", "unpack_lqg", "publish", "loop_delay", "conf_model", "conf_laws"]

LQG_STREAM, PRED_STREAM = "lawlqg", "lawpred"


def loop_delay(conf) -> tuple[int, str]:
    """The loop delay D (frames) the laws assume, and where it came from.

    ``control.delay_frames`` if set; else the latency experiment's ``loop_delay_frames``
    (``{run_dir}/exp/latency/latency.json``); else floor(loop.readout_latency_frames) + 1.
    """
    import json
    from pathlib import Path

    if conf.control.delay_frames:
        return int(conf.control.delay_frames), "conf: control.delay_frames"
    path = Path(conf.loop.run_dir) / "exp" / "latency" / "latency.json"
    if path.is_file():
        d = json.loads(path.read_text()).get("loop_delay_frames")
        if isinstance(d, int) and d >= 1:
            return d, f"{path} (loop_delay_frames)"
    return int(conf.loop.readout_latency_frames) + 1, "conf: floor(loop.readout_latency_frames) + 1"


def conf_model(conf, n: int):
    """The `rtc.control.ident.ARModel` a conf describes: disturb's AR(1) on ``n`` modes plus control.law_noise_rad."""
    from rtc.control import ident

    return ident.ARModel.ar1(conf.disturb.tc_frames, conf.disturb.amplitude_rad, conf.control.law_noise_rad, n)


def conf_laws(conf, n: int, delay: int, order: int, seconds: float = 20.0):
    """LQG matrices (A, K, G) and predictor weights (n, P, n) of `conf_model`: the Riccati solution, and the
    least-squares predictor on ``seconds`` of a seeded series of that model (loop.seed)."""
    from rtc.control import ident, loopsim

    model = conf_model(conf, n)
    x, v = loopsim.ar_series(model, int(seconds * conf.loop.rate_hz), [conf.loop.seed, 7])
    return ident.lqg_gains(model, delay)[:3], ident.fit_predictor(x + v, delay, order)


def pack_lqg(A: np.ndarray, K: np.ndarray, G: np.ndarray) -> np.ndarray:
    """(n, 6) rows [a1, a2, K0, K1, G0, G1] of per-mode LQG matrices."""
    return np.column_stack([A[:, 0, 0], A[:, 0, 1], K, G]).astype(np.float64)


def unpack_lqg(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of `pack_lqg`: A (n, 2, 2), K (n, 2), G (n, 2)."""
    rows = np.asarray(rows, np.float64)
    if rows.ndim != 2 or rows.shape[1] != 6:
        raise ValueError(f"LQG rows have shape {rows.shape}; expected (n, 6)")
    A = np.zeros((len(rows), 2, 2))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0] = rows[:, 0], rows[:, 1], 1.0
    return A, np.ascontiguousarray(rows[:, 2:4]), np.ascontiguousarray(rows[:, 4:6])


def publish(conf, lqg, coef: np.ndarray) -> None:
    """Write LQG matrices (A, K, G) and predictor weights to the loop's law streams (created if missing)."""
    import streams
    from rtc.runtime.proc import stream_name

    for short, data in ((LQG_STREAM, pack_lqg(*lqg)), (PRED_STREAM, np.asarray(coef, np.float64))):
        name = stream_name(conf, short)
        try:
            s = streams.open(name, shape=data.shape, dtype=np.float64)
        except streams.StreamError:
            s = streams.create(name, data.shape, np.float64)
        s.write(data)
        s.close()
