"""supervise: keeps the loop's real-time processes alive (conf ``loop.supervise`` or ``loop.standby``).

A process that crashed (killed, or died of an error) leaves its status block behind with a dead
owner; a process stopped on purpose (``scripts/stop.sh``, a restart by hand) removes it. So the
supervisor looks, every ``period_ms``, at the owner of each RT process's status block.

With ``loop.standby: true`` a hot standby waits beside each RT process (`rtc.runtime.standby`) and
takes over by itself when it dies; the supervisor only starts the standbys, one at a time (each
loads its compiled loop: seconds of CPU), and a new one once a standby took over. A standby still
loading when its process dies is waited for (it is ahead of a restart, which would start from
nothing); a dead process whose ready standby does not take over within ``standby_grace_s`` is
restarted.

Without standbys (or past the grace), every process found dead in one look is restarted together
(`rtc.runtime.runctl.restart` spawns them all, then waits for all): five dead processes cost about
one restart's time, not five. The replacement takes up the parameters of its predecessor.
Meanwhile the loop holds the DM: ctrl holds its command when dmcomb stops, dmcomb keeps the last
sum when ctrl stops, and the others wait for their input. The reader semaphores of the dead
processes are unlinked (`rtc.runtime.owner.reclaim_semaphores`). Each restart and take-over is
logged (``{run_dir}/logs/supervise.log``) and counted in the status (``restarts``, one
``restarts_PROC`` per process, ``takeovers``, ``standbys_started``). A restart that fails is
retried after ``backoff_s``. The supervisor runs time-shared, never at real-time priority (what it
spawns inherits its policy until the replacement takes its own).
"""

from __future__ import annotations

import time

from rtc.errors import RTCError
from rtc.params import Param
from rtc.params import segment as seg
from rtc.runtime import owner, runctl, standby
from rtc.runtime.proc import RTProcess, run_main

SUPERVISED = runctl.RT_PROCS
HOUSEKEEP_S = 0.5  # s between two looks at the standbys (a scan of /proc)

PARAMS = (
    Param("on", True, doc="restart dead RT processes (false: only watch)"),
    Param("period_ms", 20.0, min=5.0, max=5000.0, unit="ms", doc="how often the processes are looked at"),
    Param("backoff_s", 5.0, min=0.5, max=600.0, unit="s", doc="wait before retrying a restart that failed"),
    Param("standby_grace_s", 3.0, min=0.1, max=60.0, unit="s",
          doc="a dead process whose standby has not taken over after this is restarted"),
)
EXTRA = ("restarts", "failed_restarts", "last_restart_s", "takeovers", "standbys_started",
         *(f"restarts_{p}" for p in SUPERVISED))


def crashed(loop: str, proc: str) -> int:
    """The pid of ``proc``'s dead owner if its status block is still there (a crash), else 0."""
    owner_ = seg.read_owner(seg.block_path(loop, proc, "status"))
    if owner_ is None:  # no block: never started, or stopped on purpose
        return 0
    _magic, _fmt, pid, ticks = owner_
    return 0 if seg.pid_alive(pid, ticks) else pid


