"""The zenoh gateway process: the loop's one zenoh session (telemetry, parameters, liveliness, streams).

Run with ``python -m processes.gateway --conf conf/plwfs.yaml``; stops cleanly on SIGTERM or
SIGINT (session closed, tokens withdrawn, its status block removed). Exits 2, with one line naming
the key and the value, on a conf it refuses: an endpoint off loopback without access control and
TLS (or ``zenoh.insecure``), a users or credentials file that is missing or readable by others.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from rtc.config import load
from rtc.errors import RTCError
from rtc.gateway import Gateway, GatewaySettings

SWITCH_INTERVAL_S = 0.0002  # s, GIL hand-over interval (Python's default is 0.005)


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
    # The stream threads must get the GIL within a frame of their semaphore firing; the default
    # 5 ms switch interval lets the telemetry thread hold it for 5 frames at 1 kHz.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    sec = settings.security
    access = (f"access control on (viewers {', '.join(sec.viewers) or 'none'}; operators "
              f"{', '.join(sec.operators) or 'none'})" if sec.enabled else "access control off")

    def ready(session) -> None:
        print(f"gateway: loop {settings.loop} on {', '.join(settings.listen)}"
              f" (connect {', '.join(settings.connect) or 'none'}), "
              f"streams {', '.join(s.name for s in settings.streams) or 'none'}, {access}", flush=True)

    try:
        Gateway(settings).serve(stop, on_ready=ready)
    except RTCError as exc:
        print(f"gateway: {exc}", file=sys.stderr)
        return 1
    print("gateway: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
