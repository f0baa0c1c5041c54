"""A zenoh router in front of the gateway, for clients on other machines (docs/telemetry.md).

``python -m rtc.gateway.router --conf conf/secure.yaml --listen tls/192.168.1.5:7448`` opens a
router session on the given endpoints with the conf's security: with access control on it
holds the same users file and applies the same roles to its clients, trusts the gateway's user
(``zenoh.access.gateway_credentials``) and takes the id ``zenoh.access.router_id``, whose link
the gateway trusts in turn. The gateway joins it with ``zenoh.connect: [that endpoint]``.
Endpoints off loopback follow the gateway's rule (access control and TLS, or ``insecure``).
Stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from rtc.config import load
from rtc.errors import RTCError
from rtc.gateway.security import Security, SecurityError
from rtc.gateway.session import open_session, router_config
from rtc.gateway.settings import check_exposure

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Run the router until SIGTERM/SIGINT; return the exit code (2: refused conf, 1: zenoh error)."""
    parser = argparse.ArgumentParser(prog="python -m rtc.gateway.router", description=__doc__.splitlines()[0])
    parser.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    parser.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                        help="where the router listens, e.g. tls/192.168.1.5:7448; repeatable")
    args = parser.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        conf = load(args.conf)
        sec = Security.from_conf(conf)
        source = str(conf.path)
        check_exposure(tuple(args.listen), (), sec, source)
        sec.check_users()
        if sec.enabled and not (sec.own and conf.zenoh.access.router_id):
            raise SecurityError(f"{source}: a router with access control needs zenoh.access.gateway_credentials "
                                "(whose user it trusts) and zenoh.access.router_id (its own zenoh id)")
        cfg = router_config(args.listen, loop=conf.loop.name, security=sec,
                            gateway_user=sec.own.user if sec.own else "", zid=conf.zenoh.access.router_id)
    except RTCError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    try:
        with open_session(cfg, "router") as session:
            print(f"router: {session.info.zid()} on {', '.join(args.listen)} for loop {conf.loop.name}"
                  f" (access control {'on' if sec.enabled else 'off'})", flush=True)
            stop.wait()
    except RTCError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
