"""An outside tool that writes a static offset into a DM channel and stays, as a user's script does.

``python -m rtc.ops.dmwriter --conf CONF [--channel 5] [--um 0.01] [--release]`` opens (or creates)
``dm{NN}disp{CC}``, writes a constant surface of ``--um`` um once, keeps the writer claim (or hands
it back with ``--release``, as ``Stream.release()`` does) and prints one JSON line
``{"event": "ready", "pid", "stream", "claimed"}``. It then waits until its stdin closes or it is
sent SIGTERM, and exits without removing the stream. The chaos soak and the DM-ownership tests run
it beside a loop: a loop's start or restart must never be refused because of it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys

import numpy as np

import streams
from rtc import config
from rtc.runtime.proc import dm_channel

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtc.ops.dmwriter", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--channel", type=int, default=5, help="DM channel (05-07 are for outside tools)")
    ap.add_argument("--um", type=float, default=0.01, help="the constant offset, um of surface")
    ap.add_argument("--release", action="store_true", help="hand the writer claim back after the write")
    a = ap.parse_args(argv)
    conf = config.load(a.conf)
    n = conf.optics.dm.actuators
    name = dm_channel(conf, a.channel)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    with streams.open_or_create(name, (n, n), np.float32) as s:
        s.write(np.full((n, n), a.um, np.float32))
        if a.release:
            s.release()
        print(json.dumps({"event": "ready", "pid": os.getpid(), "stream": name, "claimed": s.claimed}), flush=True)
        sys.stdin.read()  # until the caller closes our stdin
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
