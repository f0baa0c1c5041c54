"""A calibration session on a running loop: parameters, the probe channel, stamp-aligned averages.

Everything a measured calibration does goes through the loop's own processes::

    with LoopSession(conf) as s:
        s.set("ctrl", "loop", False)          # remembered, restored on exit
        c = s.probe(surface)                  # DM channel 04; c = last camera frame released
        sig = s.average("wfssig", 10, after=c + settle)

On exit, whatever happened (an exception, Ctrl-C, SIGTERM), the probe channel is written flat
and every parameter the session changed is put back; SIGTERM is turned into `Interrupted` for
the duration of the session so that a ``kill`` runs the same clean-up as a Ctrl-C.

For the session the process takes SCHED_FIFO priority one below the loop's (``loop.rt_priority``;
without the right it runs time-shared): it only ever blocks on the loop's semaphores, and
time-shared it would lag behind the real-time processes on a loaded machine, making the
acquisition take several times the camera frames it needs.
"""

from __future__ import annotations

import os
import signal
from typing import Any

import numpy as np

import streams
from rtc.config import Section, wfs_signals
from rtc.edges import camera_isio
from rtc.errors import CalibrationError
from rtc.params import ParamBlock
from rtc.runtime.proc import dm_channel, stream_name

__all__ = ["LoopSession", "Interrupted", "PROBE_CHANNEL"]

PROBE_CHANNEL = 4  # dm{NN}disp04: the calibration probe
WAIT_S = 2.0  # s without a frame before the session gives up (the loop is not running)


class Interrupted(KeyboardInterrupt):
    """The acquisition was interrupted by a signal (SIGTERM, SIGINT)."""


def _raise_interrupted(signum, frame):
    raise Interrupted(f"interrupted by {signal.Signals(signum).name}")


class _IsioCameraReader:
    """An ImageStreamIO camera's semaphore, waited on as a `streams.Reader` is (``wait(t).status``)."""

    def __init__(self, reader):
        self.reader = reader

    def wait(self, timeout: float):
        from types import SimpleNamespace

        from streams import isio

        st = self.reader.wait(timeout)
        return SimpleNamespace(status=streams.OK if st is isio.OK else st)

    def close(self) -> None:
        self.reader.close()


