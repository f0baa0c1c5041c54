"""replay: the loop's camera from a recorded cube (conf ``camera.source: replay``), for offline debugging.

Plays ``camera.replay`` (a recording folder, a .npy or a FITS cube; `rtc.replay`) into
``{loop}_wfsim`` at ``loop.rate_hz`` (or the recorded intervals with
``camera.replay_recorded_rate``), once or looping (``camera.replay_loop``), each frame stamped with
its own counter in the recording (source cnt) and the time it is played (source time). It takes
camsim's place: wfsproc and everything after it run as on the simulated bench. When a cube played
once is over, the stream holds its last frame and the state says so.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rtc.errors import RTCError
from rtc.params import Param
from rtc.replay import Replay, load_cube
from rtc.runtime.proc import RTProcess, run_main, stream_name

PARAMS = (Param("on", True, doc="play frames (false: hold the last)"),)


def main(argv=None) -> int:
    rt = RTProcess("replay", PARAMS, argv, extra=("index", "lap"), description=__doc__.splitlines()[0])
    conf = rt.conf
    c = conf.camera
    if not c.replay:
        raise RTCError(f"{conf.path}: camera.source is replay but camera.replay names no cube")
    path = Path(c.replay) if Path(c.replay).is_absolute() else Path(conf.root) / c.replay
    cube = load_cube(path, c.replay_stream or None)
    shape, dtype = tuple(conf.optics.detector.shape), np.dtype(conf.optics.detector.dtype)
    player = Replay(cube, None if c.replay_recorded_rate else conf.loop.rate_hz, c.replay_loop, shape=shape)
    out = rt.create_output(stream_name(conf, "wfsim"), shape, dtype)
    rt.log.info("replaying %s: %d frames %s %s, %s", cube.source, len(cube), cube.shape, cube.frames.dtype,
                "looping" if c.replay_loop else "once")
    frame = np.zeros(shape, dtype)
    rt.running_now()
    on = rt.params.values().on
    version = rt.params.version
    last = None
    for f in player.frames(stop=lambda: not rt.alive):
        t0 = time.monotonic_ns()
        if rt.params.version != version:
            version, on = rt.params.version, rt.params.values().on
        if on:
            np.copyto(frame, f.data, casting="unsafe")
            out.write(frame, source_cnt=f.source_cnt, source_time_ns=f.time_ns)
        missed = 0 if last is None else max(0, f.index - last - 1)
        last = f.index
        rt.status.set_extra("index", float(f.index))
        rt.status.set_extra("lap", float(f.lap))
        rt.status.tick(time.monotonic_ns() - t0, missed)
    if rt.alive:
        rt.status.set_state("open", f"replay of {cube.source} over ({len(cube)} frames); holding the last")
        while rt.alive:
            rt.status.heartbeat()
            time.sleep(0.2)
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "replay"))
