"""``rtc access init``: make the credential files a conf with access control names (docs/telemetry.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register"]


def _init(args: argparse.Namespace) -> int:
    from rtc.config import load
    from rtc.gateway.security import SecurityError, make_credentials

    conf = load(args.conf)
    a = conf.zenoh.access
    if not a.users and not args.dir:
        raise SecurityError(f"{conf.path}: zenoh.access.users names no users file; give --dir")
    folder = Path(args.dir) if args.dir else Path(a.users).parent
    users = [*a.viewers, *a.operators]
    if a.gateway_credentials:  # the gateway's own login is named like its file: gateway.login -> gateway
        users.append(Path(a.gateway_credentials).stem)
    paths = make_credentials(folder, list(dict.fromkeys(users)))
    for what, p in paths.items():
        print(f"{what:>10}  {p}")
    if a.users and Path(a.users) != paths["users"]:
        print(f"note: zenoh.access.users is {a.users}; point it at {paths['users']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc access init --conf FILE [--dir DIR]``."""
    p = sub.add_parser("access", help="make the zenoh credential files of a conf",
                       description="Make a users file and one login per user (random passwords, mode 0600; "
                                   "nothing is overwritten) for the roles of the conf's zenoh.access.")
    p.add_argument("action", choices=["init"])
    p.add_argument("--conf", required=True, help="a conf with zenoh.access (e.g. conf/secure.yaml)")
    p.add_argument("--dir", default=None, help="folder (default: the folder of zenoh.access.users)")
    p.set_defaults(func=_init)
