"""The dashboard's zenoh session and role: the same path as the ``rtc`` CLI.

The session is opened by `rtc.cli.common.open_client`, the function every ``rtc`` subcommand
uses, so whatever it takes from the conf (endpoint, and with access control on, the credentials
file the conf names) the dashboard takes too; no credential ever goes on a command line.

The role (``viewer``: sees everything, its controls are disabled; ``operator``: may act) is what
the gateway's access control lets this login do, asked once (`rtc.gateway.Client.may_set`);
without access control every client may act.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["open_client", "role", "ROLES", "may_act"]

ROLES = ("viewer", "operator")
TIMEOUT_S = 3.0  # s, how long a query of the dashboard waits (the CLI's default is 2 s; pages are patient)


def open_client(conf: Any, connect: list[str] | None = None) -> Any:
    """A `rtc.gateway.Client` for the loop of `conf`, opened as ``rtc`` opens it."""
    from rtc.cli.common import open_client as cli_open_client

    return cli_open_client(argparse.Namespace(conf=str(conf.path), connect=connect, timeout=TIMEOUT_S))


def role(client: Any, conf: Any = None) -> tuple[str, str]:
    """(role, where it came from) of an open client: ``operator`` if its login may set (the gateway's
    access control lets its set path through, `Client.may_set`), else ``viewer``."""
    secured = conf is not None and bool(conf.zenoh.access.enabled)
    if client.may_set():
        return "operator", "access control: this login may set" if secured else "no access control on this gateway"
    return "viewer", "access control: this login may read, not set"


def may_act(role_name: str) -> bool:
    """True for a role whose controls are enabled."""
    return role_name == "operator"
