"""supervise: restarts a dead real-time process of the loop by itself (conf ``loop.supervise: true``).

A process that crashed (killed, or died of an error) leaves its status block behind with a dead
owner; a process stopped on purpose (``scripts/stop.sh``, a restart by hand) removes it. So the
supervisor looks, every ``period_ms``, at the owner of each RT process's status block, and
restarts (``rtc.runtime.runctl.restart``) one whose owner is dead: the replacement takes up the
parameters of its predecessor. Meanwhile the loop holds the DM: ctrl holds its command when
dmcomb stops, dmcomb keeps the last sum when ctrl stops, and the others wait for their input.
Each restart is logged (``{run_dir}/logs/supervise.log``) and counted in the status
(``restarts``, and one ``restarts_PROC`` per process). A restart that fails is retried after
``backoff_s``. The supervisor runs time-shared, never at real-time priority (what it spawns
inherits its policy until the replacement takes its own).
"""

from __future__ import annotations

import time

from rtc.errors import RTCError
from rtc.params import Param
from rtc.params import segment as seg
from rtc.runtime import runctl
from rtc.runtime.proc import RTProcess, run_main

SUPERVISED = runctl.RT_PROCS

PARAMS = (
    Param("on", True, doc="restart dead RT processes (false: only watch)"),
    Param("period_ms", 20.0, min=5.0, max=5000.0, unit="ms", doc="how often the processes are looked at"),
    Param("backoff_s", 5.0, min=0.5, max=600.0, unit="s", doc="wait before retrying a restart that failed"),
)
EXTRA = ("restarts", "failed_restarts", "last_restart_s", *(f"restarts_{p}" for p in SUPERVISED))


def crashed(loop: str, proc: str) -> int:
    """The pid of ``proc``'s dead owner if its status block is still there (a crash), else 0."""
    owner = seg.read_owner(seg.block_path(loop, proc, "status"))
    if owner is None:  # no block: never started, or stopped on purpose
        return 0
    _magic, _fmt, pid, ticks = owner
    return 0 if seg.pid_alive(pid, ticks) else pid


def main(argv=None) -> int:
    rt = RTProcess("supervise", PARAMS, argv, extra=EXTRA, description=__doc__.splitlines()[0])
    conf = rt.conf
    for name in EXTRA:
        rt.status.set_extra(name, 0.0)
    counts = {p: 0 for p in SUPERVISED}
    failed = 0
    retry_at = {p: 0.0 for p in SUPERVISED}
    # not rt.running_now(): no real-time priority, pinning or memory lock (the spawned replacements
    # would inherit the first two until they take their own)
    rt.status.set_state("running", f"watching {', '.join(SUPERVISED)}")
    p = rt.params.values()
    version = rt.params.version
    while rt.alive:
        if rt.params.version != version:
            version = rt.params.version
            p = rt.params.values()
        rt.status.heartbeat()
        time.sleep(p.period_ms / 1e3)
        if not p.on:
            continue
        for proc in SUPERVISED:
            dead = crashed(rt.loop, proc)
            if not dead or time.monotonic() < retry_at[proc] or not rt.alive:
                continue
            t0 = time.monotonic()
            rt.log.warning("%s (pid %d) died: restarting it", proc, dead)
            rt.status.set_state("running", f"restarting {proc} (pid {dead} died)")
            try:
                with runctl.loop_lock(conf, abort=lambda: not rt.alive):
                    if crashed(rt.loop, proc) != dead:  # restarted or stopped by hand meanwhile
                        continue
                    _, pids = runctl.restart(conf, (proc,), timeout=60.0)
            except RTCError as exc:
                if not rt.alive:
                    break
                failed += 1
                retry_at[proc] = time.monotonic() + p.backoff_s
                rt.status.set_extra("failed_restarts", failed)
                rt.log.error("restart of %s failed (%s); retrying in %.0f s", proc, exc, p.backoff_s)
                rt.status.set_state("running", f"restart of {proc} failed; retrying in {p.backoff_s:.0f} s")
                continue
            took = time.monotonic() - t0
            counts[proc] += 1
            total = sum(counts.values())
            rt.status.set_extra(f"restarts_{proc}", counts[proc])
            rt.status.set_extra("restarts", total)
            rt.status.set_extra("last_restart_s", took)
            rt.log.warning("restarted %s (pid %d) in %.2f s; %d restarts so far", proc, pids[proc], took, total)
            rt.status.set_state("running", f"restarted {proc} at {time.strftime('%H:%M:%S')} "
                                           f"in {took:.1f} s; {total} restarts")
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "supervise"))
