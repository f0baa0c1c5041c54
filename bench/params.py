"""Benchmark of the per-frame costs of the blocks: ``python -m bench.params``.

Prints median / p99 / max per call (us) of what an RT process does every frame (``st.tick``,
``pb.version``, ``st.set_extra``) and when a parameter changed (``pb.values``), plus
``pb.set`` (the gateway's path), each beside a baseline measured in the same run: a Python
method call that does nothing, with the same arguments.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from rtc.params import Param, ParamBlock, StatusBlock, remove_blocks

PARAMS = (
    Param("gain", 0.2, min=0.0, max=2.0), Param("leak", 0.99, min=0.0, max=1.0), Param("loop", False),
    Param("mode_gain", 1.0, min=0.0, max=10.0, size=12), Param("mode_leak", 1.0, min=0.0, max=1.0, size=12),
    Param("zero", False), Param("stroke_um", 1.0, min=0.0, max=1.0),
)


class _Null:
    def tick(self, iteration_ns, missed=0):
        pass


def _per_call(fn, batches: int, per_batch: int = 100) -> np.ndarray:
    """Per-call time, us, of ``fn()`` in each of ``batches`` batches of ``per_batch`` calls."""
    out = np.empty(batches)
    clock = time.perf_counter_ns
    for b in range(batches):
        t0 = clock()
        for _ in range(per_batch):
            fn()
        out[b] = (clock() - t0) / per_batch / 1e3
    return out


def _line(name: str, t: np.ndarray, base: float | None) -> str:
    ratio = f"  x {np.median(t) / base:6.1f} baseline" if base else ""
    return (f"{name:28s} median {np.median(t):7.3f}  p99 {np.percentile(t, 99):7.3f}  "
            f"max {t.max():8.3f} us{ratio}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.params", description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=2000, help="batches of 100 calls per measurement")
    args = ap.parse_args(argv)
    loop = f"bench{os.getpid()}"
    try:
        pb = ParamBlock.create(loop, "ctrl", PARAMS)
        st = StatusBlock.create(loop, "ctrl", extra=("residual_rms",))
        null = _Null()
        base = _per_call(lambda: null.tick(1000), args.batches)
        base_med = float(np.median(base))
        print(_line("baseline (empty call)", base, None))
        print(_line("StatusBlock.tick", _per_call(lambda: st.tick(1000), args.batches), base_med))
        print(_line("ParamBlock.version", _per_call(lambda: pb.version, args.batches), base_med))
        print(_line("StatusBlock.set_extra", _per_call(lambda: st.set_extra("residual_rms", 0.1), args.batches),
                    base_med))
        print(_line("ParamBlock.values", _per_call(pb.values, args.batches // 10), base_med))
        print(_line("ParamBlock.set (scalar)", _per_call(lambda: pb.set("gain", 0.3), args.batches // 10), base_med))
        vec = np.full(12, 0.5)
        print(_line("ParamBlock.set (12-vector)", _per_call(lambda: pb.set("mode_gain", vec), args.batches // 10),
                    base_med))
        pb.close()
        st.close()
    finally:
        remove_blocks(loop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
