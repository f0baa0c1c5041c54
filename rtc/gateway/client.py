"""A client of the gateway: read and set parameters, read status, follow telemetry and streams.

The client opens its own zenoh session in client mode, connected to the gateway's endpoint
(the conf's ``zenoh.listen``, loopback by default) or to a router, and listens nowhere. With
access control on it logs in with the credentials file named by ``$RTC_ZENOH_CREDENTIALS`` or
the conf's ``zenoh.access.credentials`` (never a command-line argument); `Client.from_conf`
takes the loop, endpoint, credentials and TLS files from a conf.

>>> with Client.from_conf(rtc.config.load("conf/plwfs.yaml")) as c:
...     c.set("ctrl", "gain", 0.05)["value"]
0.05
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from rtc.gateway import streamcodec, telemetry
from rtc.gateway.errors import NoAnswerError, RefusedError, UnreachableError
from rtc.gateway.keys import (
    action_key,
    liveliness_key,
    param_key,
    set_key,
    split_proc_key,
    stream_key,
    telemetry_key,
    view_key,
)
from rtc.gateway.security import ENV_CREDENTIALS, Credentials, TlsFiles, client_credentials
from rtc.gateway.server import GATEWAY_PROC
from rtc.gateway.session import client_config, zenoh_message

__all__ = ["Client"]


def _gateway_error(payload: bytes) -> str | None:
    """The message of a gateway error reply ``{"error": ...}``; None for zenoh's own (e.g. "Timeout")."""
    try:
        obj = json.loads(payload)
    except (ValueError, TypeError):
        return None
    return str(obj["error"]) if isinstance(obj, dict) and "error" in obj else None


