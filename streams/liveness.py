"""Is a process alive? Reads /proc so that zombies and recycled pids count as dead."""

from __future__ import annotations

import os

from . import layout as L

__all__ = ["process_start", "pid_alive", "pid_stopped", "writer_state"]


def _stat_fields(pid: int) -> list[str] | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            text = f.read().decode("ascii", "replace")
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    # the command name (field 2) may hold spaces and parentheses: split after the last ')'
    return text[text.rfind(")") + 2:].split()


def process_start(pid: int | None = None) -> int:
    """Start time of process ``pid`` (default: this one), clock ticks since boot; 0 if unknown.

    This is field 22 of ``/proc/<pid>/stat``. With the pid it identifies a process uniquely,
    since a recycled pid has a later start time.
    """
    fields = _stat_fields(os.getpid() if pid is None else pid)
    return int(fields[19]) if fields and len(fields) > 19 else 0


def pid_alive(pid: int, start: int = 0) -> bool:
    """True if process ``pid`` exists, is not a zombie, and (if ``start`` > 0) started at ``start``.

    Parameters
    ----------
    pid : int
        Process id; 0 or negative means "no process" and is never alive.
    start : int
        Start time recorded with the pid (see process_start), or 0 to skip the pid-reuse check.
    """
    if pid <= 0:
        return False
    fields = _stat_fields(pid)
    if fields is None:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    if fields[0] in ("Z", "X", "x"):
        return False
    return start <= 0 or len(fields) <= 19 or int(fields[19]) == start


def pid_stopped(pid: int) -> bool:
    """True if process ``pid`` is stopped (SIGSTOP, SIGTSTP, or a debugger's trace stop: state T or t)."""
    fields = _stat_fields(pid) if pid > 0 else None
    return bool(fields) and fields[0] in ("T", "t")


def writer_state(state: int, pid: int, start: int) -> str:
    """What a stream header's ``writer_state`` word and writer pid say about its writer.

    ``"closed"``: the writer (or, if nobody claimed the stream, its creator) closed it cleanly or
    handed it over; ``"alive"``: writer_pid is alive; ``"dead"``: it died without closing.
    """
    if state == L.WRITER_CLOSED:
        return "closed"
    return "alive" if pid_alive(pid, start) else "dead"
