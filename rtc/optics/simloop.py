"""The loop's chain in one process, frame by frame, for model studies (no streams, no processes).

camera kernel (the one camsim runs, noise included) -> photometry (wfsproc's) -> reconstructor
(linear cmat @ s, or the nonlinear `rtc.optics.nonlinear` solve) -> leaky integrator
``cmd = leak cmd - gain m`` -> DM correction ``sum cmd_i mode_i``, applied ``delay`` frames later
(3 frames on this bench, docs/experiments.md). It answers what the running loop would do for a
static injection, faster than real time and without the machine's scheduling, so scans over flux,
alignment, reconstructors and lantern models can be many points. What it leaves out: the real
processes, their timing and missed frames; the running-loop experiments measure those.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from rtc.control.cmat import tikhonov_pinv
from rtc.frame.wfs import Photometry
from rtc.optics import detector

__all__ = ["Chain", "static_point", "linear_reconstructor", "nonlinear_reconstructor", "OFF_LINE"]

OFF_LINE = 0.25  # as rtc.exp.static: a point is unstable off y = f x by more than 25 % |x| + 0.05 rad


class Chain:
    """Camera + photometry + reference for one conf and model (``camera``: CameraKernel or BandCamera)."""

    def __init__(self, conf: Any, camera: Any, modes: np.ndarray):
        self.conf = conf
        self.cam = camera
        self.modes = np.asarray(modes, dtype=np.float32)  # (n, 50, 50) control modes, 1 rad each
        self.phot = Photometry(detector.spot_masks(conf))
        self.dark = np.full(camera.shape, conf.optics.detector.dark_e, np.float32)
        self.nsig = self.phot.nports
        self.frame = np.empty(camera.shape, camera.dtype)
        self.sig = np.zeros(self.nsig, np.float32)
        self.ref = np.zeros(self.nsig, np.float32)
        self.ref[:] = self.mean_signal(np.zeros(self.modes.shape[1:], np.float32), 1, noise=False)

    def signal(self, surface: np.ndarray, pupil_phase: np.ndarray | None = None) -> np.ndarray:
        """One frame's wfssig for a DM surface (reference subtracted), with an extra pupil phase if given
        (`CameraKernel.render`'s ``pupil_phase``: first-stage AO residuals)."""
        if pupil_phase is None:
            self.cam.render(surface.astype(np.float32, copy=False), self.frame)
        else:
            self.cam.render(surface.astype(np.float32, copy=False), self.frame, pupil_phase=pupil_phase)
        self.phot.compute_into(self.frame, self.dark, self.ref, self.sig)
        return self.sig

    def mean_signal(self, surface: np.ndarray, frames: int, noise: bool = True) -> np.ndarray:
        keep = self._noise(noise)
        try:
            return np.mean([self.signal(surface).copy() for _ in range(frames)], axis=0)
        finally:
            self._noise(keep)

    def _noise(self, on: bool) -> bool:
        """Switch the camera's noise (both kernels keep it in their `Camera` bundle); returns the old state."""
        from rtc.optics.kernel import DET_NOISE

        det = self.cam.camera.det
        old = bool(det[DET_NOISE])
        det[DET_NOISE] = float(on)
        return old

    def response(self, amplitude: float = 0.05) -> np.ndarray:
        """Push-pull response matrix (nsig, n) of the control modes, noiseless."""
        cols = []
        for m in self.modes:
            plus = self.mean_signal(amplitude * m, 1, noise=False)
            minus = self.mean_signal(-amplitude * m, 1, noise=False)
            cols.append((plus - minus) / (2 * amplitude))
        return np.stack(cols, axis=1)

    def run(self, inject: np.ndarray, recon: Callable[[np.ndarray], np.ndarray], frames: int, gain: float,
            leak: float, delay: int = 3, divergence_rad: float = 3.0, record: int = 0,
            pupil_phase: Callable[[int], np.ndarray] | None = None,
            observe: Callable[[int], None] | None = None) -> dict:
        """Close the loop from a zero command on a static ``inject``; return the last commands.

        ``pupil_phase(k)``, if given, is frame k's extra pupil phase (N, N) float32 rad (first-stage
        AO residuals, `signal`); ``observe(k)``, if given, is called after frame k is rendered
        (the camera's ``camera.buf`` then holds the phase the sensor saw) and before ``recon``.

        Returns {"cmd": (record, n) the integrator's commands over the last ``record`` frames,
        "tripped": the watchdog's verdict (RMS command above divergence_rad, or non-finite),
        "residual": (record, n) the reconstructor's outputs}.
        """
        n = self.modes.shape[0]
        cmd = np.zeros(n)
        pending: deque = deque([np.zeros(n)] * delay)
        cmds, res = [], []
        for k in range(frames):
            applied = pending.popleft()
            surface = inject + np.tensordot(applied, self.modes, axes=1)
            sig = self.signal(surface, None if pupil_phase is None else pupil_phase(k))
            if observe is not None:
                observe(k)
            m = recon(sig)
            cmd = leak * cmd - gain * m
            if not np.all(np.isfinite(cmd)) or np.sqrt(np.mean(cmd ** 2)) > divergence_rad:
                return {"cmd": np.zeros((1, n)), "residual": np.zeros((1, n)), "tripped": True}
            pending.append(cmd.copy())
            if k >= frames - record:
                cmds.append(cmd.copy())
                res.append(np.array(m, dtype=float))
        return {"cmd": np.array(cmds), "residual": np.array(res), "tripped": False}


def linear_reconstructor(cmat: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    cm = np.asarray(cmat, dtype=np.float64)
    return lambda s: cm @ s


def nonlinear_reconstructor(model: Any, modes: np.ndarray, **kw) -> tuple[Callable, Any]:
    """A per-frame Gauss-Newton reconstructor (state kept between frames) and its (GNModel, GNState)."""
    from rtc.optics.nonlinear import build_gn, gn_reconstruct

    gm, st = build_gn(model, modes, **kw)
    out = np.zeros(len(modes))

    def recon(s):
        gn_reconstruct(gm, st, s, out)
        return out

    return recon, (gm, st)


def static_point(chain: Chain, recon_factory: Callable[[], Callable], mode: int, amp: float, gain: float = 0.2,
                 leak: float = 0.99, frames: int = 200, record: int = 20, stroke_um: float | None = None) -> dict:
    """One point of the static scan: inject ``amp`` rad of control mode ``mode``; correction and stability."""
    inject = amp * chain.modes[mode]
    if stroke_um is not None and np.abs(inject).max() > stroke_um:
        return {"amp": amp, "skipped": "beyond the DM stroke"}
    out = chain.run(inject, recon_factory(), frames, gain, leak, record=record)
    corr = -out["cmd"]
    frac = gain / (1 - leak + gain)
    y = float(corr[:, mode].mean())
    stable = not out["tripped"] and abs(y - frac * amp) <= OFF_LINE * abs(amp) + 0.05
    return {"amp": amp, "correction": y, "std": float(corr[:, mode].std()), "all": corr.mean(0).tolist(),
            "tripped": out["tripped"], "stable": bool(stable)}


def tikhonov(chain: Chain, reg: float = 0.1) -> np.ndarray:
    """The loop's control matrix from the chain's own push-pull response."""
    return tikhonov_pinv(chain.response(), reg)


def derived_conf(conf_path: Any, **optics: Any):
    """The conf file ``conf_path`` (None: the default) with optics values changed, "a.b" -> optics.a.b."""
    from pathlib import Path

    import yaml

    from rtc import config

    path = Path(conf_path) if conf_path is not None else config.DEFAULT_CONF
    raw = config.raw(path)
    for key, value in optics.items():
        node = raw["optics"]
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return config.loads(yaml.safe_dump(raw), source=f"{path} with {optics}")


def noise_gain(gain: float, leak: float, delay: int = 3, taps: int = 4000) -> float:
    """Residual variance per unit variance of white measurement noise on a mode, for `Chain.run`'s loop.

    There the command after frame k is c[k] = leak c[k-1] - gain (c[k-delay] + d + n[k]) and the
    residual is d + c[k-delay]; the residual's noise variance is the sum of the squared impulse
    response of c to n, summed here numerically.
    """
    c = np.zeros(taps)
    for k in range(taps):
        prev = c[k - 1] if k >= 1 else 0.0
        back = c[k - delay] if k >= delay else 0.0
        c[k] = leak * prev - gain * back - gain * (1.0 if k == 0 else 0.0)
    return float(np.sum(c ** 2))
