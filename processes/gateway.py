"""The zenoh gateway process: the loop's one zenoh session (telemetry, parameters, liveliness, streams).

Run with ``python -m processes.gateway --conf conf/plwfs.yaml``; stops cleanly on SIGTERM or
SIGINT (session closed, tokens withdrawn, its status block removed).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from rtc.config import load
from rtc.errors import RTCError
from rtc.gateway import Gateway, GatewaySettings


def main(argv: list[str] | None = None) -> int:
    """Serve the loop of ``--conf`` until SIGTERM/SIGINT; return the exit code."""
    parser = argparse.ArgumentParser(prog="python -m processes.gateway", description=__doc__.splitlines()[0])
    parser.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    args = parser.parse_args(argv)
    try:
        settings = GatewaySettings.from_conf(load(args.conf))
    except RTCError as exc:
        print(f"gateway: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def ready(session) -> None:
        print(f"gateway: loop {settings.loop} on {', '.join(settings.listen)}"
              f" (connect {', '.join(settings.connect) or 'none'}), "
              f"streams {', '.join(s.name for s in settings.streams) or 'none'}", flush=True)

    try:
        Gateway(settings).serve(stop, on_ready=ready)
    except RTCError as exc:
        print(f"gateway: {exc}", file=sys.stderr)
        return 1
    print("gateway: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
