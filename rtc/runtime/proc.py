"""The life of a real-time process: arguments, logging, signals, parameter and status blocks.

Every process in `processes/` reads top to bottom the same way::

    rt = RTProcess("mvm", PARAMS, argv, extra=("residual_rms",))
    ... open streams, warm up kernels ...
    rt.running_now()
    while rt.alive:
        wait, work, post
        rt.status.tick(...)
    rt.close()

`RTProcess` owns what is common: ``--conf`` parsing and validation (a bad conf stops here, before
any segment exists), a log file in the run folder, SIGTERM/SIGINT turned into a clean stop, the
parameter block (declared once, as a table, in the process module) and the status block, waiting
for input streams that another process has not created yet, and the real-time settings of the
interpreter (timer slack, no cyclic GC in the loop).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import importlib
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.params import ParamBlock, StatusBlock

__all__ = ["RTProcess", "stream_name", "stream_history", "dm_channel", "dm_output", "nchannels", "NCHANNELS"]

NCHANNELS = 12  # dm{NN}disp00 .. 11: conf dm.channels' default (milk's DMcomb); `nchannels` is a conf's

_PR_SET_TIMERSLACK = 29


def stream_name(conf: config.Section, short: str) -> str:
    """The loop's name for a stream: ``{loop}_{short}`` (e.g. ``pl0_wfsim``)."""
    return f"{conf.loop.name}_{short}"


def stream_history(conf: config.Section, name: str) -> int:
    """Frames of history stream ``name`` (full name) needs: the gateway republishes it in batches,
    or the logger records it (``rtc.ops.record`` reads the ring: recordings without gaps; the flight
    recorder's ``logger.flight_streams`` too).

    ``zenoh.streams`` entries in batch mode and ``logger.streams`` name ``{loop}_NAME`` by its
    short name, or a full name (``dm00disp``); the largest ``history`` (frames) asked for is
    returned, 0 for any other stream.
    """
    depth = 0
    for s in conf.zenoh.streams:
        if s.mode == "batch" and name in (stream_name(conf, s.name), s.name):
            depth = max(depth, s.history)
    logged = (*conf.logger.streams, *(conf.logger.flight_streams if conf.logger.flight else ()))
    if any(name in (stream_name(conf, n), n) or (n == "dmdisp" and name == dm_output(conf)) for n in logged):
        depth = max(depth, conf.logger.history)
    return depth


def dm_output(conf: config.Section) -> str:
    """The combined DM stream, ``dm{NN}disp``."""
    return f"dm{conf.loop.dm_index:02d}disp"


def nchannels(conf: config.Section) -> int:
    """The DM channels of ``conf`` (dm.channels; NCHANNELS for a conf without the section)."""
    return int(conf.dm.channels)


def dm_channel(conf: config.Section, channel: int) -> str:
    """A DM channel stream, ``dm{NN}disp{CC}``."""
    n = nchannels(conf)
    if not 0 <= channel < n:
        raise ValueError(f"DM channel {channel} does not exist; channels are 0..{n - 1} (conf dm.channels)")
    return f"dm{conf.loop.dm_index:02d}disp{channel:02d}"


_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _lock_memory() -> str:
    """Lock the process's pages in RAM (no page fault, swap-in or compaction stall in the loop)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            return os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        return str(exc)
    return ""


def _set_timer_slack(ns: int = 1) -> None:
    """Ask the kernel for tight sleeps (default slack is 50 us, a visible jitter at 1 kHz)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def settle_memory(conf, log) -> None:
    """Lock the pages in RAM (with a real-time priority) and move what exists out of the cyclic GC's way.

    `RTProcess.running_now` does it; a hot standby does it once before it waits (~0.2 s for a
    process of this size), so that its take-over does not pay it (`rtc.runtime.standby`).
    """
    if conf.loop.rt_priority:
        err = _lock_memory()
        if err:
            log.warning("cannot lock memory (%s): page faults may stall the loop", err)
    gc.collect()
    gc.freeze()


