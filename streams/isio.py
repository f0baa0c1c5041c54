"""ImageStreamIO (milk/CACAO) streams, natively: create, open, write, read, wait, close, remove.

    cam = isio.create("plcam", (40, 40), "uint16")       # this process writes it
    cam.write(frame)                                      # write flag, cnt0, times, every semaphore posted
    dm = isio.open("dm00disp", (50, 50), "float32")      # someone else's stream
    with dm.reader() as rd:                               # holds one semaphore (semReadPID protocol)
        if rd.wait(1.0) is isio.OK:
            stamp = dm.read_into(buf)                     # never torn; Stamp(cnt, write, source cnt, source time)

The format is implemented here (over an mmap of ``<name>.im.shm`` in `isio_layout.shm_dir`),
not through libImageStreamIO: the compiled loops reach it with no Python per frame
(`streams.isio_fast`, which the methods here call too), and the project runs where milk is not
installed. Files made here are what libImageStreamIO makes (its openIm, semwait and counters
work on them; tests/test_isio.py checks it against the real library). A stream's numpy shape is
ImageStreamIO's ``size[:naxis]`` reversed ((ny, nx) for an nx-by-ny image).
"""

from __future__ import annotations

import builtins
import ctypes
import enum
import mmap
import os
import struct
import time
from dataclasses import dataclass

import numpy as np

from . import isio_layout as IL
from .errors import StreamClosedError, StreamError, StreamExistsError, StreamFormatError, StreamMismatchError, StreamNotFoundError
from .liveness import pid_alive, pid_stopped
from .segment import WRITER_STUCK_S, Stamp

__all__ = ["IsioStream", "IsioReader", "IsioInfo", "create", "open", "remove", "exists", "list_isio",
           "Status", "OK", "TIMEOUT", "RECREATED", "GONE", "StreamError", "StreamNotFoundError",
           "StreamFormatError", "StreamMismatchError"]

_libc = ctypes.CDLL("libc.so.6", use_errno=True)
_libc.sem_init.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint]
_libc.sem_trywait.argtypes = [ctypes.c_void_p]
_libc.sem_getvalue.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]


def _fast():
    """streams.isio_fast, imported on first use (numba), so that listing streams does not load it."""
    from . import isio_fast
    return isio_fast


class Status(enum.IntEnum):
    """Outcome of IsioReader.wait."""

    OK = 0         # a new frame: read it
    TIMEOUT = 1    # nothing new within the timeout
    RECREATED = 2  # the file was replaced by a new stream of that name: reattach
    GONE = 3       # the file was removed


OK, TIMEOUT, RECREATED, GONE = Status.OK, Status.TIMEOUT, Status.RECREATED, Status.GONE


def _timespec(ns: int) -> tuple[int, int]:
    return ns // 1_000_000_000, ns % 1_000_000_000


def _tai_ns() -> int:
    return time.clock_gettime_ns(IL.CLOCK_TAI)


@dataclass(frozen=True)
class _Md:
    """The static fields of a stream's metadata."""

    name: str
    shape: tuple
    dtype: np.dtype
    nelement: int
    nsem: int
    layout: dict
    creator_pid: int
    inode: int
    imagetype: int = 0


