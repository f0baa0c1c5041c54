"""Process deaths, stops and restarts, seen by the gateway in its scan of the status blocks."""

from __future__ import annotations

__all__ = ["Lifecycle"]


class Lifecycle:
    """Compare each scan with the last: a new pid for a known process is a restart; a process no
    longer alive is a stop (its state says stopped) or a death."""

    def __init__(self):
        self.pids: dict[str, int] = {}
        self.gone: set[str] = set()

    def update(self, snaps: list[tuple[str, dict]]) -> list[dict]:
        """Events (kind, proc, text, pid) since the last scan."""
        out = []
        for proc, snap in snaps:
            pid, alive = int(snap.get("pid") or 0), bool(snap.get("alive"))
            if alive and proc in self.pids and pid != self.pids[proc]:
                out.append({"kind": "restart", "proc": proc, "text": f"pid {self.pids[proc]} -> {pid}", "pid": pid})
            if alive:
                self.pids[proc] = pid
                self.gone.discard(proc)
            elif proc in self.pids and proc not in self.gone:
                self.gone.add(proc)
                stopped = snap.get("state") == "stopped"
                out.append({"kind": "stop" if stopped else "death", "proc": proc, "pid": pid,
                            "text": f"pid {pid} {'stopped' if stopped else 'died'} ({snap.get('reason') or snap.get('state')})"})
        seen = {proc for proc, _ in snaps}
        for proc in [p for p in self.pids if p not in seen and p not in self.gone]:  # its block removed: a clean stop
            self.gone.add(proc)
            out.append({"kind": "stop", "proc": proc, "pid": self.pids[proc], "text": f"pid {self.pids[proc]} stopped"})
        return out
