"""Alarm rules: declared in the conf, checked when it loads, raised by the gateway, and for
``open_loop`` acted on by ctrl inside its compiled guard, on the frame.

A rule (conf ``alarms``, a list)::

    - {name: dm_peak, when: "ctrl.dm_peak_frac > 0.98", for_s: 0.05, priority: 1, action: open_loop}
    - {name: residual, when: "mvm.residual_rms > 0.5", for_s: 2.0, priority: 3, action: warn}
    - {name: silent, when: "*.heartbeat_age_s > 1.0", for_s: 0.0, priority: 2, action: warn}
    - {name: camera_rate, when: "camsim.rate_hz off 5% of loop.rate_hz", for_s: 1.0, priority: 2, action: warn}

``when`` is ``PROC.FIELD OP NUMBER`` (OP one of ``> >= < <=``) or ``PROC.FIELD off P% of NUMBER``
(true when the value is more than P % from NUMBER, which may be ``loop.rate_hz``); PROC is a process of ``processes/`` or ``*``
(each process that publishes FIELD), FIELD a field it publishes (`rtc.telemetry.fields`). The
condition must hold for ``for_s`` s (0: at once). Priority 1 is the most urgent.

``warn`` rules are evaluated by the gateway on each telemetry record (`AlarmEngine`, at
``zenoh.telemetry_hz``). An ``open_loop`` rule is ``ctrl.dm_peak_frac > F`` (or ``>=``): ctrl
compares the peak of its loop-channel map over the stroke with F on every frame and opens the
loop once it has held for ``ceil(for_s * loop.rate_hz)`` frames in a row (`interlock`); the
gateway raises the alarm when ctrl's ``interlock_trips`` grows. An alarm stays active until its
condition is false again and an operator acknowledged it (``rtc ack NAME``).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass

__all__ = ["Rule", "parse_rules", "AlarmEngine", "interlock", "RuleError", "ACTIONS", "PRIORITIES"]

ACTIONS = ("warn", "open_loop")
PRIORITIES = (1, 5)
INTERLOCK_FIELD = "ctrl.dm_peak_frac"
_WHEN = re.compile(r"\s*(?P<proc>\*|[a-z][a-z0-9_]*)\.(?P<field>[a-z][a-z0-9_]*)\s*"
                   r"(?:(?P<op>>=|<=|>|<)\s*(?P<value>[-+0-9.eE]+)|off\s+(?P<pct>[0-9.]+)\s*%\s+of\s+(?P<ref>[-+0-9.eE]+|loop\.rate_hz))\s*")
_KEYS = ("name", "when", "for_s", "priority", "action", "doc")


class RuleError(ValueError):
    """A bad rule; the message names the key (``alarms[i].KEY``), the value and what is allowed."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class Rule:
    name: str
    proc: str          # a process, or "*"
    field: str
    op: str            # > >= < <= or "off"
    value: float       # the threshold, or the reference of "off"
    pct: float         # "off": percent
    for_s: float
    priority: int
    action: str
    doc: str = ""
    when: str = ""

    def to_dict(self) -> dict:
        """The rule as the conf writes it."""
        return {"name": self.name, "when": self.when, "for_s": self.for_s, "priority": self.priority,
                "action": self.action, **({"doc": self.doc} if self.doc else {})}

    def true(self, x: float) -> bool:
        if self.op == "off":
            return abs(x - self.value) > self.pct / 100.0 * abs(self.value)
        return {">": x > self.value, ">=": x >= self.value, "<": x < self.value, "<=": x <= self.value}[self.op]


