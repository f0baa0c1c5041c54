"""Who may reach the loop over zenoh: credential files, roles, access-control rules, TLS files.

Everything here uses zenoh's own mechanisms (docs/telemetry.md, "Security"):

- **authentication**: zenoh's user/password (``transport/auth/usrpwd``). The gateway (and a
  router in front of it) holds the users file, one ``user:password`` a line (zenoh's
  ``dictionary_file``); every session that connects must log in with one of them, or zenoh
  refuses the connection;
- **access control**: zenoh's ``access_control``, default deny. A ``viewer`` may query
  parameters and telemetry, subscribe to telemetry and streams, and see liveliness tokens; an
  ``operator`` may also query the set and action keys (`rtc.gateway.keys.set_keys`,
  `action_keys`), and serve actions (declare an action queryable, as the dashboard does). A query
  the ACL denies is dropped by zenoh: the client sees no answer (the
  `rtc.gateway.Client` turns that into a clear refusal);
- **TLS** for ``tls/`` endpoints (a link off the machine), from the PEM files of ``zenoh.tls``.

Credentials never come from a command line: a client's file is named by the environment
variable ``RTC_ZENOH_CREDENTIALS`` or by ``zenoh.access.credentials``; the gateway's own (to log
in to a router) by ``zenoh.access.gateway_credentials``. Every such file, the users file and
a TLS private key must be a regular file of this user that no group or other user can read
(mode 0600 or 0400), else it is refused.
"""

from __future__ import annotations

import dataclasses
import os
import stat
from pathlib import Path
from typing import Any

from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import action_keys, liveliness_keys, read_keys, set_keys

__all__ = [
    "ENV_CREDENTIALS", "SecurityError", "Credentials", "TlsFiles", "Security",
    "check_private", "read_credentials", "read_users", "client_credentials", "access_control", "make_credentials",
]

ENV_CREDENTIALS = "RTC_ZENOH_CREDENTIALS"  # path of a client's user:password file


class SecurityError(GatewayError):
    """A credentials, users or key file is missing, malformed or readable by others; a role is wrong."""


