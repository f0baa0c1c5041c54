"""Which loop owns a DM: the loop's registration, not who wrote a DM channel last.

A start of a loop registers it in ``{shm}/plwfs.dm{NN}.loop`` (JSON): the loop's name, its conf
(path and `rtc.config.section_hash` of its ``loop`` section), the pid that registered it (the
start, or the supervisor's restart) and every process the loop has spawned since (pid and start
time, so a recycled pid is not taken for one of them). A DM is another loop's while that
registration names another loop *and* one of its processes is alive; a registration whose
processes are all dead is stale and the next start takes it over.

Outside tools writing DM channels (a CACAO offset writer, a calibration script, the user's
``dm00disp05``) are not loops: they never register and never block a start or a restart.
The pids the loop registered are also how its stop finds the reader semaphores of processes that
were killed (``sem.plwfs.r.<pid>.N``, `reclaim_semaphores`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import posix_ipc

from rtc import config
from rtc.errors import RTCError
from streams import layout
from streams.liveness import pid_alive, process_start

__all__ = ["registration_path", "read", "is_ours", "live_pids", "register", "unregister", "other_owner",
           "refuse_other_owner", "registered_pids", "reclaim_semaphores", "dead_pid_semaphores"]

SEM_DIR = "/dev/shm"  # POSIX semaphores live here whatever PLWFS_SHM_DIR says
SEM_PREFIX = "sem.plwfs.r."  # streams.reader.SEM_PREFIX as a /dev/shm file name


def registration_path(dm_index: int) -> Path:
    """The registration file of DM ``dm_index``."""
    return Path(layout.SHM_DIR) / f"plwfs.dm{dm_index:02d}.loop"


def read(dm_index: int) -> dict | None:
    """The registration of DM ``dm_index``, or None (none, or unreadable: a torn file is no owner)."""
    try:
        data = json.loads(registration_path(dm_index).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and "loop" in data else None


def _conf_hash(conf) -> str:
    return config.section_hash(conf, "loop")


def is_ours(conf, reg: dict) -> bool:
    """True if registration ``reg`` is this conf's loop (same loop name, same conf file)."""
    if reg.get("loop") != conf.loop.name:
        return False
    try:
        return os.path.samefile(reg.get("conf", ""), conf.path)
    except OSError:
        return False


def live_pids(reg: dict) -> list[int]:
    """The registered processes of ``reg`` that are still alive (start time checked)."""
    return [int(pid) for pid, start in reg.get("pids", {}).items() if pid_alive(int(pid), int(start))]


def _write(dm_index: int, reg: dict) -> None:
    path = registration_path(dm_index)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(reg, indent=1) + "\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def register(conf, pids=()) -> dict:
    """Register this conf's loop as the owner of its DM, adding ``pids`` (the processes just spawned).

    Called under the loop's lock (`rtc.runtime.runctl.loop_lock`), after `refuse_other_owner`.
    A stale registration (another loop, all dead) or another run of this loop's is replaced;
    this run's keeps its earlier pids (the stop reclaims their semaphores).
    """
    reg = read(conf.loop.dm_index)
    if reg is None or not is_ours(conf, reg):
        reg = {"loop": conf.loop.name, "conf": str(conf.path), "conf_hash": _conf_hash(conf), "pids": {}}
    reg["conf_hash"] = _conf_hash(conf)
    reg["registered_by"] = os.getpid()
    for pid in pids:
        reg["pids"][str(pid)] = process_start(pid)
    _write(conf.loop.dm_index, reg)
    return reg


def unregister(conf) -> None:
    """Remove the registration if it is this loop's (a stop of the whole loop)."""
    reg = read(conf.loop.dm_index)
    if reg is not None and is_ours(conf, reg):
        registration_path(conf.loop.dm_index).unlink(missing_ok=True)


def other_owner(conf) -> dict | None:
    """The registration of another live loop on this conf's DM, or None (free, stale, or ours)."""
    reg = read(conf.loop.dm_index)
    if reg is None or is_ours(conf, reg) or not live_pids(reg):
        return None
    return reg


def refuse_other_owner(conf) -> None:
    """Raise RTCError naming the other loop if another live loop owns this conf's DM."""
    reg = other_owner(conf)
    if reg is not None:
        raise RTCError(
            f"DM {conf.loop.dm_index:02d} belongs to loop {reg['loop']} ({reg.get('conf')}, running as pids "
            f"{', '.join(map(str, live_pids(reg)))}); give loop {conf.loop.name} its own loop.dm_index in "
            f"{conf.path}, or stop loop {reg['loop']} first")


def _sem_pid(entry: str) -> int | None:
    if not entry.startswith(SEM_PREFIX):
        return None
    head = entry[len(SEM_PREFIX):].split(".", 1)[0]
    return int(head) if head.isdigit() else None


def dead_pid_semaphores(pids) -> list[str]:
    """Reader semaphores (/dev/shm file names) of the processes ``pids`` that are dead."""
    dead = {int(p) for p in pids if not pid_alive(int(p))}
    try:
        entries = os.listdir(SEM_DIR)
    except OSError:
        return []
    return sorted(e for e in entries if _sem_pid(e) in dead)


def reclaim_semaphores(pids) -> list[str]:
    """Unlink the reader semaphores of the dead processes among ``pids``; return their names.

    A reader killed with SIGKILL cannot unlink its own semaphore; its slots are freed by the
    writers, but a semaphore of a stream that was re-created meanwhile is in no slot any more.
    """
    removed = []
    for entry in dead_pid_semaphores(pids):
        try:
            posix_ipc.unlink_semaphore("/" + entry[len("sem."):])
            removed.append(entry)
        except posix_ipc.ExistentialError:
            pass
    return removed


def registered_pids(conf) -> list[int]:
    """Every process this loop's registration names (alive or not)."""
    reg = read(conf.loop.dm_index)
    return [int(p) for p in reg.get("pids", {})] if reg is not None and is_ours(conf, reg) else []