def _number(text: str, key: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise RuleError(key, f"{key}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise RuleError(key, f"{key}: {what} {text!r} is not finite")
    return v


def _parse_when(text, at: str, fields) -> tuple:
    from rtc.telemetry.fields import STATUS_FIELDS, process_names

    key = f"{at}.when"
    m = _WHEN.fullmatch(text) if isinstance(text, str) else None
    if m is None:
        raise RuleError(key, f"{key} = {text!r}: expected 'PROC.FIELD OP NUMBER' (OP one of > >= < <=) or "
                             "'PROC.FIELD off P% of NUMBER', e.g. 'mvm.residual_rms > 0.5'")
    proc, field = m["proc"], m["field"]
    names = process_names()
    if proc != "*" and proc not in names:
        raise RuleError(key, f"{key} = {text!r}: no process {proc!r}; processes: {', '.join(names)}, or *")
    if field in STATUS_FIELDS:  # every process has them: no module need be read
        have: tuple | list = STATUS_FIELDS
    else:
        have = fields(proc) if proc != "*" else sorted({f for p in names for f in fields(p)})
    if field not in have:
        raise RuleError(key, f"{key} = {text!r}: {proc} publishes no field {field!r}; its fields: {', '.join(have)}")
    if m["op"]:
        return proc, field, m["op"], _number(m["value"], key, "threshold"), 0.0
    ref = math.nan if m["ref"] == "loop.rate_hz" else _number(m["ref"], key, "reference")  # the conf's, when it is built
    return proc, field, "off", ref, _number(m["pct"], key, "percent")


def parse_rules(items, fields=None) -> tuple[Rule, ...]:
    """Check the conf's ``alarms`` list; the rules, or a `RuleError` naming the first bad key.
    `fields(proc)` gives a process's telemetry fields (default `rtc.telemetry.fields.fields_of`)."""
    if fields is None:
        from rtc.telemetry.fields import fields_of as fields
    if not isinstance(items, list):
        raise RuleError("alarms", f"alarms = {items!r}: expected a list of rules {{name, when, for_s, priority, action}}")
    out, names = [], set()
    for i, item in enumerate(items):
        at = f"alarms[{i}]"
        if not isinstance(item, dict):
            raise RuleError(at, f"{at} = {item!r}: expected a mapping {{name, when, for_s, priority, action}}")
        extra = sorted(set(item) - set(_KEYS))
        if extra:
            raise RuleError(f"{at}.{extra[0]}", f"{at} has unknown key '{extra[0]}'; allowed {', '.join(_KEYS)}")
        missing = [k for k in _KEYS[:-1] if k not in item]
        if missing:
            raise RuleError(at, f"{at} lacks '{missing[0]}' (a rule has {', '.join(_KEYS[:-1])}, and may have doc)")
        name = item["name"]
        if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,39}", name) or name in names:
            raise RuleError(f"{at}.name", f"{at}.name = {name!r}: expected a new lower-case name ([a-z][a-z0-9_]*)")
        names.add(name)
        proc, field, op, value, pct = _parse_when(item["when"], at, fields)
        d = item["for_s"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not (0.0 <= d <= 86400.0):
            raise RuleError(f"{at}.for_s", f"{at}.for_s = {d!r}: a duration in s, 0 <= for_s <= 86400")
        pr = item["priority"]
        if isinstance(pr, bool) or not isinstance(pr, int) or not PRIORITIES[0] <= pr <= PRIORITIES[1]:
            raise RuleError(f"{at}.priority", f"{at}.priority = {pr!r}: an integer {PRIORITIES[0]} (most urgent) "
                                              f"to {PRIORITIES[1]}")
        action = item["action"]
        if action not in ACTIONS:
            raise RuleError(f"{at}.action", f"{at}.action = {action!r}: one of {', '.join(ACTIONS)}")
        if action == "open_loop" and (f"{proc}.{field}" != INTERLOCK_FIELD or op not in (">", ">=")):
            raise RuleError(f"{at}.when", f"{at}.when = {item['when']!r}: an open_loop rule acts in ctrl's compiled "
                                          f"guard, which watches '{INTERLOCK_FIELD} > F'; other conditions can warn")
        out.append(Rule(name, proc, field, op, value, pct, float(d), pr, action, str(item.get("doc", "")),
                        item["when"]))
    if sum(r.action == "open_loop" for r in out) > 1:
        raise RuleError("alarms", "alarms: at most one open_loop rule (ctrl's interlock has one threshold)")
    return tuple(out)


def interlock(rules, rate_hz: float) -> tuple[float, int]:
    """(peak fraction of the stroke, frames) of the open_loop rule; (0, 0): none (ctrl's interlock off)."""
    for r in rules:
        if r.action == "open_loop":
            return r.value, max(1, math.ceil(r.for_s * rate_hz))
    return 0.0, 0


class AlarmEngine:
    """The gateway's evaluation of the rules on each telemetry tick (see the module doc)."""

    def __init__(self, conf):
        self.rules = tuple(dataclasses.replace(r, value=conf.loop.rate_hz) if math.isnan(r.value) else r
                           for r in conf.alarms)  # 'off P% of loop.rate_hz
        self.since: dict[tuple[str, str], float] = {}   # (rule, proc) -> time the condition became true
        self.active: dict[tuple[str, str], dict] = {}   # (rule, proc) -> the alarm
        self.trips: dict[str, float] = {}               # ctrl's interlock_trips last seen
        self.raised = 0

    def _value(self, msg: dict, field: str):
        v = msg.get(field, (msg.get("extra") or {}).get(field))
        if isinstance(v, bool):
            return float(v)
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    def _raise(self, r: Rule, proc: str, t: float, value: float, text: str) -> dict:
        self.raised += 1
        a = {"state": "raised", "alarm": r.name, "proc": proc, "priority": r.priority, "action": r.action,
             "value": value, "when": r.when, "since": t, "acked": False, "text": text}
        self.active[(r.name, proc)] = a
        return a

    def update(self, messages: list[dict], t: float) -> list[dict]:
        """Alarms raised and cleared by these telemetry records (each a dict with ``state``)."""
        out = []
        for msg in messages:
            proc = msg.get("proc", "")
            for r in self.rules:
                if r.proc not in ("*", proc):
                    continue
                if r.action == "open_loop":
                    out += self._interlock(r, proc, msg, t)
                    continue
                x = self._value(msg, r.field)
                if x is None:
                    continue
                key = (r.name, proc)
                if r.true(x):
                    t0 = self.since.setdefault(key, t)
                    if t - t0 >= r.for_s and key not in self.active:
                        out.append(self._raise(r, proc, t, x, f"{r.name}: {proc}.{r.field} = {x:.4g} ({r.when} "
                                                              f"for {r.for_s:g} s)"))
                else:
                    self.since.pop(key, None)
                    a = self.active.get(key)
                    if a is not None and a["state"] == "raised":
                        a["state"] = "cleared"
                        if a["acked"]:
                            del self.active[key]
        return out

    def _interlock(self, r: Rule, proc: str, msg: dict, t: float) -> list[dict]:
        n = self._value(msg, "interlock_trips")
        if n is None:
            return []
        last, self.trips[proc] = self.trips.get(proc), n
        if last is None or n <= last:
            return []
        peak = self._value(msg, "dm_peak_frac") or 0.0
        return [self._raise(r, proc, t, peak, f"{r.name}: ctrl opened the loop ({r.when} for {r.for_s:g} s)")]

    def ack(self, name: str, login: str) -> bool:
        """An operator acknowledged alarm `name`: a cleared one goes, a raised one stays, acked."""
        hit = False
        for key in [k for k in self.active if k[0] == name]:
            a = self.active[key]
            a["acked"], a["acked_by"] = True, login
            hit = True
            if a["state"] == "cleared" or a["action"] == "open_loop":
                del self.active[key]
        return hit

    def listing(self) -> list[dict]:
        """Active alarms, the most urgent first, then the oldest."""
        return sorted(self.active.values(), key=lambda a: (a["priority"], a["since"]))
