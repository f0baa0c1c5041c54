"""The telemetry fields each process publishes, read from the process modules' own declarations.

A field is a status-block number every process has (`STATUS_FIELDS`) or one of the process's
extras, declared once in ``processes/NAME.py`` (``EXTRAS = (...)``, ``EXTRA = (...)`` or the
``extra=(...)`` of its `RTProcess`). They are read from the module's source (its syntax tree,
without importing it: a conf loads without numba), so an alarm rule naming a field that no
process publishes is refused when the conf loads.
"""

from __future__ import annotations

import ast
import functools
import importlib
from pathlib import Path

__all__ = ["STATUS_FIELDS", "process_fields"]

STATUS_FIELDS = ("loop_count", "missed_frames", "heartbeat_age_s", "rate_hz", "iter_us_median", "iter_us_p99",
                 "iter_us_max", "alive")
_PROCESSES = Path(__file__).resolve().parents[2] / "processes"


def _imports(tree: ast.Module) -> dict[str, str]:
    return {a.asname or a.name: node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
            for a in node.names if node.module}


def _strings(node: ast.AST, imports: dict[str, str]) -> list[str]:
    out: list[str] = []
    for el in getattr(node, "elts", ()):
        if isinstance(el, ast.Constant) and isinstance(el.value, str):
            out.append(el.value)
        elif isinstance(el, ast.Starred) and isinstance(el.value, ast.Attribute) and isinstance(el.value.value, ast.Name):
            name = el.value.value.id
            module = imports.get(name)
            if module:  # ``*Flight.EXTRA``, ``*keeper.EXTRA``: the tuple another module declares
                try:
                    holder = importlib.import_module(f"{module}.{name}")
                except ImportError:
                    holder = getattr(importlib.import_module(module), name)
                out.extend(getattr(holder, el.value.attr))
    return out


def _declared(path: Path) -> tuple[str, ...]:
    tree = ast.parse(path.read_text())
    imports = _imports(tree)
    extras: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id in ("EXTRAS", "EXTRA", "_EXTRA")
                                                for t in node.targets):
            extras += _strings(node.value, imports)
        elif isinstance(node, ast.Call) and getattr(node.func, "id", "") == "RTProcess":
            for kw in node.keywords:
                if kw.arg == "extra":
                    extras += _strings(kw.value, imports)
    return STATUS_FIELDS + tuple(dict.fromkeys(extras))


@functools.cache
def process_fields() -> dict[str, tuple[str, ...]]:
    """``{process: its telemetry fields}`` for every module of ``processes/`` (the gateway's from
    `rtc.gateway.server`, whose status block it is)."""
    out = {p.stem: _declared(p) for p in sorted(_PROCESSES.glob("*.py")) if not p.name.startswith("_")}
    out["gateway"] = _declared(_PROCESSES.parent / "rtc" / "gateway" / "server.py")
    return out
