"""A camera driver of a foreign lantern for tests: writes an ImageStreamIO camera with the real library.

    python tests/foreign_camera.py --stream NAME --dm DMNAME --control FILE [--shape H W] [--dtype uint16] ...

It creates the camera stream with ImageStreamIOWrap (the library's pybind11 module, ../shared/peers),
and per frame reads the ImageStreamIO DM map (another process writes it), turns it into port powers
(`foreign.ForeignOptics`), renders the frame (`foreign.ForeignLantern`: rotated, jittered, permuted
ports, widths, bias, hot pixels, gain), writes it into the stream's buffer and publishes it with
``Image.update()`` (ImageStreamIO_UpdateIm: writetime, cnt0, the semaphores' posts). Paced at --rate.
The JSON --control file, read again when it changes, sets ``covered`` (ports), ``source`` (bool) and
``flux_scale`` from the next frame on, and says so (``{"event": "control"}``). Prints ``{"event": "created"}``
(with the true spot positions) when the stream exists; stops on SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import ImageStreamIOWrap as ISIO  # noqa: E402
from foreign import ForeignLantern, ForeignOptics  # noqa: E402

DTYPES = ("uint16", "int16", "int32", "float32")


def _view(img) -> np.ndarray:
    """The image's buffer as (rows, cols), C order: the library's size[] is (cols, rows), its buffer column-major."""
    v = np.array(img, copy=False).T
    assert v.flags.c_contiguous
    return v


def _view_any(img) -> np.ndarray:
    """A view (rows, cols) of an image another process made (C order or not: read, never written)."""
    return np.array(img, copy=False).T


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--stream", required=True)
    p.add_argument("--dm", required=True)
    p.add_argument("--control", required=True)
    p.add_argument("--shape", type=int, nargs=2, default=(64, 80))
    p.add_argument("--dtype", default="uint16", choices=DTYPES)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--rotation", type=float, default=17.0)
    p.add_argument("--pitch", type=float, default=8.0)
    p.add_argument("--centre", type=float, nargs=2, default=(30.0, 44.0))
    a = p.parse_args(argv)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    lantern = ForeignLantern(shape=tuple(a.shape), pitch=a.pitch, rotation_deg=a.rotation, centre=tuple(a.centre),
                             seed=a.seed)
    optics = ForeignOptics(seed=a.seed + 100)
    cam = ISIO.Image()
    h, w = a.shape
    if cam.create(a.stream, np.zeros((w, h), a.dtype), location=-1, shared=1, NBsem=10) != 0:  # CPU shared memory
        raise SystemExit(f"cannot create ImageStreamIO stream {a.stream}")
    buf = _view(cam)
    print(json.dumps({"event": "created", "positions": lantern.positions.tolist(), "perm": lantern.perm.tolist()}),
          flush=True)
    dm, dm_map = ISIO.Image(), None
    flat = np.zeros((optics.actuators,) * 2)
    ctl, ctl_mtime, frames = {}, None, 0
    period = 1.0 / a.rate
    t_next = time.monotonic()
    while not stop:
        if frames % 50 == 0:
            try:
                m = os.stat(a.control).st_mtime_ns
                if m != ctl_mtime:
                    ctl, ctl_mtime = json.loads(Path(a.control).read_text() or "{}"), m
                    print(json.dumps({"event": "control", "control": ctl, "frame": frames + 1}), flush=True)
            except (FileNotFoundError, json.JSONDecodeError):
                pass
        if dm_map is None and frames % 50 == 0 and (Path(os.environ.get("MILK_SHM_DIR", "/milk/shm")) /
                                                    f"{a.dm}.im.shm").exists():
            if dm.open(a.dm) == 0:  # the DM's stream, once its writer made it (Image.used stays 0 on an open)
                dm_map = _view_any(dm)
        surface = dm_map.astype(np.float64) if dm_map is not None else flat
        powers = optics.powers(surface) * float(ctl.get("flux_scale", 1.0))
        frame = lantern.render(powers, a.dtype, covered=ctl.get("covered", ()), source=ctl.get("source", True))
        buf[:] = frame
        cam.update()
        frames += 1
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # a camera's exposure clock, not a synchronisation
        else:
            t_next = time.monotonic()
    cam.destroy()
    print(json.dumps({"event": "result", "frames": frames}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
