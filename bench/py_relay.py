"""One process of the Python stream relay: ``python bench/py_relay.py ROLE JSON``.

Roles: ``source`` writes hop 0 (paced at ``rate_hz``, or free-running: the next frame as soon
as the sink acknowledged the previous one), ``relay`` waits on hop i-1 and writes hop i
carrying the source stamp, ``sink`` waits on the last hop and records, per frame, receive time
minus source time (CLOCK_MONOTONIC ns). Each prints {"event": "ready"} once registered; the
source then waits for a line on stdin before it starts.
"""

from __future__ import annotations

import gc
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import streams  # noqa: E402
import streams.layout  # noqa: E402


def _ready() -> None:
    print(json.dumps({"event": "ready", "pid": os.getpid()}), flush=True)


def source(out: str, ack: str, frames: int, rate_hz: float, nelem: int) -> None:
    dst = streams.open(out, (nelem,), np.float32)
    buf = np.zeros(nelem, np.float32)
    ack_s = streams.open(ack)
    rd = streams.Reader(ack_s)
    _ready()
    sys.stdin.readline()
    gc.disable()
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    nxt = time.monotonic()
    for k in range(1, frames + 1):
        if period:
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        elif k > 1:
            rd.wait(5.0)
        buf[0] = k
        dst.write(buf)  # its own origin: source_cnt = k, source_time_ns = write time
    rd.close()


def relay(inp: str, out: str, nelem: int, bare: bool = False) -> None:
    src = streams.open(inp, (nelem,), np.float32)
    dst = streams.open(out, (nelem,), np.float32)
    buf = np.empty(nelem, np.float32)
    rd = streams.Reader(src)
    wait, read_into, write, ok = rd.wait, src.read_into, dst.write, streams.OK
    _ready()
    gc.disable()
    if bare:
        sys.stdin.readline()  # every reader is registered now
        bare_relay(rd, src, dst)
        return
    while True:
        if wait(None).status is not ok:
            break
        st = read_into(buf)
        write(buf, source_cnt=st.source_cnt, source_time_ns=st.source_time_ns)
    rd.close()


def bare_relay(rd, src, dst) -> None:
    """The floor of Python itself: semaphore wait, payload and stamp copy, posts; no checks,
    no seqlock, no accounting (reaches into the package's internals on purpose)."""
    acquire = rd._sem.acquire
    h_in, h_out, p_in, p_out = src._h, dst._h, src._payload, dst._payload
    dst._poster.refresh(dst._m.mm, h_out)
    posts = dst._poster.posts
    fw = streams.layout.WORD_FRAMES_WRITTEN
    while True:
        acquire()
        p_out[:] = p_in
        h_out[fw:fw + 4] = h_in[fw:fw + 4]
        for post in posts:
            post()


def sink(inp: str, ack: str, frames: int, rate_hz: float, nelem: int, out_file: str) -> None:
    src = streams.open(inp, (nelem,), np.float32)
    ack_s = streams.open(ack)
    buf = np.empty(nelem, np.float32)
    one = np.zeros(1, np.float32)
    lat = np.full(frames, -1, np.int64)
    rd = streams.Reader(src)
    wait, read_into, now, ok = rd.wait, src.read_into, time.monotonic_ns, streams.OK
    free = rate_hz <= 0
    _ready()
    gc.disable()
    scnt = 0
    while scnt < frames:
        if wait(10.0).status is not ok:
            break
        st = read_into(buf)
        t = now()
        scnt = st.source_cnt
        if 1 <= scnt <= frames:
            lat[scnt - 1] = t - st.source_time_ns
        if free:
            ack_s.write(one)
    np.save(out_file, lat)
    rd.close()
    print(json.dumps({"event": "done", "received": int((lat >= 0).sum())}), flush=True)


ROLES = {"source": source, "relay": relay, "sink": sink}

if __name__ == "__main__":
    ROLES[sys.argv[1]](**json.loads(sys.argv[2]))
