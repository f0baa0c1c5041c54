"""Actions that need the RTC machine, run by the gateway on ``rtc/{loop}/action/{name}``.

A parameter set (``rtc/{loop}/{proc}/param/{name}``) changes one value; some things a remote
user (the dashboard) asks for are more than that and must happen where the loop runs:

===========  ===================================  ============================================
action       payload (JSON object)                does
===========  ===================================  ============================================
``inject``   ``{"mode": NOLL, "amplitude": RAD}``  writes Zernike NOLL (2..) of RAD rad RMS into
                                                   DM channel 02, replacing what was there
``clear``    ``{}``                                writes a flat channel 02
``start``    ``{"proc": "disturb"}``               starts a helper beside the loop (disturb,
                                                   logger, psfcam), as ``scripts/start.sh``
``calib``    ``{}``                                runs ``rtc calib all`` as a child process,
                                                   its progress in the action's status
===========  ===================================  ============================================

A get with no payload answers the action's status record (``name``, ``doc``, ``state`` one of
idle/running/done/failed, ``message``, ``progress`` 0..1, ``step``, ``elapsed_s``, ``log``: the
last lines of its output); ``rtc/{loop}/action/*`` answers every action's. A get with a payload
validates it (an object with exactly the action's keys, each of the right type and range) and
refuses with one error reply ``{"error", "key"}`` and nothing done when it is wrong, when the
action is already running, or when what it needs is missing (no loop, a helper already running,
a surface beyond the stroke); otherwise it starts the action in a thread and answers its status
as soon as it is done, or after about a second with ``state`` running (poll with a get).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import action_key
from rtc.gateway.views import aimed_at

__all__ = ["ActionSpec", "ACTIONS", "Actions", "validate_args", "register", "CALIB_STEPS"]

_REPLY_WAIT_S = 1.0  # s, how long a query waits for its action to end before answering "running"
_LOG_LINES = 8
# `rtc calib all` prints one line as each step ends (rtc/cli/calib.py): the progress of a calibration
CALIB_STEPS = (("dark:", "dark"), ("reference:", "reference"), ("response matrix:", "response matrix"),
               ("control matrix:", "control matrix"))


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    """One action: its arguments {name: (type, min, max) or (\"choice\", choices)} and its doc."""

    doc: str
    args: dict[str, tuple]


ACTIONS: dict[str, ActionSpec] = {
    "inject": ActionSpec("Zernike (Noll index) of a given rad RMS into DM channel 02",
                         {"mode": ("int", 2, 101), "amplitude": ("float", -10.0, 10.0)}),
    "clear": ActionSpec("flatten DM channel 02", {}),
    "start": ActionSpec("start a helper process beside the loop", {"proc": ("choice", ("disturb", "logger", "psfcam"))}),
    "calib": ActionSpec("measure dark, reference, response and control matrix (rtc calib all) and load them", {}),
}


def _check_one(action: str, key: str, rule: tuple, value: Any) -> Any:
    kind = rule[0]
    if kind == "choice":
        if value not in rule[1]:
            raise GatewayError(f"action {action}: {key} = {value!r}; choose one of {', '.join(rule[1])}")
        return value
    lo, hi = rule[1], rule[2]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GatewayError(f"action {action}: {key} = {value!r} is not a number; expected a {kind} in [{lo}, {hi}]")
    if kind == "int" and not float(value).is_integer():
        raise GatewayError(f"action {action}: {key} = {value!r} is not an integer in [{lo}, {hi}]")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise GatewayError(f"action {action}: {key} = {value!r} refused: expected a finite {kind} in [{lo}, {hi}]")
    return int(value) if kind == "int" else float(value)


def validate_args(action: str, payload: bytes) -> dict:
    """The checked arguments of `action` from a JSON payload.

    Raises
    ------
    GatewayError
        Unknown action, not a JSON object, a missing or unknown key, a value of the wrong type
        or out of range; the message names it.
    """
    spec = ACTIONS.get(action)
    if spec is None:
        raise GatewayError(f"no action {action!r} (known: {', '.join(ACTIONS)})")
    try:
        obj = json.loads(payload.decode(), parse_constant=lambda c: float("nan"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise GatewayError(f"action {action}: payload {payload[:60]!r} is not a JSON object") from None
    if not isinstance(obj, dict):
        raise GatewayError(f"action {action}: payload {obj!r:.60} is not a JSON object; it takes "
                           f"{', '.join(spec.args) or 'no arguments'}")
    missing, unknown = sorted(set(spec.args) - set(obj)), sorted(set(obj) - set(spec.args))
    if missing or unknown:
        what = f"missing {', '.join(missing)}" if missing else f"unknown key {unknown[0]!r}"
        raise GatewayError(f"action {action}: {what}; it takes {', '.join(spec.args) or 'no arguments'}")
    return {k: _check_one(action, k, rule, obj[k]) for k, rule in spec.args.items()}


class _Run:
    """The state of one action: what it did last, or is doing."""

    def __init__(self, name: str):
        self.name = name
        self.state = "idle"
        self.message = ""
        self.progress: float | None = None
        self.step = ""
        self.args: dict = {}
        self.started = 0.0
        self.ended = 0.0
        self.log: list[str] = []
        self.done = threading.Event()
        self.done.set()

    def record(self) -> dict:
        end = self.ended if self.state != "running" else time.monotonic()
        return {"name": self.name, "doc": ACTIONS[self.name].doc, "state": self.state, "message": self.message,
                "progress": self.progress, "step": self.step, "args": self.args,
                "elapsed_s": round(end - self.started, 3) if self.started else None, "log": self.log[-_LOG_LINES:]}


class Actions:
    """The action queryable of one loop and the actions' states.

    Parameters
    ----------
    session : zenoh.Session
        The gateway's session.
    conf : Section
        The loop conf (the gateway's).
    """

    def __init__(self, session: zenoh.Session, conf: Any):
        self.conf = conf
        self._runs = {n: _Run(n) for n in ACTIONS}
        self._lock = threading.Lock()
        self._zern: np.ndarray | None = None  # Noll 2..101 as DM surfaces, loaded in the background
        self._zern_ready = threading.Event()
        threading.Thread(target=self._load_zernikes, name="action-zernikes", daemon=True).start()
        self._children: list[subprocess.Popen] = []  # calibration or helper start running
        self._q = session.declare_queryable(action_key(conf.loop.name, "*"), self._answer)

    # ------------------------------------------------------------------ queries
    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if not aimed_at(key, "action"):
            return  # a wildcard query for something else (rtc/{loop}/*/telemetry): not ours to answer
        try:
            name = key.rsplit("/", 1)[-1]
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if payload:
                rec = self.run(name, validate_args(name, payload))
                query.reply(action_key(self.conf.loop.name, name), json.dumps(rec, allow_nan=False))
                return
            for n, run in self._runs.items():
                k = action_key(self.conf.loop.name, n)
                if zenoh.KeyExpr(k).intersects(query.key_expr):
                    query.reply(k, json.dumps(run.record(), allow_nan=False))
            if "*" not in name and name not in self._runs:
                raise GatewayError(f"no action {name!r} (known: {', '.join(ACTIONS)})")
        except GatewayError as exc:
            query.reply_err(json.dumps({"error": str(exc), "key": key}))
        except Exception as exc:  # never kill zenoh's thread silently
            query.reply_err(json.dumps({"error": f"gateway error: {type(exc).__name__}: {exc}", "key": key}))

    def run(self, name: str, args: dict) -> dict:
        """Check that `name` can run with `args` now, start it, and return its status record.

        Raises
        ------
        GatewayError
            The action is running already, or what it needs is missing; nothing was done.
        """
        run = self._runs[name]
        with self._lock:
            if run.state == "running":
                raise GatewayError(f"action {name} is already running (for {time.monotonic() - run.started:.0f} s); "
                                   "wait for it to end")
            work = getattr(self, f"_prepare_{name}")(**args)  # refuses here, before anything is done
            run.state, run.message, run.progress, run.step, run.args = "running", "", 0.0, "", args
            run.started, run.log = time.monotonic(), []
            run.done.clear()
        threading.Thread(target=self._work, args=(run, work), name=f"action-{name}", daemon=True).start()
        run.done.wait(_REPLY_WAIT_S)
        return run.record()

    def _work(self, run: _Run, work: Callable[[_Run], str]) -> None:
        try:
            run.message = work(run)
            run.state, run.progress = "done", 1.0
        except Exception as exc:
            run.state, run.message = "failed", f"{type(exc).__name__}: {exc}" if not str(exc) else str(exc)
        finally:
            run.ended = time.monotonic()
            run.done.set()

    # ------------------------------------------------------------------ the actions
    def _load_zernikes(self) -> None:
        """The model's Zernikes, once, at start (a first injection must not wait for the model)."""
        from rtc import optics

        try:
            hi = ACTIONS["inject"].args["mode"][2]
            self._zern = optics.modes.zernike(optics.load_model(self.conf), hi - 1)
        except Exception as exc:  # no model cache for this conf: injections say so
            self._zern_error = f"{type(exc).__name__}: {exc}"
        finally:
            self._zern_ready.set()

    def _zernikes(self, n: int) -> np.ndarray:
        if not self._zern_ready.wait(30.0) or self._zern is None:
            raise GatewayError(f"no Zernikes to inject: {getattr(self, '_zern_error', 'the model is still loading')}")
        return self._zern[:n]

    def _prepare_inject(self, mode: int, amplitude: float) -> Callable[[_Run], str]:
        from rtc.control.inject import modal_surface

        try:
            surface = modal_surface(self._zernikes(mode - 1), {mode: amplitude}, first_index=2)
        except Exception as exc:
            raise GatewayError(f"action inject: {exc}") from None
        stroke = self.conf.optics.dm.stroke_um
        peak = float(np.abs(surface).max())
        if peak > stroke:
            raise GatewayError(f"action inject: Zernike {mode} at {amplitude:g} rad RMS reaches {peak:.3f} um, "
                               f"beyond the DM stroke {stroke} um; nothing written")
        return lambda run: self._write02(surface, f"Zernike {mode} at {amplitude:g} rad RMS on channel 02 "
                                                  f"(peak {peak:.3f} um)")

    def _prepare_clear(self) -> Callable[[_Run], str]:
        n = int(self.conf.optics.dm.actuators)
        return lambda run: self._write02(np.zeros((n, n), np.float32), "channel 02 flat")

    def _write02(self, surface: np.ndarray, what: str) -> str:
        from rtc.control.inject import write_channel

        write_channel(self.conf, 2, surface)
        return what

    def _prepare_start(self, proc: str) -> Callable[[_Run], str]:
        from rtc.runtime import runctl

        running = runctl.loop_pids(self.conf)
        if proc in running:
            raise GatewayError(f"action start: {proc} is already running (pid {running[proc]})")
        if "mvm" not in running:
            raise GatewayError(f"action start: loop {self.conf.loop.name} is not running; start it first")
        # as scripts/start.sh CONF PROC, in a child: its kernel warm-up must not take the gateway's GIL
        cmd = ["-m", "rtc.runtime.runctl", "start", proc, "--conf", str(self.conf.path)]
        return lambda run: self._child(run, cmd, f"start {proc}")

    def _prepare_calib(self) -> Callable[[_Run], str]:
        from rtc.runtime import runctl

        if "mvm" not in runctl.loop_pids(self.conf):
            raise GatewayError(f"action calib: loop {self.conf.loop.name} is not running; start it first")
        cmd = ["-m", "rtc.cli", "calib", "all", "--conf", str(self.conf.path), "--quiet"]
        return lambda run: self._child(run, cmd, "rtc calib all", self._calib_progress)

    @staticmethod
    def _calib_progress(run: _Run, line: str) -> None:
        done = sum(1 for prefix, _ in CALIB_STEPS if any(x.startswith(prefix) for x in run.log))
        run.progress = done / len(CALIB_STEPS)
        run.step = CALIB_STEPS[done][1] if done < len(CALIB_STEPS) else "loaded"

    def _child(self, run: _Run, args: list[str], what: str, on_line=None) -> str:
        """Run ``python ARGS`` as a child of the gateway; its output lines go to ``run.log``."""
        from rtc.config import PROJECT_ROOT

        env = dict(os.environ, PYTHONUNBUFFERED="1")  # each line as it is printed, not at exit
        self._children.append(child := subprocess.Popen(
            [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            stdin=subprocess.DEVNULL, cwd=str(PROJECT_ROOT), bufsize=1, env=env))
        if on_line is not None:
            on_line(run, "")
        try:
            for line in child.stdout:
                if line.strip():
                    run.log.append(line.rstrip())
                    if on_line is not None:
                        on_line(run, line)
            rc = child.wait()
        finally:
            self._children.remove(child)
        if rc != 0:
            raise RuntimeError(f"{what} exited with code {rc}{f' at the {run.step} step' if run.step else ''}: "
                               f"{run.log[-1] if run.log else 'no output'}")
        return run.log[-1] if run.log else f"{what} done"

    def undeclare(self) -> None:
        """Undeclare the queryable; an unfinished child is interrupted (a calibration restores the loop)."""
        self._q.undeclare()
        for child in list(self._children):
            if child.poll() is None:
                child.terminate()
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    child.kill()


def register(session: zenoh.Session, settings: Any, stop: threading.Event | None = None) -> list[Any]:
    """Declare the action queryable of the loop; return it (it has ``undeclare``)."""
    return [] if settings.conf is None else [Actions(session, settings.conf)]
