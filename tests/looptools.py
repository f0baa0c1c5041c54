"""Running a real loop from a test: a private conf, start, wait for conditions, stop and clean.

Every test loop gets its own loop name, DM index, run folder and zenoh port, so tests (and
people) running loops at the same time never touch each other's streams or semaphores::

    with running_loop(tmp_path, "t1", procs=("dmcomb", "camsim", "wfsproc", "mvm", "ctrl")) as conf:
        ...

The loop is stopped, and its segments, semaphores and blocks removed, even if the test fails.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import socket
import subprocess
import threading
import time
from pathlib import Path

import yaml

import streams
from rtc import config, optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.control.inject import modal_surface, write_channel
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

if __name__ != "looptools":  # one copy per process: two would hand out the same loop names and ports
    raise ImportError(f"import looptools (tests/ is on sys.path), not {__name__}")

_counter = itertools.count()

RT_PROCS = ("dmcomb", "camsim", "wfsproc", "mvm", "ctrl")


def _worker() -> tuple[int, int]:
    """(this pytest-xdist worker's number, the number of workers); (0, 1) without xdist."""
    w = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    return int(w[2:]) if w[2:].isdigit() else 0, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))


def _free_dm_index(start: int) -> int:
    """A DM index (10..99) no stream in /dev/shm uses, so concurrent test loops never share a DM.

    Each xdist worker draws from its own residue class: two workers never hand out the same index
    (a conf names its DM before its loop creates the stream, so /dev/shm alone cannot tell them).
    """
    used = {f[2:4] for f in os.listdir("/dev/shm") if f.startswith("dm") and f[2:4].isdigit()}
    w, nw = _worker()
    mine = [i for i in range(10, 100) if i % nw == w % nw]
    for k in range(len(mine)):
        idx = mine[(start + k) % len(mine)]
        if f"{idx:02d}" not in used:
            return idx
    raise RuntimeError(f"every DM index of worker {w} (10..99, {w} mod {nw}) is in use in /dev/shm")


_ports = itertools.count()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now, below Linux's ephemeral range (so no
    outgoing connection takes it meanwhile), from this xdist worker's own range (so no other
    worker hands it out before the first binds it)."""
    w, nw = _worker()
    span = 12000 // max(nw, 1)
    lo = 20000 + (w % nw) * span
    for _ in range(span):
        port = lo + (next(_ports) * 7 + os.getpid()) % span
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in 127.0.0.1:{lo}..{lo + span - 1}")


# The test loops sample the pupil on 64 px, not the default conf's 128: docs/model.md's convergence
# study gives errors of 7e-4..1.1e-3 at 64 for the loop's small aberrations (4e-2 at 4 rad RMS), and
# the camera's frame costs ~half the CPU. The smoke loop and the tests of the default conf itself run 128.
TEST_PUPIL_SAMPLES = 64


def make_conf(tmp: Path, name: str | None = None, overrides: dict | None = None,
              base: Path | str | None = None) -> config.Section:
    """Write a copy of conf/plwfs.yaml (or `base`) with a private loop name, DM, run folder and port; load it.

    `overrides` maps dotted keys to values, e.g. ``{"optics.detector.noise": False}``.
    """
    n = next(_counter)
    name = name or f"t{os.getpid() % 10000}x{n}"
    data = config.raw(base)  # a shipped conf with its base merged in
    data["loop"]["name"] = name
    data["loop"]["dm_index"] = _free_dm_index(os.getpid() + n)
    data["loop"]["run_dir"] = str(tmp / name)
    data["loop"]["calib_dir"] = str(tmp / name / "calib")
    data["loop"]["cache_dir"] = str(config.PROJECT_ROOT / "cache")  # the model cache is shared
    data["zenoh"]["listen"] = f"tcp/127.0.0.1:{free_port()}"
    data["optics"]["pupil_samples"] = TEST_PUPIL_SAMPLES
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for k in parents:
            node = node.setdefault(k, {})  # a section the base conf leaves to its defaults
        node[leaf] = value
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


@contextlib.contextmanager
def running_loop(tmp: Path, name: str | None = None, procs=RT_PROCS, overrides: dict | None = None,
                 conf: config.Section | None = None):
    """Start the loop's processes on a private conf; always stop and clean up after."""
    conf = conf or make_conf(Path(tmp), name, overrides)
    try:
        runctl.start(conf, procs, timeout=180.0)
        yield conf
    finally:
        runctl.stop(conf, quiet=True)


