"""The optical model of the PLWFS bench and the camera kernel.

Build (hcipy, once per conf) with `build_model` or ``rtc model build --conf FILE``; at run time
`load_model` reads the cache with numpy only, and `CameraKernel` renders detector frames.

`modes`, `CameraKernel` and `OpticalModel` are loaded on first use (PEP 562): wfsproc needs only
the spot masks, not the kernel and the lantern's scipy (half a second of its start).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtc.optics.cache import ModelCacheError, cache_key, cache_path, load_arrays
from rtc.optics.detector import spot_masks, spot_positions

if TYPE_CHECKING:
    from rtc.optics.model import OpticalModel

_LAZY = {"modes": ("rtc.optics.modes", None), "CameraKernel": ("rtc.optics.kernel", "CameraKernel"),
         "OpticalModel": ("rtc.optics.model", "OpticalModel")}


def __getattr__(name: str):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'rtc.optics' has no attribute {name!r}") from None
    m = importlib.import_module(module)
    return m if attr is None else getattr(m, attr)

__all__ = ["build_model", "load_model", "OpticalModel", "CameraKernel", "ModelCacheError", "modes",
           "spot_positions", "spot_masks", "cache_key", "cache_path"]


def build_model(conf: Any, cache_dir: str | Path | None = None) -> OpticalModel:
    """Build the model of ``conf`` with hcipy and write its cache (see rtc.optics.build)."""
    from rtc.optics.build import build_model as _build

    return _build(conf, cache_dir)


def load_model(conf: Any, build: bool = False, cache_dir: str | Path | None = None) -> OpticalModel:
    """Load the cached model of ``conf`` (numpy only; hcipy is not imported).

    Parameters
    ----------
    conf : rtc.config.Section
        The loop conf.
    build : bool
        If the cache is missing or stale, build it (imports hcipy) instead of raising.
    cache_dir : str or Path, optional
        Overrides ``conf.loop.cache_dir``.

    Raises
    ------
    ModelCacheError
        The cache is missing, stale or unreadable; the message says "run: rtc model build --conf FILE".
    """
    path = cache_path(conf, cache_dir)
    try:
        arrays, meta = load_arrays(path, getattr(conf, "path", None) if "path" in conf else None)
        if meta.get("key") != cache_key(conf):
            raise ModelCacheError(f"optical-model cache {path} is stale (key {meta.get('key')}, conf "
                                  f"{cache_key(conf)}); run: rtc model build --conf FILE")
    except ModelCacheError:
        if not build:
            raise
        return build_model(conf, cache_dir)
    from rtc.optics.model import OpticalModel

    return OpticalModel(arrays, meta, path)