class RTProcess:
    """Common plumbing of one loop process.

    Parameters
    ----------
    name : str
        Process name (``camsim``, ``wfsproc``, ...): names its blocks, log and zenoh keys.
    params : sequence of rtc.params.Param, or a callable conf -> sequence
        The process's parameter table (a callable when limits or sizes come from the conf).
    argv : list of str, optional
        Command line (default ``sys.argv[1:]``): ``--conf FILE``.
    extra : tuple of str
        Process-specific status values (published in telemetry).
    initial : dict, optional
        Initial parameter values overriding the table's defaults (usually from the conf).
    """

    def __init__(
        self,
        name: str,
        params: Sequence,
        argv: Sequence[str] | None = None,
        extra: tuple[str, ...] = (),
        initial=None,
        description: str = "",
    ):
        ap = argparse.ArgumentParser(prog=f"python -m processes.{name}", description=description)
        ap.add_argument("--conf", default=str(config.DEFAULT_CONF), help="loop conf (YAML)")
        ap.add_argument("--standby", action="store_true",
                        help="a hot standby: load everything, block until the running process dies, take over")
        self.args = ap.parse_args(argv)
        self.name = name
        self.conf = config.load(self.args.conf)  # ConfigError: caught by run_main
        streams.access.configure(self.conf.loop.shm_group)  # the mode and group of every file made from now
        self.loop = self.conf.loop.name
        self.alive = True
        self._in_gap = False
        self.log_pending = ""
        self._log_setup()
        self.took_over_from = 0  # a standby that took over: the dead primary's pid
        if self.args.standby:
            from rtc.runtime.standby import wait_for_turn

            wait_for_turn(self)  # returns when the primary died (exits if stopped meanwhile)
        init = initial(self.conf) if callable(initial) else (initial or {})
        table = params(self.conf) if callable(params) else params
        init.update(self._inherited(table))
        self.params = ParamBlock.create(self.loop, name, table, initial=init)
        self.status = StatusBlock.create(self.loop, name, extra=extra)
        self.status.set_state("starting")
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        _set_timer_slack()
        self.log.info("pid %d, conf %s, loop %s", os.getpid(), self.conf.path, self.loop)
        self._say_provenance()
        if self.log_pending:
            self.log.warning(self.log_pending)

    # ----------------------------------------------------------------- set-up
    def _say_provenance(self) -> None:
        """Log and journal what this process runs: commit, conf hash, calibration generation
        (`rtc.telemetry.provenance`; the gateway copies the journal into the database)."""
        from rtc.telemetry import journal
        from rtc.telemetry.provenance import provenance

        prov = provenance(self.conf)
        self.provenance = prov
        self.log.info("runs commit %s, conf hash %s, calibration generation %d", prov["commit"], prov["conf_hash"],
                      prov["calibration_generation"])
        try:
            journal.append(self.conf, "start", self.name, proc=self.name, pid=os.getpid(), **prov)
        except OSError as exc:  # a read-only run dir must not stop a process
            self.log.warning("could not journal the start: %s", exc)

    def _log_setup(self) -> None:
        logdir = Path(self.conf.loop.run_dir) / "logs"
        logdir.mkdir(parents=True, exist_ok=True)
        self.log = logging.getLogger(self.name)
        self.log.setLevel(logging.INFO)
        fmt = logging.Formatter(f"%(asctime)s {self.name}[%(process)d] %(levelname)s %(message)s")
        fh = logging.FileHandler(logdir / f"{self.name}.log")
        fh.setFormatter(fmt)
        sh = logging.StreamHandler(sys.stderr)
        sh.setFormatter(fmt)
        self.log.handlers[:] = [fh, sh]
        self.log.propagate = False

    def _inherited(self, table) -> dict:
        """Values a crashed predecessor left in its parameter block (a restart keeps the tuning).

        Only a block whose owner is dead is taken up (a clean stop removes its block, so a fresh
        start gets the conf's values); each value is checked against this table and dropped if
        it does not fit (a parameter renamed, resized or out of the new range).
        """
        try:
            old = ParamBlock.open(self.loop, self.name)
        except Exception:  # no block, or an unreadable one: nothing to inherit
            return {}
        try:
            if old.owner_alive():
                return {}
            values = old.values()
        finally:
            old.close()
        kept = {}
        for p in table:
            if p.readonly or not hasattr(values, p.name):
                continue
            v = getattr(values, p.name)
            try:
                p.validate(v, f"{self.loop}.{self.name}.{p.name}")
            except Exception:
                continue
            kept[p.name] = v
        if kept:
            self.log_pending = f"took up the parameters of a crashed predecessor: {', '.join(sorted(kept))}"
        return kept

    def _on_signal(self, signum, frame) -> None:
        self.alive = False

    def open_input(self, name: str, shape=None, dtype=None, timeout: float = 60.0) -> streams.Stream:
        """Open a stream another process writes, waiting (heartbeat on) until it exists."""
        deadline = time.monotonic() + timeout
        self.status.set_state("waiting", f"for stream {name}")
        while True:
            try:
                return streams.open(name, shape=shape, dtype=dtype)
            except streams.StreamNotFoundError:
                if not self.alive or time.monotonic() > deadline:
                    raise RTCError(f"{self.name}: input stream '{name}' did not appear within {timeout:.0f} s") from None
                self.status.heartbeat()
                time.sleep(0.05)

    def history(self, name: str) -> int:
        """Frames of history to create stream ``name`` with (`stream_history` of this conf)."""
        return stream_history(self.conf, name)

    def create_output(self, name: str, shape, dtype) -> streams.Stream:
        """Create (or re-create) a stream this process writes, with the history the conf asks for."""
        return streams.create(name, shape, dtype, history=self.history(name))

    def open_or_create(self, name: str, shape, dtype, fill: float = 0.0) -> streams.Stream:
        """Open a stream (e.g. a DM channel, a calibration product) or create it, zero-filled.

        Used for streams that another tool writes later: whoever comes first creates them, and
        what is already there (a held DM command, a loaded calibration) is kept. A stream created
        here gets the history the conf asks for (`stream_history`).
        """
        return streams.open_or_create(name, shape, dtype, fill=fill, history=self.history(name))

    def input_gap(self, reader: streams.Reader, res: streams.WaitResult) -> None:
        """Handle a wait that brought no frame: say so in the status, re-attach re-created inputs.

        The process holds its last output meanwhile; `input_back` clears the state on the next frame.
        """
        self.status.heartbeat()
        if res.status == streams.RECREATED:
            try:
                reader.reattach()
                self.log.info("input re-created: re-attached")
            except streams.StreamError as exc:  # removed, not yet back: retry on the next wait
                self._gap("waiting", f"input gone ({exc})")
                time.sleep(0.05)
        elif res.status == streams.WRITER_DEAD:
            self._gap("waiting", "input writer dead; holding the last output")
        elif res.status == streams.TIMEOUT:
            self._gap("waiting", "no input frame; holding the last output")

    def _gap(self, state: str, reason: str) -> None:
        if not self._in_gap:
            self.log.warning(reason)
        self._in_gap = True
        self.status.set_state(state, reason)

    def camera_steps(self, reader: streams.Reader, camera: streams.Stream, on_params):
        """The loop of a Python helper that steps once per camera frame (disturb, aores), written once.

        Yields ``(advance, source_cnt, source_time_ns)`` for each new camera frame: ``advance`` is the
        camera frames since the last step (>= 1; frames the helper did not see still count).
        Before a frame, a new parameter version calls ``on_params()``; a true answer restarts the
        count (the helper's process starts again from its seed). Gaps are reported as for the RT
        processes, and each step is ticked in the status when the caller resumes the generator.
        """
        version = self.params.version
        last_cnt = None
        while self.alive:
            res = reader.wait(0.2)  # SIGTERM during the wait returns TIMEOUT; self.alive says what to do
            if res.status != streams.OK:
                self.input_gap(reader, res)
                continue
            self.input_back()
            t0 = time.monotonic_ns()
            if self.params.version != version:
                version = self.params.version
                if on_params():
                    last_cnt = None
            src_cnt, src_t = camera.cnt, camera.write_time_ns
            advance = 1 if last_cnt is None else src_cnt - last_cnt
            if advance < 1:  # a frame already taken (its wake-up came after we read it): nothing new
                continue
            last_cnt = src_cnt
            yield advance, src_cnt, src_t
            self.status.tick(time.monotonic_ns() - t0, missed=res.missed)

    def input_back(self, state: str = "running") -> None:
        """After a gap: back to `state` (cheap no-op when there was no gap)."""
        if self._in_gap:
            self._in_gap = False
            self.status.set_state(state, "")
            self.log.info("input back")

    def running_now(self, priority_offset: int = 0) -> None:
        """Mark the end of set-up: real-time priority, no cyclic GC pauses, state running.

        `priority_offset` raises this process above the conf's priority (camsim, the clock, takes
        +1 so that no step of the chain it drives can delay a frame's sample or release). The
        process is pinned to ``loop.camsim_cpus`` (camsim) or ``loop.chain_cpus`` (the others)
        when the conf names any.
        """
        self.take_cpu(priority_offset)
        settle_memory(self.conf, self.log)
        gc.disable()
        self.status.set_state("running")
        self.log.info("running")

    def take_cpu(self, priority_offset: int = 0) -> None:
        """Pin this process to its CPUs and take its SCHED_FIFO priority (`running_now`; a hot standby
        takes them before it waits, so that its wake-up and take-over are not queued behind others)."""
        cpus = self.conf.loop.camsim_cpus if self.name == "camsim" else self.conf.loop.chain_cpus
        if cpus:  # checked against this machine's online CPUs when the conf was loaded
            try:
                for tid in os.listdir("/proc/self/task"):  # every thread, not only this one
                    os.sched_setaffinity(int(tid), cpus)
                self.log.info("pinned to CPUs %s", ",".join(map(str, cpus)))
            except OSError as exc:  # a cpuset that excludes them
                self.log.warning("cannot pin to CPUs %s (%s): running on %s", ",".join(map(str, cpus)), exc,
                                 sorted(os.sched_getaffinity(0)))
        prio = self.conf.loop.rt_priority
        if prio:
            prio = min(prio + priority_offset, 99)
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (PermissionError, OSError) as exc:
                self.log.warning("cannot take SCHED_FIFO priority %d (%s): running time-shared", prio, exc)

    # ---------------------------------------------------------------- tear-down
    def close(self) -> None:
        self.status.set_state("stopped")
        self.log.info("stopped")
        self.params.close()
        self.status.close()
        self.params.unlink()
        self.status.unlink()


def run_main(body, name: str) -> int:
    """Run a process body, turning expected errors into one log line and exit code 2.

    Run as ``python -m processes.NAME``, the body is taken from the importable module
    ``processes.NAME`` instead of ``__main__``: numba's cache pickles the classes of ``__main__``
    (a loop's bundles) by value and never finds the compiled loop again, so every start compiled
    it anew (seconds; minutes on a loaded machine).
    """
    if getattr(body, "__module__", None) == "__main__":
        body = getattr(importlib.import_module(f"processes.{name}"), body.__name__)
    try:
        return body() or 0
    except RTCError as exc:  # ConfigError, CalibrationError, ...
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except streams.StreamError as exc:
        print(f"{name}: stream error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
