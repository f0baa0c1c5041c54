"""A process's parameter block: self-describing named values in shared memory.

Layout of ``/dev/shm/{loop}.{proc}.params`` (little-endian, offsets in bytes)::

    0   8s   magic b"RTCPARAM"
    8   u32  format version (1)
    12  u32  schema length S (bytes of JSON, zero-padded to a multiple of 8)
    16  i64  owner pid
    24  u64  owner start time (clock ticks since boot, /proc/PID/stat field 22)
    32  u64  created, CLOCK_MONOTONIC ns
    40  u64  seq: seqlock sequence, odd while a write is in progress
    48  u64  version: incremented by every set
    56  u32  number of float64 values N
    60  u32  reserved
    64  S    schema: JSON list of Param.schema() dicts, in slot order
    64+S     float64[N] values (a vector takes ``size`` consecutive slots)

Writers (any process) take an exclusive ``flock`` on the file - released by the kernel if the
writer dies - then make ``seq`` odd, write the values, increment ``version`` and make ``seq``
even. Readers take no lock: they copy the values between two equal, even reads of ``seq``. A
writer that died mid-write leaves ``seq`` odd; the next writer, or a reader that gives up
spinning, takes the lock and repairs it. Ordering relies on x86-64 (TSO) store/load order.
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import threading
import time
import types
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from rtc.params.errors import ParamError
from rtc.params.param import Param
from rtc.params import segment as seg

__all__ = ["ParamBlock"]

MAGIC = b"RTCPARAM"
FORMAT = 1
HEADER = 64
_SEQ, _VERSION = 5, 6  # u64 indices in the header
WORD_VERSION = _VERSION  # bumped by every set (compiled loops compare it with the version they run)
_COUNTS = struct.Struct("<II")  # at 56: nvalues, reserved
_SPIN = 200  # lock-free read attempts before a reader falls back to the lock


class _BlockLock:
    """The writers' lock of a block: this process's threads, then every process (flock).

    A module-level class, not one defined per call: a class made per set is cyclic garbage,
    and the RT processes run with the cyclic collector off.
    """

    __slots__ = ("block",)

    def __init__(self, block: "ParamBlock"):
        self.block = block

    def __enter__(self) -> None:
        b = self.block
        b._tlock.acquire()
        fcntl.flock(b._fd, fcntl.LOCK_EX)
        if b._hdr[_SEQ] & 1:  # the last writer died mid-write (we hold its lock now):
            b._hdr[_VERSION] += 1  # its value may be half-written; mark the block changed
            b._hdr[_SEQ] += 1  # and readable again

    def __exit__(self, *exc) -> None:
        b = self.block
        fcntl.flock(b._fd, fcntl.LOCK_UN)
        b._tlock.release()


class ParamBlock:
    """Named, typed, bounded parameters of one process, readable and settable by any process.

    Use ``ParamBlock.create`` in the owning process and ``ParamBlock.open`` elsewhere.
    """

    def __init__(self, loop: str, proc: str, path: str, fd: int, mm, params: tuple[Param, ...], owner: bool):
        self.loop, self.proc, self.path = loop, proc, path
        self.params = params
        self._by_name = {p.name: p for p in params}
        self._slot = {}
        i = 0
        for p in params:
            self._slot[p.name] = slice(i, i + p.nvalues)
            i += p.nvalues
        self._fd, self._mm, self._owner = fd, mm, owner
        self._hdr = memoryview(mm)[:HEADER].cast("Q")  # item reads/stores ~50 ns (numpy: ~200)
        schema_len = struct.unpack_from("<I", mm, 12)[0]
        self._vals = np.frombuffer(mm, dtype="<f8", count=i, offset=HEADER + schema_len)
        self._inode = os.fstat(fd).st_ino
        self._tlock = threading.Lock()

    # ------------------------------------------------------------------ life cycle
    @classmethod
    def create(cls, loop: str, proc: str, params: Iterable[Param],
               initial: Mapping[str, Any] | None = None) -> "ParamBlock":
        """Create (or replace a dead process's) parameter block for ``loop.proc``.

        Parameters
        ----------
        loop, proc : str
            Loop and process names (letters, digits, '_' and '-').
        params : iterable of Param
            The process's ``PARAMS`` table.
        initial : mapping, optional
            Values overriding the defaults (e.g. from the conf), validated like ``set``.

        Raises
        ------
        ParamError
            Duplicate or unknown names, an invalid initial value, or a block owned by another live process.
        """
        params = tuple(params)
        path = seg.block_path(loop, proc, "params")
        names = [p.name for p in params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ParamError(f"{loop}.{proc}: parameter(s) declared twice: {', '.join(dup)}")
        initial = dict(initial or {})
        unknown = sorted(set(initial) - set(names))
        if unknown:
            raise ParamError(f"{loop}.{proc}: initial value for unknown parameter(s) {', '.join(unknown)} "
                             f"(known: {', '.join(names)})")
        values = [p.validate(initial.get(p.name, p.default), f"{loop}.{proc}.{p.name}") for p in params]
        schema = seg.pack_json([p.schema() for p in params])
        flat = np.concatenate(values) if values else np.zeros(0)
        size = HEADER + len(schema) + 8 * max(len(flat), 1)

        def fill(mm):
            seg.OWNER.pack_into(mm, 0, MAGIC, FORMAT, len(schema), os.getpid(), seg.pid_start_ticks(os.getpid()),
                                time.monotonic_ns())
            _COUNTS.pack_into(mm, 56, len(flat), 0)
            mm[HEADER:HEADER + len(schema)] = schema
            mm[HEADER + len(schema):HEADER + len(schema) + 8 * len(flat)] = flat.astype("<f8").tobytes()

        fd, mm = seg.create_segment(path, size, fill, f"parameter block {loop}.{proc}")
        return cls(loop, proc, path, fd, mm, params, owner=True)

    @classmethod
    def open(cls, loop: str, proc: str) -> "ParamBlock":
        """Open the parameter block of ``loop.proc``, knowing nothing else about it.

        Raises
        ------
        ParamError
            ``no process 'x' in loop 'pl0' (running: ...)`` if there is no such block.
        """
        path = seg.block_path(loop, proc, "params")
        fd, mm = seg.open_segment(path, MAGIC, FORMAT, loop, proc, "params")
        try:
            schema_len = struct.unpack_from("<I", mm, 12)[0]
            schema = json.loads(bytes(mm[HEADER:HEADER + schema_len]).rstrip(b"\0"))
            params = tuple(Param.from_schema(d) for d in schema)
        except (ValueError, KeyError, ParamError) as exc:
            mm.close()
            os.close(fd)
            raise ParamError(f"{path}: unreadable schema ({exc})") from None
        return cls(loop, proc, path, fd, mm, params, owner=False)

    def close(self) -> None:
        """Unmap the block (other processes keep theirs)."""
        if self._mm is None:
            return
        self._hdr.release()
        self._hdr = self._vals = None
        try:
            self._mm.close()
        except BufferError:  # a view is still alive somewhere; the GC unmaps it later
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
        return seg.pid_alive(pid, ticks)

    def __enter__(self) -> "ParamBlock":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ParamBlock({self.loop}.{self.proc}, {len(self.params)} params, version {self.version})"

    # ------------------------------------------------------------------ reading
    @property
    def version(self) -> int:
        """Number of sets since creation (one shared-memory read)."""
        return self._hdr[_VERSION]

    @property
    def names(self) -> list[str]:
        """Parameter names, in declaration order."""
        return list(self._by_name)

    def header_words(self) -> np.ndarray:
        """int64 view of the block's header (``WORD_VERSION``), for compiled loops; drop it before `close`."""
        return np.frombuffer(self._mm, np.int64, HEADER // 8, 0)

    def _param(self, name: str) -> Param:
        try:
            return self._by_name[name]
        except KeyError:
            raise ParamError(f"{self.loop}.{self.proc} has no parameter {name!r} "
                             f"(known: {', '.join(self._by_name)})") from None

    def _read(self) -> tuple[int, np.ndarray]:
        """A consistent (version, copy of all values)."""
        hdr, vals = self._hdr, self._vals
        for attempt in range(_SPIN):
            s1 = hdr[_SEQ]
            if not s1 & 1:
                data = vals.copy()
                version = hdr[_VERSION]
                if hdr[_SEQ] == s1:
                    return int(version), data
            if attempt > 20:
                time.sleep(0)
        with self._locked():  # a writer is slow or died mid-write: read under the lock
            return int(hdr[_VERSION]), vals.copy()

    def read(self) -> tuple[int, types.SimpleNamespace]:
        """The version and all values, taken together (so a caller can compare versions later)."""
        version, data = self._read()
        return version, types.SimpleNamespace(**{p.name: p.decode(data[self._slot[p.name]]) for p in self.params})

    def values(self) -> types.SimpleNamespace:
        """All values as attributes (vectors are copies). Call it when ``version`` changed."""
        return self.read()[1]

    def get(self, name: str) -> Any:
        """Current value of ``name``: bool, int, float, or an ndarray copy for a vector."""
        p = self._param(name)
        return p.decode(self._read()[1][self._slot[name]])

    def record(self, name: str) -> dict:
        """JSON-ready description and current value of ``name`` (what the zenoh gateway answers)."""
        p = self._param(name)
        value = self.get(name)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        return {"name": name, "value": value, "min": p.min, "max": p.max, "doc": p.doc, "unit": p.unit,
                "type": p.type, "readonly": p.readonly, "size": p.size}

    def records(self) -> list[dict]:
        """``record`` of every parameter, in declaration order."""
        return [self.record(n) for n in self._by_name]

    # ------------------------------------------------------------------ writing
    def _locked(self) -> "_BlockLock":
        return _BlockLock(self)

    def _write(self, name: str, value: Any, internal: bool) -> Any:
        p = self._param(name)
        where = f"{self.loop}.{self.proc}.{name}"
        if p.readonly and not internal:
            raise ParamError(f"{where} is read-only (set by the {self.proc} process itself)")
        raw = p.validate(value, where)
        hdr = self._hdr
        with self._locked():
            hdr[_SEQ] += 1
            self._vals[self._slot[name]] = raw
            hdr[_VERSION] += 1
            hdr[_SEQ] += 1
        return p.decode(raw)

    def set(self, name: str, value: Any) -> Any:
        """Validate and write ``value``; it takes effect on the owner's next frame.

        Returns
        -------
        The applied value (as ``get`` would return it).

        Raises
        ------
        ParamError
            Unknown name, read-only parameter, wrong type (strings are never numbers, bools are
            not numbers), not finite, out of [min, max], or a vector of the wrong length. The
            message names ``loop.proc.param``, the value and what is allowed; nothing changes.
        """
        return self._write(name, value, internal=False)

    def set_internal(self, name: str, value: Any) -> Any:
        """Like ``set`` but allowed on read-only parameters: for the owning process (e.g. resetting ``zero``)."""
        return self._write(name, value, internal=True)
