"""A camera written from Python with the real library's own module, ImageStreamIOWrap (what pyMilk's
``SHM.set_data`` calls), as a milk lab's Python tools write streams.

    python tests/isio_pywriter.py SITE NAME NX NY NFRAMES RATE_HZ ORDER [CBSIZE]

SITE is the folder holding ImageStreamIOWrap (`bench.isio_build.build_python`). The stream NAME
(float32, NY x NX; with CBSIZE > 0 a 3-D circular buffer of CBSIZE slices, imagetype CIRCULAR_BUFFER)
is created with ``Image.create``; {"event": "created"} is printed; the first frame waits for SIGUSR1
(the reader is ready). Then NFRAMES frames at RATE_HZ (never two closer than half a period, so a
late writer does not burst), each once the readers' semaphores are back to 0 (they took the last
frame's post: a reader descheduled on a loaded machine loses no frame; at most 1 s), frame c
(cnt0 after the write) = c + k / 1e4 at pixel k (C order), in ORDER:

* ``write``: ``Image.write(frame)``, pyMilk's path: write flag, copy, posts, then write flag cleared
  and cnt0 (and cnt1) incremented; no writetime.
* ``update``: the frame copied into the image's buffer, then ``Image.update()``
  (``ImageStreamIO_UpdateIm``: writetime, cnt0, then the posts).
* ``slice``: the circular-buffer camera: slice ``(c - 1) % CBSIZE`` copied, then ``Image.update()``.

Prints {"frames": N, "cnt0": ...} at the end; the stream is left in place (the test removes it).
"""

from __future__ import annotations

import ctypes
import json
import signal
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    site, name, nx, ny, n, rate, order = argv[:7]
    cb = int(argv[7]) if len(argv) > 7 else 0
    ctypes.CDLL(str(Path(site) / "libImageStreamIO.so"), mode=ctypes.RTLD_GLOBAL)  # the module's own library
    sys.path.insert(0, site)
    import ImageStreamIOWrap as isio

    nx, ny, n, period = int(nx), int(ny), int(n), 1.0 / float(rate)
    # the module takes Fortran-ordered arrays (size[0] fastest, as the library stores them): the
    # project's numpy shape (ny, nx) is the module's (nx, ny), and a C-ordered frame's transpose
    shape = (nx, ny, cb) if cb > 0 else (nx, ny)
    img = isio.Image()
    img.create(name, np.zeros(shape, np.float32, order="F"), -1, 1, 10, 8, 2 | (1 if cb > 0 else 0), 0)
    buf = np.array(img, copy=False)  # the image's own memory (update order)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
    print(json.dumps({"event": "created", "cnt0": int(img.md.cnt0)}), flush=True)
    signal.sigwait({signal.SIGUSR1})
    ramp = (np.arange(nx * ny, dtype=np.float32) / 1e4).reshape(ny, nx)
    readers = [i for i, pid in enumerate(img.semReadPID) if pid > 0]
    nxt = time.monotonic()
    for c in range(int(img.md.cnt0) + 1, int(img.md.cnt0) + n + 1):
        end = time.monotonic() + 1.0  # sync: the readers took the last frame's post (at most 1 s)
        while c > 1 and any(img.semvalue(i) > 0 for i in readers) and time.monotonic() < end:
            time.sleep(2e-5)
        frame = (ramp + np.float32(c)).T  # Fortran-ordered
        if order == "write":
            img.write(frame if cb == 0 else np.asfortranarray(np.repeat(frame[:, :, None], cb, 2)))
        elif order == "update":
            buf[...] = frame if cb == 0 else frame[:, :, None]
            img.update()
        else:  # slice
            buf[:, :, (c - 1) % cb] = frame
            img.update()
        nxt = max(nxt + period, time.monotonic() + period / 2)
        time.sleep(max(0.0, nxt - time.monotonic()))
    print(json.dumps({"frames": n, "cnt0": int(img.md.cnt0), "order": order}), flush=True)
    img.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
