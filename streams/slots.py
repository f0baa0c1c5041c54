"""The reader-slot table: registration, release and reclaim under flock, and the writer's cache.

Registration and release take an exclusive ``flock`` on the segment file, so concurrent
readers never claim the same slot, and a reader killed while holding the lock releases it
(the kernel drops the lock with the process). The writer never locks in its frame path: it
reads the table only when ``slots_version`` changed, and caches one open semaphore per (slot,
generation). Dead readers' slots are reclaimed by the next registration, and by the writer's
housekeeping between frames (`reclaim_dead`, which never waits for the lock).
"""

from __future__ import annotations

import fcntl
import mmap
from typing import NamedTuple

import posix_ipc

from . import layout as L
from .errors import StreamError
from .liveness import pid_alive

__all__ = ["SlotInfo", "active_slots", "register", "release", "reclaim_dead", "Poster"]


class SlotInfo(NamedTuple):
    """One active reader slot: index, generation, reader pid, semaphore name, last consumed cnt."""

    slot: int
    gen: int
    pid: int
    sem_name: str
    last_cnt: int


def _sem_name(mm: mmap.mmap, slot: int) -> str:
    off = L.slot_offset(slot, L.SLOT_SEM)
    return mm[off:off + L.SEM_NAME_BYTES].split(b"\0", 1)[0].decode("ascii", "replace")


def active_slots(mm: mmap.mmap, words: memoryview) -> list[SlotInfo]:
    """Every slot whose generation is odd (claimed by a reader)."""
    out = []
    for slot in range(L.SLOT_COUNT):
        gen = words[L.slot_word(slot, L.SLOT_GEN)]
        if gen & 1:
            out.append(SlotInfo(slot, gen, words[L.slot_word(slot, L.SLOT_PID)], _sem_name(mm, slot),
                                words[L.slot_word(slot, L.SLOT_LAST_CNT)]))
    return out


def _free_slot(mm: mmap.mmap, words: memoryview, slot: int) -> None:
    words[L.slot_word(slot, L.SLOT_GEN)] += 1  # even: free
    words[L.slot_word(slot, L.SLOT_PID)] = 0
    words[L.WORD_SLOTS_VERSION] += 1


def _reclaim_locked(mm: mmap.mmap, words: memoryview) -> int:
    freed = 0
    for info in active_slots(mm, words):
        if not pid_alive(info.pid):
            _free_slot(mm, words, info.slot)
            try:
                posix_ipc.unlink_semaphore(info.sem_name)
            except (posix_ipc.ExistentialError, ValueError):
                pass  # already unlinked, or shared with another stream that reclaimed it first
            freed += 1
    return freed


def reclaim_dead(fd: int, mm: mmap.mmap, words: memoryview, *, block: bool = False) -> int:
    """Free the slots of dead readers and unlink their semaphores; return how many were freed.

    Takes the table lock only if a dead reader is seen (no lock at all otherwise); unless
    ``block``, gives up (returns 0) if another process holds the lock, so that an outside
    process holding it can never stall the writer that calls this.
    """
    if not any(not pid_alive(info.pid) for info in active_slots(mm, words)):
        return 0
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if block else fcntl.LOCK_NB))
    except BlockingIOError:
        return 0
    try:
        return _reclaim_locked(mm, words)
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


def register(fd: int, mm: mmap.mmap, words: memoryview, stream_name: str, sem_name: str,
             pid: int, last_cnt: int) -> tuple[int, int]:
    """Claim a free slot for semaphore ``sem_name`` of reader ``pid``; return (slot, generation)."""
    encoded = sem_name.encode("ascii")
    if len(encoded) >= L.SEM_NAME_BYTES:
        raise StreamError(f"semaphore name {sem_name!r} is longer than {L.SEM_NAME_BYTES - 1} bytes")
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        _reclaim_locked(mm, words)
        for slot in range(L.SLOT_COUNT):
            gen_word = L.slot_word(slot, L.SLOT_GEN)
            if words[gen_word] & 1 == 0:
                off = L.slot_offset(slot, L.SLOT_SEM)
                mm[off:off + L.SEM_NAME_BYTES] = encoded.ljust(L.SEM_NAME_BYTES, b"\0")
                words[L.slot_word(slot, L.SLOT_PID)] = pid
                words[L.slot_word(slot, L.SLOT_LAST_CNT)] = last_cnt
                words[gen_word] += 1  # odd: active, published after the fields above
                words[L.WORD_SLOTS_VERSION] += 1
                return slot, words[gen_word]
        pids = sorted({info.pid for info in active_slots(mm, words)})
        raise StreamError(f"stream {stream_name!r} has no free reader slot "
                          f"({L.SLOT_COUNT} in use by pids {pids}); close some readers")
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


def release(fd: int, mm: mmap.mmap, words: memoryview, slot: int, gen: int) -> None:
    """Free ``slot`` if it still holds generation ``gen`` (it may have been reclaimed already)."""
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        if words[L.slot_word(slot, L.SLOT_GEN)] == gen:
            _free_slot(mm, words, slot)
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


class Poster:
    """The writer's cache of open reader semaphores, refreshed when ``slots_version`` changes."""

    def __init__(self) -> None:
        self.version = -1
        self.handles: dict[int, tuple[int, posix_ipc.Semaphore]] = {}
        self.posts: list = []  # bound sem.release methods, one per active reader

    def refresh(self, mm: mmap.mmap, words: memoryview) -> None:
        """Re-read the slot table: open semaphores of new slots, close those of freed ones."""
        version = words[L.WORD_SLOTS_VERSION]
        new: dict[int, tuple[int, posix_ipc.Semaphore]] = {}
        for info in active_slots(mm, words):
            old = self.handles.get(info.slot)
            if old is not None and old[0] == info.gen:
                new[info.slot] = old
                continue
            try:
                new[info.slot] = (info.gen, posix_ipc.Semaphore(info.sem_name))
            except (posix_ipc.ExistentialError, ValueError):
                continue  # reader vanished between registering and now
        for slot, entry in self.handles.items():
            if new.get(slot) is not entry:
                entry[1].close()
        self.handles = new
        self.posts = [sem.release for _, sem in new.values()]
        self.version = version

    def close(self) -> None:
        """Close every cached semaphore handle (does not unlink them: readers own them)."""
        for _, sem in self.handles.values():
            sem.close()
        self.handles = {}
        self.posts = []
        self.version = -1
