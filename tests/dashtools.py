"""Running the dashboard and a real headless browser from a test.

The browser is Debian's chromium (``/usr/bin/chromium``, installed by scripts/test.sh as root)
driven by playwright; playwright's own browser downloads are never used. `skip_reason` says why
the browser tests cannot run here, for ``pytest.skip``.
"""

from __future__ import annotations

import contextlib
import socket
import time
from pathlib import Path

from rtc import config
from rtc.dashboard.browser import element, launch, open_page, unavailable  # noqa: F401 (for the tests)

browser = launch  # a headless chromium: rtc.dashboard.browser
skip_reason = unavailable


def free_port() -> int:
    """A TCP port free on loopback now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def dashboard(conf: config.Section, *args: str, timeout: float = 300.0):
    """Run ``python -m rtc.dashboard --conf CONF ARGS`` until the block ends; yield its URL.

    Its output goes to ``{run_dir}/logs/dashboard*.out``; it is stopped (SIGTERM, then SIGKILL)
    even if the test fails.
    """
    from rtc.dashboard import launch

    tag = "-".join(a.strip("-") for a in args if a.startswith("--"))
    log = Path(conf.loop.run_dir) / "logs" / f"dashboard{'-' + tag if tag else ''}.out"
    proc, url = launch.start(conf, *args, log=log, timeout=timeout)
    try:
        yield url
    finally:
        launch.stop(proc)


def wait_text(page, id_: str, predicate, timeout: float, what: str) -> str:
    """Poll the text of element `id_` until `predicate(text)`; return it, or fail naming `what`."""
    deadline = time.monotonic() + timeout
    text = ""
    while time.monotonic() < deadline:
        found = element(page, id_)
        text = found["text"] if found else ""
        if predicate(text):
            return text
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}; #{id_} says {text!r}")
