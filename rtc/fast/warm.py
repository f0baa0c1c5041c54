"""Compile the five loops into numba's cache ahead of time: ``python -m rtc.fast.warm [--conf FILE]``.

A process compiles its loop before it joins the loop (``Runner.compile``) and numba caches it
(``cache=True``), so only the first start after a code change pays; on a busy two-core
machine that first compile takes tens of seconds per process, longer than a start's patience
when four compile at once. This does it once, serially, with arrays of the same types as the
processes pass (dtype, dimensions and layout are the cache key).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rtc import config
from rtc.fast import core

__all__ = ["warm"]


def _z(n, dtype=np.int64):
    return np.zeros(n, dtype)


def warm(conf) -> dict:
    """Compile (or load) every compiled loop for ``conf``'s frame dtype; return seconds per loop."""
    from rtc.fast import camsim, ctrl, dmcomb, mvm, wfsproc

    n = config.controlled_modes(conf)
    na = conf.optics.dm.actuators
    npx = int(np.prod(conf.optics.detector.shape))
    fdt = np.dtype(conf.optics.detector.dtype)
    ctl = _z(core.CTL_SIZE)
    ctl[core.C_DRY] = 1
    ts, sig = _z(2), _z(16)
    hdr = _z(512)
    q, ring, ex = _z(40), _z(1024), np.zeros(8)
    sems = _z(32)
    f32, f64 = np.float32, np.float64
    calls = {
        "wfsproc": (wfsproc.wfs_loop, (ctl, ts, sig, 0, hdr, _z(npx, fdt), _z(npx, fdt), hdr, hdr, _z(npx, f32),
                                       _z(19, f32), _z(npx, f32), _z(19, f32), _z(3, f64), _z(20), _z(4), _z(4, f64),
                                       _z(19, f32), hdr, _z(19, f32), sems, 0, _z(8), q, ring, ring, ex)),
        "mvm": (mvm.mvm_loop, (ctl, ts, sig, 0, hdr, _z(19, f32), _z(19, f32), hdr, np.zeros((n, 19), f32),
                               _z(n, f32), hdr, _z(n, f32), sems, 0, q, ring, ring)),
        "ctrl": (ctrl.ctrl_loop, (ctl, ts, sig, 0, hdr, _z(n, f32), _z(n, f32), hdr, np.zeros((n, na, na), f32),
                                  _z(n, f64), _z(n, f64), _z(6, f64), _z(n, f64), _z(n, f64), np.zeros((na, na), f32),
                                  _z(na * na, f32), hdr, _z(n, f32), sems, 0, hdr, _z(na * na, f32), sems, 0, _z(8),
                                  q, ring, ring, ex, hdr)),
        "dmcomb": (dmcomb.dmcomb_loop, (ctl, ts, sig, 0, (hdr,) * 8, (_z(na * na, f32),) * 8,
                                        np.zeros((8, na * na), f32), np.zeros((8, na, na), f32),
                                        np.zeros((na, na), f32), _z(na * na, f32), _z(2, f64), hdr, _z(na * na, f32),
                                        sems, 0, _z(8), q, ring, ring, ex, _z(1000, f64))),
    }
    took = {}
    for name, (fn, args) in calls.items():
        t0 = time.monotonic()
        code = fn(*args)
        assert code == core.R_DRY, (name, code)
        took[name] = time.monotonic() - t0
    took["camsim"] = camsim.warm(conf)  # builds its own arguments (the optical kernel's buffers)
    return took


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    a = ap.parse_args(argv)
    for name, s in warm(config.load(a.conf)).items():
        print(f"{name:8s} {s:6.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