class Supervisor:
    """What the supervisor counts and does: restarts, standbys, take-overs."""

    def __init__(self, rt):
        self.rt, self.conf = rt, rt.conf
        self.counts = {p: 0 for p in SUPERVISED}
        self.n = {"failed_restarts": 0, "takeovers": 0, "standbys_started": 0}
        self.retry_at = {p: 0.0 for p in SUPERVISED}
        self.dead_since: dict[tuple[str, int], float] = {}
        self.primary: dict[str, int] = {}  # the pid last seen owning each process's status block
        self.pids: dict[str, int] = {}  # runctl.loop_pids, refreshed every HOUSEKEEP_S
        for name in EXTRA:
            rt.status.set_extra(name, 0.0)

    def _count(self, key: str) -> None:
        self.n[key] += 1
        self.rt.status.set_extra(key, self.n[key])

    def look(self, p) -> None:
        """One look: restart what is dead and has no standby coming (all of it together)."""
        now = time.monotonic()
        dead = {proc: pid for proc in SUPERVISED if (pid := crashed(self.rt.loop, proc))}
        self.dead_since = {k: v for k, v in self.dead_since.items() if k[0] in dead and dead[k[0]] == k[1]}
        todo = []
        for proc, pid in dead.items():
            since = self.dead_since.setdefault((proc, pid), now)
            waiting = self.conf.loop.standby and f"{proc}.standby" in self.pids and (
                now - since < p.standby_grace_s or not standby.is_ready(self.conf, proc))  # loading: it is ahead
            if not waiting and now >= self.retry_at[proc]:
                todo.append(proc)
        if todo and self.rt.alive:
            self.restart(todo, dead, p)

    def restart(self, todo: list[str], dead: dict[str, int], p) -> None:
        rt = self.rt
        t0 = time.monotonic()
        rt.log.warning("%s died: restarting %s", ", ".join(f"{q} (pid {dead[q]})" for q in todo),
                       "them together" if len(todo) > 1 else "it")
        rt.status.set_state("running", f"restarting {', '.join(todo)}")
        try:
            with runctl.loop_lock(self.conf, abort=lambda: not rt.alive):
                todo = [q for q in todo if crashed(rt.loop, q) == dead[q]]  # not restarted by hand meanwhile
                if not todo:
                    return
                _, pids = runctl.restart(self.conf, tuple(todo), timeout=60.0)
        except RTCError as exc:
            if not rt.alive:
                return
            for q in todo:
                self.retry_at[q] = time.monotonic() + p.backoff_s
            self._count("failed_restarts")
            rt.log.error("restart of %s failed (%s); retrying in %.0f s", ", ".join(todo), exc, p.backoff_s)
            rt.status.set_state("running", f"restart of {', '.join(todo)} failed; retrying in {p.backoff_s:.0f} s")
            return
        owner.reclaim_semaphores([dead[q] for q in todo])
        took = time.monotonic() - t0
        for q in todo:
            self.counts[q] += 1
            rt.status.set_extra(f"restarts_{q}", self.counts[q])
        total = sum(self.counts.values())
        rt.status.set_extra("restarts", total)
        rt.status.set_extra("last_restart_s", took)
        rt.log.warning("restarted %s in %.2f s; %d restarts so far",
                       ", ".join(f"{q} (pid {pids[q]})" for q in todo), took, total)
        rt.status.set_state("running", f"restarted {', '.join(todo)} at {time.strftime('%H:%M:%S')} "
                                       f"in {took:.1f} s; {total} restarts")

    def housekeep(self) -> None:
        """Notice take-overs (and reclaim the dead primaries' semaphores); start a missing standby."""
        rt = self.rt
        self.pids = runctl.loop_pids(self.conf)
        for proc in SUPERVISED:
            pid = self.pids.get(proc)
            old = self.primary.get(proc)
            if pid and old and pid != old and not seg.pid_alive(old):
                owner.reclaim_semaphores([old])
                if standby.STANDBY_FLAG in runctl.cmdline(pid):  # its standby, not a restart
                    self._count("takeovers")
                    rt.log.warning("standby pid %d took over %s from pid %d", pid, proc, old)
            if pid:
                self.primary[proc] = pid
        if not self.conf.loop.standby or not all(standby.is_ready(self.conf, q) for q in SUPERVISED):
            return  # one standby loads at a time: each takes seconds of CPU
        for proc in SUPERVISED:
            if proc in self.pids and f"{proc}.standby" not in self.pids and not crashed(rt.loop, proc):
                try:
                    with runctl.loop_lock(self.conf, abort=lambda: not rt.alive):
                        new = runctl.spawn(self.conf, proc, as_standby=True)
                        owner.register(self.conf, [new])
                        self.pids[f"{proc}.standby"] = new  # a death from now on waits for it
                except RTCError:
                    return
                self._count("standbys_started")
                rt.log.info("started a standby of %s (pid %d)", proc, new)
                return


def main(argv=None) -> int:
    rt = RTProcess("supervise", PARAMS, argv, extra=EXTRA, description=__doc__.splitlines()[0])
    sup = Supervisor(rt)
    # not rt.running_now(): no real-time priority, pinning or memory lock (the spawned replacements
    # would inherit the first two until they take their own)
    rt.status.set_state("running", f"watching {', '.join(SUPERVISED)}"
                                   + ("; hot standbys" if rt.conf.loop.standby else ""))
    p = rt.params.values()
    version = rt.params.version
    next_housekeep = 0.0
    while rt.alive:
        rt.status.heartbeat()
        time.sleep(p.period_ms / 1e3)
        if rt.params.version != version:  # after the sleep: a look never acts on parameters older than it
            version = rt.params.version
            p = rt.params.values()
        if not p.on:
            continue
        sup.look(p)
        if time.monotonic() >= next_housekeep and rt.alive:
            sup.housekeep()
            next_housekeep = time.monotonic() + HOUSEKEEP_S
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "supervise"))
