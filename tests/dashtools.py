"""Running the dashboard and a real headless browser from a test.

The browser is Debian's chromium (``/usr/bin/chromium``, installed by scripts/test.sh as root)
driven by playwright; playwright's own browser downloads are never used. `skip_reason` says why
the browser tests cannot run here, for ``pytest.skip``.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from looptools import free_port  # noqa: F401 (for the tests)

from rtc import config
from rtc.dashboard.browser import element, launch, open_page, unavailable  # noqa: F401 (for the tests)

browser = launch  # a headless chromium: rtc.dashboard.browser
skip_reason = unavailable


@contextlib.contextmanager
def dashboards(conf: config.Section, *specs: tuple[tuple[str, ...], dict[str, str] | None], timeout: float = 300.0):
    """Run one ``python -m rtc.dashboard --conf CONF ARGS`` per spec ``(ARGS, env added)``, started at
    the same time (Bokeh's import is the long part of a start), until the block ends; yield their URLs.

    Their output goes to ``{run_dir}/logs/dashboard*.out``; every one is stopped (SIGTERM, then
    SIGKILL) even if the test or another start fails.
    """
    from concurrent.futures import ThreadPoolExecutor

    from rtc.dashboard import launch

    def start(args, env):
        tag = "-".join([*(a.strip("-") for a in args if a.startswith("--")), *(["env"] if env else [])])
        log = Path(conf.loop.run_dir) / "logs" / f"dashboard{'-' + tag if tag else ''}.out"
        return launch.start(conf, *args, log=log, timeout=timeout, env=env)

    with ThreadPoolExecutor(len(specs)) as pool:
        futures = [pool.submit(start, args, env) for args, env in specs]
    try:
        yield [f.result()[1] for f in futures]
    finally:
        for f in futures:
            if f.exception() is None:
                launch.stop(f.result()[0])


@contextlib.contextmanager
def dashboard(conf: config.Section, *args: str, timeout: float = 300.0, env: dict[str, str] | None = None):
    """One dashboard (`dashboards` of one spec); yield its URL."""
    with dashboards(conf, (args, env), timeout=timeout) as (url,):
        yield url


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
