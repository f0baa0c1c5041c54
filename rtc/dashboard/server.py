"""The dashboard's web server: Bokeh's own server (tornado) with one app at ``/``, and its hub.

BokehJS is served by this server from the bokeh package (``/static/``), never from a CDN: the
page works on a network with no internet. The server listens where ``conf.dashboard.listen``
says (loopback by default) and accepts websocket connections only for that address.
``/stats`` answers what it sent its pages (JSON: PATCH-DOC messages and bytes since it
started; `bench.dashboard` reads it).
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable
from functools import partial
from typing import Any

from rtc.errors import ConfigError, RTCError

__all__ = ["parse_listen", "serve", "main", "url"]

_LOOPBACK = ("127.0.0.1", "localhost", "::1")


def parse_listen(text: str) -> tuple[str, int]:
    """``"127.0.0.1:8765"`` -> ("127.0.0.1", 8765).

    Raises
    ------
    ConfigError
        Not HOST:PORT with a port in 1..65535.
    """
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"dashboard.listen = {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
    return host.strip("[]"), int(port)


def url(host: str, port: int) -> str:
    """The page's address."""
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}/"


def _stats_handler() -> Any:
    """A tornado handler class answering ``/stats`` (see the module doc)."""
    import json

    from tornado.web import RequestHandler

    from rtc.dashboard import batching

    class Stats(RequestHandler):
        def get(self) -> None:
            self.set_header("Content-Type", "application/json")
            self.write(json.dumps(batching.SENT))

    return Stats


def serve(conf: Any, listen: str | None = None, connect: list[str] | None = None,
          on_ready: Callable[[str], None] | None = None, viewer: bool = False) -> int:
    """Serve the dashboard of `conf`'s loop until SIGTERM/SIGINT; return the exit code.

    ``viewer``: a view-only dashboard (every control disabled), whatever the session's role.
    """
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server
    from tornado.ioloop import IOLoop

    from rtc.dashboard import batching
    from rtc.dashboard.hub import Hub
    from rtc.dashboard.page import build

    host, port = parse_listen(listen or conf.dashboard.listen)
    batched = batching.install()  # one websocket message per page refresh
    hub = Hub(conf, connect, viewer=viewer).start()
    try:
        origins = ["*"] if host in ("0.0.0.0", "::", "") else [f"{host}:{port}"]
        if host in _LOOPBACK:
            origins += [f"{h}:{port}" for h in ("127.0.0.1", "localhost")]
        io_loop = IOLoop.current()
        server = Server({"/": Application(FunctionHandler(partial(build, hub)))}, io_loop=io_loop,
                        address=host, port=port, allow_websocket_origin=sorted(set(origins)),
                        num_procs=1, check_unused_sessions_milliseconds=2000,
                        unused_session_lifetime_milliseconds=5000,
                        extra_patterns=[("/stats", _stats_handler())])
        server.start()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: io_loop.add_callback_from_signal(io_loop.stop))
        link = url(host, port)
        print(f"dashboard: loop {conf.loop.name} at {link} (gateway {', '.join(connect or [conf.zenoh.listen])})"
              + ("" if batched else "; this Bokeh sends one message per change (rtc.dashboard.batching)"), flush=True)
        if on_ready is not None:
            on_ready(link)
        io_loop.start()
        server.stop()
    finally:
        hub.close()
    print("dashboard: stopped", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m rtc.dashboard [--conf CONF] [--listen HOST:PORT] [--connect ENDPOINT]``."""
    ap = argparse.ArgumentParser(prog="scripts/dashboard.sh", description="The live dashboard of a loop.")
    ap.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    ap.add_argument("--listen", default=None, help="HOST:PORT of the web server (default the conf's dashboard.listen)")
    ap.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh endpoint of the gateway or a router (default the conf's zenoh.listen); repeatable")
    ap.add_argument("--viewer", action="store_true", help="view only: every control disabled")
    args = ap.parse_args(argv)
    import faulthandler

    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 PID` prints every thread's stack (a stuck page)
    from rtc import config

    try:
        return serve(config.load(args.conf), args.listen, args.connect, viewer=args.viewer)
    except (RTCError, OSError) as exc:
        print(f"dashboard: {exc}", file=sys.stderr)
        return 1
