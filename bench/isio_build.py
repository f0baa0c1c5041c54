"""Build the real libImageStreamIO (../shared/peers) and the project's C peers against it.

Used by the ImageStreamIO tests (tests/isio_tools.py) and benchmark (bench/bench_isio.py). On a
real bench milk installs the library system-wide; `installed` finds it (pkg-config), but the
project does not need it: `streams.isio` implements the format natively.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PEERS = REPO.parent / "shared" / "peers"
BUILD = PEERS / "build-imagestreamio.sh"
PEER_SRC = REPO / "bench" / "isio_peer.c"
OFFSETS_SRC = REPO / "tests" / "c" / "isio_offsets.c"

__all__ = ["IsioLib", "IsioUnavailable", "build", "installed"]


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