def check_private(path: Path | str, what: str) -> Path:
    """Return `path` if it is a regular file of this user with no group/other permission bits.

    Raises
    ------
    SecurityError
        Naming `what`, the file, and (for a permission problem) its mode and the fix.
    """
    p = Path(path)
    try:
        st = p.lstat()
    except FileNotFoundError:
        raise SecurityError(f"{what} {p}: no such file") from None
    except OSError as exc:
        raise SecurityError(f"{what} {p}: cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise SecurityError(f"{what} {p}: not a regular file (a symlink or device is refused)")
    if st.st_uid != os.geteuid():
        raise SecurityError(f"{what} {p}: owned by uid {st.st_uid}, not by this user (uid {os.geteuid()})")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise SecurityError(f"{what} {p}: mode {mode:04o} lets the group or others read it; "
                            f"run `chmod 600 {p}`")
    return p


def _lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise SecurityError(f"{path}: cannot read it ({exc})") from None
    return [(i, line.strip()) for i, line in enumerate(text.splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]


def _split(path: Path, lineno: int, line: str) -> tuple[str, str]:
    user, colon, password = line.partition(":")
    if not colon or not user or not password:
        raise SecurityError(f"{path}, line {lineno}: expected user:password")
    return user, password


@dataclasses.dataclass(frozen=True)
class Credentials:
    """One zenoh user and password, read from `source` (the password is never printed)."""

    user: str
    password: str = dataclasses.field(repr=False)
    source: str = ""


def read_credentials(path: Path | str, what: str = "credentials file") -> Credentials:
    """A ``user:password`` file of one line (blank lines and ``#`` comments aside).

    Raises
    ------
    SecurityError
        Missing, not private (see `check_private`), or not exactly one ``user:password`` line.
    """
    p = check_private(path, what)
    lines = _lines(p)
    if len(lines) != 1:
        raise SecurityError(f"{what} {p}: expected one user:password line, found {len(lines)}")
    user, password = _split(p, *lines[0])
    return Credentials(user, password, str(p))


def read_users(path: Path | str) -> list[str]:
    """The user names of a users file (zenoh's ``dictionary_file``: ``user:password`` lines).

    Raises
    ------
    SecurityError
        Missing, not private, a malformed line, or a user listed twice (both line numbers).
    """
    p = check_private(path, "users file")
    seen: dict[str, int] = {}
    for lineno, line in _lines(p):
        user, _ = _split(p, lineno, line)
        if user in seen:
            raise SecurityError(f"{p}, line {lineno}: user {user!r} again (first at line {seen[user]})")
        seen[user] = lineno
    if not seen:
        raise SecurityError(f"users file {p}: no user:password line")
    return list(seen)


def client_credentials(conf: Any = None) -> Credentials | None:
    """A client's credentials: the file named by ``$RTC_ZENOH_CREDENTIALS``, else by the conf's
    ``zenoh.access.credentials``, else None (a gateway without access control needs none)."""
    env = os.environ.get(ENV_CREDENTIALS)
    if env:
        return read_credentials(env, f"credentials file (${ENV_CREDENTIALS})")
    if conf is not None and conf.zenoh.access.credentials:
        return read_credentials(conf.zenoh.access.credentials, "credentials file (zenoh.access.credentials)")
    return None


@dataclasses.dataclass(frozen=True)
class TlsFiles:
    """PEM files for ``tls/`` endpoints: the CA that signs every certificate, and this session's own."""

    root_ca: str
    certificate: str = ""
    private_key: str = ""
    mtls: bool = False

    @classmethod
    def from_conf(cls, conf: Any) -> TlsFiles | None:
        t = conf.zenoh.tls
        if not t.root_ca:
            return None
        return cls(str(t.root_ca), str(t.certificate or ""), str(t.private_key or ""), bool(t.mtls))

    def zenoh(self, listening: bool) -> dict:
        """The ``transport/link/tls`` section of a session that listens (or only connects)."""
        out: dict[str, Any] = {"root_ca_certificate": self.root_ca, "enable_mtls": self.mtls}
        if self.private_key:
            check_private(self.private_key, "TLS private key (zenoh.tls.private_key)")
        if listening:
            if not (self.certificate and self.private_key):
                raise SecurityError("zenoh.tls: a session that listens on tls/ needs certificate and private_key")
            out.update(listen_certificate=self.certificate, listen_private_key=self.private_key)
        if self.mtls and self.certificate and self.private_key:
            out.update(connect_certificate=self.certificate, connect_private_key=self.private_key)
        return out


def access_control(loop: str, viewers: tuple[str, ...], operators: tuple[str, ...],
                   trusted_zids: tuple[str, ...] = (), trusted_users: tuple[str, ...] = ()) -> dict:
    """Zenoh's ``access_control`` section for one loop: default deny, the two roles.

    Parameters
    ----------
    loop : str
        Loop name.
    viewers, operators : tuple of str
        User names (of the users file) per role.
    trusted_zids : tuple of str
        Zenoh ids of sessions that get every message of the loop both ways: the router the
        gateway connects to (it filters its own clients by the same rules).
    trusted_users : tuple of str
        Users that get the same (a router's ACL: the gateway's user).
    """
    reads, live, sets = read_keys(loop), liveliness_keys(loop), set_keys(loop) + action_keys(loop)
    every = reads + live + sets
    rules = [
        {"id": "read-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["query", "declare_subscriber"], "key_exprs": reads},
        {"id": "read-out", "permission": "allow", "flows": ["egress"], "messages": ["put", "reply"], "key_exprs": reads},
        {"id": "live-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_query", "declare_liveliness_subscriber"], "key_exprs": live},
        {"id": "live-out", "permission": "allow", "flows": ["egress"], "messages": ["liveliness_token"],
         "key_exprs": live},
        {"id": "set-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"], "key_exprs": sets},
        {"id": "set-out", "permission": "allow", "flows": ["egress"], "messages": ["reply"], "key_exprs": sets},
        # an operator's session may serve actions (the dashboard's queryables): its declaration
        # and replies come in, the queries go out to it
        {"id": "serve-in", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable", "reply"],
         "key_exprs": action_keys(loop)},
        {"id": "serve-out", "permission": "allow", "flows": ["egress"], "messages": ["query"],
         "key_exprs": action_keys(loop)},
        {"id": "trusted", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                      "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
         "key_exprs": every},
    ]
    subjects, policies = [], []
    read_rules = ["read-in", "read-out", "live-in", "live-out"]
    operator_rules = read_rules + ["set-in", "set-out", "serve-in", "serve-out"]
    for sid, users, rule_ids in (("viewers", viewers, read_rules), ("operators", operators, operator_rules),
                                 ("trusted-users", trusted_users, ["trusted"])):
        if users:
            subjects.append({"id": sid, "usernames": list(users)})
            policies.append({"rules": rule_ids, "subjects": [sid]})
    if trusted_zids:
        subjects.append({"id": "trusted-zids", "zids": list(trusted_zids)})
        policies.append({"rules": ["trusted"], "subjects": ["trusted-zids"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclasses.dataclass(frozen=True)
class Security:
    """The zenoh security of a loop's sessions, from the conf (``zenoh.access``, ``zenoh.tls``, ``zenoh.insecure``).

    Attributes
    ----------
    enabled : bool
        Access control on: every session authenticates, the roles apply.
    users_file : str
        The users file (zenoh's dictionary) of the gateway and a router.
    viewers, operators : tuple of str
        User names per role.
    own : Credentials or None
        The gateway's own login, for the router it connects to.
    router_id : str
        Zenoh id of that router, whose link the gateway trusts.
    tls : TlsFiles or None
        PEM files for ``tls/`` endpoints.
    insecure : bool
        The conf allows endpoints off loopback without access control or TLS.
    """

    enabled: bool = False
    users_file: str = ""
    viewers: tuple[str, ...] = ()
    operators: tuple[str, ...] = ()
    own: Credentials | None = None
    router_id: str = ""
    tls: TlsFiles | None = None
    insecure: bool = False

    @classmethod
    def from_conf(cls, conf: Any) -> Security:
        """Read the conf's security keys; files are read (and checked) only when access control is on."""
        a = conf.zenoh.access
        own = None
        if a.enabled and a.gateway_credentials:
            own = read_credentials(a.gateway_credentials, "gateway credentials file (zenoh.access.gateway_credentials)")
        return cls(enabled=bool(a.enabled), users_file=str(a.users or ""), viewers=tuple(a.viewers),
                   operators=tuple(a.operators), own=own, router_id=a.router_id,
                   tls=TlsFiles.from_conf(conf), insecure=bool(conf.zenoh.insecure))

    def check_users(self) -> None:
        """The users file exists, is private, and holds every user that has a role (and the gateway's own)."""
        if not self.enabled:
            return
        if not self.users_file:
            raise SecurityError("zenoh.access.enabled is true but zenoh.access.users names no users file")
        users = read_users(self.users_file)
        for role, names in (("viewers", self.viewers), ("operators", self.operators)):
            missing = [u for u in names if u not in users]
            if missing:
                raise SecurityError(f"zenoh.access.{role}: user {missing[0]!r} is not in the users file "
                                    f"{self.users_file}")

    def role_of(self, user: str) -> str | None:
        """``"operator"``, ``"viewer"`` or None."""
        return "operator" if user in self.operators else "viewer" if user in self.viewers else None


def _write_private(path: Path, text: str) -> None:
    """Create `path` mode 0600 (refusing to follow a symlink or to overwrite), write `text`, fsync."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def make_credentials(folder: Path | str, users: list[str]) -> dict[str, Path]:
    """Make a users file and one login file per user in `folder` (mode 0700), random passwords.

    Writes ``folder/users`` (every ``user:password``, for the gateway and a router) and
    ``folder/{user}.login`` (one line each, for that user's clients), all mode 0600. Nothing is
    overwritten: an existing file is an error. Returns {"users": path, user: login path}.
    """
    import secrets

    d = Path(folder).expanduser()
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    paths = {"users": d / "users", **{u: d / f"{u}.login" for u in users}}
    taken = [str(p) for p in paths.values() if p.exists() or p.is_symlink()]
    if taken:
        raise SecurityError(f"{taken[0]} exists; remove it first (nothing was written)")
    words = {u: secrets.token_urlsafe(24) for u in users}
    _write_private(paths["users"], "".join(f"{u}:{w}\n" for u, w in words.items()))
    for u, w in words.items():
        _write_private(paths[u], f"{u}:{w}\n")
    return paths

