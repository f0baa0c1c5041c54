"""Keep numba's on-disk cache honest: clear it when the source of any kernel changes.

numba (0.5x-0.6x) keys a cached function on its own file's modification time and size only. A
compiled loop in ``rtc/fast/ctrl.py`` that calls ``rtc/fast/prims.py::write_frame`` keeps the
old ``write_frame`` inlined after ``prims.py`` changes, silently. `ensure_fresh` hashes every
source file that defines numba kernels, and every project module those import from (a layout
constant is folded into the compiled code too), and when the hash moved since the last call
removes the cached objects of all of them, so the next compile starts from the current sources.
``runctl.start`` calls it before compiling anything (``warm_kernels``), before any process runs.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

__all__ = ["kernel_sources", "ensure_fresh"]

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("rtc", "streams", "processes")
STAMP = ROOT / "rtc" / "__pycache__" / "numba-sources.sha256"


_PKGS = "|".join(PACKAGES)
_IMPORT = re.compile(rf"^\s*(?:from\s+({_PKGS})(?:\.[\w.]+)?\s+import\s+([\w, ]+)|import\s+((?:{_PKGS})[\w.]*))", re.M)


def _module_files(root: Path, dotted: str) -> list[Path]:
    """The file(s) of project module ``dotted`` (a package's ``__init__.py``), if they exist."""
    base = root.joinpath(*dotted.split("."))
    return [p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()]


def _imports(root: Path, path: Path, text: str) -> set[Path]:
    """Project files ``path`` imports from (kernels fold their constants in when compiled)."""
    found: set[Path] = set()
    for m in _IMPORT.finditer(text):
        if m.group(3):
            found.update(_module_files(root, m.group(3)))
            continue
        stmt = m.group(0).strip()
        pkg = stmt.split()[1]
        found.update(_module_files(root, pkg))
        for name in m.group(2).split(","):  # `from rtc.fast import core`: a module, or a name in one
            words = name.split()
            if words:
                found.update(_module_files(root, f"{pkg}.{words[0]}"))
    return found


def kernel_sources(root: Path = ROOT) -> list[Path]:
    """Python files of the project that define numba kernels or that those files import from, sorted."""
    kernels: set[Path] = set()
    deps: set[Path] = set()
    for pkg in PACKAGES:
        for path in (root / pkg).rglob("*.py"):
            text = path.read_text(errors="replace")
            if "numba" in text:
                kernels.add(path)
                deps |= _imports(root, path, text)
    return sorted(kernels | deps)


def _digest(paths: list[Path], root: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def ensure_fresh(root: Path = ROOT, stamp: Path | None = None) -> int:
    """Remove numba's cached objects if a kernel source changed since the last call.

    Returns the number of cache files removed (0 when the sources are as they were).
    """
    stamp = stamp or root / STAMP.relative_to(ROOT)
    paths = kernel_sources(root)
    digest = _digest(paths, root)
    if stamp.exists() and stamp.read_text().strip() == digest:
        return 0
    removed = 0
    for p in paths:
        cache = p.parent / "__pycache__"
        for f in list(cache.glob(f"{p.stem}.*.nbi")) + list(cache.glob(f"{p.stem}.*.nbc")):
            f.unlink(missing_ok=True)
            removed += 1
    stamp.parent.mkdir(parents=True, exist_ok=True)
    tmp = stamp.with_suffix(".tmp")
    tmp.write_text(digest + "\n")
    tmp.replace(stamp)
    return removed
