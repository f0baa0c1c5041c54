"""A stand-in loop process for the gateway tests (no tests here; run as a script).

``python tests/test_gateway_standin.py LOOP PROC RATE_HZ [HISTORY]`` creates a real ParamBlock and
StatusBlock for ``LOOP.PROC`` and a stream ``{LOOP}_modeval`` (5 float32, with HISTORY frames
of history, default 0), then ticks at
RATE_HZ like ctrl does: it picks up its parameters when their version changes, and writes
each frame ``[frame counter, gain in use, 0, 0, 0]``, so a test can read off the stream (and
off the status extras ``gain_used``, ``param_frame``, ``param_time_ns``) which frame first used
a new value. It prints ``ready`` once everything exists and cleans up on SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import time

import numpy as np

import streams
from rtc.params import Param, ParamBlock, StatusBlock

PARAMS = (
    Param("gain", 0.2, min=0.0, max=2.0, doc="leaky-integrator gain"),
    Param("leak", 0.99, min=0.0, max=1.0, doc="leak (1 = pure integrator)"),
    Param("loop", False, doc="loop closed (true) or open (false)"),
    Param("mode_gain", 1.0, min=0.0, max=10.0, size=5, doc="per-mode gain multiplier"),
    Param("nmodes", 5, min=1, max=19, readonly=True, doc="controlled modes"),
)


def main(loop: str, proc: str, rate_hz: float, history: int = 0) -> int:
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    pb = ParamBlock.create(loop, proc, PARAMS)
    st = StatusBlock.create(loop, proc, extra=("residual_rms", "gain_used", "param_frame", "param_time_ns"))
    # one writer per stream: ctrl's stand-in writes modeval, another process its own output
    out = streams.create(f"{loop}_modeval" if proc == "ctrl" else f"{loop}_{proc}out", (5,), "float32", history=history)
    frame = np.zeros(5, np.float32)
    period = 1.0 / rate_hz
    last_version, p = -1, None
    st.set_state("running")
    print("ready", flush=True)
    next_t = time.monotonic()
    try:
        while not stop:
            t0 = time.monotonic_ns()
            if pb.version != last_version:
                last_version, p = pb.read()
                st.set_extra("param_frame", st.loop_count + 1)
                st.set_extra("param_time_ns", float(t0))
            frame[0], frame[1] = out.cnt + 1, p.gain
            out.write(frame)
            st.set_extra("gain_used", p.gain)
            st.set_extra("residual_rms", 0.01 * p.gain)
            next_t += period
            missed = 0
            delay = next_t - time.monotonic()
            if delay < 0:
                missed = int(-delay // period)
                next_t += missed * period
                delay = max(next_t - time.monotonic(), 0.0)
            st.tick(time.monotonic_ns() - t0, missed)
            time.sleep(delay)
    finally:
        st.set_state("stopped")
        out.close()
        streams.remove(f"{loop}_modeval")
        pb.unlink()
        st.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], float(sys.argv[3]), *(int(a) for a in sys.argv[4:5])))
