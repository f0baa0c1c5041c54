"""Streams as a whole: list them, remove one (segment and semaphores), remove the stale ones."""

from __future__ import annotations

import glob
import mmap
import os
import re
from dataclasses import dataclass, field

import numpy as np
import posix_ipc

from . import access
from . import layout as L
from .errors import StreamError, StreamNotFoundError
from .liveness import pid_alive, writer_state
from .mapping import read_static, retire
from .slots import active_slots

__all__ = ["StreamInfo", "ReaderInfo", "list_streams", "remove", "remove_stale"]

_SEM_RE = re.compile(r"^sem\.plwfs\.r\.(\d+)\.\d+$")
_TMP_RE = re.compile(r"^\..+\.stream\.(\d+)\.tmp$")


@dataclass(frozen=True)
class ReaderInfo:
    """One registered reader: its slot, pid, semaphore name and last consumed frame."""

    slot: int
    pid: int
    sem_name: str
    last_cnt: int
    alive: bool


@dataclass(frozen=True)
class StreamInfo:
    """A snapshot of one stream's header (``error`` is set, and the rest empty, if unreadable)."""

    name: str
    path: str
    shape: tuple = ()
    dtype: str = ""
    frames_written: int = 0
    write_time_ns: int = 0
    source_cnt: int = 0
    source_time_ns: int = 0
    writer_pid: int = 0
    writer_alive: bool = False
    #: "alive", "closed" (closed cleanly or handed over) or "dead" (died without closing)
    writer_state: str = "dead"
    tag: int = 0
    stamp_backsteps: int = 0
    readers: list = field(default_factory=list)
    size_bytes: int = 0
    history: int = 0
    uid: int = -1
    gid: int = -1
    mode: int = 0
    error: str | None = None


def _snapshot(path: str) -> StreamInfo:
    name = os.path.basename(path)[:-len(L.SUFFIX)]
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        try:
            st = os.fstat(fd)
            size = st.st_size
            mm = mmap.mmap(fd, min(size, L.HEADER_BYTES), prot=mmap.PROT_READ)
        finally:
            os.close(fd)
    except (OSError, ValueError) as exc:
        return StreamInfo(name, path, error=f"cannot map: {exc}")
    try:
        buf = bytes(mm)
    finally:
        mm.close()
    try:
        static = read_static(buf, path, size)
    except StreamError as exc:
        if len(buf) < L.HEADER_BYTES or bytes(buf[0:8]) != L.MAGIC:
            return StreamInfo(name, path, size_bytes=size, error=str(exc))
        # another format version: writer_pid and writer_start have kept their place since version 1,
        # so `rm --stale` can still remove a dead writer's segment left by an older release
        wpid, wstart = memoryview(buf).cast("Q")[L.WORD_WRITER_PID:L.WORD_WRITER_START + 1].tolist()
        return StreamInfo(name, path, size_bytes=size, writer_pid=wpid, writer_alive=pid_alive(wpid, wstart),
                          error=str(exc))
    words = memoryview(buf).cast("Q")
    readers = [ReaderInfo(s.slot, s.pid, s.sem_name, s.last_cnt, pid_alive(s.pid))
               for s in active_slots(buf, words)]
    wpid, wstart = words[L.WORD_WRITER_PID], words[L.WORD_WRITER_START]
    return StreamInfo(
        name=static["name"], path=path, shape=static["shape"], dtype=str(static["dtype"]),
        frames_written=words[L.WORD_FRAMES_WRITTEN], write_time_ns=words[L.WORD_WRITE_TIME],
        source_cnt=words[L.WORD_SOURCE_CNT], source_time_ns=words[L.WORD_SOURCE_TIME],
        writer_pid=wpid, writer_alive=pid_alive(wpid, wstart),
        writer_state=writer_state(words[L.WORD_WRITER_STATE], wpid, wstart), tag=words[L.WORD_TAG],
        stamp_backsteps=words[L.WORD_STAMP_BACKSTEPS], readers=readers, size_bytes=size,
        history=static["history"], uid=st.st_uid, gid=st.st_gid, mode=st.st_mode & 0o7777)


def list_streams() -> list[StreamInfo]:
    """A StreamInfo for every /dev/shm/*.stream, sorted by name."""
    paths = sorted(glob.glob(os.path.join(glob.escape(L.SHM_DIR), "*" + L.SUFFIX)))
    return [_snapshot(p) for p in paths if not os.path.basename(p).startswith(".")]


def remove(name: str, *, missing_ok: bool = False) -> None:
    """Delete stream ``name``: wake its readers (they see RECREATED), unlink their semaphores
    and the segment. Raises StreamNotFoundError unless ``missing_ok``."""
    path = L.stream_path(L.check_name(name))
    try:
        fd = access.open_existing(path)
    except FileNotFoundError:
        if missing_ok:
            return
        raise StreamNotFoundError(f"stream {name!r} does not exist (no {path})") from None
    try:
        size = os.fstat(fd).st_size
        mm = mmap.mmap(fd, L.HEADER_BYTES) if size >= L.HEADER_BYTES else None
    finally:
        os.close(fd)
    if mm is not None and bytes(mm[0:8]) == L.MAGIC:
        retire(mm, unlink_sems=True)
    elif mm is not None:
        mm.close()
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _pid_of(regex: re.Pattern, filename: str) -> int | None:
    m = regex.match(filename)
    return int(m.group(1)) if m else None


def remove_stale(prefix: str = "") -> list[str]:
    """Remove every stream whose writer is dead, and orphaned reader semaphores and temp files.

    Parameters
    ----------
    prefix : str
        Only streams whose name starts with this (e.g. "pl0_"); semaphores and temp files of
        dead processes are removed whatever their stream.

    Returns
    -------
    list of str
        What was removed: stream names, and ``sem:<name>`` / ``tmp:<file>`` entries.
    """
    removed = []
    for info in list_streams():
        if info.name.startswith(prefix) and (info.error is None or info.writer_pid) and not info.writer_alive:
            remove(info.name, missing_ok=True)
            removed.append(info.name)
    for entry in sorted(os.listdir(L.SHM_DIR)):
        pid = _pid_of(_SEM_RE, entry)
        if pid is not None and not pid_alive(pid):
            try:
                posix_ipc.unlink_semaphore("/" + entry[len("sem."):])
                removed.append("sem:" + entry[len("sem."):])
            except posix_ipc.ExistentialError:
                pass
        pid = _pid_of(_TMP_RE, entry)
        if pid is not None and not pid_alive(pid):
            try:
                os.unlink(os.path.join(L.SHM_DIR, entry))
                removed.append("tmp:" + entry)
            except FileNotFoundError:
                pass
    return removed


def payload_summary(name: str) -> dict:
    """min, max, mean, rms and NaN count of the latest frame of stream ``name``."""
    from .segment import open_stream
    with open_stream(name) as s:
        return summary(s.read().data)


def summary(a: np.ndarray) -> dict:
    """min, max, mean, rms and NaN count of array ``a`` (of its modulus if complex)."""
    a = (np.abs(a) if np.iscomplexobj(a) else a).astype(np.float64, copy=False)
    finite = np.isfinite(a)
    good = a[finite] if not finite.all() else a
    if good.size == 0:
        return {"min": float("nan"), "max": float("nan"), "mean": float("nan"),
                "rms": float("nan"), "nonfinite": int(a.size)}
    return {"min": float(good.min()), "max": float(good.max()), "mean": float(good.mean()),
            "rms": float(np.sqrt(np.mean(good ** 2))), "nonfinite": int(a.size - good.size)}
