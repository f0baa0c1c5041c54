"""The time from ``rtc set`` to the frame in which ctrl first uses the new value, exactly.

A separate client process (`SETTER`, a gateway `Client`, as ``rtc set`` would be) reads the
camera's ``frames_written`` off the ``{loop}_wfsim`` header, takes ``time.monotonic_ns()`` and
makes the set; ctrl stamps the first frame it processes with the new parameter-block version in
its status extras: ``param_version``, ``param_frame`` (that frame's source counter, i.e. the
camera frame it derives from) and ``param_ns`` (CLOCK_MONOTONIC ns when ctrl began processing
it). CLOCK_MONOTONIC is system-wide, so on one machine

* set -> use time = ``param_ns`` - the client's time just before its set call;
* set -> use frames = ``param_frame`` - the camera's frames_written at that moment (1: the very
  next camera frame already ran with the new value).
"""

from __future__ import annotations

import subprocess
import sys
import time

from rtc import config
from rtc.params import ParamBlock, StatusBlock

__all__ = ["SETTER", "start_setter", "time_set"]

SETTER = """
import sys, time
import streams
from rtc.gateway import Client
cam = streams.open(sys.argv[3])
with Client(sys.argv[1], [sys.argv[2]], timeout=5.0) as c:
    print("ready", flush=True)
    for line in sys.stdin:
        n = cam.cnt
        t = time.monotonic_ns()
        c.set("ctrl", "gain", float(line))
        print(t, time.monotonic_ns(), n, flush=True)
"""


def start_setter(conf, endpoint: str) -> subprocess.Popen:
    """Start the setter client process; return it once its session is open."""
    p = subprocess.Popen([sys.executable, "-c", SETTER, conf.loop.name, endpoint, f"{conf.loop.name}_wfsim"],
                         cwd=str(config.PROJECT_ROOT), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline().strip()
    if line != "ready":
        p.kill()
        raise RuntimeError(f"the setter client did not start (said {line!r})")
    return p


def time_set(conf, setter: subprocess.Popen, gain: float, timeout: float = 5.0) -> dict | None:
    """Have `setter` set ctrl.gain to `gain`; return the set -> first-use figures, None if not seen.

    Returns
    -------
    dict
        ``ms`` (set call -> ctrl began the first frame using it), ``frames`` (camera frames from
        the set to that frame), ``ack_ms`` (the set's reply round trip), ``version``.
    """
    pb = ParamBlock.open(conf.loop.name, "ctrl")
    st = StatusBlock.open(conf.loop.name, "ctrl")
    try:
        v0 = pb.version
        setter.stdin.write(f"{gain}\n")
        setter.stdin.flush()
        t_call, t_ack, cam_cnt = (int(x) for x in setter.stdout.readline().split())
        target = pb.version
        if target == v0:
            return None  # the set changed nothing (same value?): nothing to time
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ex = st.snapshot()["extra"]
            if int(ex["param_version"]) >= target:
                if int(ex["param_version"]) != target:
                    return None  # another set came in between: this one is not timed
                return {"ms": (int(ex["param_ns"]) - t_call) / 1e6, "frames": int(ex["param_frame"]) - cam_cnt,
                        "ack_ms": (t_ack - t_call) / 1e6, "version": target}
            time.sleep(0.001)
        return None
    finally:
        pb.close()
        st.close()
