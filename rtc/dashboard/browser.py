"""A real headless browser for the dashboard's tests and benchmark: Debian's chromium driven by playwright.

Playwright's own browser builds are never downloaded: `launch` starts ``/usr/bin/chromium``
(installed by scripts/test.sh with apt, as root) with flags that keep it off the network.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from typing import Any

__all__ = ["CHROMIUM", "FLAGS", "LOAD_TIMEOUT_MS", "unavailable", "launch", "open_page", "element"]

CHROMIUM = "/usr/bin/chromium"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")
LOAD_TIMEOUT_MS = 300_000  # the first load on a loaded 2-core machine took up to minutes (a GET alone 6-10 s)


def unavailable() -> str | None:
    """Why no browser can be driven here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[test]')"
    if not os.access(CHROMIUM, os.X_OK):
        return f"no {CHROMIUM} (scripts/test.sh installs Debian's chromium with apt when run as root)"
    return None


@contextlib.contextmanager
def launch() -> Iterator[Any]:
    """A headless chromium (a playwright Browser), closed after the block."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=list(FLAGS))
        try:
            yield b
        finally:
            b.close()


def open_page(browser: Any, url: str, requests: list[str] | None = None, timeout_ms: int = LOAD_TIMEOUT_MS) -> Any:
    """A new page on `url`, loaded (the loop's name shown); every request URL appended to `requests`."""
    page = browser.new_page(viewport={"width": 1400, "height": 1500})
    page.set_default_timeout(timeout_ms)
    if requests is not None:
        page.on("request", lambda r: requests.append(r.url))
        page.on("websocket", lambda ws: requests.append(ws.url))
    page.goto(url, timeout=timeout_ms)
    deadline = time.monotonic() + timeout_ms / 1000
    while element(page, "loopname") is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{url}: no loop name on the page after {timeout_ms / 1000:.0f} s")
        time.sleep(0.2)
    return page


# Bokeh draws each widget in its own shadow root: look for an id through all of them
_FIND = """(id) => {
  function walk(root) {
    const el = root.querySelector('#' + id);
    if (el) return el;
    for (const e of root.querySelectorAll('*')) {
      if (e.shadowRoot) { const r = walk(e.shadowRoot); if (r) return r; }
    }
    return null;
  }
  const el = walk(document);
  return el ? {text: el.innerText, state: el.getAttribute('data-state'), cls: el.className} : null;
}"""


def element(page: Any, id_: str) -> dict | None:
    """{text, state (its data-state), cls} of the page's element with id `id_`, or None."""
    return page.evaluate(_FIND, id_)
