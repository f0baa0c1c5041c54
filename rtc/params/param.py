"""One parameter declaration (a row of a process's ``PARAMS`` table) and its validation."""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtc.errors import short_repr
from rtc.params.errors import ParamError

__all__ = ["Param", "TYPES"]

TYPES = ("bool", "int", "float")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")



def _type_of(default: Any) -> str:
    """The parameter type implied by a default value (scalar or the first element of a vector)."""
    if isinstance(default, (list, tuple, np.ndarray)):
        arr = np.asarray(default)
        if arr.dtype == bool:
            return "bool"
        if np.issubdtype(arr.dtype, np.integer):
            return "int"
        return "float"
    if isinstance(default, (bool, np.bool_)):
        return "bool"
    if isinstance(default, numbers.Integral):
        return "int"
    if isinstance(default, numbers.Real):
        return "float"
    raise TypeError(f"parameter default {default!r} is not a bool, int or float")


@dataclass(frozen=True)
class Param:
    """A named, typed, bounded value of a process, declared once.

    Parameters
    ----------
    name : str
        Python identifier; the key in the block, in ``values()`` and in zenoh
        (``rtc/{loop}/{proc}/param/{name}``).
    default : bool, int, float or sequence
        Initial value. Its type sets the parameter type (bool, int or float). For a
        vector (``size`` given), a scalar default is broadcast.
    min, max : float or None
        Inclusive bounds (None: unbounded). Not allowed for bools.
    unit : str
        Unit of the value ("" for dimensionless), shown next to it.
    doc : str
        One line saying what the parameter does.
    readonly : bool
        True: only the owning process may write it (``ParamBlock.set_internal``).
    size : int or None
        None for a scalar; N >= 1 for a vector of N values of the same type and bounds.
    remote_min, remote_max : float or None
        Tighter bounds for a set that comes from outside the machine's processes (the zenoh
        gateway: ``rtc set``, the dashboard), for parameters whose remote misuse is dangerous
        (camera rate, watchdog threshold, recording length). None: the local bound applies.
        They must lie within [min, max]; a local tool (``ParamBlock.set``) is held to
        [min, max] only.
    """

    name: str
    default: Any
    min: float | None = None
    max: float | None = None
    unit: str = ""
    doc: str = ""
    readonly: bool = False
    size: int | None = None
    type: str = field(default="", compare=False)
    remote_min: float | None = None
    remote_max: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ParamError(f"parameter name {self.name!r} is not an identifier ([A-Za-z_][A-Za-z0-9_]*)")
        try:
            kind = self.type or _type_of(self.default)
        except TypeError as exc:
            raise ParamError(f"parameter {self.name!r}: {exc}") from None
        if kind not in TYPES:
            raise ParamError(f"parameter {self.name!r}: type {kind!r} is not one of {TYPES}")
        object.__setattr__(self, "type", kind)
        # numpy scalars (e.g. from a conf array) -> Python, for JSON
        for attr in ("min", "max", "default", "remote_min", "remote_max"):
            v = getattr(self, attr)
            if isinstance(v, np.generic):
                object.__setattr__(self, attr, v.item())
        if self.size is not None and (isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 1):
            raise ParamError(f"parameter {self.name!r}: size {self.size!r} must be None or an int >= 1")
        if kind == "bool" and (self.min is not None or self.max is not None):
            raise ParamError(f"parameter {self.name!r}: a bool takes no min/max")
        if kind == "bool" and (self.remote_min is not None or self.remote_max is not None):
            raise ParamError(f"parameter {self.name!r}: a bool takes no remote_min/remote_max")
        for bound in ("min", "max", "remote_min", "remote_max"):
            b = getattr(self, bound)
            if b is not None and (isinstance(b, bool) or not isinstance(b, numbers.Real) or not math.isfinite(b)):
                raise ParamError(f"parameter {self.name!r}: {bound}={b!r} must be a finite number or None")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ParamError(f"parameter {self.name!r}: min {self.min} > max {self.max}")
        lo, hi = self.remote_bounds()
        if (self.min is not None and lo < self.min) or (self.max is not None and hi > self.max) or lo > hi:
            raise ParamError(f"parameter {self.name!r}: remote bounds [{lo}, {hi}] must lie within "
                             f"[{self.min}, {self.max}] and not be empty")
        if isinstance(self.default, (list, tuple, np.ndarray)) and self.size is None:
            raise ParamError(f"parameter {self.name!r}: a vector default needs size=")
        # the default must itself be a valid value
        self.validate(self.default, where=self.name)

    @property
    def nvalues(self) -> int:
        """Number of float64 slots the value takes in the block."""
        return 1 if self.size is None else self.size

    def allowed(self) -> str:
        """Human-readable description of the values this parameter accepts."""
        what = {"bool": "a bool (true/false)", "int": "an integer", "float": "a finite number"}[self.type]
        if self.type != "bool":
            lo = "-inf" if self.min is None else repr(self.min)
            hi = "inf" if self.max is None else repr(self.max)
            what += f" in [{lo}, {hi}]"
        if self.size is not None:
            what = f"{self.size} values (or one, broadcast), each {what}"
        return what

    def _scalar(self, value: Any, where: str) -> float:
        """Check one element; return it as the float64 stored in the block."""
        bad = f"{where} = {short_repr(value)} refused: expected {self.allowed()}"
        if isinstance(value, (str, bytes)):
            raise ParamError(bad + " (got a string)")
        if self.type == "bool":
            if isinstance(value, (bool, np.bool_)):
                return 1.0 if value else 0.0
            if isinstance(value, numbers.Integral) and int(value) in (0, 1):
                return float(int(value))
            raise ParamError(bad)
        if isinstance(value, (bool, np.bool_)):
            raise ParamError(bad + " (got a bool)")
        if not isinstance(value, numbers.Real):
            raise ParamError(bad)
        try:
            x = float(value)
        except OverflowError:  # an int beyond float64 (about 1.8e308)
            raise ParamError(f"{where} = {short_repr(value)} refused: expected {self.allowed()} (out of range)") from None
        if not math.isfinite(x):
            raise ParamError(bad + " (not finite)")
        if self.type == "int":
            if x != math.floor(x) or abs(x) > 2**53:
                raise ParamError(bad + " (not an integer)")
        if (self.min is not None and x < self.min) or (self.max is not None and x > self.max):
            raise ParamError(bad + " (out of range)")
        return x

    def validate(self, value: Any, where: str | None = None) -> np.ndarray:
        """Check ``value`` against type, finiteness, bounds and size.

        Parameters
        ----------
        value : bool, int, float, sequence or ndarray
            Candidate value. A vector accepts a sequence of ``size`` elements or one
            scalar, broadcast.
        where : str, optional
            The name used in error messages (``loop.proc.param``).

        Returns
        -------
        ndarray of float64, shape (nvalues,)
            The value as stored in the block.

        Raises
        ------
        ParamError
            Naming ``where``, the value, and what is allowed.
        """
        where = where or self.name
        seq = None
        if isinstance(value, np.ndarray):
            seq = value if value.ndim else None
            value = value.item() if not value.ndim else value
        elif isinstance(value, (list, tuple)):
            seq = np.asarray(value, dtype=object) if value else np.zeros(0, dtype=object)
            if seq.dtype != object:  # a list of lists of equal length became numeric
                seq = seq.astype(object)
        if self.size is None:
            if seq is not None:
                raise ParamError(f"{where} = {value!r} refused: expected {self.allowed()}, not a sequence")
            return np.array([self._scalar(value, where)])
        if seq is None:
            return np.full(self.size, self._scalar(value, where))
        if seq.ndim != 1 or len(seq) != self.size:
            got = f"{len(seq)} values" if seq.ndim == 1 else f"shape {seq.shape}"
            raise ParamError(f"{where} = {value!r} refused: expected {self.allowed()}; got {got}")
        if seq.dtype.kind in "fiu" and self._fast_ok(seq):
            return seq.astype(np.float64)
        # (an object array of Python ints beyond float64 goes the per-element way, which names it)
        out = np.empty(self.size)
        for i, v in enumerate(seq.tolist()):
            out[i] = self._scalar(v, f"{where}[{i}]")
        return out

    def _fast_ok(self, arr: np.ndarray) -> bool:
        """Vectorised check of a numeric array (the per-element path explains any failure)."""
        try:
            x = arr.astype(np.float64)
        except OverflowError:
            return False
        if self.type == "bool":
            return arr.dtype.kind in "iu" and bool(np.all((x == 0) | (x == 1)))
        ok = np.all(np.isfinite(x))
        ok = ok and (self.min is None or x.min() >= self.min) and (self.max is None or x.max() <= self.max)
        if self.type == "int":
            ok = ok and bool(np.all(x == np.floor(x)))
        return bool(ok)

    def remote_bounds(self) -> tuple[float, float]:
        """(lo, hi) a remote set may use: the remote bounds where declared, else the local ones."""
        lo = self.remote_min if self.remote_min is not None else self.min
        hi = self.remote_max if self.remote_max is not None else self.max
        return (-math.inf if lo is None else lo), (math.inf if hi is None else hi)

    def validate_remote(self, value: Any, where: str | None = None) -> np.ndarray:
        """`validate`, then the remote bounds: what the zenoh gateway's set path calls.

        Raises
        ------
        ParamError
            As `validate`, or naming the remote limit the value exceeds (and the local one).
        """
        where = where or self.name
        raw = self.validate(value, where)
        lo, hi = self.remote_bounds()
        outside = np.flatnonzero((raw < lo) | (raw > hi)) if self.type != "bool" else []
        if len(outside):
            i = int(outside[0])
            bad = raw[i]
            which, limit = ("remote_min", lo) if bad < lo else ("remote_max", hi)
            shown = int(bad) if self.type == "int" else float(bad)
            at = f"{where}[{i}]" if self.size is not None else where
            unit = f" {self.unit}" if self.unit else ""
            raise ParamError(
                f"{at} = {shown!r}{unit} refused from a remote client: its {which} is {limit:g}{unit} "
                f"(remote range [{lo:g}, {hi:g}]; the local range [{self.min}, {self.max}] is for tools "
                f"on the RTC machine)")
        return raw

    def decode(self, raw: np.ndarray) -> Any:
        """Convert stored float64 slots back to the parameter's Python value (vectors: a copy)."""
        if self.size is None:
            x = float(raw[0])
            return bool(x) if self.type == "bool" else int(x) if self.type == "int" else x
        dtype = {"bool": bool, "int": np.int64, "float": np.float64}[self.type]
        return np.array(raw, dtype=dtype)

    def schema(self) -> dict:
        """The JSON-ready declaration stored in the block, from which ``Param`` is rebuilt by ``open``."""
        default = self.default
        if isinstance(default, (list, tuple, np.ndarray)):
            default = np.asarray(default).tolist()
        return {"name": self.name, "type": self.type, "default": default, "min": self.min, "max": self.max,
                "unit": self.unit, "doc": self.doc, "readonly": self.readonly, "size": self.size,
                "remote_min": self.remote_min, "remote_max": self.remote_max}

    @classmethod
    def from_schema(cls, d: dict) -> Param:
        """Rebuild a declaration from its ``schema()`` dict."""
        return cls(d["name"], d["default"], min=d["min"], max=d["max"], unit=d["unit"], doc=d["doc"],
                   readonly=d["readonly"], size=d["size"], type=d["type"],
                   remote_min=d.get("remote_min"), remote_max=d.get("remote_max"))
