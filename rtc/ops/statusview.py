"""The status table of a loop, as the terminal shows it (rich) or as JSON."""

from __future__ import annotations

import json

__all__ = ["print_status", "status_table"]


def _fmt(v, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def status_table(conf, rows: list[dict]):
    """A rich Table: one row per process (alive, state, rate, iteration time, missed, extras)."""
    from rich.table import Table

    t = Table(title=f"loop {conf.loop.name}  ({conf.path})")
    for col in ("process", "pid", "alive", "state", "rate Hz", "iter med us", "iter p99 us", "missed", "notes"):
        t.add_column(col, justify="right" if col not in ("process", "state", "notes") else "left")
    for r in rows:
        extra = r.get("extra", {}) or {}
        notes = []
        if "latency_us_median" in extra:
            notes.append(f"e2e {extra['latency_us_median']:.0f}/{extra.get('latency_us_p99', 0):.0f} us med/p99")
        if "residual_rms" in extra:
            notes.append(f"residual {extra['residual_rms']:.4f} rad")
        if "flux" in extra:
            notes.append(f"flux {extra['flux']:.3g}")
        if r.get("reason"):
            notes.append(r["reason"])
        alive = r.get("alive")
        t.add_row(
            r["proc"], str(r.get("pid", "-")),
            "[green]yes[/]" if alive else "[red]no[/]",
            str(r.get("state", "-")),
            _fmt(r.get("rate_hz")), _fmt(r.get("iter_us_median")), _fmt(r.get("iter_us_p99")),
            str(r.get("missed_frames", "-")), "; ".join(notes),
        )
    return t


def print_status(conf, rows: list[dict], as_json: bool = False) -> None:
    if as_json:
        print(json.dumps(rows, default=float, indent=1))
        return
    if not rows:
        print(f"loop {conf.loop.name} is not running")
        return
    from rich.console import Console

    Console().print(status_table(conf, rows))
