"""Worker processes for the multi-process stream tests: ``python streams_workers.py ROLE JSON``.

Each role prints JSON lines on stdout: {"event": "ready", ...} when it is set up, and its
result as the last line. Payloads carry their own checksum (see make_frame / check_frame).
"""

from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import streams  # noqa: E402

_MIX = np.uint64(0x9E3779B97F4A7C15)


def make_frame(k: int, out: np.ndarray) -> None:
    """Fill uint64 ``out`` for frame ``k``: out[0] = k, a k-dependent body, out[-1] = xor of the rest."""
    n = out.size
    out[0] = k
    out[1:-1] = (np.arange(1, n - 1, dtype=np.uint64) + np.uint64(k)) * _MIX
    out[-1] = np.bitwise_xor.reduce(out[:-1])


def check_frame(a: np.ndarray) -> bool:
    """True if ``a`` is an untorn frame made by make_frame (its checksum and body agree)."""
    if np.bitwise_xor.reduce(a[:-1]) != a[-1]:
        return False
    k = np.uint64(a[0])
    return bool(np.array_equal(a[1:-1], (np.arange(1, a.size - 1, dtype=np.uint64) + k) * _MIX))


def say(**msg) -> None:
    print(json.dumps(msg), flush=True)


def role_writer(name: str, frames: int, period_s: float = 0.0, create: bool = False,
                size: int = 4096) -> None:
    """Write ``frames`` checksummed frames, one every ``period_s``, then exit."""
    s = streams.create(name, (size,), np.uint64) if create else streams.open(name, (size,), np.uint64)
    buf = np.empty(size, np.uint64)
    say(event="ready", pid=os.getpid())
    for k in range(1, frames + 1):
        make_frame(k, buf)
        s.write(buf)
        if period_s:
            time.sleep(period_s)
    say(event="done", cnt=s.cnt)


def role_forever_writer(name: str, period_s: float = 0.001, shape=(19,)) -> None:
    """Create ``name``, hold its writer claim, and write frames until killed."""
    s = streams.create(name, tuple(shape), np.float32)
    s.claim()
    x = np.zeros(shape, np.float32)
    s.write(x)
    say(event="ready", pid=os.getpid())
    while True:
        x += 1
        s.write(x)
        time.sleep(period_s)


def role_checker(name: str, last: int, delay_s: float = 0.0) -> None:
    """Read until frame ``last``; count torn frames, frames read, and missed frames reported."""
    s = streams.open(name)
    out = np.empty(s.shape, s.dtype)
    good = torn = missed = reads = 0
    cnts = []
    with streams.Reader(s) as rd:
        start = s.cnt
        say(event="ready", pid=os.getpid(), sem=rd.sem_name)
        idle_since = time.monotonic()
        while True:
            res = rd.wait(10.0)
            # a loaded machine can take long to start the writer: until it writes, the stream has
            # none alive (the test made it and closed it), which a wait reports each 0.15 s slice
            waiting = res.status is streams.TIMEOUT or (res.status is streams.WRITER_DEAD and not reads)
            if waiting and time.monotonic() - idle_since < 200:
                continue
            if res.status is not streams.OK:
                say(event="result", error=f"wait returned {res.status.name}", reads=reads, missed=missed,
                    last_read=cnts[-1] if cnts else None, written=s.cnt, start=start)
                return
            idle_since = time.monotonic()
            missed += res.missed
            stamp = s.read_into(out)
            reads += 1
            cnts.append(stamp.cnt)
            if check_frame(out) and int(out[0]) == stamp.cnt:
                good += 1
            else:
                torn += 1
            if stamp.cnt >= last:
                break
            if delay_s:
                time.sleep(delay_s)
    say(event="result", start=start, good=good, torn=torn, missed=missed, reads=reads,
        distinct=len(set(cnts)), last=cnts[-1])


def role_idle_reader(name: str) -> None:
    """Register a reader on ``name`` and sleep until killed."""
    s = streams.open(name)
    rd = streams.Reader(s)
    say(event="ready", pid=os.getpid(), sem=rd.sem_name)
    time.sleep(600)


def role_reattacher(name: str) -> None:
    """Wait on ``name``; on RECREATED re-attach and report the new shape and first frame."""
    s = streams.open(name)
    with streams.Reader(s) as rd:
        say(event="ready", pid=os.getpid(), shape=list(s.shape))
        statuses = []
        while True:
            res = rd.wait(10.0)
            statuses.append(res.status.name)
            if res.status is streams.RECREATED:
                rd.reattach()
                continue
            if res.status is not streams.OK:
                break
            if len(s.shape) == 2:
                f = s.read()
                say(event="result", statuses=statuses, shape=list(s.shape), dtype=str(s.dtype),
                    data=f.data.tolist())
                return
            s.read()
    say(event="result", statuses=statuses, shape=list(s.shape))


def role_dies_mid_write(name: str, size: int = 64) -> None:
    """Create ``name``, write frame 1, start writing frame 2 (seq odd, half a payload), and die (SIGKILL)."""
    import signal

    from streams import layout as L
    s = streams.create(name, (size,), np.uint64)
    s.claim()
    buf = np.empty(size, np.uint64)
    make_frame(1, buf)
    s.write(buf)
    s._h[L.WORD_SEQ] += 1           # what Stream.write does first ...
    s.data[: size // 2] = 12345     # ... and half of the copy
    say(event="ready", pid=os.getpid())
    os.kill(os.getpid(), signal.SIGKILL)


def role_tool_writer(name: str, frames: int = 1, hold_s: float = 0.0, size: int = 64) -> None:
    """Open ``name`` as a tool does, write ``frames`` checksummed frames, keep it ``hold_s``, close."""
    s = streams.open(name, (size,), np.uint64)
    buf = np.empty(size, np.uint64)
    try:
        for _k in range(1, frames + 1):
            make_frame(s.cnt + 1, buf)
            s.write(buf)
    except streams.StreamError as exc:
        say(event="result", error=str(exc), kind=type(exc).__name__)
        return
    say(event="ready", pid=os.getpid())
    time.sleep(hold_s)
    cnt = s.cnt
    s.close()
    say(event="result", cnt=cnt)


def role_flock_holder(name: str, hold_s: float) -> None:
    """An outside process holding the reader-table flock of ``name`` for ``hold_s``; report the writer's progress."""
    import fcntl
    s = streams.open(name)
    fd = os.open(s.path, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    cnt0 = s.cnt
    say(event="ready", pid=os.getpid(), cnt=cnt0)
    time.sleep(hold_s)
    cnt1 = s.cnt
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    say(event="result", during=cnt1 - cnt0)


ROLES = {k[5:]: v for k, v in globals().items() if k.startswith("role_")}

if __name__ == "__main__":
    ROLES[sys.argv[1]](**json.loads(sys.argv[2]))
