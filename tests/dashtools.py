"""Running the dashboard and a real headless browser from a test.

The browser is Debian's chromium (``/usr/bin/chromium``, installed by scripts/test.sh as root)
driven by playwright; playwright's own browser downloads are never used. `skip_reason` says why
the browser tests cannot run here, for ``pytest.skip``.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path

from rtc import config

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
LOAD_TIMEOUT_MS = 300_000  # the first load on a loaded 2-core machine took up to minutes (a GET alone 6-10 s)


def skip_reason() -> str | None:
    """Why the browser tests cannot run here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[test]')"
    if not os.access(CHROMIUM, os.X_OK):
        return f"no {CHROMIUM} (scripts/test.sh installs Debian's chromium with apt when run as root)"
    return None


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


@contextlib.contextmanager
def browser():
    """A headless chromium (playwright), closed after the block."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            yield b
        finally:
            b.close()


def open_page(b, url: str, requests: list[str] | None = None):
    """A new page on `url`, loaded (the loop's name shown); every request URL appended to `requests`."""
    page = b.new_page(viewport={"width": 1400, "height": 1500})
    page.set_default_timeout(LOAD_TIMEOUT_MS)
    if requests is not None:
        page.on("request", lambda r: requests.append(r.url))
        page.on("websocket", lambda ws: requests.append(ws.url))
    page.goto(url, timeout=LOAD_TIMEOUT_MS)
    page.wait_for_selector("#loopname", timeout=LOAD_TIMEOUT_MS)
    return page


def wait_text(page, selector: str, predicate, timeout: float, what: str) -> str:
    """Poll the inner text of `selector` until `predicate(text)`; return it, or fail naming `what`."""
    deadline = time.monotonic() + timeout
    text = ""
    while time.monotonic() < deadline:
        try:
            text = page.locator(selector).inner_text(timeout=5000)
        except Exception:
            text = ""
        if predicate(text):
            return text
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}; {selector} says {text!r}")