def _parse(buf, path: str, size: int) -> _Md:
    """Check a stream file's metadata as libImageStreamIO's openIm does; StreamFormatError if bad."""
    if size <= IL.MD_BYTES:
        raise StreamFormatError(f"{path} is not an ImageStreamIO stream ({size} bytes)")
    version = bytes(buf[IL.MD_VERSION:IL.MD_VERSION + 32]).split(b"\0", 1)[0]
    if version != IL.VERSION:
        raise StreamFormatError(f"{path} has ImageStreamIO format version {version!r}; this code reads "
                                f"{IL.VERSION.decode()} only (or the stream is being created)")
    name = bytes(buf[IL.MD_NAME:IL.MD_NAME + IL.NAME_BYTES]).split(b"\0", 1)[0].decode("ascii", "replace")
    naxis = buf[IL.MD_NAXIS]
    sizes = struct.unpack_from("<3I", buf, IL.MD_SIZE)
    (nelement,) = struct.unpack_from("<Q", buf, IL.MD_NELEMENT)
    code = buf[IL.MD_DATATYPE]
    (imagetype,) = struct.unpack_from("<Q", buf, IL.MD_IMAGETYPE)
    creator, _owner = struct.unpack_from("<ii", buf, IL.MD_CREATORPID)
    (inode,) = struct.unpack_from("<Q", buf, IL.MD_INODE)
    location = struct.unpack_from("<b", buf, IL.MD_LOCATION)[0]
    nsem, nproc = struct.unpack_from("<HH", buf, IL.MD_SEM)
    nkw, cbsize = struct.unpack_from("<HI", buf, IL.MD_NBKW)
    (nbytes,) = struct.unpack_from("<Q", buf, IL.MD_IMDATAMEMSIZE)
    if not 1 <= naxis <= 3 or any(s < 1 for s in sizes[:naxis]):
        raise StreamFormatError(f"{path}: naxis {naxis}, size {sizes}: not an image of 1 to 3 axes")
    if location != -1 or buf[IL.MD_SHARED] != 1:
        raise StreamFormatError(f"{path}: location {location}, shared {buf[IL.MD_SHARED]}: only streams in "
                                "shared CPU memory are supported (not GPU streams)")
    dtype = IL.dtype_of(code)
    if nelement != int(np.prod(sizes[:naxis])) or nbytes != nelement * dtype.itemsize:
        raise StreamFormatError(f"{path}: nelement {nelement}, {nbytes} data bytes do not match size "
                                f"{sizes[:naxis]} of {dtype}")
    layout = IL.file_layout(nbytes, nkw, nsem, nproc, imagetype, sizes[2], cbsize)
    if layout["size"] != size or nproc < 1:
        raise StreamFormatError(f"{path}: {size} bytes, but its metadata ({nsem} semaphores, {nkw} keywords, "
                                f"{nproc} trace entries, CBsize {cbsize}) make {layout['size']}")
    return _Md(name, tuple(int(s) for s in reversed(sizes[:naxis])), dtype, nelement, nsem, layout,
               creator, inode, int(imagetype))


