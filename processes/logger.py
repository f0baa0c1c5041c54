"""logger: records streams of the loop at full rate to disk, every frame with its stamps.

Runs beside the loop (``scripts/start.sh CONF logger``) and waits, idle, until its parameter
``record`` is set (``rtc set logger.record true``); it then records the conf's
``logger.streams`` for ``seconds`` (or ``frames`` of the first stream) into
``{run_dir}/rec/YYYYmmdd-HHMMSS/`` in the layout of `rtc.ops.record` (``NAME.npy`` frames,
``NAME_stamps.npy`` counters and times, ``meta.json``), sets ``record`` back to false and
reports the frames, the gaps (frames it could not take) and the drops (frames its bounded disk
queue could not hold) in its status. Setting ``record`` to false during a recording, or stopping
the logger (SIGTERM), ends it early and keeps what was taken, marked complete; a logger killed
(SIGKILL) leaves every frame flushed before (at most `rtc.ops.record.FLUSH_S` earlier), with its
stamps, in a recording marked ``"complete": false`` that `rtc.ops.record.load` opens.

Extra options, for a run by hand::

    python -m processes.logger --conf FILE [--streams wfssig,modeval] [--now] [--once] [--out DIR]

``--streams`` overrides ``logger.streams``, ``--now`` starts a recording at once, ``--once``
exits after the first recording, ``--out`` replaces ``{run_dir}/rec``.

**The flight recorder.** With ``logger.flight`` (the default) the logger also records
``logger.flight_streams`` continuously into ``{run_dir}/flight`` (`rtc.flight`), keeps the frames
around each trigger of the event journal (`rtc.flight.keep`), and publishes in its status
``flight_frames``, ``flight_mb``, ``flight_ratio``, ``flight_lost`` (must stay 0),
``flight_paused`` (1: the disk is nearly full, recording stopped) and ``flight_kept``. A stream that
stops (the loop restarts) ends the recorder; it starts again, on new segments, when the streams are back.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from rtc.errors import RTCError
from rtc.flight.life import Flight
from rtc.ops import record as rec
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main

PARAMS = (
    Param("record", False, doc="true: start a recording (reset to false when done); false during one: end it"),
    Param("seconds", 10.0, min=0.0, max=1e6, unit="s", doc="duration of a recording (0: use frames)"),
    Param("frames", 0, min=0, max=2**31, doc="frames of the first stream per recording (0: use seconds)"),
    Param("recordings", 0, min=0, max=2**53, readonly=True, doc="recordings written since start"),
)


def _options(argv):
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--streams", default=None)
    ap.add_argument("--now", action="store_true")
    ap.add_argument("--once", action="store_true")
    ap.add_argument("--out", default=None)
    return ap.parse_known_args(argv)


def _folder(root: Path) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    folder, k = root / stamp, 1
    while folder.exists():
        folder, k = root / f"{stamp}-{k}", k + 1
    return folder


def _one_recording(rt: RTProcess, names: list[str], root: Path, tick=lambda: None) -> dict:
    """Record once, watching `record` and the process's life to end early; return a summary."""
    p = rt.params.values()
    frames = p.frames or None
    seconds = None if frames else p.seconds
    if not frames and not seconds:
        raise RTCError("logger: seconds and frames are both 0; set one of them")
    folder = _folder(root)
    stop = threading.Event()
    box: dict = {}

    def body():
        try:
            box["recs"] = rec.record(rt.conf, names, frames=frames, seconds=seconds, folder=folder, stop=stop)
        except BaseException as exc:  # reported by the main thread
            box["error"] = exc

    what = f"{frames} frames" if frames else f"{seconds:g} s"
    rt.status.set_state("running", f"recording {', '.join(names)} ({what}) to {folder}")
    rt.status.set_extra("recording", 1)
    rt.log.info("recording %s (%s) to %s", ", ".join(names), what, folder)
    th = threading.Thread(target=body, name="logger", daemon=True)
    th.start()
    while th.is_alive():
        th.join(0.1)
        rt.status.heartbeat()
        tick()
        if not rt.alive or not rt.params.get("record"):
            stop.set()
    rt.status.set_extra("recording", 0)
    if "error" in box:
        raise box["error"]
    recs = box["recs"]
    total = sum(len(r) for r in recs.values())
    gaps = sum(r.gaps for r in recs.values())
    dropped = sum(r.meta.get("dropped", 0) for r in recs.values())
    return {"folder": folder, "frames": total, "gaps": gaps, "dropped": dropped,
            "per_stream": {n: (len(r), r.gaps) for n, r in recs.items()}}


def main(argv=None) -> int:
    opts, rest = _options(argv)
    rt = RTProcess("logger", PARAMS, rest, extra=("recording", "frames", "gaps", "last_gaps", "dropped",
                                                  *Flight.EXTRA),
                   initial=lambda c: {"seconds": c.logger.seconds, "frames": c.logger.frames, "record": opts.now},
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    names = [n for n in (opts.streams.split(",") if opts.streams else conf.logger.streams) if n]
    root = Path(opts.out) if opts.out else Path(conf.loop.run_dir) / "rec"
    count = frames_total = gaps_total = dropped_total = 0
    flight = Flight(conf, rt.log, rt.status) if conf.logger.flight else None
    tick = flight.tick if flight else (lambda: None)
    rt.running_now()
    idle = f"idle: set logger.record true to record {', '.join(names)}"
    rt.status.set_state("running", idle)
    while rt.alive:
        if not rt.params.get("record"):
            rt.status.heartbeat()
            tick()
            time.sleep(0.1)
            continue
        try:
            res = _one_recording(rt, names, root, tick)
        except RTCError as exc:
            rt.log.error("recording failed: %s", exc)
            rt.status.set_state("running", f"last recording failed: {exc}")
            rt.params.set_internal("record", False)
            if opts.once:
                break
            continue
        count += 1
        frames_total += res["frames"]
        gaps_total += res["gaps"]
        dropped_total += res["dropped"]
        rt.status.set_extra("frames", frames_total)  # the figures first: who sees the recording done sees them
        rt.status.set_extra("gaps", gaps_total)
        rt.status.set_extra("last_gaps", res["gaps"])
        rt.status.set_extra("dropped", dropped_total)
        rt.params.set_internal("recordings", count)
        rt.params.set_internal("record", False)
        per = ", ".join(f"{n} {k} frames, {g} gaps" for n, (k, g) in res["per_stream"].items())
        rt.log.info("recorded %s: %s", res["folder"], per)
        rt.status.set_state("running", f"wrote {res['folder']} ({res['frames']} frames, {res['gaps']} gaps, "
                                       f"{res['dropped']} dropped); " + idle)
        if opts.once:
            break
    if flight:
        flight.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "logger"))
