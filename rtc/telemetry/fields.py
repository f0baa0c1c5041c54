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
from pathlib import Path

__all__ = ["STATUS_FIELDS", "process_fields", "process_names", "fields_of"]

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
            module = imports.get(el.value.value.id)
            if module:  # ``*Flight.EXTRA``, ``*keeper.EXTRA``: the tuple another module declares
                out.extend(_elsewhere(module, el.value.value.id, el.value.attr))
    return out


def _assigned(body: list, attr: str) -> list[str]:
    for node in body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == attr for t in node.targets):
            return [e.value for e in getattr(node.value, "elts", ()) if isinstance(e, ast.Constant)]
    return []


def _elsewhere(module: str, name: str, attr: str) -> list[str]:
    """The string constants of ``name.attr`` in `module`'s source, ``name`` a class of it or a
    module under it (read, not imported: a conf loads without numpy)."""
    root = _PROCESSES.parent / module.replace(".", "/")
    sub = root / f"{name}.py"
    if sub.is_file():
        return _assigned(ast.parse(sub.read_text()).body, attr)
    src = root.with_suffix(".py") if root.with_suffix(".py").is_file() else root / "__init__.py"
    for node in ast.parse(src.read_text()).body:
        if isinstance(node, ast.ClassDef) and node.name == name:
            return _assigned(node.body, attr)
    return []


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


def process_names() -> tuple[str, ...]:
    """Every process of ``processes/`` and the gateway."""
    return tuple(sorted({p.stem for p in _PROCESSES.glob("*.py") if not p.name.startswith("_")} | {"gateway"}))


@functools.cache
def fields_of(proc: str) -> tuple[str, ...]:
    """The telemetry fields of one process (its module's source is parsed once per process)."""
    if proc == "gateway":  # the gateway's status block is rtc.gateway.server's
        return _declared(_PROCESSES.parent / "rtc" / "gateway" / "server.py")
    return _declared(_PROCESSES / f"{proc}.py")


def process_fields() -> dict[str, tuple[str, ...]]:
    """``{process: its telemetry fields}`` for every process."""
    return {p: fields_of(p) for p in process_names()}
