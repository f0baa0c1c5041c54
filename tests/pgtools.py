"""A private PostgreSQL server for a test: Debian's postgresql (installed by apt-get when root and
missing), a fresh cluster in a temporary folder, on a free loopback port, stopped after."""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from looptools import free_port

if __name__ != "pgtools":
    raise ImportError(f"import pgtools (tests/ is on sys.path), not {__name__}")


def _bindir() -> str | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return str(Path(found[-1]).parent) if found else None


def server_or_reason() -> tuple[str | None, str]:
    """(the folder of initdb and pg_ctl, '') or (None, why there is none)."""
    if _bindir() is None and os.geteuid() == 0 and shutil.which("apt-get"):
        try:
            subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "postgresql"],
                           capture_output=True, timeout=600, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
        except (OSError, subprocess.SubprocessError):
            pass
    b = _bindir()
    if b is None:
        return None, "no PostgreSQL server here (Debian's postgresql package is not installed, and apt-get could not)"
    return b, ""


@contextlib.contextmanager
def postgres():
    """Yield the URL of a running private server (skips the test, saying why, where there is none)."""
    import pytest

    bindir, why = server_or_reason()
    if bindir is None:
        pytest.skip(why)
    tmp = Path(tempfile.mkdtemp(prefix="rtc-pg-"))  # not under pytest's 0700 root folder: the postgres user reads it
    data = tmp / "pgdata"
    as_user: list[str] = []
    run = lambda *a: subprocess.run([*as_user, *a], capture_output=True, text=True, timeout=120, check=True)
    try:
        data.mkdir()
        if os.geteuid() == 0:  # postgres refuses to run as root: its own user runs it
            shutil.chown(tmp, "postgres")
            shutil.chown(data, "postgres")
            as_user = ["runuser", "-u", "postgres", "--"]
        port = free_port()
        try:
            run(f"{bindir}/initdb", "-D", str(data), "-A", "trust", "-U", "rtc")
            run(f"{bindir}/pg_ctl", "-D", str(data), "-w", "-l", str(tmp / "pg.log"),
                "-o", f"-p {port} -h 127.0.0.1 -k {data}", "start")
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"the PostgreSQL server did not start: {exc.stderr.strip()[-300:]}")
        yield f"postgresql://rtc@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_user, f"{bindir}/pg_ctl", "-D", str(data), "-m", "immediate", "stop"],
                       capture_output=True, timeout=60)
        shutil.rmtree(tmp, ignore_errors=True)