class LoopSession:
    """Drive a running loop for a calibration; restore it on exit.

    Parameters
    ----------
    conf : rtc.config.Section
        The running loop's conf.
    """

    def __init__(self, conf: Section):
        self.conf = conf
        self.loop = conf.loop.name
        self._blocks: dict[str, ParamBlock] = {}
        self._saved: list[tuple[str, str, Any]] = []
        self._streams: dict[str, streams.Stream] = {}
        self._readers: dict[str, streams.Reader] = {}
        self._buf: dict[str, np.ndarray] = {}
        self._old_handlers: dict[int, Any] = {}
        self._probe: streams.Stream | None = None
        self._last_cnt: dict[str, int] = {}
        self.nonfinite: dict[str, int] = {}  # frames of the last `average` of each stream that held NaN or inf
        self._old_sched = None

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> LoopSession:
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old_handlers[sig] = signal.signal(sig, _raise_interrupted)
        self._raise_priority()
        try:
            shape = (self.conf.optics.dm.actuators,) * 2
            name = dm_channel(self.conf, PROBE_CHANNEL)
            try:
                self._probe = streams.open(name, shape=shape, dtype=np.float32)
            except streams.StreamNotFoundError:
                raise CalibrationError(f"loop {self.loop} is not running: DM channel {name} does not exist "
                                       f"(start the loop with scripts/start.sh {self.conf.path})") from None
            if hasattr(self._probe, "release"):  # exclusive writer claims: hold the probe channel for the session
                try:
                    self._probe.claim(wait=2.0)
                except streams.StreamError as exc:
                    raise CalibrationError(f"the probe channel {name} has another writer ({exc}); "
                                           "is another calibration or experiment running?") from None
            self._flat = np.zeros(shape, np.float32)
            self._open_input("wfssig", (wfs_signals(self.conf),), np.float32)
            shape, dtype = tuple(self.conf.optics.detector.shape), np.dtype(self.conf.optics.detector.dtype)
            if camera_isio(self.conf) is None:
                self._open_input("wfsim", shape, dtype)
            else:
                self._open_isio_camera(camera_isio(self.conf), shape, dtype)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        # No second signal may cut the clean-up short: ignore them until the loop is restored.
        for sig in self._old_handlers:
            signal.signal(sig, signal.SIG_IGN)
        try:
            if self._probe is not None:
                self._probe.write(self._flat)
                self._probe.close()
                self._probe = None
            for proc, name, value in reversed(self._saved):
                self._blocks[proc].set(name, value)
            self._saved.clear()
            for r in self._readers.values():
                r.close()
            for s in self._streams.values():
                s.close()
            for b in self._blocks.values():
                b.close()
            self._readers.clear()
            self._streams.clear()
            self._blocks.clear()
        finally:
            if self._old_sched is not None:
                os.sched_setscheduler(0, *self._old_sched)
                self._old_sched = None
            for sig, handler in self._old_handlers.items():
                signal.signal(sig, handler)
            self._old_handlers.clear()

    def _raise_priority(self) -> None:
        prio = self.conf.loop.rt_priority
        if not prio:
            return
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
            self._old_sched = old
        except (PermissionError, OSError):
            pass

    def _open_input(self, short: str, shape, dtype) -> None:
        name = stream_name(self.conf, short)
        try:
            s = streams.open(name, shape=shape, dtype=dtype)
        except streams.StreamNotFoundError:
            raise CalibrationError(f"loop {self.loop} is not running: stream {name} does not exist") from None
        self._streams[short] = s
        self._readers[short] = streams.Reader(s)
        self._buf[short] = np.zeros(shape, dtype)

    def _open_isio_camera(self, name: str, shape, dtype) -> None:
        """The camera as an ImageStreamIO stream (``camera.source: isio``), under the short name ``wfsim``."""
        from streams import isio

        try:
            cam = isio.open(name, shape, dtype)
        except (isio.StreamNotFoundError, isio.StreamFormatError):
            raise CalibrationError(f"loop {self.loop}: the camera is not running: ImageStreamIO stream {name} does not "
                                   f"exist in {isio.IL.shm_dir()} (start the camera driver)") from None
        except isio.StreamMismatchError as exc:
            raise CalibrationError(f"loop {self.loop}: {exc} (conf optics.detector)") from None
        self._streams["wfsim"] = cam
        self._readers["wfsim"] = _IsioCameraReader(cam.reader())
        self._buf["wfsim"] = np.zeros(shape, dtype)

    # ------------------------------------------------------------------ parameters
    def block(self, proc: str) -> ParamBlock:
        """The parameter block of one of the loop's processes (opened once)."""
        if proc not in self._blocks:
            try:
                self._blocks[proc] = ParamBlock.open(self.loop, proc)
            except Exception as exc:
                raise CalibrationError(f"loop {self.loop}: process {proc} is not running ({exc})") from None
        return self._blocks[proc]

    def set(self, proc: str, name: str, value: Any) -> None:
        """Set a parameter, remembering its old value (the first time) to restore on exit."""
        b = self.block(proc)
        if not any(p == proc and n == name for p, n, _ in self._saved):
            old = b.get(name)
            if name != "zero":  # a one-shot: nothing to restore
                self._saved.append((proc, name, old))
        b.set(name, value)

    # ------------------------------------------------------------------ probes and frames
    def camera_frame(self) -> int:
        """Counter of the latest camera frame released (wfsim's frames written)."""
        return self._streams["wfsim"].cnt

    def probe(self, surface: np.ndarray) -> int:
        """Write a probe surface (um) to the probe channel; return the camera frame at the write.

        Frames with ``source_cnt <= returned + settle`` may still show the previous probe.
        """
        surface = np.asarray(surface, np.float32)
        stroke = self.conf.optics.dm.stroke_um
        if not np.isfinite(surface).all():
            raise CalibrationError("probe surface holds non-finite values; nothing was written")
        peak = float(np.abs(surface).max(initial=0.0))
        if peak > stroke:
            raise CalibrationError(f"probe reaches {peak:.3f} um, beyond the stroke {stroke} um: "
                                   "lower calibration.amplitude_rad")
        c = self.camera_frame()
        self._probe.write(surface)
        return c

    def flat(self) -> int:
        """Zero the probe channel; return the camera frame at the write."""
        return self.probe(self._flat)

    def frames(self, short: str, nframes: int, after: int):
        """The next `nframes` frames of ``{loop}_{short}`` whose source_cnt > `after`, one buffer, refilled.

        Frames are taken as the stream's semaphore delivers them (never polled); each is yielded once.
        """
        reader, s, buf = self._readers[short], self._streams[short], self._buf[short]
        got = 0
        last = self._last_cnt.get(short, -1)
        while got < nframes:
            res = reader.wait(WAIT_S)
            if res.status != streams.OK:
                raise CalibrationError(f"no frame on {s.name} for {WAIT_S:.0f} s ({res.status.name}): "
                                       f"is loop {self.loop} running?")
            stamp = s.read_into(buf)
            origin = stamp.cnt if isinstance(reader, _IsioCameraReader) else stamp.source_cnt  # a camera is its own
            if origin <= after or stamp.cnt == last:
                continue
            last = self._last_cnt[short] = stamp.cnt
            got += 1
            yield buf

    def average(self, short: str, nframes: int, after: int) -> np.ndarray:
        """Mean of the next `nframes` frames of ``{loop}_{short}`` whose source_cnt > `after` (`frames`).

        ``nonfinite[short]`` is then the number of them that held a NaN or an inf.

        Returns
        -------
        ndarray, float64, the stream's shape
        """
        acc = np.zeros(self._buf[short].shape, np.float64)
        bad = 0
        for buf in self.frames(short, nframes, after):
            if not np.isfinite(buf).all():
                bad += 1
            acc += buf
        self.nonfinite[short] = bad
        return acc / nframes
