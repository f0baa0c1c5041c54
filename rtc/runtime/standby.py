"""Hot standbys (``loop.standby: true``): a second copy of a real-time process, ready, blocked on the first's death.

A standby is the process's own module run with ``--standby`` (``python -m processes.mvm --conf F
--standby``), spawned by the supervisor beside a running primary. Before it waits it has done the
slow part of a start: the interpreter and the process's imports (numpy, numba, the optics
package), and its compiled loop loaded from numba's cache into memory (the module's ``warm(conf)``,
the same dry call the start's warm-up makes), what the module's ``preload(conf, log)`` builds from
files (mvm's nonlinear reconstructor), its memory locked (`rtc.runtime.proc.settle_memory`), and its
real-time priority and CPUs taken (`RTProcess.take_cpu`).
Then it blocks in ``poll`` on a pidfd of the
primary (the owner of the process's status block): no CPU, no timer, woken by the kernel when the
primary dies. On that wake-up it goes on with the process's ordinary start, which is then only
what depends on the streams: its parameter and status blocks (taking up the dead primary's
parameter values, `RTProcess._inherited`), its inputs opened and its outputs created (the readers
re-attach), the calibration generation in force (`rtc.calib.products.Follower` reads calgen),
ctrl's command from ``{loop}_modecmd``; the compiled loop starts from the next input frame
(`rtc.fast.driver.Runner.compile` skips frames written before).

A SIGTERM while it waits (a stop, a restart of that process by hand) ends the standby at once.
The supervisor starts a new standby once one took over (processes/supervise.py).
"""

from __future__ import annotations

import importlib
import os
import select
import signal
import sys
import time
from pathlib import Path

from rtc.params import segment as seg
from rtc.runtime.proc import settle_memory
from streams.liveness import pid_alive

__all__ = ["STANDBY_FLAG", "wait_for_turn", "primary_of", "pid_file", "is_ready"]

STANDBY_FLAG = "--standby"
READY = "ready"  # second line of a standby's pid file once it waits (`is_ready`)
_APPEAR_S = 0.05  # s between two looks for a primary that has not made its status block yet


def pid_file(conf, proc: str, standby: bool) -> Path:
    """``{run_dir}/pids/PROC.pid``, or ``PROC.standby.pid`` for its standby."""
    return Path(conf.loop.run_dir) / "pids" / (f"{proc}.standby.pid" if standby else f"{proc}.pid")


def is_ready(conf, proc: str) -> bool:
    """True if ``proc``'s standby has loaded everything and waits (or there is no standby starting)."""
    try:
        lines = pid_file(conf, proc, True).read_text().split()
    except OSError:
        return True
    return READY in lines or not (lines and lines[0].isdigit() and pid_alive(int(lines[0])))


def primary_of(loop: str, proc: str) -> tuple[int, int] | None:
    """(pid, start time) of the owner of ``proc``'s status block, or None if there is no block."""
    owner = seg.read_owner(seg.block_path(loop, proc, "status"))
    return None if owner is None else (owner[2], owner[3])


def _block_until_dead(pid: int, start: int, stop_fd: int) -> bool:
    """Block until process ``pid`` dies (True) or a stop signal arrives (False); no CPU meanwhile."""
    try:
        pidfd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        if not pid_alive(pid, start):  # died, or the pid was recycled, before the pidfd was open
            return True
        poller = select.poll()
        poller.register(pidfd, select.POLLIN)
        poller.register(stop_fd, select.POLLIN)
        while True:
            for fd, _ in poller.poll():  # a signal's handler runs, then poll resumes (PEP 475)
                if fd == stop_fd:
                    return False
                if fd == pidfd:
                    return True
    finally:
        os.close(pidfd)


def wait_for_turn(rt) -> None:
    """Make process ``rt`` (an `RTProcess` being set up) hot, then block until its primary dies.

    Returns when this process is to take over; exits (code 0) on SIGTERM/SIGINT while waiting.
    """
    conf, name, log = rt.conf, rt.name, rt.log
    t0 = time.monotonic()
    module = importlib.import_module(f"processes.{name}")
    module.warm(conf)  # the compiled loop, loaded into this process
    if hasattr(module, "preload"):  # what the process builds at start from files (mvm: the nonlinear model)
        module.preload(conf, log)
    settle_memory(conf, log)
    log.info("standby: compiled loop and start-up data loaded in %.2f s", time.monotonic() - t0)
    rt.take_cpu()  # blocked, a real-time priority costs nothing; woken, it runs before the time-shared work
    pid_file(conf, name, True).write_text(f"{os.getpid()}\n{READY}\n")  # the supervisor may start the next one
    rfd, wfd = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
    stopped = []
    old = {s: signal.signal(s, lambda signum, frame: stopped.append(signum)) for s in (signal.SIGTERM, signal.SIGINT)}
    old_fd = signal.set_wakeup_fd(wfd)
    try:
        while not stopped:
            primary = primary_of(rt.loop, name)
            if primary is None or primary[0] == os.getpid():
                if select.select([rfd], [], [], _APPEAR_S)[0]:  # no primary yet: look again, or stop
                    break
                continue
            pid, start = primary
            log.info("standby: waiting on the death of %s pid %d", name, pid)
            if not _block_until_dead(pid, start, rfd) or stopped:
                break
            rt.took_over_from = pid
            log.warning("standby: %s pid %d died: taking over", name, pid)
            _own_pid_file(conf, name)
            return
    finally:
        signal.set_wakeup_fd(old_fd)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(rfd)
        os.close(wfd)
    log.info("standby: stopped while waiting")
    pid_file(conf, name, True).unlink(missing_ok=True)
    sys.exit(0)


def _own_pid_file(conf, name: str) -> None:
    """The standby is the process now: its pid in ``PROC.pid``, no ``PROC.standby.pid``."""
    pid_file(conf, name, False).write_text(f"{os.getpid()}\n")
    pid_file(conf, name, True).unlink(missing_ok=True)