class IsioStream:
    """One process's handle on an ImageStreamIO stream (from `create` or `open`).

    Attributes
    ----------
    name, path, shape, dtype, nsem, inode
    data : ndarray
        Zero-copy view of the data (reading it directly may see a frame being written).
    view : streams.isio_fast.IsioView
        What compiled code takes (`isio_fast.read`, `write`, `wait_new`).
    """

    def __init__(self, name: str, path: str, fd: int, mm: mmap.mmap, md: _Md, expect, owner: bool,
                 slices: int = 0):
        F = _fast()
        self.name, self.path = name, path
        self._fd, self._mm, self._md = fd, mm, md
        self._expect = expect
        self.owner = owner  # created by this handle
        self.shape, self.dtype, self.nsem, self.inode = md.shape, md.dtype, md.nsem, md.inode
        self.slices = slices  # > 0: a circular buffer of this many frames, cnt1 the latest (see `open`)
        if slices:
            self.shape = md.shape[1:]
        self._frame_elements = md.nelement // max(slices, 1)
        lay = md.layout
        size = lay["size"]
        self.data = np.frombuffer(mm, md.dtype, md.nelement, lay["data"]).reshape(md.shape)
        base = ctypes.addressof(ctypes.c_char.from_buffer(mm))
        meta = np.zeros(F.META_SIZE, np.int64)
        meta[F.M_PID] = os.getpid()
        meta[F.M_SEMLOG] = base + lay["semlog"]
        meta[F.M_TRACE] = lay["trace"]
        meta[F.M_WRITEPID] = lay["writepid"]
        meta[F.M_READPID] = lay["readpid"]
        meta[F.M_SLICES] = slices
        sems = base + lay["sem"] + IL.SEM_BYTES * np.arange(md.nsem, dtype=np.int64)
        self.view = F.IsioView(np.frombuffer(mm, np.int64, size // 8), np.frombuffer(mm, np.uint8, size),
                               np.frombuffer(mm, np.int32, size // 4), self.data.reshape(-1), sems, meta,
                               np.zeros(2, np.int32))
        self._base = base
        self._ts = np.zeros(2, np.int64)
        self._stamp = np.zeros(4, np.int64)
        self.read_pids = np.frombuffer(mm, np.int32, md.nsem, lay["readpid"])
        self.write_pids = np.frombuffer(mm, np.int32, md.nsem, lay["writepid"])
        self.sem_status = np.frombuffer(mm, np.uint32, md.nsem, lay["semstatus"])

    # ---- header fields -------------------------------------------------------------------
    def _live(self):
        if self._mm is None:
            raise StreamClosedError(f"ImageStreamIO stream {self.name!r} is closed")
        return self.view

    @property
    def cnt(self) -> int:
        """cnt0: frames written."""
        return int(self._live().w[IL.W_CNT0])

    @property
    def creator_pid(self) -> int:
        return self._md.creator_pid

    @property
    def writer_pid(self) -> int:
        """The process that last posted a semaphore, else the creator."""
        posted = [int(p) for p in self.write_pids if p > 0]
        return max(posted) if posted else self._md.creator_pid

    def writing(self) -> bool:
        """The write flag (1 while a frame is being written)."""
        return bool(self._live().b[IL.MD_WRITE])

    def recreated(self) -> Status | None:
        """RECREATED if the file now is another stream's, GONE if removed, else None (a stat)."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return GONE
        return None if st.st_ino == self.inode else RECREATED

    # ---- writing and reading -----------------------------------------------------------
    def _flat(self, array) -> np.ndarray:
        a = np.asarray(array)
        if a.size != self._md.nelement:
            raise StreamMismatchError(f"ImageStreamIO stream {self.name!r} holds {self.shape} "
                                      f"({self._md.nelement} elements); got an array of shape {a.shape}")
        if not np.can_cast(a.dtype, self.dtype, "same_kind"):
            raise TypeError(f"ImageStreamIO stream {self.name!r} is {self.dtype}: cannot write {a.dtype} "
                            "into it (same-kind casts only)")
        return np.ascontiguousarray(a.reshape(-1), self.dtype)

    def write(self, array, *, source_cnt: int | None = None, source_time_ns: int | None = None) -> int:
        """Write a frame (write flag, data, times, trace, cnt0) and post every semaphore; return cnt0.

        ``source_cnt`` / ``source_time_ns`` (CLOCK_MONOTONIC ns) name its origin, carried in the
        trace entry 0 and in atime; None makes the frame its own origin.
        """
        return int(_fast().write(self._live(), self._flat(array), -1 if source_cnt is None else source_cnt,
                           -1 if source_time_ns is None else source_time_ns, self._ts))

    def read_into(self, out: np.ndarray) -> Stamp:
        """Copy the latest frame into ``out`` (shape of the stream, any numeric dtype), never torn."""
        if out.size != self._frame_elements or not out.flags.c_contiguous:
            raise StreamMismatchError(f"ImageStreamIO stream {self.name!r}: read_into needs a C-contiguous "
                                      f"array of {self._frame_elements} elements, got {out.shape}")
        if not _fast().read(self._live(), out.reshape(-1), self._stamp, self._ts):
            pid = self.writer_pid
            how = "is stopped (SIGSTOP or a debugger)" if pid_stopped(pid) else \
                "is alive" if pid_alive(pid) else "died"
            raise StreamError(f"ImageStreamIO stream {self.name!r}: its write flag stayed up for {WRITER_STUCK_S:g} s "
                              f"(writer pid {pid} {how}); no frame until it is cleared")
        return Stamp(*(int(x) for x in self._stamp))

    @property
    def untimed_reads(self) -> int:
        """Frames this handle read whose writetime was unknown (0, or before the stream's creation, as
        ImageStreamIOWrap's ``Image.write`` leaves it): stamped with the reader's clock at the take."""
        return int(self._live().meta[_fast().M_NOTIME])

    def read(self) -> tuple[np.ndarray, Stamp]:
        """A copy of the latest frame and its Stamp."""
        out = np.empty(self.shape, self.dtype)
        return out, self.read_into(out)

    def reader(self, semindex: int | None = None) -> IsioReader:
        """Hold one of the stream's semaphores to wait for frames (see IsioReader)."""
        return IsioReader(self, semindex)

    # ---- life cycle --------------------------------------------------------------------
    def reattach(self) -> None:
        """Map the stream now at this name (after RECREATED); shape and dtype checked again."""
        new = open(self.name, *self._expect)
        self._release()
        self.__dict__.update(new.__dict__)
        new.__dict__.clear()
        self.owner = False

    def _release(self) -> None:
        if self._mm is None:
            return
        self.view = self.data = self.read_pids = self.write_pids = self.sem_status = None
        try:
            self._mm.close()
        except BufferError:
            pass  # an outside view of the data keeps the mapping; the GC unmaps it later
        os.close(self._fd)
        self._mm = None

    def close(self) -> None:
        """Unmap (the stream lives on; `remove` deletes it)."""
        self._release()

    @property
    def closed(self) -> bool:
        return self._mm is None

    def __enter__(self) -> IsioStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._mm is None else f"cnt0={self.cnt}"
        return f"<IsioStream {self.name!r} shape={self.shape} dtype={self.dtype} {state}>"


def _free(pid: int) -> bool:
    return pid <= 0 or not pid_alive(pid)


class IsioReader:
    """One semaphore of a stream, held by this process (libImageStreamIO's reader protocol).

    The index is the one whose semReadPID already is this pid, else ``semindex`` if it is free
    (semReadPID 0, -1 or a dead pid), else the first free one; semReadPID is then this pid and
    the semaphore is flushed, so that only frames written from now on wake the reader (``last``
    is cnt0 when it was taken: a compiled loop passes it to `isio_fast.wait_new`). `close`
    gives the index back (semReadPID 0).
    """

    def __init__(self, stream: IsioStream, semindex: int | None = None):
        self.stream = stream
        pids = stream.read_pids
        me = os.getpid()
        n = stream.nsem
        if semindex is not None and not 0 <= semindex < n:
            raise StreamError(f"ImageStreamIO stream {stream.name!r} has semaphores 0..{n - 1}; "
                              f"semindex={semindex} does not exist")
        mine = [i for i in range(n) if pids[i] == me]
        if mine:
            idx = mine[0]
        elif semindex is not None and _free(int(pids[semindex])):
            idx = semindex
        else:
            free = [i for i in range(n) if _free(int(pids[i]))]
            if not free:
                raise StreamError(f"ImageStreamIO stream {stream.name!r}: all {n} semaphores are held by live "
                                  f"readers (semReadPID {pids.tolist()})")
            idx = free[0]
        self.semindex = idx
        self.sem = int(stream.view.sems[idx])
        self._ts = np.zeros(2, np.int64)
        self.last = stream.cnt  # frames written before this reader count as seen; those after wake it
        self.flush()
        pids[idx] = me  # a writer that waits for its readers starts now
        stream.sem_status[idx] |= IL.SEM_STATUS_CONNECTED

    def flush(self) -> int:
        """Take every pending post of the semaphore (ImageStreamIO_semflush); return how many."""
        n = 0
        while _libc.sem_trywait(ctypes.c_void_p(self.sem)) == 0:
            n += 1
        return n

    def value(self) -> int:
        v = ctypes.c_int()
        _libc.sem_getvalue(ctypes.c_void_p(self.sem), ctypes.byref(v))
        return v.value

    def wait(self, timeout: float) -> Status:
        """Until a frame newer than the last one waited for: OK, TIMEOUT, RECREATED or GONE.

        On OK, ``self.last`` is the new cnt0 and ``self.missed`` the frames written in between
        that were not waited for. On a timeout the file is checked (re-created or removed).
        """
        s = self.stream
        F = _fast()
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            r = F.wait_new(s._live(), self.semindex, self.last, max(0, int(left * 1e9)), self._ts)
            if r == F.POSTED:
                c = s.cnt
                self.missed = max(0, c - self.last - 1)
                self.last = c
                return OK
            if r == F.TIMED_OUT:
                return s.recreated() or TIMEOUT

    def close(self) -> None:
        """Give the semaphore index back (semReadPID 0) if this process still holds it."""
        s = self.stream
        if s is None or s.closed:
            return
        if s.read_pids[self.semindex] == os.getpid():
            s.sem_status[self.semindex] = 0
            s.read_pids[self.semindex] = 0
        self.stream = None

    def __enter__(self) -> IsioReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _map(path: str, name: str):
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        raise StreamNotFoundError(f"ImageStreamIO stream {name!r} does not exist (no {path}; "
                                  f"$MILK_SHM_DIR={os.environ.get('MILK_SHM_DIR')!r})") from None
    try:
        size = os.fstat(fd).st_size
        if size <= IL.MD_BYTES:
            raise StreamFormatError(f"{path} is not an ImageStreamIO stream ({size} bytes)")
        mm = mmap.mmap(fd, size)
        try:
            md = _parse(mm, path, size)
        except BaseException:
            mm.close()
            raise
    except BaseException:
        os.close(fd)
        raise
    return fd, mm, md


def open(name: str, shape=None, dtype=None) -> IsioStream:  # noqa: A001 - isio.open mirrors streams.open
    """Open existing ImageStreamIO stream ``name``; check ``shape`` and ``dtype`` if given.

    A 3-D stream whose imagetype has CIRCULAR_BUFFER, opened with the shape of one of its slices
    (``shape == its shape[1:]``), is a camera's circular buffer: a read takes the slice ``cnt1`` names
    (the latest frame), and the handle's ``shape`` is a slice's (``slices`` says how many).

    Raises StreamNotFoundError, StreamFormatError (not a stream, or another format version) or
    StreamMismatchError (naming the expected and the actual shape and dtype).
    """
    path = IL.path(name)
    fd, mm, md = _map(path, name)
    slices = md.shape[0] if (shape is not None and len(md.shape) == 3 and md.imagetype & IL.CIRCULAR_BUFFER
                             and tuple(shape) == md.shape[1:]) else 0
    bad_shape = shape is not None and tuple(shape) != md.shape and not slices
    bad_dtype = dtype is not None and np.dtype(dtype) != md.dtype
    if bad_shape or bad_dtype:
        mm.close()
        os.close(fd)
        raise StreamMismatchError(f"ImageStreamIO stream {name!r} ({path}) has shape {md.shape} dtype "
                                  f"{md.dtype}, expected shape {tuple(shape) if shape is not None else md.shape}"
                                  f" dtype {np.dtype(dtype) if dtype is not None else md.dtype}")
    return IsioStream(name, path, fd, mm, md, (shape, dtype), owner=False, slices=slices)


def exists(name: str) -> bool:
    return os.path.exists(IL.path(name))


def create(name: str, shape, dtype, *, replace: bool = True, nkw: int = 0, nsem: int = IL.NB_SEM) -> IsioStream:
    """Create ImageStreamIO stream ``name`` (as ImageStreamIO_createIm does) and return its handle.

    Parameters
    ----------
    shape : tuple of 1 to 3 ints, numpy order ((ny, nx) for an nx-by-ny image)
    dtype : uint8, int8, (u)int16/32/64, float16/32/64, complex64/128
    replace : bool
        If the file exists: True replaces it (readers of the old one see RECREATED); False raises
        StreamExistsError.
    nkw, nsem : keywords and semaphores in the file (ImageStreamIO_createIm: 10 semaphores)

    The file is filled under a temporary name and renamed into place, so that no reader sees a
    half-made stream; its mode is 0666, as libImageStreamIO makes it (a DM driver of another
    user can open it).
    """
    path = IL.path(name)
    dims = tuple(int(d) for d in ((shape,) if np.isscalar(shape) else shape))
    if not 1 <= len(dims) <= 3 or any(d < 1 or d >= 2**32 for d in dims):
        raise StreamError(f"ImageStreamIO stream {name!r}: shape {shape!r}; expected 1 to 3 axes, each >= 1")
    if not 1 <= nsem <= 1000 or not 0 <= nkw < 65536:
        raise StreamError(f"ImageStreamIO stream {name!r}: nsem={nsem} (1..1000), nkw={nkw} (0..65535)")
    code = IL.datatype_of(dtype)
    dt = IL.dtype_of(code)
    nelement = int(np.prod(dims))
    nbytes = nelement * dt.itemsize
    if not replace and os.path.exists(path):
        raise StreamExistsError(f"ImageStreamIO stream {name!r} already exists ({path}); pass replace=True "
                                "to re-create it")
    lay = IL.file_layout(nbytes, nkw, nsem, IL.NB_PROCTRACE, IL.MATH_DATA, 0, 0)
    tmp = os.path.join(os.path.dirname(path), f".{name}{IL.SUFFIX}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        os.fchmod(fd, 0o666)
        os.ftruncate(fd, lay["size"])
        mm = mmap.mmap(fd, lay["size"])
        _fill(mm, fd, name, dims, code, nelement, nbytes, nkw, nsem, lay)
        if replace:
            os.rename(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise StreamExistsError(f"ImageStreamIO stream {name!r} already exists ({path})") from None
            finally:
                os.unlink(tmp)
        md = _parse(mm, path, lay["size"])
    except BaseException:
        os.close(fd)
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return IsioStream(name, path, fd, mm, md, (dims, dt), owner=True)


def _fill(mm, fd, name, dims, code, nelement, nbytes, nkw, nsem, lay) -> None:
    """Write the metadata, semaphores and tables of a new stream; the version last (it makes it valid)."""
    now = _timespec(_tai_ns())
    sizes = tuple(reversed(dims)) + (0,) * (3 - len(dims))
    mm[IL.MD_NAME:IL.MD_NAME + IL.NAME_BYTES] = name.encode("ascii").ljust(IL.NAME_BYTES, b"\0")
    mm[IL.MD_NAXIS] = len(dims)
    struct.pack_into("<3IQ", mm, IL.MD_SIZE, *sizes, nelement)
    mm[IL.MD_DATATYPE] = code
    struct.pack_into("<Q4q", mm, IL.MD_IMAGETYPE, IL.MATH_DATA, *now, *now)
    struct.pack_into("<ii", mm, IL.MD_CREATORPID, os.getpid(), 0)
    mm[IL.MD_SHARED] = 1
    struct.pack_into("<Qb", mm, IL.MD_INODE, os.fstat(fd).st_ino, -1)
    struct.pack_into("<HH", mm, IL.MD_SEM, nsem, IL.NB_PROCTRACE)
    struct.pack_into("<HI", mm, IL.MD_NBKW, nkw, 0)
    struct.pack_into("<Q", mm, IL.MD_IMDATAMEMSIZE, nbytes)
    for k in range(nkw):
        mm[lay["kw"] + k * IL.KW_BYTES + IL.KW_TYPE] = ord("N")
    base = ctypes.addressof(ctypes.c_char.from_buffer(mm))
    try:
        for i in range(nsem + 1):  # the stream's semaphores, then semlog right after them
            addr = base + (lay["sem"] + i * IL.SEM_BYTES if i < nsem else lay["semlog"])
            if _libc.sem_init(ctypes.c_void_p(addr), 1, 0) != 0:
                raise OSError(ctypes.get_errno(), f"sem_init in {name!r}: {os.strerror(ctypes.get_errno())}")
    finally:
        del base
    for part in ("readpid", "writepid"):
        struct.pack_into(f"<{nsem}i", mm, lay[part], *([-1] * nsem))
    for k in range(IL.NB_PROCTRACE):
        struct.pack_into("<i", mm, lay["trace"] + k * IL.TRACE_BYTES + IL.TRACE_TRIGSEM, -1)
    mm[IL.MD_VERSION:IL.MD_VERSION + len(IL.VERSION)] = IL.VERSION


def remove(name: str, *, missing_ok: bool = False) -> None:
    """Delete ImageStreamIO stream ``name`` (its file; the semaphores are in it)."""
    try:
        os.unlink(IL.path(name))
    except FileNotFoundError:
        if not missing_ok:
            raise StreamNotFoundError(f"ImageStreamIO stream {name!r} does not exist (no {IL.path(name)})") from None


@dataclass(frozen=True)
class IsioInfo:
    """A snapshot of one ImageStreamIO stream (``error`` set, and the rest empty, if unreadable)."""

    name: str
    path: str
    shape: tuple = ()
    dtype: str = ""
    cnt0: int = 0
    write_time_ns: int = 0      # CLOCK_TAI
    atime_ns: int = 0           # CLOCK_TAI
    writing: bool = False
    creator_pid: int = 0
    writer_pid: int = 0
    writer_alive: bool = False
    readers: tuple = ()         # (semindex, pid, alive) of every held semaphore
    nsem: int = 0
    size_bytes: int = 0
    error: str | None = None


def _snapshot(path: str) -> IsioInfo:
    name = os.path.basename(path)[:-len(IL.SUFFIX)]
    try:
        with builtins.open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            buf = f.read()
        md = _parse(buf, path, size)
    except (OSError, StreamError) as exc:
        return IsioInfo(name, path, error=str(exc))
    lay = md.layout
    w = struct.unpack_from("<4q", buf, IL.MD_ATIME)
    (cnt0,) = struct.unpack_from("<Q", buf, IL.MD_CNT0)
    rp = struct.unpack_from(f"<{md.nsem}i", buf, lay["readpid"])
    wp = [p for p in struct.unpack_from(f"<{md.nsem}i", buf, lay["writepid"]) if p > 0]
    writer = max(wp) if wp else md.creator_pid
    readers = tuple((i, p, pid_alive(p)) for i, p in enumerate(rp) if p > 0)
    return IsioInfo(name, path, md.shape, str(md.dtype), cnt0, w[2] * 10**9 + w[3], w[0] * 10**9 + w[1],
                    bool(buf[IL.MD_WRITE]), md.creator_pid, writer, pid_alive(writer), readers, md.nsem, size)


def list_isio() -> list[IsioInfo]:
    """An IsioInfo for every ``*.im.shm`` in the ImageStreamIO directory, sorted by name."""
    try:
        d = IL.shm_dir()
    except StreamError:
        return []
    files = sorted(f for f in os.listdir(d) if f.endswith(IL.SUFFIX) and not f.startswith("."))
    return [_snapshot(os.path.join(d, f)) for f in files]
