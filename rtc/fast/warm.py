"""Compile the five loops into numba's cache ahead of time: ``python -m rtc.fast.warm [--conf FILE]``.

A process compiles its loop before it joins the loop (`rtc.fast.driver.Runner.compile`) and
numba caches it (``cache=True``), so only the first start after a code change pays; on a busy
two-core machine that first compile takes tens of seconds per process, longer than a start's
patience when four compile at once. This does it once, serially: each process module's ``warm``
builds its bundles with the same builders the process uses, on stand-in arrays of the same types
(dtype, dimensions and layout are numba's cache key), and makes a dry call.
"""

from __future__ import annotations

import argparse
import importlib
import time

from rtc import config

__all__ = ["warm", "RT_PROCESSES"]

RT_PROCESSES = ("wfsproc", "mvm", "ctrl", "dmcomb", "camsim")


def warm(conf) -> dict:
    """Compile (or load) every compiled loop for ``conf``; return seconds per process."""
    took = {}
    for name in RT_PROCESSES:
        t0 = time.monotonic()
        importlib.import_module(f"processes.{name}").warm(conf)
        took[name] = time.monotonic() - t0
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
