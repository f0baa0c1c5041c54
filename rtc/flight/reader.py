"""Read the flight recorder's segments back as `rtc.ops.record.Recording` objects.

`load` gives what `rtc.ops.record.load` gives for a recording folder (name -> Recording, frames
with their stamps), for any time window of a flight folder: replay and the experiments read a
flight folder like any recording (``rtc.ops.record.load`` sends a folder holding ``flight.json``
here). Times are Unix seconds (the segments carry the offset from the loop's CLOCK_MONOTONIC).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtc.errors import RTCError
from rtc.flight.segment import SUFFIX, iter_chunks, read_chunk, read_header
from rtc.ops.record import GAP_LIST_MAX, Recording

__all__ = ["load", "is_flight", "segments_of", "INDEX"]

INDEX = "flight.json"


def is_flight(folder: str | Path) -> bool:
    """True for a flight-recorder folder (it holds ``flight.json``)."""
    return (Path(folder) / INDEX).is_file()


def segments_of(folder: Path, name: str) -> list[Path]:
    """A stream's segment files, oldest first (their names are their UTC start times)."""
    return sorted((folder / name).glob(f"*{SUFFIX}"))


def _stream(folder: Path, name: str, since: float | None, until: float | None) -> Recording:
    datas, stamps, meta = [], [], None
    for path in segments_of(folder, name):
        with open(path, "rb") as f:
            head, _ = read_header(f)
            off = head["mono_to_unix"]
            meta = meta or head
            for info in iter_chunks(path):
                if until is not None and info.t_first_ns * 1e-9 + off > until:
                    break
                if since is not None and info.t_last_ns * 1e-9 + off < since:
                    continue
                d, s = read_chunk(path, info, head, f)
                t = s[:, 1] * 1e-9 + off
                keep = np.ones(len(s), bool)
                if since is not None:
                    keep &= t >= since
                if until is not None:
                    keep &= t <= until
                datas.append(d[keep])
                stamps.append(s[keep])
    if meta is None:
        raise RTCError(f"{folder}: no segment of {name} (nothing recorded, or retention removed it)")
    shape, dtype = tuple(meta["shape"]), np.dtype(meta["dtype"])
    data = np.concatenate(datas) if datas else np.empty((0, *shape), dtype)
    st = np.concatenate(stamps) if stamps else np.empty((0, 5), np.int64)
    r = Recording(name, data, st)
    r.meta = {"shape": list(shape), "dtype": str(dtype), "frames": len(r), "gaps": r.gaps,
              "gap_list": r.gap_list()[:GAP_LIST_MAX], "dropped": 0, "complete": True,
              "mono_to_unix": meta["mono_to_unix"], "provenance": meta.get("provenance", {})}
    return r


def load(folder: str | Path, since: float | None = None, until: float | None = None,
         names: list[str] | None = None) -> dict[str, Recording]:
    """Frames of a flight folder between Unix times `since` and `until` (None: from the first / to the last).

    Parameters
    ----------
    folder : str or Path
        A flight folder (``{run_dir}/flight``).
    since, until : float, optional
        Unix s; a frame is kept when its write time is within them.
    names : list of str, optional
        Streams (full names, as in ``flight.json``); default every stream.

    Returns
    -------
    dict name -> Recording (in memory), in the order of ``flight.json``
    """
    folder = Path(folder)
    try:
        index = json.loads((folder / INDEX).read_text())
    except FileNotFoundError:
        raise RTCError(f"{folder}: not a flight-recorder folder (no {INDEX})") from None
    except json.JSONDecodeError as exc:
        raise RTCError(f"{folder}/{INDEX}: not JSON ({exc})") from None
    have = list(index.get("streams", {}))
    for n in names or ():
        if n not in have:
            raise RTCError(f"{folder}: stream {n!r} is not recorded; it has {', '.join(have)}")
    return {n: _stream(folder, n, since, until) for n in (names or have)}
