"""The one driver of every compiled loop: call it with stop signals blocked, act on what it returns.

A process builds its bundles, hands its loop and a table of its own handlers to `Runner`, and
calls `Runner.serve`; everything else is here, written once for all five processes:

- stop signals: SIGTERM and SIGINT are *blocked* while the compiled loop runs (Python's handler
  cannot run inside it), and the loop polls ``sigpending`` after every wait; when one is pending
  it returns R_STOP, Python unblocks, the handler runs (``rt.alive = False``), and the process
  stops. A stop takes at most one wait slice (``timeout``) plus one frame;
- the input: a timeout, a dead writer, a re-created or torn segment (the state ``waiting`` and
  its reason, re-attach, the input bundle rebuilt), the end of a gap (R_DONE);
- the outputs: their readers' semaphore tables (R_SLOTS);
- housekeeping (R_HOUSEKEEP, about every 250 ms): dead readers' slots, then each process's own
  periodic work (`Runner.periodic`).

A process's table (`serve`'s ``on``) handles its own codes (parameters, calibration, watchdog,
events) or replaces a shared handler.
"""

from __future__ import annotations

import signal
import time

import numpy as np

import streams
from rtc.errors import RTCError
from rtc.fast import core
from rtc.fast.bind import In, SemTable, link_in, link_isio_in, link_isio_out, link_out, new_drv, stand_in_in
from rtc.fast.libc import sem_close_ptr, sem_open_ptr
from streams import isio

