"""Shared-memory segment plumbing common to parameter and status blocks.

A block is a file in ``/dev/shm`` named ``{loop}.{proc}.{kind}`` (kind ``params`` or
``status``), mapped by every process that uses it. ``create_segment`` fills a block
under a temporary name and renames it into place, so an opener never sees a
half-initialised block. Each block records its owner's pid and the pid's start time
(from ``/proc``), so a reused pid is not mistaken for the owner.

Blocks follow the streams' access rules (`streams.access`): created ``0600`` (``0660`` with
the bench's group), new files only (``O_EXCL | O_NOFOLLOW``), space reserved at creation, and
the owner checked on open. They live in the streams' directory (``streams.layout.SHM_DIR``).
"""

from __future__ import annotations

import json
import mmap
import os
import re
import struct
from collections.abc import Callable

from rtc.params.errors import ParamError
from streams import access
from streams import layout as _layout
from streams.errors import StreamError
from streams.liveness import pid_alive
from streams.liveness import process_start as pid_start_ticks

__all__ = ["SharedBlock", "block_path", "check_name", "create_segment", "open_segment", "pid_start_ticks",
           "pid_alive", "list_processes", "remove_blocks", "read_owner", "pack_json", "KINDS"]

KINDS = ("params", "status")
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")
# every block starts with: magic (8 s), format version (u32), json length (u32), owner pid (i64),
# owner start ticks (u64), created CLOCK_MONOTONIC ns (u64)
OWNER = struct.Struct("<8sIIqQQ")


