"""Segment files: create one atomically, map one and check its header, retire an old one."""

from __future__ import annotations

import mmap
import os
import struct

import numpy as np
import posix_ipc

from . import access, claim
from . import layout as L
from .errors import StreamExistsError, StreamFormatError, StreamNotFoundError, StreamWriterError
from .liveness import pid_alive, process_start
from .slots import active_slots

__all__ = ["Mapping", "create_segment", "map_segment", "retire", "read_static", "writer_busy"]


class Mapping:
    """An open, mapped segment file and the views the Stream uses on it."""

    def __init__(self, fd: int, mm: mmap.mmap, static: dict, inode: int):
        self.fd = fd
        self.mm = mm
        self.inode = inode
        self.name = static["name"]
        self.shape = static["shape"]
        self.dtype = static["dtype"]
        self.creation_id = static["creation_id"]
        self.history = static["history"]
        self.path = L.stream_path(self.name)
        self.words = memoryview(mm)[:L.HEADER_BYTES].cast("Q")
        count = int(np.prod(self.shape, dtype=np.int64))
        self.data = np.frombuffer(mm, self.dtype, count, L.HEADER_BYTES).reshape(self.shape)
        self.ring = self.ring_stamps = self.ring_data = None
        if self.history:
            off, entry, _ = L.history_geometry(static["data_bytes"], self.history)
            #: the ring as (depth, entry bytes), its stamp words (depth, 4) and its frames (depth, *shape)
            self.ring = np.frombuffer(mm, np.uint8, self.history * entry, off).reshape(self.history, entry)
            self.ring_stamps = self.ring.view(np.uint64)[:, :L.HIST_STAMP_BYTES // 8]
            payload = self.ring[:, L.HIST_STAMP_BYTES:L.HIST_STAMP_BYTES + static["data_bytes"]]
            self.ring_data = payload.view(self.dtype).reshape(self.history, *self.shape)

    def close(self) -> None:
        """Release the views and unmap; an outside view of ``data`` keeps the memory alive."""
        if self.mm is None:
            return
        self.words.release()
        self.data = self.ring = self.ring_stamps = self.ring_data = None
        try:
            self.mm.close()
        except BufferError:
            pass  # someone still holds a view of the payload: the GC unmaps it later
        os.close(self.fd)
        self.mm = None


def read_static(buf, path: str, file_size: int | None = None) -> dict:
    """Check magic, version and sizes of a header; return name, shape, dtype, sizes, ids, history.

    ``file_size`` is the segment file's size if ``buf`` holds only its header (default len(buf)).
    """
    size = len(buf) if file_size is None else file_size
    if len(buf) < L.HEADER_BYTES or bytes(buf[0:8]) != L.MAGIC:
        raise StreamFormatError(f"{path} is not a stream segment (bad magic or too short)")
    version, header_bytes = struct.unpack_from("<II", buf, L.OFF_VERSION)
    if version != L.VERSION:
        raise StreamFormatError(f"{path} has stream format version {version}; "
                                f"this code reads version {L.VERSION} only")
    name = bytes(buf[L.OFF_NAME:L.OFF_NAME + L.NAME_BYTES]).split(b"\0", 1)[0].decode("ascii")
    dtype = L.decode_dtype(bytes(buf[L.OFF_DTYPE:L.OFF_DTYPE + L.DTYPE_BYTES]))
    ndim, itemsize = struct.unpack_from("<II", buf, L.OFF_NDIM)
    shape = struct.unpack_from(f"<{L.MAX_NDIM}Q", buf, L.OFF_SHAPE)[:ndim]
    data_bytes, creation_id = struct.unpack_from("<QQ", buf, L.OFF_DATA_BYTES)
    depth, hist_off, hist_entry = struct.unpack_from("<QQQ", buf, L.OFF_HIST_DEPTH)
    expected = int(np.prod(shape, dtype=np.int64)) * itemsize
    want_off, want_entry, want_size = L.history_geometry(data_bytes, depth) if depth <= L.MAX_HISTORY \
        else (-1, -1, -1)
    if (header_bytes != L.HEADER_BYTES or ndim > L.MAX_NDIM or itemsize != dtype.itemsize
            or data_bytes != expected or size < header_bytes + data_bytes
            or (hist_off, hist_entry) != (want_off, want_entry) or size < want_size):
        raise StreamFormatError(f"{path} has an inconsistent header (header_bytes {header_bytes}, "
                                f"shape {shape}, itemsize {itemsize}, data_bytes {data_bytes}, history "
                                f"{depth} x {hist_entry} bytes at {hist_off}, file {size} bytes)")
    return {"name": name, "shape": tuple(int(d) for d in shape), "dtype": dtype,
            "data_bytes": data_bytes, "creation_id": creation_id, "history": int(depth)}


def map_segment(name: str) -> Mapping:
    """Open and map stream ``name``'s segment; raise StreamNotFoundError if there is none."""
    path = L.stream_path(L.check_name(name))
    try:
        fd = access.open_existing(path)
    except FileNotFoundError:
        raise StreamNotFoundError(
            f"stream {name!r} does not exist (no {path}); create it with "
            f"streams.create({name!r}, shape, dtype) first") from None
    try:
        st = os.fstat(fd)
        if st.st_size < L.HEADER_BYTES:
            raise StreamFormatError(f"{path} is not a stream segment ({st.st_size} bytes)")
        mm = mmap.mmap(fd, st.st_size)
        try:
            static = read_static(mm, path)
        except BaseException:
            mm.close()
            raise
    except BaseException:
        os.close(fd)
        raise
    return Mapping(fd, mm, static, st.st_ino)


def _write_header(mm: mmap.mmap, name: str, shape: tuple, dt: np.dtype, dtype_field: bytes,
                  data_bytes: int, history: int) -> None:
    mm[0:8] = L.MAGIC
    struct.pack_into("<II", mm, L.OFF_VERSION, L.VERSION, L.HEADER_BYTES)
    mm[L.OFF_NAME:L.OFF_NAME + L.NAME_BYTES] = name.encode("ascii").ljust(L.NAME_BYTES, b"\0")
    mm[L.OFF_DTYPE:L.OFF_DTYPE + L.DTYPE_BYTES] = dtype_field
    struct.pack_into("<II", mm, L.OFF_NDIM, len(shape), dt.itemsize)
    struct.pack_into(f"<{L.MAX_NDIM}Q", mm, L.OFF_SHAPE, *(shape + (0,) * (L.MAX_NDIM - len(shape))))
    creation_id = int.from_bytes(os.urandom(8), "little")
    struct.pack_into("<QQQ", mm, L.OFF_DATA_BYTES, data_bytes, creation_id, 0)
    struct.pack_into("<II", mm, L.OFF_SLOT_COUNT, L.SLOT_COUNT, L.SLOT_BYTES)
    struct.pack_into("<QQ", mm, L.OFF_WRITER_PID, os.getpid(), process_start())
    off, entry, _ = L.history_geometry(data_bytes, history)
    struct.pack_into("<QQQ", mm, L.OFF_HIST_DEPTH, history, off, entry)


def writer_busy(name: str, fd: int, words) -> str | None:
    """Why a process may not write stream ``name`` now (another live claim), or None if it may.

    ``fd`` is the segment opened by the caller (its own claim does not count).
    """
    if not claim.is_locked(fd):
        return None
    pid, start = words[L.WORD_WRITER_PID], words[L.WORD_WRITER_START]
    who = f"pid {pid}" if pid_alive(pid, start) else f"a process that inherited pid {pid}'s file"
    return (f"stream {name!r} is being written by {who} (it holds the writer claim); one writer at a "
            "time: stop it or wait until it closes the stream (Stream.claim(wait=S) waits)")


def _new_file(tmp: str) -> int:
    """Create the temporary file new (never reusing or following what is there)."""
    try:
        return access.create_new(tmp)
    except FileExistsError:  # left by a crash of a process that had our pid (or planted): drop it
        os.unlink(tmp)
        return access.create_new(tmp)


def create_segment(name: str, shape, dtype, *, replace: bool, history: int = 0) -> Mapping:
    """Write a new segment under a temporary name, then rename it into place (atomic)."""
    path = L.stream_path(L.check_name(name))
    shape = L.check_shape(shape)
    dt, dtype_field = L.encode_dtype(dtype)
    data_bytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    history = L.check_history(name, history, data_bytes)
    if not replace and os.path.exists(path):
        raise StreamExistsError(f"stream {name!r} already exists ({path}); "
                                "pass replace=True to re-create it, or streams.remove it first")
    size = L.history_geometry(data_bytes, history)[2]
    tmp = os.path.join(L.SHM_DIR, f".{name}.stream.{os.getpid()}.tmp")
    fd = _new_file(tmp)
    old = None
    try:
        os.ftruncate(fd, size)
        access.reserve(fd, size, path, f"stream {name!r} ({history} frames of history)" if history
                       else f"stream {name!r}")
        mm = mmap.mmap(fd, size)
        _write_header(mm, name, shape, dt, dtype_field, data_bytes, history)
        old = _open_old(name, path) if replace else None
        if replace:
            os.rename(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if someone created it meanwhile
            except FileExistsError:
                raise StreamExistsError(f"stream {name!r} already exists ({path})") from None
            finally:
                os.unlink(tmp)
        if old is not None:
            retire(old)
            old = None
        static = read_static(mm, path)
    except BaseException:
        if old is not None:
            old.close()
        os.close(fd)
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return Mapping(fd, mm, static, os.fstat(fd).st_ino)


def _open_old(name: str, path: str):
    """Map an existing segment to retire it after the rename; None if absent or not a stream.

    Raises StreamWriterError if another live process holds its writer claim (a process may
    re-create a stream it writes itself).
    """
    try:
        fd = access.open_existing(path)
    except FileNotFoundError:
        return None
    try:
        size = os.fstat(fd).st_size
        if size < L.HEADER_BYTES:
            return None
        mm = mmap.mmap(fd, L.HEADER_BYTES)
        if bytes(mm[0:8]) != L.MAGIC:
            mm.close()
            return None
        words = memoryview(mm).cast("Q")
        try:
            busy = words[L.WORD_WRITER_PID] != os.getpid() and writer_busy(name, fd, words)
        finally:
            words.release()
        if busy:
            mm.close()
            raise StreamWriterError(f"cannot re-create it: {busy}")
        return mm
    finally:
        os.close(fd)


def retire(mm: mmap.mmap, *, unlink_sems: bool = False) -> None:
    """Mark a segment obsolete and post all its readers, so their waits return RECREATED.

    With ``unlink_sems`` also unlink the readers' semaphores (used by streams.remove).
    """
    words = memoryview(mm)[:L.HEADER_BYTES].cast("Q")
    try:
        words[L.WORD_FLAGS] |= L.FLAG_OBSOLETE
        for info in active_slots(mm, words):
            try:
                sem = posix_ipc.Semaphore(info.sem_name)
            except (posix_ipc.ExistentialError, ValueError):
                continue
            sem.release()
            sem.close()
            if unlink_sems:
                try:
                    posix_ipc.unlink_semaphore(info.sem_name)
                except posix_ipc.ExistentialError:
                    pass
    finally:
        words.release()
        mm.close()