class Client:
    """A zenoh client session to one loop's gateway.

    Parameters
    ----------
    loop : str
        Loop name (conf.loop.name).
    connect : sequence of str
        Endpoints: the gateway's listen endpoint, or a router's.
    timeout : float
        s, how long a query waits for its answers.
    credentials : Credentials, optional
        The login; by default the file named by ``$RTC_ZENOH_CREDENTIALS``, if set.
    tls : TlsFiles, optional
        CA (and, for mutual TLS, own certificate) for ``tls/`` endpoints.

    Raises
    ------
    UnreachableError
        Nothing listens at `connect`, or it refused the login (zenoh does not say which).
    SecurityError
        The credentials file is missing, malformed or readable by others.
    """

    def __init__(self, loop: str, connect: Sequence[str], timeout: float = 2.0,
                 credentials: Credentials | None = None, tls: TlsFiles | None = None):
        self.loop = loop
        self.connect = list(connect)
        self.timeout = float(timeout)
        self.credentials = credentials if credentials is not None else client_credentials()
        self.login = self.credentials.user if self.credentials is not None else "local"  # what the audit says
        try:
            self.session = zenoh.open(client_config(self.connect, self.credentials, tls))
        except zenoh.ZError as exc:
            if self.credentials is not None:
                who = (f"or it refused user {self.credentials.user!r} of {self.credentials.source} "
                       "(wrong password, or not in its users file)")
            else:
                who = (f"or it requires a login (access control on): name a user:password file in "
                       f"${ENV_CREDENTIALS} or zenoh.access.credentials")
            raise UnreachableError(
                f"cannot reach the gateway of loop {loop!r} at {', '.join(self.connect)} "
                f"({zenoh_message(exc)}): is the loop running (scripts/start.sh)? {who}") from None
        self._subs: list[Any] = []

    @classmethod
    def from_conf(cls, conf: Any, connect: Sequence[str] | None = None, timeout: float = 2.0) -> Client:
        """A client of the loop of `conf`: its name, its gateway's endpoint (or `connect`), the
        credentials of ``$RTC_ZENOH_CREDENTIALS`` or ``zenoh.access.credentials``, its TLS files."""
        from rtc.gateway.settings import client_endpoint

        return cls(conf.loop.name, list(connect or [client_endpoint(conf.zenoh.listen)]), timeout=timeout,
                   credentials=client_credentials(conf), tls=TlsFiles.from_conf(conf))

    def close(self) -> None:
        """Undeclare subscribers and close the session (zenoh hangs at exit otherwise)."""
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ queries
    def query(self, selector: str, payload: bytes | None = None) -> list[tuple[str, bytes]]:
        """All answers to a get, as [(key, payload)].

        Raises
        ------
        RefusedError
            The gateway answered with an error (its message is the exception's).
        NoAnswerError
            Nothing answered within the timeout.
        """
        replies = self.session.get(selector, payload=payload, timeout=self.timeout,
                                   consolidation=zenoh.ConsolidationMode.NONE,
                                   attachment=self.login if payload else None)  # who set it: the audit's
        out, errors = [], []
        for r in replies:
            if r.ok is not None:
                out.append((str(r.ok.key_expr), r.ok.payload.to_bytes()))
            else:
                errors.append(_gateway_error(r.err.payload.to_bytes()))
        refused = [e for e in errors if e is not None]
        if refused:
            raise RefusedError(refused[0])
        if not out:  # nothing, or only zenoh's own errors (a timeout)
            maybe = " (a set may still have been applied: check with a get)" if payload else ""
            raise NoAnswerError(
                f"no answer for {selector} within {self.timeout:g} s from {', '.join(self.connect)}{maybe}; "
                f"is processes.gateway running for loop {self.loop!r}?")
        return out  # the answers that came; a timeout after them only means no more would

    def get(self, proc: str, name: str) -> dict:
        """The record of one parameter: name, value, min, max, doc, unit, type, readonly, size."""
        return json.loads(self.query(param_key(self.loop, proc, name))[0][1])

    def set(self, proc: str, name: str, value: Any) -> dict:
        """Validate and set one parameter (on its set key); return the applied record.

        Raises
        ------
        RefusedError
            Unknown process or parameter, wrong type, not finite, out of range (local or remote
            limit), read-only; or the gateway's access control dropped it (a viewer's set).
        """
        if isinstance(value, np.ndarray):
            value = value.tolist()
        try:
            body = json.dumps({"value": value}, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RefusedError(f"{proc}.{name} = {value!r} cannot be sent: {exc}") from None
        try:
            return json.loads(self.query(set_key(self.loop, proc, name), body.encode())[0][1])
        except NoAnswerError:
            self._denied(f"set of {proc}.{name}", lambda: f"; {proc}.{name} is still {self.get(proc, name)['value']!r}")
            raise

    def may_set(self) -> bool:
        """True if this session's login may set and run actions (the operator role, or no access control).

        Asks for a set the gateway always refuses (a parameter of its own process, which has
        none): an answer, even that refusal, means the set path is open to this session; none
        means zenoh's access control dropped it. Nothing is changed either way. A dashboard
        calls it once to enable or disable its controls.
        """
        try:
            self.query(set_key(self.loop, GATEWAY_PROC, "access_probe"), b'{"value": 0}')
        except RefusedError:
            return True
        except NoAnswerError:
            return False
        return True

    def _denied(self, what: str, state: Any) -> None:
        """After a set or action got no answer: tell access control's silent drop from a timeout.

        Zenoh drops a query its ACL denies, with no reply. If the gateway answers a read but
        not even the probe of `may_set`, this session may not set: raise a RefusedError saying so.
        """
        try:
            self.query(telemetry_key(self.loop, GATEWAY_PROC))
            still = state()
        except (NoAnswerError, RefusedError):
            return  # the gateway does not answer reads either: a plain NoAnswerError
        if self.may_set():
            return  # the set path answers: the first query only timed out
        user = f"user {self.credentials.user!r}" if self.credentials else "this session (no login)"
        raise RefusedError(f"{what} refused by the gateway's access control: {user} may read but not set "
                           f"(the operator role sets and runs actions){still}") from None

    def params(self, proc: str) -> list[dict]:
        """Every parameter record of `proc`, sorted by name."""
        return sorted((json.loads(p) for _, p in self.query(param_key(self.loop, proc, "*"))),
                      key=lambda r: r["name"])

    def live(self) -> list[str]:
        """Names of the processes holding a liveliness token, sorted."""
        replies = self.session.liveliness().get(liveliness_key(self.loop, "*"), timeout=self.timeout)
        return sorted({split_proc_key(str(r.ok.key_expr))[1] for r in replies if r.ok is not None})

    def status(self) -> dict[str, dict]:
        """{proc: telemetry record} of every process the gateway knows, fresh."""
        return {split_proc_key(k)[1]: telemetry.decode(p)
                for k, p in self.query(telemetry_key(self.loop, "*"))}

    # ------------------------------------------------------------------ subscriptions
    def recv_telemetry(self, sub: Any, timeout: float) -> dict | None:
        """One telemetry record from a subscriber made by `subscribe_telemetry`, or None after `timeout` s."""
        deadline = time.monotonic() + timeout
        while True:
            sample = sub.try_recv()
            if sample is not None:
                return telemetry.decode(sample.payload.to_bytes())
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def subscribe_telemetry(self, proc: str = "*", capacity: int = 64) -> Any:
        """A RingChannel subscriber on telemetry (use `recv_telemetry`); closed with the client."""
        sub = self.session.declare_subscriber(telemetry_key(self.loop, proc), zenoh.handlers.RingChannel(capacity))
        self._subs.append(sub)
        return sub

    def subscribe_stream(self, name: str, capacity: int = 1024) -> Any:
        """A FIFO subscriber on ``rtc/{loop}/stream/{name}``; decode its samples with `decode_stream`."""
        sub = self.session.declare_subscriber(stream_key(self.loop, name), zenoh.handlers.FifoChannel(capacity))
        self._subs.append(sub)
        return sub

    def unsubscribe(self, sub: Any) -> None:
        """Undeclare one subscriber of this client (the others stay)."""
        if sub in self._subs:
            self._subs.remove(sub)
            sub.undeclare()

    @staticmethod
    def decode_stream(sample: Any) -> tuple[dict, np.ndarray]:
        """A stream sample -> (header, frames (count, *shape))."""
        return streamcodec.decode(sample.payload.to_bytes())

    def live_subscriber(self, capacity: int = 256) -> Any:
        """A subscriber on liveliness changes (history: current tokens first); closed with the client."""
        sub = self.session.liveliness().declare_subscriber(
            liveliness_key(self.loop, "*"), zenoh.handlers.FifoChannel(capacity), history=True)
        self._subs.append(sub)
        return sub

    # ------------------------------------------------------------------ views and actions (rtc/gateway/views.py, actions.py)
    def view(self, name: str) -> tuple[dict, np.ndarray]:
        """The latest frame of a loop stream (``wfsim``, ``dmdisp``, ``dmdisp02``, ...): (header, frame)."""
        head, frames = streamcodec.decode(self.query(view_key(self.loop, name))[0][1])
        return head, frames[0]

    def action(self, name: str, **args: Any) -> dict:
        """Run an action on the RTC machine (``inject``, ``clear``, ``start``, ``calib``); its status record.

        Raises
        ------
        RefusedError
            Unknown action, bad arguments, already running, or what it needs is missing: nothing done;
            or access control dropped it (a viewer's login).
        """
        body = json.dumps(args, allow_nan=False).encode()
        try:
            return json.loads(self.query(action_key(self.loop, name), body)[0][1])
        except NoAnswerError:  # access control drops an action a viewer asks for: say so
            self._denied(f"action {name!r}", lambda: "")
            raise

    def action_status(self, name: str) -> dict:
        """An action's status record (``state`` idle/running/done/failed, ``progress``, ``message``, ...)."""
        return json.loads(self.query(action_key(self.loop, name))[0][1])