def check_name(what: str, name: str) -> str:
    """Refuse a loop or process name that could not be part of a ``/dev/shm`` file name."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ParamError(f"{what} name {name!r} is invalid: use letters, digits, '_' or '-' (no dots)")
    return name


def block_path(loop: str, proc: str, kind: str) -> str:
    """Path of the ``kind`` block of ``loop.proc`` in ``/dev/shm``."""
    return os.path.join(_layout.SHM_DIR, f"{check_name('loop', loop)}.{check_name('process', proc)}.{kind}")


def pack_json(obj: object) -> bytes:
    """Compact JSON, utf-8, zero-padded to a multiple of 8 bytes."""
    raw = json.dumps(obj, separators=(",", ":")).encode()
    return raw + b"\0" * (-len(raw) % 8)


def read_owner(path: str) -> tuple[bytes, int, int, int] | None:
    """(magic, format, pid, start ticks) of the block at ``path``, None if absent or too short."""
    try:
        with open(path, "rb") as f:
            head = f.read(OWNER.size)
    except FileNotFoundError:
        return None
    if len(head) < OWNER.size:
        return None
    magic, fmt, _, pid, ticks, _ = OWNER.unpack(head)
    return magic, fmt, pid, ticks


def create_segment(path: str, size: int, fill: Callable[[mmap.mmap], None], what: str) -> tuple[int, mmap.mmap]:
    """Create the block at ``path``: map a new file of ``size`` bytes, ``fill`` it, rename it into place.

    A block left by a dead process is replaced; a block owned by another live process is not.

    Returns
    -------
    fd, mmap
        The open file (kept for locking and identity checks) and its read-write mapping.
    """
    owner = read_owner(path)
    if owner is not None and owner[2] != os.getpid() and pid_alive(owner[2], owner[3]):
        raise ParamError(f"{what} already exists and belongs to live pid {owner[2]} ({path}); "
                         f"stop that process or remove the block first")
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        try:
            fd = access.create_new(tmp)
        except FileExistsError:  # left by a crash of a process that had our pid (or planted): drop it
            os.unlink(tmp)
            fd = access.create_new(tmp)
    except OSError as exc:
        raise ParamError(f"{what}: cannot create {tmp} ({exc.strerror})") from None
    try:
        os.ftruncate(fd, size)
        try:
            access.reserve(fd, size, path, what)
        except StreamError as exc:
            raise ParamError(str(exc)) from None
        mm = mmap.mmap(fd, size)
        fill(mm)
        os.rename(tmp, path)
    except BaseException:
        os.close(fd)
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return fd, mm


def open_segment(path: str, magic: bytes, fmt: int, loop: str, proc: str, kind: str) -> tuple[int, mmap.mmap]:
    """Open and map an existing block, checking its magic and format version."""
    try:
        fd = access.open_existing(path)
    except FileNotFoundError:
        running = ", ".join(list_processes(loop)) or "none"
        raise ParamError(f"no process '{proc}' in loop '{loop}' (running: {running}; no {path})") from None
    except access.StreamPermissionError as exc:
        raise ParamError(str(exc)) from None
    try:
        size = os.fstat(fd).st_size
        if size < OWNER.size:
            raise ParamError(f"{path} is not a {kind} block (only {size} bytes)")
        mm = mmap.mmap(fd, size)
        got, got_fmt = OWNER.unpack_from(mm)[:2]
        if got != magic:
            mm.close()
            raise ParamError(f"{path} is not a {kind} block (magic {got!r}, expected {magic!r})")
        if got_fmt != fmt:
            mm.close()
            raise ParamError(f"{path} has {kind} format {got_fmt}, this code reads only format {fmt}")
    except BaseException:
        os.close(fd)
        raise
    return fd, mm


def _blocks(loop: str, with_tmp: bool = False) -> list[tuple[str, str]]:
    """(proc, kind) of every block of ``loop`` in ``/dev/shm``."""
    check_name("loop", loop)
    out = []
    for entry in os.listdir(_layout.SHM_DIR):
        parts = entry.split(".")
        if len(parts) == 3 and parts[0] == loop and parts[2] in KINDS:
            out.append((parts[1], parts[2]))
        elif with_tmp and len(parts) == 4 and parts[0] == loop and parts[2] in KINDS and parts[3].startswith("tmp"):
            out.append((parts[1], f"{parts[2]}.{parts[3]}"))  # left by a creation that crashed
    return out


def list_processes(loop: str) -> list[str]:
    """Sorted names of the processes of ``loop`` that have a status or parameter block."""
    return sorted({proc for proc, _ in _blocks(loop)})


def remove_blocks(loop: str, proc: str | None = None) -> list[str]:
    """Unlink the blocks of ``loop`` (only those of ``proc`` if given); return the removed paths.

    For stop scripts and tests; processes that still map a block keep their mapping.
    """
    removed = []
    for name, kind in _blocks(loop, with_tmp=True):
        if proc is None or name == proc:
            path = os.path.join(_layout.SHM_DIR, f"{loop}.{name}.{kind}")
            try:
                os.unlink(path)
                removed.append(path)
            except FileNotFoundError:
                pass
    return removed


class SharedBlock:
    """What a parameter block and a status block share: a mapped segment with an owner, its life cycle.

    A subclass sets ``_views`` to the memoryviews it holds on the mapping (released by `close`).
    The owner (pid, start time) is at offset 16 of every block (`OWNER`).
    """

    def __init__(self, loop: str, proc: str, path: str, fd: int, mm, owner: bool):
        self.loop, self.proc, self.path = loop, proc, path
        self._fd, self._mm, self._owner = fd, mm, owner
        self._inode = os.fstat(fd).st_ino
        self._views: tuple = ()

    def close(self) -> None:
        """Unmap the block (other processes keep theirs)."""
        if self._mm is None:
            return
        for view in self._views:
            view.release()
        self._views = ()
        try:
            self._mm.close()
        except BufferError:  # a numpy view is still alive somewhere; the GC unmaps it later
            pass
        os.close(self._fd)
        self._mm = None

    def __del__(self) -> None:
        # a block opened for one look (``StatusBlock.open(...).snapshot()``) must not keep its
        # file descriptor: a long-lived tool polling status would run out of them
        try:
            self.close()
        except Exception:
            pass

    def unlink(self) -> None:
        """Remove the block from ``/dev/shm`` if it is still this one (not a newer process's)."""
        if self.is_current():
            os.unlink(self.path)

    def is_current(self) -> bool:
        """True while ``/dev/shm`` still holds the block this object maps (not removed or re-created)."""
        try:
            return os.stat(self.path).st_ino == self._inode
        except FileNotFoundError:
            return False

    def owner_pid(self) -> int:
        """Pid of the process that created the block."""
        return struct.unpack_from("<q", self._mm, 16)[0]

    def owner_alive(self) -> bool:
        """True if the creating process is still running."""
        pid, ticks = struct.unpack_from("<qQ", self._mm, 16)
        return pid_alive(pid, ticks)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
