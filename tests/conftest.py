"""Shared fixtures. Others may append fixtures below; keep each one self-contained."""

from __future__ import annotations

import gc
import itertools
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from looptools import json_event, json_result

REPO = Path(__file__).resolve().parents[1]
SHM = Path("/dev/shm")
_names = itertools.count()


def pytest_sessionstart(session):
    """Clear numba's cache of stale kernels before any test compiles one (runctl.start does it too,
    but under pytest -n a loop started on one worker would remove what the other just compiled)."""
    from rtc.runtime import kernelcache

    kernelcache.ensure_fresh()


DURATIONS = REPO / "tests" / "durations.json"  # s per test id, from a quiet run: PLWFS_RECORD_DURATIONS=1 scripts/test.sh
_took: dict[str, float] = {}


def _durations() -> dict[str, float]:
    return json.loads(DURATIONS.read_text()) if DURATIONS.exists() else {}


def pytest_collection_modifyitems(config, items):
    """Under pytest -n (--dist loadgroup), each module's tests run on one worker, in order, and the
    longest groups start first.

    A module-scoped fixture (a running loop, a dashboard and its browser) is set up once per
    worker that runs a test of its module: spread over two workers, every shared loop would be
    started twice. A test marked with its own ``xdist_group`` (the tests of the session's
    reproduce run, across modules) keeps it. Groups go out longest first (by `DURATIONS`, a
    second for a test it does not know), so that no long group starts last; scripts/test.sh
    passes --no-loadscope-reorder to keep this order.
    """
    known = _durations()
    groups: dict[str, list] = {}
    for item in items:
        mark = item.get_closest_marker("xdist_group")
        if mark is None:
            mark = pytest.mark.xdist_group(item.module.__name__)
            item.add_marker(mark)
        groups.setdefault(str(mark.args[0] if mark.args else mark.kwargs.get("name")), []).append(item)
    weight = {g: sum(known.get(i.nodeid, 1.0) for i in members) for g, members in groups.items()}
    items[:] = [i for g in sorted(groups, key=lambda g: -weight[g]) for i in groups[g]]


def pytest_runtest_logreport(report):
    _took[report.nodeid] = _took.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session):
    """With PLWFS_RECORD_DURATIONS=1, merge this run's times (setup + call + teardown) into `DURATIONS`."""
    if os.environ.get("PLWFS_RECORD_DURATIONS") == "1" and os.environ.get("PYTEST_XDIST_WORKER") is None and _took:
        known = _durations()
        known.update({k: round(v, 2) for k, v in _took.items()})
        DURATIONS.write_text(json.dumps(dict(sorted(known.items())), indent=0) + "\n")


def _shm_entries(pids: set[int], prefixes: set[str]) -> set[str]:
    """Entries of /dev/shm that belong to ``pids`` (reader semaphores) or start with ``prefixes``."""
    out = set()
    for entry in os.listdir(SHM):
        if any(entry.startswith(p) or entry.startswith("." + p) for p in prefixes):
            out.add(entry)
        elif entry.startswith("sem.plwfs.r."):
            try:
                if int(entry.split(".")[3]) in pids:
                    out.add(entry)
            except (IndexError, ValueError):
                pass
    return out


