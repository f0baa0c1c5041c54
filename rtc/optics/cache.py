"""The on-disk cache of the optical model: its key, its file, and reading/writing it.

The key is a sha256 over exactly the conf values the model depends on (rtc.config.section_hash
of the optics values below plus loop.seed, which draws the Haar unitary), the model-format
version, and the bytes of the transfer-matrix file when the conf names one. Detector values
(flux, noise, shape) are not in the key: they are applied by the camera kernel at run time, so
changing them does not force a rebuild. The cache is one .npz file, read with numpy only.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from rtc.errors import RTCError

__all__ = ["ModelCacheError", "MODEL_VERSION", "cache_key", "cache_path", "save_arrays", "load_arrays",
           "transfer_path", "KEY_SECTIONS", "read_npz"]

MODEL_VERSION = 3  # bump when the cache's content or meaning changes
# numerical choices of the build (rtc.optics.build), part of the key
FOCAL_Q = 8          # focal-plane samples per lambda/D for the LP-mode overlap
FOCAL_MARGIN = 4.0   # focal field computed out to this many core radii around the lantern

# The conf values the cached matrices depend on (dotted names for rtc.config.section_hash).
KEY_SECTIONS = (
    "optics.wavelength_um",
    "optics.pupil_samples",
    "optics.pupil_diameter_m",
    "optics.dm",
    "optics.lantern.ports",
    "optics.lantern.core_na",
    "optics.lantern.f_number",
    "optics.lantern.offset_lambda_over_d",
    "optics.lantern.transfer",
    "psfcam.shape",
    "psfcam.pixels_per_lambda_over_d",
)


class ModelCacheError(RTCError):
    """The optical-model cache for this conf is missing, stale or unreadable."""


def transfer_path(conf: Any) -> Path | None:
    """The transfer-matrix file the conf names, resolved like rtc.config does, or None for "haar"."""
    from rtc.config import PROJECT_ROOT

    transfer = conf.optics.lantern.transfer
    if transfer == "haar":
        return None
    p = Path(transfer)
    return p if p.is_absolute() else PROJECT_ROOT / p


def cache_key(conf: Any) -> str:
    """A 16-hex-digit key of everything the cached model depends on."""
    from rtc.config import section_hash

    parts = [section_hash(conf, *KEY_SECTIONS), f"v{MODEL_VERSION}", f"q{FOCAL_Q}", f"m{FOCAL_MARGIN}"]
    if conf.optics.lantern.model == "realistic":  # the taper's transfer (rtc.optics.taper) replaces U
        from rtc.optics.taper import taper_key

        parts.append(f"taper-{taper_key(conf)}-L{float(conf.optics.lantern.taper.length_mm)!r}")
    tp = transfer_path(conf)
    if tp is not None:
        try:
            parts.append(hashlib.sha256(tp.read_bytes()).hexdigest())
        except OSError as exc:
            raise ModelCacheError(f"optics.lantern.transfer = {str(tp)!r}: cannot read ({exc.strerror})") from None
    return hashlib.sha256("/".join(parts).encode()).hexdigest()[:16]


def cache_path(conf: Any, cache_dir: str | Path | None = None) -> Path:
    """Where the model of this conf is cached: ``{cache_dir}/optics_{key}.npz``."""
    folder = Path(cache_dir) if cache_dir is not None else Path(conf.loop.cache_dir)
    return folder / f"optics_{cache_key(conf)}.npz"


def save_arrays(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write the cache atomically (a temporary file renamed over the target)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    tmp.replace(path)


def read_npz(path: Path, hint: str = "run: rtc model build --conf FILE") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and the JSON ``meta`` of a cache file written by save_arrays; ModelCacheError if unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError) as exc:
        raise ModelCacheError(f"optical-model cache {path} is unreadable ({exc}); {hint}") from None
    return arrays, meta


def load_arrays(path: Path, conf_path: Any = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a cache file written by save_arrays; raise ModelCacheError naming the fix."""
    hint = f"run: rtc model build --conf {conf_path or 'FILE'}"
    if not path.is_file():
        raise ModelCacheError(f"no optical-model cache {path} for this conf; {hint}")
    arrays, meta = read_npz(path, hint)
    if meta.get("version") != MODEL_VERSION:
        raise ModelCacheError(f"optical-model cache {path} has format v{meta.get('version')}, "
                              f"this code reads v{MODEL_VERSION}; {hint}")
    return arrays, meta