__all__ = ["Runner", "STOP_SIGNALS", "SIGMASK"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
SIGMASK = sum(1 << (int(s) - 1) for s in STOP_SIGNALS)


class Runner:
    """State shared by a process's compiled loop and its Python handlers.

    Parameters
    ----------
    rt : rtc.runtime.proc.RTProcess
    inputs : streams.Stream, a list of them, or None
        What the loop waits on: one stream (``inp`` is its `In` bundle, rebuilt after a
        re-attach), several on one semaphore (dmcomb: ``reader.streams``), or none (camsim, the clock).
    outputs : list of streams.Stream
        Streams the loop writes; ``outs`` are their `Out` bundles (same order).
    buf : ndarray, optional
        The single input's copy of the latest frame (a new one by default).
    timeout : float
        s, one wait at most before the loop returns to Python (the gap checks).
    """

    def __init__(self, rt, inputs=None, outputs=(), buf: np.ndarray | None = None, timeout: float = 0.2,
                 semindex: int | None = None):
        self.rt = rt
        self.isio = isinstance(inputs, isio.IsioStream)  # an ImageStreamIO input: wait on one of its semaphores
        self.semindex = semindex
        if self.isio:
            self.reader = inputs.reader(semindex)
            self._sem = 0  # the semaphore lives in the stream's file: nothing to close
        else:
            self.reader = streams.Reader(inputs) if inputs is not None else None
            self._sem = sem_open_ptr(self.reader.sem_name) if self.reader else 0
        self.ctl = core.new_ctl(timeout, SIGMASK)
        self.drv = new_drv(self.ctl, self.reader.sem if self.isio else self._sem, rt.params, rt.status)
        if len(outputs) > core.MAX_OUTPUTS:
            raise ValueError(f"at most {core.MAX_OUTPUTS} outputs, got {len(outputs)}")
        # an ImageStreamIO output has no reader table: its writes post every semaphore of its file
        self.tables = [None if isinstance(s, isio.IsioStream) else SemTable(s) for s in outputs]
        self.outs = tuple(link_isio_out(s) if t is None else link_out(s, t) for s, t in zip(outputs, self.tables))
        self.single = isinstance(inputs, streams.Stream) or self.isio
        self.inp: In | None = (link_isio_in if self.isio else link_in)(inputs, buf) if self.single else None
        self.cals = (stand_in_in((1,), np.int64).hdr,)  # headers of the calibration streams watched (`watch`)
        self._watched: tuple = ()
        self.periodic: list = []  # the process's own housekeeping, after the shared one
        self.back_state = lambda: "running"  # the state a process returns to after a gap
        self.refresh_slots()
        if self.single:
            self.ctl[core.C_ACC] = inputs.cnt

    def watch(self, *cal_streams: streams.Stream) -> None:
        """Calibration streams whose new frames the loop hands to Python (R_CALIB) before a frame.

        With none, the views of the ones watched so far are dropped (before one is re-attached).
        """
        if len(cal_streams) > core.MAX_CALS:
            raise ValueError(f"at most {core.MAX_CALS} calibration streams, got {len(cal_streams)}")
        if cal_streams:
            self._watched = cal_streams
        self.cals = tuple(s.header_words() for s in cal_streams) or (stand_in_in((1,), np.int64).hdr,)

    def take_generation(self, cal, out: dict):
        """Take the loop's current calibration generation into ``out`` (a `rtc.calib.products.Follower`).

        The loop watches calgen (the first stream given to `watch`: ctl[C_CAL]); the views are
        dropped while `take` may re-attach it. A generation that cannot be read whole is logged and
        skipped (the products in use stay); returns the generation taken, or None.
        """
        watched = self._watched
        self.watch()
        try:
            return cal.take(out)
        except RTCError as exc:
            self.rt.log.error("calibration not taken, the products in use stay: %s", exc)
            cal.seen = cal.calgen.cnt
            return None
        finally:
            self.ctl[core.C_CAL] = cal.seen
            self.watch(*watched)

    @property
    def input(self) -> streams.Stream:
        return self.reader.stream if self.isio else self.reader.streams[0]

    # ------------------------------------------------------------------ calling the loop
    def call(self, loop, args) -> int:
        """Run the compiled loop with the stop signals blocked; return its code."""
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            return loop(*args)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # a pending stop runs its handler now

    def compile(self, loop, args) -> None:
        """Compile (or load from the cache) the loop before the process joins the loop."""
        self.ctl[core.C_DRY] = 1
        code = loop(*args)
        self.ctl[core.C_DRY] = 0
        if code != core.R_DRY:
            raise AssertionError(f"a dry call of {loop} returned {core.REASONS[code]}")
        if self.single:  # frames written while compiling are not news (as for a reader that registers now)
            self.ctl[core.C_ACC] = self.input.cnt

    def serve(self, name: str, loop, args, on: dict | None = None) -> None:
        """Run the compiled loop until the process stops, then release; ``args()`` gives its bundles.

        A code in ``on`` runs that handler (the process's own, replacing the shared one for that
        code); any other goes to `handle`; a code nobody handles is a bug and raises.
        """
        on = on or {}
        try:
            while self.rt.alive:
                code = self.call(loop, args())
                if code in on:
                    on[code]()
                elif not self.handle(code):
                    raise AssertionError(f"{name}'s loop returned {core.REASONS[code]}, which nobody handles")
        finally:
            self.release()

    # ------------------------------------------------------------------ shared handlers
    def refresh_slots(self) -> None:
        """Re-open the semaphores of every output's readers."""
        for i, t in enumerate(self.tables):
            if t is not None:
                t.refresh()
                self.ctl[core.C_SLOTS + i] = t.version

    def handle(self, code: int) -> bool:
        """Act on a code every process shares; False if the code is the process's to handle."""
        rt = self.rt
        if code == core.R_STOP:
            rt.alive = False
        elif code == core.R_TIMEOUT and self.isio:
            self._isio_gap()
        elif code == core.R_TIMEOUT:
            res = self.reader.check_idle() or streams.WaitResult(streams.TIMEOUT, None, 0)
            rt.input_gap(self.reader, res)
            if res.status == streams.RECREATED:
                self._reattached()
            self.ctl[core.C_ONE] = 1  # tell us when frames are back
        elif code == core.R_RECREATED:
            rt.input_gap(self.reader, streams.WaitResult(streams.RECREATED, None, 0))
            self._reattached()
            self.ctl[core.C_ONE] = 1
        elif code == core.R_SLOTS:
            self.refresh_slots()
        elif code == core.R_DONE:
            rt.input_back(self.back_state())
        elif code == core.R_HOUSEKEEP:
            self.housekeep()
        elif code == core.R_TORN:
            self.torn()
        else:
            return False
        return True

    def _reattached(self) -> None:
        """After the input was re-attached: rebuild its bundle; every frame of the new segment is new."""
        if self.single and not self.input.obsolete:
            self.inp = link_in(self.input, self.inp.buf)
            self.ctl[core.C_ACC] = 0

    def _isio_gap(self) -> None:
        """No frame from the ImageStreamIO input: say so; if its file was re-created (a driver restart) or
        removed, wait for it (state ``waiting``) and follow the new one."""
        rt, s = self.rt, self.reader.stream
        rt.status.heartbeat()
        self.ctl[core.C_ONE] = 1  # tell us when frames are back
        why = s.recreated()
        if why is None:
            rt._gap("waiting", f"no frame from ImageStreamIO stream {s.name}; holding the last output")
            return
        rt._gap("waiting", f"for ImageStreamIO stream {s.name} ({'re-created' if why is isio.RECREATED else 'removed'})")
        self.reader.close()
        while rt.alive:
            try:
                s.reattach()
                break
            except (isio.StreamNotFoundError, isio.StreamFormatError):
                rt.status.heartbeat()
                time.sleep(0.05)
            except isio.StreamMismatchError as exc:
                rt.log.error("%s; waiting for a stream of the conf's shape and dtype", exc)
                rt.status.heartbeat()
                time.sleep(0.5)
        if not rt.alive:
            self.reader = s.reader(self.semindex)  # released by `release`
            return
        self.reader = s.reader(self.semindex)
        self.drv.sem[0] = self.reader.sem
        self.inp = link_isio_in(s, self.inp.buf)
        self.ctl[core.C_ACC] = 0  # every frame of the new stream is new
        rt.log.info("ImageStreamIO stream %s re-attached (semaphore %d)", s.name, self.reader.semindex)

    def torn(self) -> None:
        """The input's writer stayed mid-write (~2 s): drop that frame, say so, wait for the next."""
        s = self.input
        self.rt.input_gap(self.reader, streams.WaitResult(streams.WRITER_DEAD, s, 0))
        self.rt.log.error("stream %r: its writer (pid %d) stayed in the middle of a write; frame %d dropped",
                          s.name, s.writer_pid, s.cnt)
        if self.single:
            self.ctl[core.C_ACC] = s.cnt
        self.ctl[core.C_ONE] = 1

    def housekeep(self) -> None:
        """Periodic work off the hot path: a missed-frame sample of the status (the last 10 s), the slots of
        output readers that died (without waiting for their lock), then the process's own."""
        self.rt.status.sample()
        for t in filter(None, self.tables):  # an ImageStreamIO output has no table
            t.stream.reclaim_dead_readers()  # lock-free unless a reader died; never waits for the lock
        for f in self.periodic:
            f()

    # ------------------------------------------------------------------ tear-down
    def release(self) -> None:
        """Close the semaphore pointers and the reader, drop the views of the blocks (before they are closed)."""
        for t in filter(None, self.tables):
            t.close()
        if self._sem:
            sem_close_ptr(self._sem)
        self._sem = 0
        if self.reader is not None:
            self.reader.close()
        self.drv = self.outs = self.inp = self.cals = None


def now_ns() -> int:
    return time.monotonic_ns()