class ShmSandbox:
    """Unique stream names and worker processes for one test, all cleaned up at its end.

    ``name(tag)`` gives a stream name no other test uses; ``spawn(role, **kw)`` starts
    ``tests/streams_workers.py ROLE JSON`` as a real process. At teardown every worker is
    killed, every stream named here is removed, and the test fails if anything of its own is
    still left in /dev/shm afterwards (segments, reader semaphores of its processes).
    """

    def __init__(self) -> None:
        self.prefix = f"tst{os.getpid()}x{next(_names)}_"
        self.procs: list[subprocess.Popen] = []
        self.before = _shm_entries({os.getpid()}, set())

    def name(self, tag: str = "s") -> str:
        return f"{self.prefix}{tag}"

    def spawn(self, role: str, **kwargs) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, str(REPO / "tests" / "streams_workers.py"), role,
                              json.dumps(kwargs)], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        return p

    @staticmethod
    def expect_line(p: subprocess.Popen, word: str, timeout: float = 120.0) -> dict:
        """Read the worker's stdout until a JSON line with "event" == word; return it."""
        return json_event(p, word, timeout, "worker")

    @staticmethod
    def result(p: subprocess.Popen, timeout: float = 240.0) -> dict:
        """Wait for the worker to finish; return its last JSON line (fails on a non-zero exit)."""
        return json_result(p, timeout, "worker")

    def cleanup(self) -> set[str]:
        """Kill workers, remove this test's streams and its workers' semaphores; return what of
        this process or this test's names is still left (a leak)."""
        import streams
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
            try:
                p.communicate(timeout=10)
            except (subprocess.TimeoutExpired, ValueError):
                pass
        gc.collect()  # run the finalizers of readers the test dropped without closing
        workers = {p.pid for p in self.procs}
        for entry in _shm_entries(workers, {self.prefix}):
            if entry.endswith(".stream") and not entry.startswith("."):
                streams.remove(entry[:-len(".stream")], missing_ok=True)
            elif entry.startswith("sem."):  # a killed worker's semaphore: expected garbage
                _unlink(entry)
        leftovers = _shm_entries({os.getpid()}, {self.prefix}) - self.before
        for entry in leftovers:
            _unlink(entry)
        return leftovers


def _unlink(entry: str) -> None:
    try:
        (SHM / entry).unlink()
    except FileNotFoundError:
        pass


@pytest.fixture
def shm():
    """A ShmSandbox; the test errors at teardown if it leaked anything into /dev/shm."""
    box = ShmSandbox()
    yield box
    leftovers = box.cleanup()
    assert not leftovers, f"test left behind in /dev/shm: {sorted(leftovers)}"


# --- optics (rtc/optics): one model build per test session, in a temporary cache -------------
@pytest.fixture(scope="session")
def optics_cache(tmp_path_factory):
    """A temporary optical-model cache folder shared by the optics tests."""
    return tmp_path_factory.mktemp("optics_cache")


@pytest.fixture(scope="session")
def optics_model(optics_cache):
    """The default conf's optical model, built once (hcipy) into ``optics_cache``."""
    from rtc import config, optics

    return optics.build_model(config.load(), cache_dir=optics_cache)


# --- the paper's experiments on real loops: scripts/reproduce.sh --quick, run once per session ---------
class Reproduced:
    """One ``python -m rtc.ops.reproduce --quick`` over private copies of the paper's confs.

    tests/test_reproduce.py checks its report; each experiment's tests (test_exp_*.py) check the
    physics of the result it wrote, so every experiment runs once on its own measured loop.
    """

    def __init__(self, tmp: Path):
        from looptools import make_conf

        from rtc import config
        from rtc.ops.reproduce import PLAN
        from rtc.runtime import runctl

        self.confs = {key: make_conf(tmp, base=config.PROJECT_ROOT / path) for key, path, _ in PLAN}
        self.out = tmp / "report"
        args = [a for key, c in self.confs.items() for a in ("--conf", f"{key}={c.path}")]
        try:
            self.proc = subprocess.run([sys.executable, "-m", "rtc.ops.reproduce", "--quick", "--out", str(self.out),
                                        *args], capture_output=True, text=True, timeout=1500, cwd=str(REPO))
        finally:  # a reproduce killed mid-run leaves its loop: stop every one (nothing is left when it ran to the end)
            for c in self.confs.values():
                runctl.stop(c, quiet=True)

    def log(self) -> str:
        return self.proc.stdout[-4000:] + self.proc.stderr[-2000:]

    def result(self, key: str, name: str) -> dict:
        """The result.json that experiment ``name`` wrote on the loop of conf ``key``."""
        f = Path(self.confs[key].loop.run_dir) / "exp" / name / "result.json"
        assert f.exists(), f"reproduce wrote no {f}:\n{self.log()}"
        return json.loads(f.read_text())


@pytest.fixture(scope="session")
def reproduced(tmp_path_factory):
    return Reproduced(tmp_path_factory.mktemp("reproduce"))
