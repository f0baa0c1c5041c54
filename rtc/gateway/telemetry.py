"""Telemetry payloads: a process's status block snapshot as JSON (``rtc/{loop}/{proc}/telemetry``).

Schema (one JSON object, UTF-8; docs/telemetry.md is the reference):

- ``loop``, ``proc`` : str
- ``seq`` : int, message counter of this gateway for this process (0, 1, 2, ...)
- ``time_unix`` : float, s, gateway wall-clock time of the snapshot
- ``pid``, ``alive``, ``state``, ``reason``, ``loop_count``, ``missed_frames``,
  ``heartbeat_age_s``, ``rate_hz``, ``iter_us_median``, ``iter_us_p99``, ``iter_us_max``,
  ``started_ns`` : the StatusBlock snapshot (rtc.params)
- ``extra`` : {name: float}, what the process publishes about itself (mvm ``residual_rms``,
  wfsproc ``flux``, dmcomb ``latency_us``, ...)
- ``latency_ms`` : float or null, for dmcomb only: end-to-end latency of the last DM frame,
  camera frame written -> DM written, read off the ``dm{NN}disp`` source stamp by the gateway

Values that are not finite are sent as null (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import numpy as np

__all__ = ["to_json_ready", "telemetry_message", "encode", "decode"]


def to_json_ready(value: Any) -> Any:
    """Turn numpy scalars and arrays into plain Python, and NaN/inf into None, recursively."""
    if isinstance(value, dict):
        return {str(k): to_json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return [to_json_ready(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def telemetry_message(loop: str, proc: str, snapshot: dict, seq: int, latency_ms: float | None = None) -> dict:
    """The telemetry record of one process (`encode` makes it JSON-ready).

    Parameters
    ----------
    loop, proc : str
        Loop and process names.
    snapshot : dict
        ``StatusBlock.snapshot()`` of the process.
    seq : int
        Message counter.
    latency_ms : float, optional
        ms, end-to-end latency of the last DM frame (dmcomb only).
    """
    msg: dict[str, Any] = {"loop": loop, "proc": proc, "seq": int(seq), "time_unix": time.time()}
    msg.update(snapshot)
    msg["extra"] = dict(snapshot.get("extra") or {})
    if latency_ms is not None:
        msg["latency_ms"] = latency_ms
    return msg


def encode(msg: dict) -> bytes:
    """Telemetry record -> UTF-8 JSON bytes (strict: no NaN)."""
    return json.dumps(to_json_ready(msg), allow_nan=False, separators=(",", ":")).encode()


def decode(payload: bytes | str) -> dict:
    """UTF-8 JSON bytes -> telemetry record."""
    return json.loads(payload)
