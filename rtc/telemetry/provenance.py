"""What a process runs: the git commit, the conf's hash and the calibration generation in force.

Every process says it at start (`rtc.runtime.proc.RTProcess` logs it and journals a ``start``
event with it); the flight recorder writes it into every segment, the database keeps it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess

from rtc import config

__all__ = ["provenance", "git_commit", "conf_hash"]


@functools.cache
def git_commit() -> str:
    """The project's commit (``+dirty`` with uncommitted changes to tracked files), or ``unknown``."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, timeout=5,
                                  cwd=str(config.PROJECT_ROOT)).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    head = git("rev-parse", "HEAD")
    if not head:
        return "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def conf_hash(conf) -> str:
    """sha256 (16 hex) of the conf as loaded: every key, its value or default."""
    return hashlib.sha256(json.dumps(conf.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def calibration_generation(conf) -> int:
    """The generation of the loop's calibration now (0: none loaded, or no loop)."""
    import streams
    from rtc.calib.products import calgen_name, read_generation

    try:
        s = streams.open(calgen_name(conf))
    except streams.StreamError:
        return 0
    try:
        return read_generation(s.read().data).gen if s.cnt else 0
    finally:
        s.close()


def provenance(conf) -> dict:
    """``{"commit", "conf_path", "conf_hash", "calibration_generation"}`` of this process, now."""
    return {"commit": git_commit(), "conf_path": str(conf.path) if "path" in conf else "",
            "conf_hash": conf_hash(conf), "calibration_generation": calibration_generation(conf)}