class _Pipes:
    """A spawned helper's stdout as a queue of lines and its stderr as text, each drained by a thread
    (so a helper that goes quiet cannot block a reader past its deadline, and no pipe fills)."""

    def __init__(self, p: subprocess.Popen):
        self.lines: queue.Queue = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._pump, args=(p.stdout,), daemon=True).start()
        self._err = threading.Thread(target=self._drain, args=(p.stderr,), daemon=True)
        self._err.start()

    def _pump(self, f) -> None:
        with contextlib.suppress(ValueError, OSError):  # the pipe closed under it by a test's clean-up
            for line in f:
                self.lines.put(line)
        self.lines.put(None)  # end of output

    def _drain(self, f) -> None:
        with contextlib.suppress(ValueError, OSError):
            self.err.append(f.read())

    @staticmethod
    def of(p: subprocess.Popen) -> _Pipes:
        if getattr(p, "_pipes", None) is None:
            p._pipes = _Pipes(p)
        return p._pipes


def next_line(p: subprocess.Popen, timeout: float) -> str | None:
    """The next line a spawned helper prints within `timeout` s; None once its output ended.

    Raises TimeoutError if no line came. Read this way (not with ``p.stdout`` itself) a helper's
    output is drained as it comes, and lines already buffered are never waited for.
    """
    pipes = _Pipes.of(p)
    try:
        line = pipes.lines.get(timeout=max(timeout, 0.0))
    except queue.Empty:
        raise TimeoutError(f"no line from {p.args!r} within {timeout} s") from None
    if line is None:
        pipes.lines.put(None)  # the end stays for the next reader
    return line


def helper_stderr(p: subprocess.Popen, timeout: float = 10.0) -> str:
    """What a spawned helper read with `next_line` wrote on stderr (all of it once it exited)."""
    pipes = _Pipes.of(p)
    pipes._err.join(timeout)
    return "".join(pipes.err)


