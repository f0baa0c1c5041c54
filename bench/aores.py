"""Per-frame cost of the first-stage AO residual generator: ``python -m bench.aores [--conf CONF]``.

Builds `rtc.atmo.AOResidual` for the conf's ``aores`` section on its SCExAO pupil (the screens:
the one-off cost, printed) and times ``step`` (NCPA drift, every layer's gather and blend over
the pupil pixels, the (N, N) output) per frame: median, p99, max (us) of wall time and of the
thread's CPU time (on a shared machine the wall time includes waiting for a CPU), beside a
baseline measured in the same run, a plain copy of the (N, N) float32 output.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rtc import config
from rtc.atmo import AOResidual, params_from_conf
from rtc.optics.pupil import make_pupil


def _times(fn, n: int, clock=time.perf_counter_ns) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = (clock() - t0) / 1e3
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.aores", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    ap.add_argument("--frames", type=int, default=3000)
    args = ap.parse_args(argv)
    conf = config.load(args.conf)
    o = conf.optics
    _, amplitude, _ = make_pupil(o.pupil_samples, o.pupil_diameter_m)
    t0 = time.monotonic()
    gen = AOResidual(params_from_conf(conf), amplitude, o.pupil_diameter_m, o.wavelength_um, conf.loop.rate_hz,
                     conf.loop.seed)
    print(f"build: {time.monotonic() - t0:.1f} s, screens {gen.screens.shape} = {gen.screens.nbytes / 1e6:.0f} MB, "
          f"{gen.index.size} pupil pixels, {len(gen.r0)} layers")
    out = np.zeros(gen.shape, np.float32)
    gen.step(out)  # compile / load the cache
    src = np.ones(gen.shape, np.float32)
    base = _times(lambda: np.copyto(out, src), args.frames)
    step = _times(lambda: gen.step(out), args.frames)
    cpu = _times(lambda: gen.step(out), args.frames, time.thread_time_ns)  # CPU time: what a loaded machine hides
    for name, t, ref in (("copy of the output (baseline)", base, None), ("AOResidual.step", step, np.median(base)),
                         ("AOResidual.step, CPU time", cpu, np.median(base))):
        ratio = f"  x{np.median(t) / ref:6.1f} baseline" if ref else ""
        print(f"{name:32s} median {np.median(t):8.1f}  p99 {np.percentile(t, 99):8.1f}  max {t.max():9.1f} us{ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
