"""The loop's edges: where the camera frames come from and where the DM map goes (conf ``camera``, ``dm``).

    camera.source camsim   camsim writes {loop}_wfsim (the project's stream), wfsproc reads it
    camera.source isio     wfsproc reads the ImageStreamIO stream camera.stream ($MILK_SHM_DIR), written by
                           camsim (camera.simulate) or by a camera driver
    camera.source replay   a replay of camera.replay writes {loop}_wfsim (`rtc.replay`)
    dm.isio                dmcomb also writes the ImageStreamIO dm{NN}disp (for a DM driver) and sums the
                           ImageStreamIO channels dm{NN}disp00..11 with the project's; camsim reads the
                           ImageStreamIO dm{NN}disp

ImageStreamIO streams a loop process creates are listed in ``{run_dir}/isio-created`` (one path and
inode a line); `remove_created` (run by the loop's stop) removes those and never a stream the loop
only opened (a camera driver's), nor one another process re-created at that path since.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from rtc.errors import RTCError
from streams import isio
from streams.errors import StreamError, StreamExistsError, StreamFormatError, StreamNotFoundError

__all__ = ["camera_isio", "dm_isio", "runs_camsim", "loop_rate", "open_isio_input", "create_isio", "open_or_create_isio",
           "remove_created", "CREATED_FILE"]

CREATED_FILE = "isio-created"


def camera_isio(conf) -> str | None:
    """The ImageStreamIO camera stream wfsproc reads, or None (a project stream)."""
    return conf.camera.stream if conf.camera.source == "isio" else None


def dm_isio(conf) -> bool:
    return bool(conf.dm.isio)


def runs_camsim(conf) -> bool:
    """Does the loop run camsim? Not with a camera driver (isio, simulate false) nor a replay."""
    return conf.camera.source == "camsim" or (conf.camera.source == "isio" and conf.camera.simulate)


def loop_rate(conf, camera: isio.IsioStream | None = None, fallback: tuple[float, str] | None = None
              ) -> tuple[float, str]:
    """The loop's frame rate, Hz, and where it came from, for its latency and rejection models.

    The rate an ImageStreamIO camera publishes in its keywords (a rate such as ``FRATE``, else
    1 / an exposure such as ``EXPTIME``: `streams.isio_keywords.camera_rate_hz`) comes first: that of
    ``camera`` (the open stream), else of conf ``camera.stream`` if it exists. Else ``fallback``
    ((rate, source), e.g. camsim's ``rate_hz`` parameter on a running loop), else conf ``loop.rate_hz``.
    """
    from streams.isio_keywords import camera_rate_hz, read_keywords

    name = camera_isio(conf)
    if name is not None:
        try:
            s = camera if camera is not None else isio.open(name)
        except StreamError:
            s = None  # no camera stream (yet): the other sources
        if s is not None:
            try:
                rate, key = camera_rate_hz(read_keywords(s))
            finally:
                if camera is None:
                    s.close()
            if rate is not None:
                return rate, f"ImageStreamIO camera {name}, keyword {key}"
    return fallback if fallback is not None else (float(conf.loop.rate_hz), "conf loop.rate_hz")


def _note(conf, s: isio.IsioStream) -> None:
    d = Path(conf.loop.run_dir)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / CREATED_FILE, "a") as f:
        f.write(f"{s.path} {s.inode}\n")


KEYWORDS = 16  # keyword slots of the ImageStreamIO streams the loop creates (dmcomb marks dm{NN}disp in them)


def create_isio(conf, name: str, shape, dtype, replace: bool = True) -> isio.IsioStream:
    """Create (or re-create) ImageStreamIO stream ``name`` this loop writes; noted for the loop's stop."""
    s = isio.create(name, shape, dtype, replace=replace, nkw=KEYWORDS)
    _note(conf, s)
    return s


def open_or_create_isio(conf, name: str, shape, dtype) -> isio.IsioStream:
    """Open ImageStreamIO stream ``name`` (a DM channel another tool may write) or create it, zero-filled.

    A stream of that name but another shape or dtype is an error naming both (never replaced:
    it may be a CACAO process's).
    """
    try:
        return isio.open(name, shape, dtype)
    except StreamNotFoundError:
        pass
    try:
        s = create_isio(conf, name, shape, dtype, replace=False)
    except StreamExistsError:  # lost a creation race (camsim and dmcomb both want dm{NN}disp): the other wins
        return isio.open(name, shape, dtype)
    s.write(np.zeros(shape, dtype))
    return s


def open_isio_input(rt, name: str, shape, dtype) -> isio.IsioStream | None:
    """Open the ImageStreamIO input ``name``, waiting (state ``waiting``, naming it) until it exists.

    Waits as long as the process lives (a camera driver may start after the loop); None if the
    process was asked to stop meanwhile. A stream of another shape or dtype stops the process
    with an error naming both.
    """
    where = isio.IL.shm_dir()
    said = False
    while rt.alive:
        try:
            return isio.open(name, shape, dtype)
        except (StreamNotFoundError, StreamFormatError) as exc:
            if not said:
                rt.status.set_state("waiting", f"for ImageStreamIO stream {name} in {where}")
                rt.log.info("waiting for ImageStreamIO stream %s in %s (%s)", name, where, exc)
                said = True
            rt.status.heartbeat()
            time.sleep(0.05)
        except isio.StreamMismatchError as exc:
            raise RTCError(f"{rt.name}: {exc} (conf optics.detector / optics.dm)") from None
    return None


def remove_created(conf) -> list[str]:
    """Remove the ImageStreamIO streams the loop of ``conf`` created (``{run_dir}/isio-created``), each
    only if its file is still the one the loop made (same inode)."""
    f = Path(conf.loop.run_dir) / CREATED_FILE
    try:
        lines = f.read_text().splitlines()
    except FileNotFoundError:
        return []
    made: dict[str, set[int]] = {}
    for line in lines:
        path, _, inode = line.partition(" ")
        if path:
            made.setdefault(path, set()).add(int(inode or -1))
    removed = []
    for p, inodes in sorted(made.items()):
        try:
            if os.stat(p).st_ino in inodes or -1 in inodes:  # -1: a list written before inodes were kept
                os.unlink(p)
                removed.append(p)
        except FileNotFoundError:
            pass
    f.unlink()
    return removed
