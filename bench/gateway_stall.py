"""Counting what a client receives of the batch streams, and the same gateway stall for every stream.

`Tally` decodes every stream message a client's subscribers got and counts, per stream, frames,
gaps reported by the messages, and counters missing between the first and the last frame
received (the two agree when the gateway is honest). `stall` stops the gateway (SIGSTOP) for a
while, resumes it and tallies what arrived around it: a stream whose history covers the stall
loses nothing, one without a history loses the whole stall (less the frame it finds on waking).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from rtc.gateway.client import Client

__all__ = ["Tally", "stall"]


class Tally:
    """Per-stream counts of the messages received by `subs` ({name: FIFO subscriber})."""

    def __init__(self, client: Client, subs: dict):
        self.client = client
        self.subs = subs
        self.heads: dict[str, list[dict]] = {name: [] for name in subs}

    def discard(self) -> None:
        """Forget what arrived so far."""
        self.collect(0.0)
        self.heads = {name: [] for name in self.subs}

    def collect(self, seconds: float) -> None:
        """Take every message for `seconds` (at least once)."""
        deadline = time.monotonic() + seconds
        while True:
            got = False
            for name, sub in self.subs.items():
                while (s := sub.try_recv()) is not None:
                    self.heads[name].append(self.client.decode_stream(s)[0])
                    got = True
            if time.monotonic() >= deadline:
                return
            if not got:
                time.sleep(0.005)

    def counts(self) -> dict:
        """{name: messages, frames, gaps (sum of the messages' gap), missing (counters not received)}."""
        out = {}
        for name, heads in self.heads.items():
            if not heads:
                out[name] = {"messages": 0, "frames": 0, "gaps": 0, "missing": 0}
                continue
            cnt = np.concatenate([h["first_cnt"] + np.arange(h["count"]) for h in heads])
            out[name] = {"messages": len(heads), "frames": int(len(cnt)),
                         "gaps": int(sum(h["gap"] or 0 for h in heads[1:])),
                         "missing": int(cnt[-1] - cnt[0] + 1 - len(np.unique(cnt))),
                         "in_order": bool(np.all(np.diff(cnt) > 0))}
        return out


def stall(tally: Tally, gateway_pid: int, stall_s: float, before_s: float = 0.5, after_s: float = 2.0) -> dict:
    """Stop the gateway for `stall_s`, resume it, and return the tally of messages around it."""
    tally.discard()
    tally.collect(before_s)
    os.kill(gateway_pid, signal.SIGSTOP)
    try:
        time.sleep(stall_s)
    finally:
        os.kill(gateway_pid, signal.SIGCONT)
    tally.collect(after_s)
    return {"stall_s": stall_s, "streams": tally.counts()}
