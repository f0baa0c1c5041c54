"""The gateway's view of a loop's processes: their blocks and their liveliness tokens.

Every scan (at the telemetry rate) lists the blocks in ``/dev/shm``, opens the new ones,
re-opens the ones a restarted process re-created, and keeps one liveliness token
``rtc/{loop}/{proc}`` per process whose pid is alive: a process that dies loses its token at
the next scan, i.e. within one telemetry period (100 ms at 10 Hz).

Zenoh query callbacks run on zenoh's threads while the scan runs on the gateway's: the
registry's lock guards the table (it is never shared with an RT process).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections.abc import Iterator
from typing import Any

import zenoh

from rtc.gateway.keys import RESERVED_PROCS, liveliness_key
from rtc.params import ParamBlock, ParamError, StatusBlock, list_processes

__all__ = ["Entry", "Registry"]


def _try_open(cls: type, loop: str, proc: str) -> Any:
    try:
        return cls.open(loop, proc)
    except (ParamError, FileNotFoundError, ValueError, OSError):
        return None  # not (yet) created, half-created, or removed: try again at the next scan


def _current(block: Any) -> bool:
    return block is not None and block.is_current()


@dataclasses.dataclass
class Entry:
    """One process: its blocks (None until they exist), token, and telemetry counter."""

    proc: str
    status: StatusBlock | None = None
    params: ParamBlock | None = None
    token: zenoh.LivelinessToken | None = None
    seq: int = 0

    def close(self) -> None:
        """Withdraw the token and unmap the blocks."""
        if self.token is not None:
            self.token.undeclare()
            self.token = None
        for block in (self.status, self.params):
            if block is not None:
                block.close()
        self.status = self.params = None


class Registry:
    """The processes of one loop, as the gateway sees them.

    Parameters
    ----------
    loop : str
        Loop name.
    session : zenoh.Session
        The session that declares the liveliness tokens.
    """

    def __init__(self, loop: str, session: zenoh.Session):
        self.loop = loop
        self._session = session
        self._entries: dict[str, Entry] = {}
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def locked(self) -> Iterator[dict[str, Entry]]:
        """The table {proc: Entry}, held for the duration of the block (keep it short)."""
        with self._lock:
            yield self._entries

    def scan(self) -> list[tuple[str, dict]]:
        """Refresh the table and the tokens; return [(proc, status snapshot)] of processes with a status block."""
        names = [n for n in list_processes(self.loop) if n not in RESERVED_PROCS]
        out = []
        with self._lock:
            for proc in list(self._entries):
                if proc not in names:
                    self._entries.pop(proc).close()
            for proc in names:
                entry = self._entries.setdefault(proc, Entry(proc))
                self._refresh(entry)
                snap = entry.status.snapshot() if entry.status is not None else None
                alive = snap["alive"] if snap is not None else (entry.params is not None and entry.params.owner_alive())
                self._set_token(entry, alive)
                if snap is not None:
                    out.append((proc, snap))
        return out

    def _refresh(self, entry: Entry) -> None:
        if not _current(entry.status):
            if entry.status is not None:
                entry.status.close()
            entry.status = _try_open(StatusBlock, self.loop, entry.proc)
        if not _current(entry.params):
            if entry.params is not None:
                entry.params.close()
            entry.params = _try_open(ParamBlock, self.loop, entry.proc)

    def _set_token(self, entry: Entry, alive: bool) -> None:
        if alive and entry.token is None:
            entry.token = self._session.liveliness().declare_token(liveliness_key(self.loop, entry.proc))
        elif not alive and entry.token is not None:
            entry.token.undeclare()
            entry.token = None

    def close(self) -> None:
        """Withdraw every token and unmap every block."""
        with self._lock:
            for entry in self._entries.values():
                entry.close()
            self._entries.clear()
