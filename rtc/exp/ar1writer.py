"""A stand-in disturbance writer: the AR(1) process of Lin et al. (appendix A) on DM channel 03.

Used by the dynamic experiment until ``processes.disturb`` is running beside the loop. A thread
blocks on the camera stream and, once per camera frame, advances the AR(1) modal amplitudes and
writes their DM surface into ``dm{NN}disp03`` (so the disturbance is updated at the frame rate,
1 kHz, as on the bench).
"""

from __future__ import annotations

import threading

import numpy as np

import streams
from rtc.config import Section
from rtc.control.ar1 import AR1
from rtc.proc import dm_channel, stream_name

__all__ = ["AR1Writer"]


class AR1Writer:
    """AR(1) modal disturbance written into DM channel 03 at the camera's frame rate.

    Parameters
    ----------
    conf : Section
        The loop conf.
    modes : ndarray (n, 50, 50), um per rad RMS
        The disturbed modes' DM shapes.
    tc_frames : float
        Decorrelation time, frames.
    amplitude_rad : float
        Stationary RMS of each mode, rad.
    seed : int
        Seed of the process.
    """

    def __init__(self, conf: Section, modes: np.ndarray, tc_frames: float, amplitude_rad: float, seed: int):
        self.modes = np.asarray(modes, np.float32).reshape(len(modes), -1)
        self.shape = modes.shape[1:]
        self.ar = AR1(len(modes), tc_frames, amplitude_rad, seed)
        self.stroke = float(conf.optics.dm.stroke_um)
        name = dm_channel(conf, 3)
        try:
            self.out = streams.open(name, shape=self.shape, dtype=np.float32)
        except streams.StreamNotFoundError:
            self.out = streams.create(name, self.shape, np.float32)
        self.cam = streams.open(stream_name(conf, "wfsim"))
        self.frames = 0
        self.missed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "AR1Writer":
        self._reader = streams.Reader(self.cam)
        self._thread.start()
        return self

    def _run(self) -> None:
        z = np.zeros(self.ar.n)
        surf = np.zeros(self.modes.shape[1], np.float32)
        while not self._stop.is_set():
            res = self._reader.wait(0.5)
            if res.status != streams.OK:
                continue
            self.missed += res.missed
            for _ in range(1 + res.missed):  # one AR step per camera frame, even for frames we missed
                self.ar.step(z)
            np.dot(z.astype(np.float32), self.modes, out=surf)
            np.clip(surf, -self.stroke, self.stroke, out=surf)
            self.out.write(surf.reshape(self.shape))
            self.frames += 1

    def stop(self) -> None:
        """Stop the thread, flatten channel 03, close the streams."""
        self._stop.set()
        self._thread.join(2.0)
        self._reader.close()
        self.out.write(np.zeros(self.shape, np.float32))
        self.out.close()
        self.cam.close()
