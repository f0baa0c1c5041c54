"""Build the real libImageStreamIO (../shared/peers) and the project's C peers against it.

Used by the ImageStreamIO tests (tests/isio_tools.py) and benchmark (bench/bench_isio.py). On a
real bench milk installs the library system-wide; `installed` finds it (pkg-config), but the
project does not need it: `streams.isio` implements the format natively.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PEERS = REPO.parent / "shared" / "peers"
BUILD = PEERS / "build-imagestreamio.sh"
BUILD_PY = PEERS / "build-imagestreamio-python.sh"
PY_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "plwfs-rtc"
PEER_SRC = REPO / "bench" / "isio_peer.c"
OFFSETS_SRC = REPO / "tests" / "c" / "isio_offsets.c"

__all__ = ["IsioLib", "IsioUnavailable", "build", "build_python", "installed"]


class IsioUnavailable(RuntimeError):
    """The library cannot be built here (the message says what is missing)."""


@dataclass(frozen=True)
class IsioLib:
    """The built library and the programs linked against it."""

    lib: Path        # libImageStreamIO.so
    include: Path
    peer: str        # bench/isio_peer.c: camera, DM driver, probe
    offsets: str     # tests/c/isio_offsets.c: the real structures' offsets


def build(out: Path) -> IsioLib:
    """Build libImageStreamIO and the C peers into folder ``out``."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise IsioUnavailable("no C compiler (cc/gcc) on this machine")
    if not BUILD.is_file():
        raise IsioUnavailable(f"{BUILD} is missing (the real libImageStreamIO lives in ../shared/peers "
                              "beside the repository)")
    out = Path(out)
    subprocess.run(["bash", str(BUILD), str(out)], check=True, capture_output=True, timeout=300)
    inc = out / "include"
    peer, offsets = out / "isio_peer", out / "isio_offsets"
    subprocess.run([cc, "-O2", "-o", str(peer), str(PEER_SRC), f"-I{inc}", f"-L{out}", "-lImageStreamIO",
                    f"-Wl,-rpath,{out}", "-lpthread", "-lm"], check=True, timeout=300)
    subprocess.run([cc, "-o", str(offsets), str(OFFSETS_SRC), f"-I{inc}"], check=True, timeout=300)
    return IsioLib(out / "libImageStreamIO.so", inc, str(peer), str(offsets))


def installed() -> Path | None:
    """libImageStreamIO.so as milk installs it (``pkg-config --variable=libdir ImageStreamIO``), or None."""
    if shutil.which("pkg-config") is None:
        return None
    p = subprocess.run(["pkg-config", "--variable=libdir", "ImageStreamIO"], capture_output=True, text=True)
    lib = Path(p.stdout.strip()) / "libImageStreamIO.so"
    return lib if p.returncode == 0 and lib.is_file() else None


def build_python() -> Path:
    """The library's own Python module (ImageStreamIOWrap, what pyMilk's ``SHM`` calls), built once per
    machine and Python version; returns the folder to put on ``sys.path`` (or PYTHONPATH) to import it.

    It is built by ../shared/peers/build-imagestreamio-python.sh into a virtual environment of its own
    under ~/.cache/plwfs-rtc (pip fetches pybind11 and cmake from the package registry), keyed by the
    module's sources and the Python version, under a file lock (processes of several test runs may ask
    at once). Raises IsioUnavailable, naming what failed, where it cannot be built.
    """
    if not BUILD_PY.is_file():
        raise IsioUnavailable(f"{BUILD_PY} is missing (the real ImageStreamIO lives in ../shared/peers)")
    h = hashlib.sha256(sys.version.encode())
    for f in ("python_module/ImageStreamIOWrap.cpp", "ImageStreamIO.c", "ImageStreamIO.h", "ImageStruct.h"):
        h.update((PEERS / "ImageStreamIO" / f).read_bytes())
    root = PY_CACHE / f"isio-python-{h.hexdigest()[:16]}"
    venv = root / "venv"
    site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (root / "built").is_file():
            return site
        try:
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, capture_output=True,
                           timeout=300)
            subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "numpy"], check=True, capture_output=True,
                           text=True, timeout=600)
            subprocess.run(["bash", str(BUILD_PY), str(venv)], check=True, capture_output=True, text=True,
                           timeout=900)
        except subprocess.CalledProcessError as exc:
            raise IsioUnavailable(f"{' '.join(map(str, exc.cmd))} failed (rc {exc.returncode}): "
                                  f"{(exc.stderr or '')[-800:]}") from None
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise IsioUnavailable(f"building ImageStreamIOWrap: {exc}") from None
        (root / "built").write_text(str(site))
    return site
