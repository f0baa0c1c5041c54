"""The Python side of a compiled loop: call it with stop signals blocked, and act on what it returns.

Stop signals: SIGTERM and SIGINT are *blocked* while the compiled loop runs (Python's handler
cannot run inside it), and the loop polls ``sigpending`` after every wait; when one is pending
it returns R_STOP, Python unblocks, the handler runs (``rt.alive = False``), and the process
stops as it does on the Python path. A stop takes at most one wait slice (``timeout``) plus one
frame.

`Runner` handles the return codes every process shares (stop, timeout and re-created input:
the gap handling of `rtc.runtime.proc.RTProcess`; output reader tables; housekeeping); a process's
module handles its own (parameters, calibration, watchdog).
"""

from __future__ import annotations

import signal

import numpy as np

import streams
from rtc.fast import core
from rtc.fast.bind import SemTable, param_header, status_views
from rtc.fast.libc import sem_close_ptr, sem_open_ptr
from streams.liveness import pid_alive

__all__ = ["Runner", "STOP_SIGNALS", "SIGMASK"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
SIGMASK = sum(1 << (int(s) - 1) for s in STOP_SIGNALS)
SIGSET_WORDS = 16  # glibc sigset_t: 1024 bits


class Runner:
    """State shared by a process's compiled loop and its Python handlers.

    Parameters
    ----------
    rt : rtc.runtime.proc.RTProcess
    reader : streams.Reader
        The process's input reader (one stream, or several on one semaphore).
    outputs : list of streams.Stream
        Streams the loop writes; their reader tables are kept in ``tables`` (same order).
    timeout : float
        s, one wait at most before the loop returns to Python (the gap checks).
    """

    def __init__(self, rt, reader: streams.Reader, outputs, timeout: float = 0.2):
        self.rt = rt
        self.reader = reader
        self.ctl = core.new_ctl(timeout, SIGMASK)
        self.ts = np.zeros(2, np.int64)
        self.sigset = np.zeros(SIGSET_WORDS, np.int64)
        self.sem = sem_open_ptr(reader.sem_name)
        for s in outputs:
            if not s._claimed:  # opened, not created: name this process as the writer first
                s._claim()
        self.tables = [SemTable(s) for s in outputs]
        self.par_hdr = param_header(rt.params)
        self.q, self.ri, self.rt_ring, self.ex = status_views(rt.status)
        self.ctl[core.C_ACC] = reader.streams[0]._accounted
        self.ctl[core.C_NEXT_HK] = 0
        self.refresh_slots()
        self.back_state = lambda: "running"  # the state a process returns to after a gap

    # ------------------------------------------------------------------ calling the loop
    def call(self, kernel, args) -> int:
        """Run the compiled loop with the stop signals blocked; return its code."""
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            return kernel(*args)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # a pending stop runs its handler now

    def compile(self, kernel, args) -> None:
        """Compile (or load from the cache) the loop before the process joins the loop."""
        self.ctl[core.C_DRY] = 1
        code = kernel(*args)
        self.ctl[core.C_DRY] = 0
        assert code == core.R_DRY, code
        # frames written while compiling are not news (as for a reader that registers now)
        for s in self.reader.streams:
            s._accounted = s._announced = s.cnt
        self.ctl[core.C_ACC] = self.reader.streams[0].cnt

    def serve(self, name: str, kernel, args, on: dict | None = None) -> None:
        """Run the compiled loop until the process stops, then release; ``args()`` gives its arguments.

        A code in ``on`` runs that handler (the process's own, replacing the shared one for that
        code); any other goes to `handle`; a code nobody handles is a bug and raises.
        """
        on = on or {}
        try:
            while self.rt.alive:
                code = self.call(kernel, args())
                if code in on:
                    on[code]()
                elif not self.handle(code):
                    raise AssertionError(f"{name} fast loop returned {core.REASONS[code]}")
        finally:
            self.release()

    # ------------------------------------------------------------------ shared handlers
    def refresh_slots(self) -> None:
        """Re-open the semaphores of every output's readers."""
        for i, t in enumerate(self.tables):
            t.refresh()
            self.ctl[core.C_SLOTS + i] = t.version

    def handle(self, code: int) -> bool:
        """Act on a code every process shares; False if the code is the process's to handle."""
        rt = self.rt
        if code == core.R_STOP:
            rt.alive = False
        elif code == core.R_TIMEOUT:
            res = self.reader._check_idle() or streams.WaitResult(streams.TIMEOUT, None, 0)
            rt.input_gap(self.reader, res)
            self.ctl[core.C_ONE] = 1  # tell us when frames are back
        elif code == core.R_RECREATED:
            rt.input_gap(self.reader, streams.WaitResult(streams.RECREATED, None, 0))
            if not any(s.obsolete for s in self.reader.streams):
                self.reattached()
            self.ctl[core.C_ONE] = 1
        elif code == core.R_SLOTS:
            self.refresh_slots()
        elif code == core.R_DONE:
            rt.input_back(self.back_state())
        elif code == core.R_HOUSEKEEP:
            self.housekeep()
        elif code == core.R_TORN:
            s = self.reader.streams[0]
            raise streams.StreamError(f"stream {s.name!r}: its writer (pid {s.writer_pid}) died "
                                      "in the middle of a write; the last frame is lost")
        else:
            return False
        return True

    def reattached(self) -> None:
        """After the input was re-attached: every frame of the new segment is new."""
        self.ctl[core.C_ACC] = self.reader.streams[0]._accounted

    def housekeep(self) -> None:
        """Periodic work off the hot path: free the slots of output readers that died."""
        for t in self.tables:
            s = t.stream
            if any(not pid_alive(info.pid) for info in s.readers()):
                s.reclaim_dead_readers()

    # ------------------------------------------------------------------ tear-down
    def release(self) -> None:
        """Close the semaphore pointers and drop the views of the blocks (before they are closed)."""
        for t in self.tables:
            t.close()
        sem_close_ptr(self.sem)
        self.sem = 0
        self.par_hdr = self.q = self.ri = self.rt_ring = self.ex = None
