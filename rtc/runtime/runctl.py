"""Start, stop and report the processes of a loop (behind scripts/start.sh, stop.sh, status.sh).

Each process runs as ``python -m processes.NAME --conf FILE`` in its own session, with its pid in
``{run_dir}/pids/NAME.pid`` and its output in ``{run_dir}/logs/NAME.out``. `stop` leaves nothing
behind: no process, no stream segment, no semaphore, no parameter or status block of the loop.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.params import StatusBlock, list_processes, remove_blocks
from rtc.runtime import owner, standby
from streams.liveness import pid_alive

__all__ = ["LOOP_PROCS", "RT_PROCS", "start", "stop", "restart", "prepare", "status_rows", "main", "loop_streams",
           "loop_pids"]

# Start order: each process finds the streams it reads already there, or waits for them.
LOOP_PROCS = ("dmcomb", "camsim", "wfsproc", "mvm", "ctrl", "gateway")
HELPER_PROCS = ("disturb", "psfcam", "logger", "supervise", "aores")
RT_PROCS = ("dmcomb", "camsim", "wfsproc", "mvm", "ctrl")
READY_STATES = ("running", "open", "held")  # held: ctrl is up, waiting for the DM (dmcomb)
_POLL = 0.01  # s between two looks at a starting process's status
ISIO_WAIT = "for ImageStreamIO stream"  # a process waiting for a camera driver's stream is up (rtc/edges.py)


def _pid_dir(conf) -> Path:
    return Path(conf.loop.run_dir) / "pids"


def loop_procs(conf) -> tuple[str, ...]:
    """The processes a start of the whole loop runs: `LOOP_PROCS` (no camsim with a camera driver, replay
    instead with a replay: `rtc.edges`), and the supervisor if the conf asks."""
    from rtc import edges

    procs = tuple(p for p in LOOP_PROCS if p != "camsim" or edges.runs_camsim(conf))
    if conf.camera.source == "replay":
        procs += ("replay",)
    return (*procs, "supervise") if conf.loop.supervise or conf.loop.standby else procs


_held: dict[str, tuple[int, int]] = {}  # lock file -> (fd, depth): re-entrant within a process


def loop_lock(conf, abort=None):
    """Hold the loop's start/stop lock (``{run_dir}/pids/.lock``): one start, stop or restart at a time.

    A restart by hand and one by the supervisor then never run together. Re-entrant in one
    process. ``abort``, if given, is polled while waiting; when it returns True, RTCError.
    """
    return _file_lock(_pid_dir(conf) / ".lock", f"loop {conf.loop.name}", abort)


@contextlib.contextmanager
def _file_lock(file: Path, what: str, abort=None):
    """Hold an exclusive flock on ``file`` (made if missing), re-entrant in one process (`loop_lock`)."""
    path = str(file)
    if path in _held:
        fd, depth = _held[path]
        _held[path] = (fd, depth + 1)
        try:
            yield
        finally:
            _held[path] = (fd, _held[path][1] - 1)
        return
    file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (fcntl.LOCK_NB if abort else 0))
                break
            except BlockingIOError:
                if abort():
                    raise RTCError(f"gave up waiting for the lock of {what} ({path})") from None
                time.sleep(_POLL)
        _held[path] = (fd, 1)
        try:
            yield
        finally:
            del _held[path]
    finally:
        os.close(fd)  # releases the lock


def cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def loop_pids(conf) -> dict[str, int]:
    """Live processes of this loop, found in /proc by their command line (``-m processes.NAME --conf CONF``).

    A hot standby (``--standby``) is ``NAME.standby`` while it waits, and ``NAME`` once it took over
    (it owns NAME's status block).
    """
    found: dict[str, int] = {}
    conf_path = str(conf.path)
    for pid_s in os.listdir("/proc"):
        if not pid_s.isdigit():
            continue
        args = cmdline(int(pid_s))
        if "-m" in args and "--conf" in args:
            mod = args[args.index("-m") + 1] if args.index("-m") + 1 < len(args) else ""
            cpath = args[args.index("--conf") + 1] if args.index("--conf") + 1 < len(args) else ""
            if mod.startswith("processes.") and _same_file(cpath, conf_path) and pid_alive(int(pid_s)):
                proc, pid = mod.split(".", 1)[1], int(pid_s)
                if standby.STANDBY_FLAG in args and (standby.primary_of(conf.loop.name, proc) or (0,))[0] != pid:
                    proc += ".standby"
                found[proc] = pid
    return found


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def loop_streams(conf) -> list[str]:
    """Stream names that belong to this loop: ``{loop}_*`` and its DM's ``dm{NN}disp*``."""
    prefix = f"{conf.loop.name}_"
    dm = f"dm{conf.loop.dm_index:02d}disp"
    return [i.name for i in streams.list_streams() if i.name.startswith(prefix) or i.name.startswith(dm)]


def dm_users(conf) -> dict[str, int]:
    """Streams of this loop's DM whose writer is alive but not a process of this loop: outside tools'
    channels (a CACAO offset writer, a script's ``dm00disp05``), which `clean` leaves to their writer.

    They never block a start: which loop owns the DM is the loops' registration's (`rtc.runtime.owner`).
    """
    ours = set(loop_pids(conf).values())
    dm = f"dm{conf.loop.dm_index:02d}disp"
    return {i.name: i.writer_pid for i in streams.list_streams()
            if i.name.startswith(dm) and i.writer_alive and i.writer_pid not in ours and i.writer_pid != os.getpid()}


def clean(conf, quiet: bool = False) -> list[str]:
    """Remove every stream, semaphore and block of the loop and the stale pid files."""
    removed = []
    busy = dm_users(conf)
    for name in loop_streams(conf):
        if name in busy:  # an outside writer's live DM channel: not ours to remove
            continue
        try:
            streams.remove(name)
            removed.append(f"stream {name}")
        except streams.StreamError:
            pass
    for proc in list_processes(conf.loop.name):
        remove_blocks(conf.loop.name, proc)
        removed.append(f"blocks {conf.loop.name}.{proc}")
    pdir = _pid_dir(conf)
    if pdir.is_dir():
        for f in pdir.glob("*.pid"):
            f.unlink(missing_ok=True)
    from rtc import edges
    removed += [f"ImageStreamIO {p}" for p in edges.remove_created(conf)]  # never a stream it only opened
    removed += [f"semaphore {s}" for s in owner.reclaim_semaphores(owner.registered_pids(conf))]
    owner.unregister(conf)
    if removed and not quiet:
        print(f"removed what was left of loop {conf.loop.name}: " + ", ".join(removed))
    return removed


def ensure_model(conf) -> None:
    """Build the optical-model cache (and the band model's, for the band camera) if this conf has none
    (the camera never builds it).

    A cache file that is there is not read here (camsim and wfsproc read it, and say so if it is
    unreadable): a start costs a stat, not a load.
    """
    from rtc import optics
    from rtc.optics.cache import cache_path

    if not cache_path(conf).is_file():
        print("building the optical model for this conf (once; cached under cache_dir) ...", flush=True)
        optics.build_model(conf)
    if conf.optics.camera == "band":  # camsim's band camera renders from the band model's cache
        from rtc.optics import broadband

        if not broadband.band_path(conf).is_file():
            print("building the band model for this conf (once; cached under cache_dir) ...", flush=True)
            broadband.build_band(conf)


def _warm_stamp(conf) -> Path:
    """Stamp of a warm-up done for these kernel sources and this conf's kernel types."""
    import hashlib
    from importlib.metadata import version  # not `import numba`: a restart should not pay its import

    from rtc.runtime import kernelcache

    # numba keys a compiled function on its argument types (dtype, dimensions, layout), not on sizes
    key = [kernelcache.STAMP.read_text().strip() if kernelcache.STAMP.exists() else "", version("numba"),
           sys.version, conf.optics.detector.dtype]
    return kernelcache.STAMP.with_name("numba-warm-" + hashlib.sha256("/".join(key).encode()).hexdigest()[:16])


def prepare(conf, loop_running: bool = False) -> None:
    """What a start needs before spawning: the optical model, and every numba kernel compiled once.

    The kernels are loaded or compiled here only when the kernel sources or this conf's kernel
    types changed since the last warm-up (a stamp beside numba's cache says so): loading them
    all costs ~0.7 s that the processes spend again anyway. When the loop is already running
    (a restart, a helper added) its model exists: checking it would import the optics package
    (~0.3 s, scipy and numba), so it is not checked.
    """
    from rtc.runtime import kernelcache

    if not loop_running:
        ensure_model(conf)
    # one warm-up at a time on this checkout: two loops started together on a fresh clone would
    # each compile every kernel (a minute of CPU each); the second waits, then only loads them
    with _file_lock(kernelcache.STAMP.with_name("numba-warm.lock"), "the kernels' warm-up"):
        changed = kernelcache.ensure_fresh()
        stamp = _warm_stamp(conf)
        if changed or not stamp.exists():
            warm_kernels(conf)
            stamp.write_text(time.strftime("%Y-%m-%dT%H:%M:%S\n"))


def warm_kernels(conf) -> None:
    """Compile every numba kernel of the loop into numba's cache, one after the other.

    On a fresh clone six processes compiling at once on two cores take minutes to get ready;
    compiled once here (seconds when the cache is already there), each process only loads them.
    """
    from rtc.fast.warm import warm
    from rtc.runtime import kernelcache

    if kernelcache.ensure_fresh():
        print("kernel sources changed: numba's cache cleared, compiling (once) ...", flush=True)
    warm(conf)


def spawn(conf, proc: str, as_standby: bool = False) -> int:
    """Start one process in the background (or its hot standby, `rtc.runtime.standby`); return its pid."""
    if importlib.util.find_spec(f"processes.{proc}") is None:
        raise RTCError(f"no process module processes.{proc}")
    logdir = Path(conf.loop.run_dir) / "logs"
    logdir.mkdir(parents=True, exist_ok=True)
    _pid_dir(conf).mkdir(parents=True, exist_ok=True)
    out = open(logdir / (f"{proc}.standby.out" if as_standby else f"{proc}.out"), "ab")
    p = subprocess.Popen(
        [sys.executable, "-m", f"processes.{proc}", "--conf", str(conf.path),
         *((standby.STANDBY_FLAG,) if as_standby else ())],
        stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        start_new_session=True, cwd=str(config.PROJECT_ROOT),
    )
    out.close()
    standby.pid_file(conf, proc, as_standby).write_text(f"{p.pid}\n")
    return p.pid


def wait_ready(conf, procs: dict[str, int], timeout: float) -> None:
    """Wait until every process's status says running (or open), or fail naming the one that did not."""
    deadline = time.monotonic() + timeout
    pending = dict(procs)
    while pending:
        for proc, pid in list(pending.items()):
            if not pid_alive(pid):
                log = Path(conf.loop.run_dir) / "logs" / f"{proc}.out"
                tail = log.read_text(errors="replace").strip().splitlines()[-5:] if log.exists() else []
                raise RTCError(f"{proc} (pid {pid}) died while starting; last lines of {log}:\n  " + "\n  ".join(tail))
            try:
                snap = StatusBlock.open(conf.loop.name, proc).snapshot()
            except Exception:
                continue
            if snap["pid"] == pid and (snap["state"] in READY_STATES or (
                    snap["state"] == "waiting" and snap["reason"].startswith(ISIO_WAIT))):
                del pending[proc]
        if pending and time.monotonic() > deadline:
            raise RTCError(f"not ready after {timeout:.0f} s: {', '.join(pending)} (see {conf.loop.run_dir}/logs)")
        time.sleep(_POLL)


def start(conf, procs=None, timeout: float = 120.0) -> dict[str, int]:
    """Start the loop's processes (default `loop_procs`); refuse if any is already running; clean a crashed run first."""
    with loop_lock(conf):
        return _start(conf, loop_procs(conf) if procs is None else tuple(procs), timeout)


def _start(conf, procs, timeout: float) -> dict[str, int]:
    running = loop_pids(conf)
    clash = {p: pid for p, pid in running.items() if p in procs}
    if clash:
        raise RTCError(
            f"loop {conf.loop.name} is already running ({', '.join(f'{p} pid {pid}' for p, pid in clash.items())}); "
            f"stop it first with scripts/stop.sh {conf.path}"
        )
    owner.refuse_other_owner(conf)  # another live loop's DM; an outside writer of a channel never refuses
    if not running:
        clean(conf)
    prepare(conf, loop_running=bool(running))
    started = {}
    try:
        for proc in procs:
            started[proc] = spawn(conf, proc)
        owner.register(conf, started.values())
        wait_ready(conf, started, timeout)
    except BaseException:
        if running:  # processes added to a running loop: stop those, not the loop
            stop(conf, list(started), quiet=True)
        else:
            stop(conf, quiet=True)
        raise
    return started


def restart(conf, procs, timeout: float = 120.0) -> tuple[list[str], dict[str, int]]:
    """Stop these processes of a running loop if they run (a crashed one is just cleaned), start them again.

    Returns (the processes that were running and were stopped, {proc: new pid}).
    """
    procs = tuple(procs)
    unknown = [p for p in procs if importlib.util.find_spec(f"processes.{p}") is None]
    if unknown:
        raise RTCError(f"no process module processes.{unknown[0]}")
    with loop_lock(conf):
        stopped = stop(conf, procs, quiet=True)
        for proc in procs:  # a crashed process leaves its blocks; its successor takes up the parameters
            (_pid_dir(conf) / f"{proc}.pid").unlink(missing_ok=True)
        return stopped, start(conf, procs, timeout)


def stop(conf, procs=None, quiet: bool = False, grace: float = 5.0) -> list[str]:
    """Stop the loop's processes (SIGTERM, then SIGKILL after `grace` s) and clean up after them."""
    with loop_lock(conf):
        return _stop(conf, procs, grace)


def _stop(conf, procs, grace: float) -> list[str]:
    running = loop_pids(conf)
    if procs is not None:
        running = {p: pid for p, pid in running.items() if p in procs or p.removesuffix(".standby") in procs}
    standbys = {p: pid for p, pid in running.items() if p.endswith(".standby")}
    if standbys:  # first: a standby must not take over from a process stopped on purpose
        _terminate(standbys, grace)
    running = {p: pid for p, pid in running.items() if p not in standbys}
    _terminate(running, grace)
    if procs is None:
        clean(conf, quiet=True)
    else:
        for proc in running:
            remove_blocks(conf.loop.name, proc)
            (_pid_dir(conf) / f"{proc}.pid").unlink(missing_ok=True)
    for proc in standbys:
        (_pid_dir(conf) / f"{proc}.pid").unlink(missing_ok=True)
    return list(running)


def _terminate(running: dict[str, int], grace: float) -> None:
    """SIGTERM these processes, SIGKILL those still alive after ``grace`` s; return once all are gone."""
    for pid in running.values():
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace
    while any(pid_alive(pid) for pid in running.values()) and time.monotonic() < deadline:
        time.sleep(_POLL)
    for proc, pid in running.items():
        if pid_alive(pid):
            print(f"{proc} (pid {pid}) ignored SIGTERM for {grace:.0f} s: killing it", file=sys.stderr)
            os.kill(pid, signal.SIGKILL)
    while any(pid_alive(pid) for pid in running.values()):
        time.sleep(_POLL)


def left_behind(conf, pids=()) -> list[str]:
    """What of the loop is still there after a stop: streams (not an outside writer's live DM channel),
    blocks, processes, its DM registration, and reader semaphores of the dead processes among ``pids``
    (`owner.registered_pids`, taken before the stop)."""
    kept = dm_users(conf)
    left = [f"stream {n}" for n in loop_streams(conf) if n not in kept]
    left += [f"blocks {conf.loop.name}.{p}" for p in list_processes(conf.loop.name)]
    left += [f"process {p} pid {pid}" for p, pid in loop_pids(conf).items()]
    left += [f"semaphore {s}" for s in owner.dead_pid_semaphores(pids)]
    reg = owner.read(conf.loop.dm_index)
    if reg is not None and owner.is_ours(conf, reg):
        left.append(f"registration {owner.registration_path(conf.loop.dm_index)}")
    return left


def status_rows(conf) -> list[dict]:
    """One row per known process of the loop, from its status block."""
    rows = []
    pids = loop_pids(conf)
    names = list(dict.fromkeys([*LOOP_PROCS, *HELPER_PROCS, *list_processes(conf.loop.name)]))
    for proc in names:
        try:
            snap = StatusBlock.open(conf.loop.name, proc).snapshot()
        except Exception:
            if proc in pids:
                rows.append({"proc": proc, "pid": pids[proc], "alive": True, "state": "no status"})
            continue
        snap["proc"] = proc
        rows.append(snap)
    return rows


def status_title(conf) -> str:
    """The status table's title line: the loop, its conf and the time."""
    return f"loop {conf.loop.name} ({conf.path})  {time.strftime('%H:%M:%S')}"


# ---------------------------------------------------------------------------- command line
def _cmd_start(conf, args) -> int:
    procs = tuple(args.procs) if args.procs else loop_procs(conf)
    t0 = time.monotonic()
    pids = start(conf, procs)
    print(f"loop {conf.loop.name} running ({time.monotonic() - t0:.1f} s): "
          + ", ".join(f"{p} {pid}" for p, pid in pids.items()))
    print(f"logs in {conf.loop.run_dir}/logs; status: scripts/status.sh; stop: scripts/stop.sh")
    return 0


def _cmd_stop(conf, args) -> int:
    pids = owner.registered_pids(conf)
    stopped = stop(conf, tuple(args.procs) if args.procs else None)
    if args.procs:
        rest = [p for p in args.procs if p not in stopped]
        print(f"loop {conf.loop.name}: " + "; ".join(
            ([f"stopped {', '.join(stopped)}"] if stopped else []) + ([f"{', '.join(rest)} not running"] if rest else [])))
        return 0
    left = left_behind(conf, pids)
    kept = dm_users(conf)
    if left:
        print(f"loop {conf.loop.name}: {'stopped ' + ', '.join(stopped) if stopped else 'not running'}; "
              f"left behind: {', '.join(left)}", file=sys.stderr)
        return 1
    print(f"loop {conf.loop.name}" + (f": stopped {', '.join(stopped)}; no segment or semaphore left (checked)"
                                       if stopped else " is not running (nothing to stop)")
          + "".join(f"; {n} kept: its writer pid {pid} is not of the loop" for n, pid in kept.items()))
    return 0


def _cmd_restart(conf, args) -> int:
    if not args.procs:
        raise RTCError("restart needs the processes to restart, e.g. scripts/restart.sh mvm")
    t0 = time.monotonic()
    stopped, pids = restart(conf, tuple(args.procs))
    crashed = [p for p in args.procs if p not in stopped]
    print(f"loop {conf.loop.name}: restarted " + ", ".join(f"{p} (pid {pid})" for p, pid in pids.items())
          + (f"; {', '.join(crashed)} had died, " if crashed else "; ")
          + f"running after {time.monotonic() - t0:.1f} s")
    return 0


def _cmd_status(conf, args) -> int:
    from rtc.ops.statusview import print_status, records_from_rows

    rows = status_rows(conf)
    print_status(records_from_rows(rows), as_json=args.json, title=status_title(conf), json_value=rows)
    return 0 if rows else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtc.runtime.runctl", description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=("start", "stop", "restart", "status", "clean"))
    ap.add_argument("procs", nargs="*", help="only these processes (default: the whole loop)")
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_intermixed_args(argv)
    try:
        conf = config.load(args.conf)
        if args.command == "clean":
            clean(conf)
            return 0
        return {"start": _cmd_start, "stop": _cmd_stop, "restart": _cmd_restart,
                "status": _cmd_status}[args.command](conf, args)
    except RTCError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