def json_event(p: subprocess.Popen, event: str, timeout: float, who: str) -> dict:
    """Read a spawned helper's stdout until its JSON line whose "event" is ``event``; return it."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            text = next_line(p, deadline - time.monotonic())
        except TimeoutError:
            raise AssertionError(f"no {event!r} from {who} within {timeout} s") from None
        if text is None:
            raise AssertionError(f"{who} exited (rc {p.wait()}) before {event!r}: {helper_stderr(p)}")
        msg = json.loads(text)
        if msg.get("event") == event:
            return msg


def json_result(p: subprocess.Popen, timeout: float, who: str) -> dict:
    """Wait for a spawned helper to finish; its last JSON line (fails on a non-zero exit)."""
    _Pipes.of(p)
    try:
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise AssertionError(f"{who} still running after {timeout} s: killed") from None
    out = []
    while (line := next_line(p, 10)) is not None:
        if line.strip():
            out.append(line)
    err = helper_stderr(p)
    assert p.returncode == 0, f"{who} failed (rc {p.returncode}): {err}"
    assert out, f"{who} printed nothing: {err}"
    return json.loads(out[-1])


def process_gone(pid: int) -> bool:
    """True once ``pid`` has exited (a zombie, not yet reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in "ZX"
    except FileNotFoundError:
        return True


def next_frames(stream: streams.Stream, n: int, timeout: float = 30.0) -> list:
    """The next ``n`` frames written to ``stream``, each a new one (woken by its semaphore; reading in
    a tight loop instead gives the same frame several times, an average of one or two frames)."""
    out = []
    deadline = time.monotonic() + timeout
    with streams.Reader(stream) as rd:
        while len(out) < n:
            assert time.monotonic() < deadline, f"{len(out)} of {n} new frames of {stream.name} in {timeout} s"
            if rd.wait(1.0):
                out.append(stream.read().data.copy())
    return out


def wait_for(predicate, timeout: float, what: str, period: float = 0.02):
    """Poll `predicate` until it returns a truthy value (returned) or fail naming `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(period)


def _loop_name(loop) -> str:
    return loop if isinstance(loop, str) else loop.loop.name


def status(loop, proc: str) -> dict:
    """``proc``'s status block now (`rtc.params.StatusBlock.snapshot`), opened and closed; `loop`
    is a conf or a loop name."""
    with StatusBlock.open(_loop_name(loop), proc) as st:
        return st.snapshot()


def wait_processed(loop, proc: str, n: int, timeout: float = 30.0) -> int:
    """Wait until ``proc`` has processed ``n`` more frames than now (its status block's frame
    counter); return the counter then. What a test waits for after a change a process takes
    at its next frames (a parameter, a stream written by hand), instead of sleeping."""
    n0 = status(loop, proc)["loop_count"]
    return wait_for(lambda: (c := status(loop, proc)["loop_count"]) >= n0 + n and c, timeout,
                    f"{proc} of loop {_loop_name(loop)} to process {n} more frames (from frame {n0})")


def wait_heard(loop, procs, timeout: float = 10.0) -> None:
    """Wait until each of ``procs`` has ticked or woken from a wait since now (its heartbeat is
    newer): every one of them has looked at its inputs again (a starved process beats too)."""
    t0 = time.monotonic_ns()

    def beat_after(proc: str) -> bool:
        before = time.monotonic_ns()  # the snapshot's age is taken later: beat >= before - age
        return before - status(loop, proc)["heartbeat_age_s"] * 1e9 > t0
    wait_for(lambda: all(beat_after(p) for p in procs), timeout,
             f"{', '.join(procs)} of loop {_loop_name(loop)} to beat again")


def wait_written(stream: streams.Stream, n: int, timeout: float = 30.0) -> int:
    """Wait until ``stream`` has ``n`` more frames written than now (its frame counter); return it.
    What a test waits for to let the processes that read the stream have their chance."""
    c0 = stream.cnt
    return wait_for(lambda: stream.cnt >= c0 + n and stream.cnt, timeout,
                    f"{n} more frames of {stream.name} (from frame {c0})")


def wait_logged(conf, proc: str, text: str, timeout: float = 30.0) -> None:
    """Wait until ``proc``'s log (``{run_dir}/logs/{proc}.log``) holds ``text``."""
    path = Path(conf.loop.run_dir) / "logs" / f"{proc}.log"
    wait_for(lambda: path.exists() and text in path.read_text(), timeout, f"{text!r} in {path}")


def inject_seen(conf, model, channel: int, surface, timeout: float = 30.0) -> float:
    """Write `surface` (um) into DM channel `channel`, wait until dmcomb has summed it into the DM
    (the loop open, the other channels flat) and return the DM's phase RMS (rad) then.

    A read straight after the write can still find the old sum: dmcomb may not have run yet."""
    want = 0.9 * model.phase_rms(surface)
    write_channel(conf, channel, surface)
    with streams.open(dm_output(conf)) as dm:
        return wait_for(lambda: (r := model.phase_rms(dm.read().data)) > want and r, timeout,
                        f"the surface of channel {channel:02d} on the DM")


TILT = 0.2  # rad RMS injected on channel 02 by `ClosedLoop`


class ClosedLoop:
    """A private loop, calibrated, with a static tilt injected and the loop closed."""

    def __init__(self, conf):
        self.conf = conf
        self.model = optics.load_model(conf)
        self.cal = synthetic_calibration(conf, self.model)  # what the loop runs with (cmat, rm, dmmodes)
        load_into_loop(conf, self.cal)
        zern = optics.modes.zernike(self.model, 1)
        inject_seen(conf, self.model, 2, modal_surface(zern, {2: TILT}, first_index=2))
        self.dm = streams.open(dm_output(conf))
        self.ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        self.ctrl.set("loop", True)
        self.wait_converged(10)

    def residual(self) -> float:
        return self.model.phase_rms(self.dm.read().data)

    def converged(self) -> bool:
        return self.residual() < 0.1 * TILT

    def wait_converged(self, timeout: float) -> float:
        t0 = time.monotonic()
        wait_for(self.converged, timeout, "the loop to correct the tilt")
        return time.monotonic() - t0

    def close(self):
        self.dm.close()
        self.ctrl.close()
