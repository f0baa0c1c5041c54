"""Loop configuration: the YAML schema, its validation, and the read-only conf object.

The schema below is the one declaration of every conf key: type, limits, unit and a line of doc.
`load` checks a file against it completely before anything starts, and a bad file stops with a
single line naming the file, the line, the key, the value and what is allowed::

    conf/plwfs.yaml, line 55: control.gain = 7.0 is out of range; allowed 0 <= gain <= 2

A conf may be another with some keys changed: ``base: plwfs.yaml`` (relative to its own folder)
takes that file's keys and puts this one's on top, a mapping key by key and anything else (a
number, a string, a list) whole. An error names the file and line that set the key.

The result is a tree of frozen `Section` objects with attribute access that mirrors the YAML
(``conf.optics.dm.actuators``), plus ``conf.path`` (the file) and ``conf.root`` (the folder that
relative paths are resolved against).
"""

from __future__ import annotations

import difflib
import hashlib
import ipaddress
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rtc.errors import ConfigError, short_repr

__all__ = ["load", "loads", "load_with_origins", "section_hash", "controlled_modes", "wfs_signals", "Section", "DEFAULT_CONF",
           "PROJECT_ROOT", "parse_endpoint", "is_loopback", "raw"]

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONF = PROJECT_ROOT / "conf" / "plwfs.yaml"


@dataclass(frozen=True)
class Key:
    """One conf value: its type and what it may be."""

    type: str  # "int", "float", "bool", "str", "path", "endpoint", "list[float]", "list[int]", "list[str]",
    #           "list[endpoint]", "streams", "alarms"
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None
    pattern: str | None = None
    doc: str = ""
    default: Any = None  # if not None, the value of an absent key (keys added after confs were written)


_STREAM_MODES = ("batch", "decimate")
STREAM_HISTORY_BATCHES = 20  # default zenoh.streams[].history of a batch stream: this many batches, frames

SCHEMA: dict[str, Any] = {
    "loop": {
        "name": Key("str", pattern=r"[a-z][a-z0-9_]{0,15}", doc="loop name, prefix of streams and keys"),
        "dm_index": Key("int", 0, 99, doc="DM number NN in dm{NN}disp"),
        "rate_hz": Key("float", 1.0, 20000.0, doc="camera frame rate, Hz"),
        "readout_latency_frames": Key("float", 0.0, 20.0, doc="frames from DM sample to frame release"),
        "seed": Key("int", 0, 2**63 - 1, doc="master seed"),
        "rt_priority": Key("int", 0, 99, doc="SCHED_FIFO priority of the RT processes; 0 = time-sharing"),
        "camsim_cpus": Key("list[int]", 0, 4095, doc="CPUs camsim runs on ([]: any)", default=()),
        "chain_cpus": Key("list[int]", 0, 4095, doc="CPUs the other real-time processes run on ([]: any)",
                          default=()),
        "shm_group": Key("str", pattern=r"([a-z_][a-z0-9_-]{0,31})?", default="",
                         doc="group sharing the loop's streams, blocks and semaphores (0660); empty: 0600, owner only"),
        "supervise": Key("bool", doc="a supervisor process restarts a dead RT process by itself (processes/supervise.py)",
                         default=False),
        "standby": Key("bool", doc="a hot standby beside each RT process takes over when it dies (rtc/runtime/standby.py); "
                       "runs the supervisor, which starts the standbys", default=False),
        "run_dir": Key("path", doc="pid files, logs, recordings"),
        "calib_dir": Key("path", doc="calibration products"),
        "cache_dir": Key("path", doc="optical-model cache"),
    },
    "optics": {
        "wavelength_um": Key("float", 0.3, 5.0, doc="um"),
        "band_um": Key("list[float]", 0.3, 5.0, doc="um, sub-band centres of the source's spectrum (rtc.optics.broadband)",
                       default=(1.51, 1.53, 1.55, 1.57, 1.59)),
        "band_weights": Key("list[float]", 0.0, 1e6, doc="relative photon weight of each sub-band (normalised)",
                            default=(1.0, 1.0, 1.0, 1.0, 1.0)),
        "exposure_samples": Key("int", 1, 64, doc="DM samples integrated within one camera exposure", default=1),
        "camera": Key("str", choices=("mono", "band"), default="mono",
                      doc="camsim's camera: mono (CameraKernel at wavelength_um) or band (BandCamera: band_um, "
                          "exposure_samples, detector.spectral_channels; rtc.optics.bandkernel)"),
        "pupil_samples": Key("int", 32, 512, doc="pupil samples across the diameter"),
        "pupil_diameter_m": Key("float", 0.01, 50.0, doc="m"),
        "dm": {
            "actuators": Key("int", 4, 128, doc="actuators across"),
            "actuators_across_pupil": Key("float", 2.0, 128.0, doc="actuators across the pupil"),
            "coupling": Key("float", 0.01, 0.6, doc="influence at the neighbouring actuator"),
            "stroke_um": Key("float", 0.01, 10.0, doc="um, largest |surface|"),
        },
        "lantern": {
            "ports": Key("int", 19, 19, doc="single-mode outputs"),
            "core_na": Key("float", 0.01, 1.0, doc="numerical aperture"),
            "f_number": Key("float", 0.5, 100.0, doc="injection focal ratio"),
            "offset_lambda_over_d": Key("list[float]", -5.0, 5.0, length=2, doc="lambda/D"),
            "transfer": Key("str", doc='"haar" or a path to a .npy 19x19 complex unitary'),
            "drift_per_day": Key("float", 0.0, 10.0, doc="rad/day, norm of the drift generator"),
            "dispersion_length_mm": Key("float", 0.0, 1000.0, default=10.0,
                                        doc="mm over which the LP modes dephase with their own propagation constants"),
            "port_layout": Key("str", pattern=r"|hex|.+\.npy", default="",
                               doc="nominal port positions `rtc calib ports` matches its spots to (Hungarian, after a "
                                   "similarity fit): '' none (ports ordered by ring, then angle), hex, or a .npy (ports, 2) "
                                   "(row, col) in any unit"),
            "model": Key("str", choices=("ideal", "realistic"), default="ideal",
                         doc="ideal: the transfer is optics.lantern.transfer (a unitary); realistic: computed from the "
                             "19-core taper's local modes (rtc.optics.taper, optics.lantern.taper)"),
            "taper": {  # the realistic lantern's 19-core taper (rtc.optics.taper); lengths at the single-mode end
                "core_diameter_um": Key("float", 0.5, 50.0, default=6.5, doc="um, single-mode cores"),
                "core_pitch_um": Key("float", 5.0, 500.0, default=60.0, doc="um, hexagonal core spacing"),
                "ratio": Key("float", 0.02, 0.5, default=0.1,
                             doc="taper ratio: multimode-end size / single-mode-end size (the entrance radius fixes "
                                 "the cladding's)"),
                "length_mm": Key("float", 0.01, 1000.0, default=20.0, doc="mm, taper length (s linear in z)"),
                "jacket_ratio": Key("float", 1.1, 4.0, default=1.5,
                                    doc="capillary jacket's outer radius / the cladding's (field zero beyond)"),
                "grid_um": Key("float", 0.2, 20.0, default=1.5, doc="um, grid cell in the cladding (single-mode end)"),
                "stations": Key("int", 2, 200, default=16, doc="cross-sections solved along the taper"),
                "modes_per_class": Key("int", 8, 60, default=10,
                                       doc="local modes tracked per mirror-parity class (4 classes)"),
            },
        },
        "detector": {
            "shape": Key("list[int]", 8, 1024, length=2, doc="pixels"),
            "spot_pitch_px": Key("float", 2.0, 100.0, doc="px"),
            "spot_sigma_px": Key("float", 0.2, 20.0, doc="px"),
            "flux_photons": Key("float", 0.0, 1e12, doc="photons per frame"),
            "read_noise_e": Key("float", 0.0, 1000.0, doc="e- RMS"),
            "dark_e": Key("float", 0.0, 1e6, doc="e- per pixel per frame"),
            "noise": Key("bool", doc="photon and read noise on"),
            "dtype": Key("str", choices=("float32", "uint16"), doc="frame dtype"),
            "spectral_channels": Key("int", 1, 64, default=1, doc="spectral channels per port (1: undispersed)"),
            "channel_pitch_px": Key("float", 1.0, 100.0, default=3.0, doc="px between a port's spectral channels (x)"),
        },
    },
    "control": {
        "basis": Key("str", choices=("zernike", "lwe", "hadamard"), doc="modal basis"),
        "nmodes": Key("int", 1, 2500, doc="modes of the basis"),
        "svd_modes": Key("int", 0, 2500, doc="0: pseudo-inverse; N: keep N SVD modes"),
        "regularisation": Key("float", 0.0, 10.0, doc="relative Tikhonov regularisation"),
        "gain": Key("float", 0.0, 2.0, doc="integrator gain"),
        "leak": Key("float", 0.0, 1.0, doc="integrator leak"),
        "divergence_rad": Key("float", 0.01, 100.0, doc="watchdog threshold, rad RMS"),
        "law": Key("str", choices=("integrator", "lqg", "predictive"), default="integrator",
                   doc="control law at start (ctrl param law: 0 integrator, 1 lqg, 2 predictive)"),
        "delay_frames": Key("int", 0, 16, default=0,
                            doc="loop delay D the laws assume, frames (0: the latency experiment's, else "
                                "floor(readout_latency_frames) + 1)"),
        "predictor_order": Key("int", 1, 64, default=12, doc="predictive law: past frames per mode"),
        "law_ramp_frames": Key("int", 0, 100000, default=50, doc="frames a switch to lqg/predictive ramps over"),
        "law_noise_rad": Key("float", 0.0, 10.0, default=0.01,
                             doc="measurement noise RMS of the model ctrl starts lqg/predictive on when no "
                                 "identified matrices are in the law streams (with disturb.tc_frames, amplitude_rad)"),
    },
    "calibration": {
        "amplitude_rad": Key("float", 1e-4, 2.0, doc="rad RMS per probe"),
        "cycles": Key("int", 1, 1000, doc="push-pull cycles"),
        "settle_frames": Key("int", 0, 1000, doc="frames dropped after a probe change"),
        "average_frames": Key("int", 1, 100000, doc="frames averaged per push or pull"),
        "dark_frames": Key("int", 1, 1000000, doc="frames for the dark"),
        "ref_frames": Key("int", 1, 1000000, doc="frames for the reference"),
        "port_frames": Key("int", 1, 1000000, default=200, doc="frames averaged to find the ports (rtc calib ports)"),
    },
    "disturb": {
        "basis": Key("str", choices=("zernike", "lwe", "hadamard"), doc="modal basis of the disturbance"),
        "nmodes": Key("int", 1, 2500, doc="modes of the basis the disturber can drive"),
        "modes": Key("int", 0, 2500, doc="the first N of them driven at start"),
        "tc_frames": Key("float", 1.0, 1e9, doc="AR(1) decorrelation time, frames"),
        "amplitude_rad": Key("float", 0.0, 10.0, doc="rad RMS per driven mode"),
        "enabled": Key("bool", doc="write the disturbance from the start (process param `on`)"),
    },
    "logger": {
        "streams": Key("list[str]", doc="streams recorded ({loop}_NAME short names or full names)"),
        "seconds": Key("float", 0.0, 1e6, doc="s per recording (0: use frames)"),
        "frames": Key("int", 0, 2**31, doc="frames of the first stream per recording (0: use seconds)"),
        "history": Key("int", 0, 1_000_000, default=500,
                       doc="frames kept in each logged stream's history ring: recordings lose no frame "
                           "unless the recorder falls this far behind (0: no ring)"),
        # the flight recorder (rtc/flight, docs/telemetry.md): every frame, continuously, while the logger runs
        "flight": Key("bool", default=True, doc="record flight_streams continuously into {run_dir}/flight"),
        "flight_streams": Key("list[str]", default=("wfsim", "wfssig", "modeval", "modecmd", "dmdisp"),
                              doc="streams the flight recorder keeps (short or full names; dmdisp: dm{NN}disp)"),
        "codec": Key("str", choices=("zstd", "lz4", "blosc2", "none"), default="blosc2",
                     doc="chunk compression (rtc.flight.codec; docs/telemetry.md compares them)"),
        "level": Key("int", 0, 22, default=1, doc="compression level (blosc2 0-9, lz4 0-16, zstd 1-22)"),
        "chunk_frames": Key("int", 16, 100_000, default=512, doc="frames per compressed chunk (or 1 s of them)"),
        "rotate_mb": Key("float", 0.1, 100_000.0, default=10.0, doc="MB: a segment file is closed at this size"),
        "rotate_s": Key("float", 1.0, 86400.0, default=600.0, doc="s: a segment file is closed at this age"),
        "keep_gb": Key("float", 0.001, 1e6, default=20.0, doc="GB the flight folder may hold; the oldest go first"),
        "keep_days": Key("float", 0.001, 3650.0, default=7.0, doc="days a segment is kept at most"),
        "min_free_gb": Key("float", 0.0, 1e6, default=2.0,
                           doc="GB free on the disk below which recording stops (an alarm; the loop goes on)"),
        "trigger_s": Key("float", 0.0, 3600.0, default=5.0,
                         doc="s kept before and after a trigger (mark, alarm, watchdog, process death), "
                             "beyond retention, under {run_dir}/flight/kept"),
    },
    "alarms": Key("alarms", default=(), doc="alarm rules {name, when, for_s, priority, action} (rtc.telemetry.alarms)"),
    "telemetry": {  # the telemetry database (rtc/telemetry, docs/telemetry.md); every key has a default
        "database": Key("str", default="",
                        doc="'' : SQLite file {run_dir}/telemetry.sqlite; sqlite:///PATH; or postgresql://..."),
        "keep_days": Key("float", 0.01, 36500.0, default=90.0, doc="days of rows the database keeps"),
        "batch_s": Key("float", 0.05, 60.0, default=1.0, doc="s between the gateway's batched writes"),
        "sample_s": Key("float", 0.0, 3600.0, default=1.0,
                        doc="s between two telemetry records of a process kept (0: every one, at zenoh.telemetry_hz)"),
    },
    "aores": {  # first-stage AO residuals (rtc.atmo, processes.aores); every key has a default
        "r0_m": Key("float", 0.01, 10.0, default=0.2, doc="Fried parameter at 500 nm, m"),
        "L0_m": Key("float", 0.1, 1e4, default=10.0, doc="outer scale, m"),
        "heights_m": Key("list[float]", 0.0, 1e5, default=(500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0),
                         doc="layer heights, m"),
        "cn2_weights": Key("list[float]", 0.0, 1.0, default=(0.2283, 0.0883, 0.0666, 0.1458, 0.3350, 0.1350),
                           doc="relative Cn2 per layer"),
        "wind_mps": Key("list[float]", 0.0, 200.0, default=(10.0,) * 6, doc="wind speed per layer, m/s"),
        "wind_deg": Key("list[float]", -360.0, 360.0, default=(0.0, 90.0, 180.0, 270.0, 0.0, 90.0),
                        doc="wind direction per layer, deg from +x (multiples of 90)"),
        "fs_modes": Key("int", 0, 100000, default=1590, doc="first-stage controlled modes (0: no first stage)"),
        "fs_rate_hz": Key("float", 10.0, 1e5, default=2000.0, doc="first-stage loop rate, Hz"),
        "fs_gain": Key("float", 0.0, 2.0, default=0.5, doc="first-stage integrator gain"),
        "fs_leak": Key("float", 0.0, 1.0, default=0.99, doc="first-stage leak"),
        "fs_delay_frames": Key("float", 0.0, 20.0, default=1.5, doc="first-stage latency, its frames"),
        "ncpa_modes": Key("int", 0, 200, default=10, doc="Zernikes (Noll 2..) of the NCPA drift"),
        "ncpa_rms_nm": Key("float", 0.0, 1000.0, default=20.0, doc="NCPA drift RMS, nm of wavefront"),
        "ncpa_tc_s": Key("float", 0.01, 1e6, default=30.0, doc="NCPA drift decorrelation time, s"),
        "screen_length_px": Key("int", 64, 1 << 20, default=8192, doc="screen length along the wind, pupil pixels"),
        "screen_width_px": Key("int", 32, 8192, default=256, doc="screen width across the wind, pupil pixels"),
    },
    "psfcam": {
        "rate_hz": Key("float", 0.1, 1000.0, doc="Hz"),
        "shape": Key("list[int]", 8, 1024, length=2, doc="pixels"),
        "pixels_per_lambda_over_d": Key("float", 0.5, 32.0, doc="sampling"),
    },
    "camera": {  # the loop's camera input (rtc/edges.py; docs/cacao.md)
        "source": Key("str", choices=("camsim", "isio", "replay"), default="camsim",
                      doc="what wfsproc reads: camsim's {loop}_wfsim, the ImageStreamIO stream camera.stream, "
                          "or a replay of camera.replay into {loop}_wfsim"),
        "simulate": Key("bool", default=True,
                        doc="run camsim; with source isio it writes camera.stream (false: a camera driver does)"),
        "stream": Key("str", pattern=r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,78}", default="plcam",
                      doc="ImageStreamIO camera stream ($MILK_SHM_DIR/NAME.im.shm)"),
        "semindex": Key("int", -1, 999, default=-1,
                        doc="ImageStreamIO semaphore wfsproc asks for (-1: the first free one)"),
        "roi": Key("list[int]", 0, 100000, length=4, default=(),
                   doc="[row0, col0, rows, cols]: the window of the camera frame the ports are found in (rtc calib ports); "
                       "[] the whole frame"),
        "replay": Key("str", default="", doc="cube replayed with source replay: a recording folder, .npy or FITS"),
        "replay_stream": Key("str", default="", doc="stream of a recording folder to replay ('': its *_wfsim)"),
        "replay_loop": Key("bool", default=True, doc="replay again from the first frame after the last"),
        "replay_recorded_rate": Key("bool", default=False,
                                    doc="pace a replay at its recorded intervals instead of loop.rate_hz"),
    },
    "dm": {  # the loop's DM output (rtc/edges.py; docs/cacao.md)
        "isio": Key("bool", default=False,
                    doc="dmcomb also writes the ImageStreamIO dm{NN}disp and sums ImageStreamIO channels "
                        "dm{NN}disp00..; camsim reads the ImageStreamIO dm{NN}disp"),
        "channels": Key("int", 5, 16, default=12,
                        doc="DM channels dm{NN}disp00.. that dmcomb sums, native and ImageStreamIO "
                            "(12, as milk's DMcomb; 00 flat, 01 loop, 02 scans, 03 disturbance, 04 probes)"),
        "flat": Key("str", default="",
                    doc="FITS file of the DM flat (um of surface, the DM's shape) loaded into channel 00 by dmcomb "
                        "at its start ('': channel 00 as it is); relative to the project's folder"),
    },
    "zenoh": {
        "listen": Key("endpoint", doc="zenoh endpoint the gateway listens on, PROTO/HOST:PORT"),
        "connect": Key("list[endpoint]", doc="endpoints to connect to"),
        "telemetry_hz": Key("float", 0.1, 100.0, doc="Hz"),
        "streams": Key("streams", doc="streams to republish"),
        "insecure": Key("bool", default=False,
                        doc="allow listen/connect off loopback without access control or TLS (a bench on a "
                            "private network only)"),
        "access": {  # zenoh's own user/password authentication and access control (docs/telemetry.md)
            "enabled": Key("bool", default=False, doc="authenticate every session and apply the roles"),
            "users": Key("path", default="", doc="the gateway's (and router's) user:password file, mode 0600"),
            "viewers": Key("list[str]", default=(), doc="users who read telemetry, streams and parameters"),
            "operators": Key("list[str]", default=(), doc="users who also set parameters and run actions"),
            "credentials": Key("path", default="",
                               doc="this client's user:password file, mode 0600 (env RTC_ZENOH_CREDENTIALS wins)"),
            "gateway_credentials": Key("path", default="",
                                       doc="the gateway's own user:password file, to log in to a router"),
            "router_id": Key("str", pattern=r"([0-9a-f]{2}){1,16}", default="",
                             doc="zenoh id (hex) of the router the gateway connects to; its link is trusted"),
        },
        "tls": {  # TLS for tls/ endpoints (a link off the machine)
            "root_ca": Key("path", default="", doc="CA certificate (PEM) that signed the peers' certificates"),
            "certificate": Key("path", default="", doc="this session's certificate (PEM)"),
            "private_key": Key("path", default="", doc="this session's private key (PEM), mode 0600"),
            "mtls": Key("bool", default=False, doc="require a certificate from the connecting side too"),
        },
    },
    "dashboard": {  # scripts/dashboard.sh (rtc/dashboard); optional: a conf without it gets these defaults
        "listen": Key("str", pattern=r"[^\s:/]+:\d+", default="127.0.0.1:8765",
                      doc="host:port of the dashboard's web server (loopback unless you mean otherwise)"),
        "image_hz": Key("float", 1.0, 50.0, default=5.0,
                        doc="Hz, camera and DM images the gateway publishes while a dashboard watches "
                            "(5: the live page's floor; each Hz more costs the gateway and the dashboard)"),
        "views": Key("list[str]", default=("wfsim", "dmdisp"),
                     doc="streams the gateway publishes as images (latest frame at image_hz): a loop stream "
                         "without its prefix, dmdisp (the DM) or dmdispCC (a DM channel); every DM channel is "
                         "published as dmdispCC besides, while subscribed (the channel a page shows)"),
    },
}


class Section:
    """A read-only conf section with attribute access (``conf.control.gain``)."""

    __slots__ = ("_d", "_name")

    def __init__(self, name: str, values: dict[str, Any]):
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_d", dict(values))

    def __getattr__(self, key: str) -> Any:
        try:
            return self._d[key]
        except KeyError:
            raise AttributeError(f"conf section '{self._name}' has no key '{key}'") from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError(f"conf is read-only (tried to set {self._name}.{key})")

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __contains__(self, key: str) -> bool:
        return key in self._d

    def keys(self):
        return self._d.keys()

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict/list copy (JSON- and YAML-ready)."""
        return {k: _plain(v) for k, v in self._d.items()}

    def __repr__(self) -> str:
        return f"Section({self._name!r}, {self.to_dict()!r})"


def _plain(v: Any) -> Any:
    if isinstance(v, Section) or hasattr(v, "to_dict"):  # a section, an alarm rule
        return v.to_dict()
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


class _Where:
    """Where each key was written (file and line, read from the YAML node trees), for error messages.

    With a base (`load`), the layers are given base first: a key set again on top is where the top
    file sets it."""

    def __init__(self, source: str, node: yaml.Node | None = None):
        self.source = source  # the conf asked for: named when a key has no line (a missing key)
        self.at: dict[str, tuple[str, int, int]] = {}  # dotted key -> (file, line, layer: 0 the deepest base)
        self.layer = -1
        if node is not None:
            self.add(source, node)

    def add(self, source: str, node: yaml.Node) -> None:
        """Record the keys of one file's node tree, a layer above the last (refusing a key written
        twice in it)."""
        self.layer += 1
        self._walk(source, node, "")

    def _walk(self, source: str, node: yaml.Node, prefix: str) -> None:
        if isinstance(node, yaml.MappingNode):
            here: dict[str, int] = {}
            for knode, vnode in node.value:
                if knode.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor` merges, it does not repeat
                    continue
                dotted = f"{prefix}{knode.value}"
                line = knode.start_mark.line + 1
                if dotted in here:  # YAML would silently keep the last one
                    raise ConfigError(f"{source}, line {line}: duplicate key '{dotted}' (first at line "
                                      f"{here[dotted]}); each key may appear once")
                here[dotted] = line
                self.at[dotted] = (source, line, self.layer)
                self._walk(source, vnode, dotted + ".")
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self._walk(source, item, f"{prefix.rstrip('.')}[{i}].")

    def _find(self, dotted: str) -> tuple[str, int, int] | None:
        item = re.sub(r"(\[\d+\])+$", "", dotted)  # an item of a list: where the list was written
        return self.at.get(dotted) or self.at.get(item) or self.at.get(item.rsplit(".", 1)[0])

    def error(self, dotted: str, message: str, *also: str) -> ConfigError:
        """The error at `dotted`, or, of `dotted` and the keys `also` that the message is about
        too, at the one the topmost file set (the one the user changed last)."""
        found = [w for w in map(self._find, (dotted, *also)) if w]
        got = max(found, key=lambda w: w[2]) if found else None  # max keeps the first of equals
        return ConfigError(f"{got[0]}, line {got[1]}: {message}" if got else f"{self.source}: {message}")


def _check_number(key: Key, dotted: str, value: Any, where: _Where, kind: str) -> float | int:
    leaf = dotted.rsplit(".", 1)[-1].split("[")[0]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        hint = ""
        if isinstance(value, str) and re.fullmatch(r"[-+]?[0-9.]+[eE][0-9]+", value):
            hint = " (YAML reads 2e5 as text: write 2.0e+5)"
        raise where.error(dotted, f"{dotted} = {value!r} is not a number; expected {kind}{hint}")
    if kind == "int" and not isinstance(value, int):
        if float(value).is_integer():
            value = int(value)
        else:
            raise where.error(dotted, f"{dotted} = {value!r} is not an integer")
    rng = f"allowed {key.min:g} <= {leaf} <= {key.max:g}" if key.min is not None else ""
    if kind == "float":
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float64
            raise where.error(dotted, f"{dotted} = {short_repr(value)} is out of range; {rng}") from None
        if not math.isfinite(value):
            raise where.error(dotted, f"{dotted} = {value!r} is not finite")
    if (key.min is not None and value < key.min) or (key.max is not None and value > key.max):
        raise where.error(dotted, f"{dotted} = {short_repr(value)} is out of range; {rng}")
    return value


_SCHEMES = ("tcp", "tls", "udp", "quic")
_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


def parse_endpoint(text: Any) -> tuple[str, str, int]:
    """``"tcp/127.0.0.1:7447"`` -> ``("tcp", "127.0.0.1", 7447)``; IPv6 hosts in brackets: ``tcp/[::1]:7447``.

    Raises
    ------
    ValueError
        Saying what is wrong: the scheme (one of tcp, tls, udp, quic), the host (an IPv4 or
        bracketed IPv6 address, or a host name), or the port (1..65535).
    """
    if not isinstance(text, str) or "/" not in text:
        raise ValueError(f"{text!r} is not a zenoh endpoint; expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    proto, _, rest = text.partition("/")
    if proto not in _SCHEMES:
        raise ValueError(f"{text!r}: scheme {proto!r} is not one of {', '.join(_SCHEMES)}")
    if any(c in rest for c in "?#"):
        raise ValueError(f"{text!r}: endpoint options (?...#...) are not taken; TLS files go in zenoh.tls")
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: port {port!r} is not an integer in 1..65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"{text!r}: {host} is not an IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ValueError(f"{text!r}: {host!r} is not an IPv4 address (four numbers 0..255)") from None
    elif not _HOSTNAME.fullmatch(host):
        raise ValueError(f"{text!r}: host {host!r} is not an IP address or a host name")
    return proto, host, int(port)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost`` (a wildcard 0.0.0.0 or [::] is every interface: False)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _check_value(key: Key, dotted: str, value: Any, where: _Where, root: Path) -> Any:
    t = key.type
    if t in ("int", "float"):
        return _check_number(key, dotted, value, where, t)
    if t == "endpoint":
        try:
            parse_endpoint(value)
        except ValueError as exc:
            raise where.error(dotted, f"{dotted} = {exc}") from None
        return value
    if t == "bool":
        if not isinstance(value, bool):
            raise where.error(dotted, f"{dotted} = {value!r} is not a boolean; expected true or false")
        return value
    if t in ("str", "path"):
        if value == "" and key.default == "":  # an optional name or file, left empty: none
            return ""
        if not isinstance(value, str) or not value:
            raise where.error(dotted, f"{dotted} = {value!r} is not a non-empty string")
        if key.choices and value not in key.choices:
            raise where.error(dotted, f"{dotted} = {value!r} is not allowed; choose one of {', '.join(key.choices)}")
        if key.pattern and not re.fullmatch(key.pattern, value):
            raise where.error(dotted, f"{dotted} = {value!r} does not match the pattern {key.pattern}")
        if t == "path":
            p = Path(value).expanduser()
            return p if p.is_absolute() else (root / p)
        return value
    if t.startswith("list["):
        inner = t[5:-1]
        if not isinstance(value, list):
            raise where.error(dotted, f"{dotted} = {value!r} is not a list")
        if key.length is not None and len(value) != key.length:
            raise where.error(dotted, f"{dotted} = {value!r} has {len(value)} items; expected {key.length}")
        if inner in ("str", "endpoint"):
            bad = [v for v in value if not isinstance(v, str)]
            if bad:
                raise where.error(dotted, f"{dotted} item {bad[0]!r} is not a string")
            if inner == "endpoint":
                for i, v in enumerate(value):
                    _check_value(Key("endpoint"), f"{dotted}[{i}]", v, where, root)
            return tuple(value)
        item_key = Key(inner, key.min, key.max)
        return tuple(_check_number(item_key, f"{dotted}[{i}]", v, where, inner) for i, v in enumerate(value))
    if t == "streams":
        return _check_streams(dotted, value, where)
    if t == "alarms":
        from rtc.telemetry.alarms import RuleError, parse_rules
        try:
            return parse_rules(value)
        except RuleError as exc:
            raise where.error(exc.key, str(exc)) from None
    raise AssertionError(f"schema type {t!r} unknown")  # a bug in SCHEMA, not in the file


def _check_streams(dotted: str, value: Any, where: _Where) -> tuple[Section, ...]:
    if not isinstance(value, list):
        raise where.error(dotted, f"{dotted} must be a list of {{name, mode, ...}} entries")
    out = []
    for i, item in enumerate(value):
        at = f"{dotted}[{i}]"
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise where.error(dotted, f"{at} = {item!r} needs a string 'name'")
        mode = item.get("mode")
        if mode not in _STREAM_MODES:
            raise where.error(dotted, f"{at}.mode = {mode!r}; choose one of {', '.join(_STREAM_MODES)}")
        size_key = "batch" if mode == "batch" else "every"
        allowed = {"name", "mode", size_key} | ({"history"} if mode == "batch" else set())
        extra = sorted(set(item) - allowed)
        if extra:
            raise where.error(dotted, f"{at} has unknown key '{extra[0]}'; allowed {', '.join(sorted(allowed))}")
        size = item.get(size_key)
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= 100000:
            raise where.error(dotted, f"{at}.{size_key} = {size!r}; expected an integer in 1..100000")
        entry = {"name": item["name"], "mode": mode, size_key: size}
        if mode == "batch":  # frames the stream keeps in its history ring for the gateway
            hist = item.get("history", STREAM_HISTORY_BATCHES * size)
            if isinstance(hist, bool) or not isinstance(hist, int) or not 0 <= hist <= 1_000_000:
                raise where.error(dotted, f"{at}.history = {hist!r} frames; expected an integer in 0..1000000 "
                                          "(0: no history, the gateway may then miss frames)")
            entry["history"] = hist
        out.append(Section(f"{at}", entry))
    return tuple(out)


def _build(schema: dict, data: Any, prefix: str, where: _Where, root: Path) -> Section:
    name = prefix.rstrip(".") or "conf"
    if not isinstance(data, dict):
        raise where.error(name, f"section '{name}' must be a mapping of keys, got {data!r}")
    unknown = sorted(set(data) - set(schema))
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), list(schema), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise where.error(
            f"{prefix}{unknown[0]}",
            f"unknown key '{prefix}{unknown[0]}'{hint}; allowed in '{name}': {', '.join(schema)}",
        )
    values = {}
    for k, spec in schema.items():
        dotted = f"{prefix}{k}"
        if k not in data and isinstance(spec, Key) and spec.default is not None:
            values[k] = spec.default
            continue
        if k not in data and isinstance(spec, dict) and _all_default(spec):  # an optional section
            values[k] = _build(spec, {}, dotted + ".", where, root)
            continue
        if k not in data:
            raise where.error(name, f"missing key '{dotted}'" + (f" ({spec.doc})" if isinstance(spec, Key) else ""))
        if isinstance(spec, dict):
            values[k] = _build(spec, data[k], dotted + ".", where, root)
        else:
            values[k] = _check_value(spec, dotted, data[k], where, root)
    return Section(name, values)


def _all_default(schema: dict) -> bool:
    """True if every key of a section (and its subsections) has a default: the section may be left out."""
    return all(_all_default(v) if isinstance(v, dict) else v.default is not None for v in schema.values())


def online_cpus() -> list[int]:
    """The machine's online CPUs (``/sys/devices/system/cpu/online``; else 0..cpu_count-1)."""
    try:
        text = Path("/sys/devices/system/cpu/online").read_text().strip()
        cpus = []
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            cpus.extend(range(int(lo), int(hi or lo) + 1))
        return cpus
    except (OSError, ValueError):
        return list(range(os.cpu_count() or 1))


def _ranges(cpus: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    out, start = [], None
    for i, c in enumerate(cpus):
        if start is None:
            start = c
        if i + 1 == len(cpus) or cpus[i + 1] != c + 1:
            out.append(f"{start}" if start == c else f"{start}-{c}")
            start = None
    return ",".join(out)


def _cross_checks(conf: Section, where: _Where) -> None:
    here = online_cpus()
    for key in ("camsim_cpus", "chain_cpus"):
        bad = [c for c in conf.loop[key] if c not in here]
        if bad:
            raise where.error(f"loop.{key}", f"loop.{key} = {list(conf.loop[key])}: CPU {bad[0]} is not online "
                                             f"on this machine; its CPUs are {_ranges(here)}")
    c = conf.control
    if c.svd_modes > c.nmodes:
        raise where.error("control.svd_modes", f"control.svd_modes = {c.svd_modes} exceeds control.nmodes = {c.nmodes}",
                          "control.nmodes")
    if c.basis == "lwe" and c.nmodes > 12:
        raise where.error("control.nmodes", f"control.nmodes = {c.nmodes} but the lwe basis has 12 modes", "control.basis")
    d = conf.disturb
    if d.modes > d.nmodes:
        raise where.error("disturb.modes", f"disturb.modes = {d.modes} exceeds disturb.nmodes = {d.nmodes}", "disturb.nmodes")
    if d.basis == "lwe" and d.nmodes > 12:
        raise where.error("disturb.nmodes", f"disturb.nmodes = {d.nmodes} but the lwe basis has 12 modes", "disturb.basis")
    lg = conf.logger
    if not lg.streams:
        raise where.error("logger.streams", "logger.streams is empty; name at least one stream (e.g. [wfssig])")
    if lg.seconds == 0 and lg.frames == 0:
        raise where.error("logger.seconds", "logger.seconds and logger.frames are both 0; set one of them", "logger.frames")
    dm = conf.optics.dm
    if c.basis == "hadamard" and c.nmodes > dm.actuators**2:
        raise where.error("control.nmodes", f"control.nmodes = {c.nmodes} exceeds the {dm.actuators**2} actuators",
                          "control.basis", "optics.dm.actuators")
    if dm.actuators_across_pupil > dm.actuators:
        raise where.error(
            "optics.dm.actuators_across_pupil",
            f"optics.dm.actuators_across_pupil = {dm.actuators_across_pupil} exceeds optics.dm.actuators = {dm.actuators}",
            "optics.dm.actuators",
        )
    _access_checks(conf.zenoh.access, where)
    if conf.optics.lantern.model == "realistic":
        from rtc.optics.taper import check_conf

        for key, message in check_conf(conf):
            raise where.error(key, message)
    transfer = conf.optics.lantern.transfer
    if transfer != "haar":
        p = Path(transfer)
        p = p if p.is_absolute() else PROJECT_ROOT / p
        if not p.is_file():
            raise where.error(
                "optics.lantern.transfer",
                f"optics.lantern.transfer = {transfer!r}: no such file ({p}); use \"haar\" or a path to a .npy file",
            )


_USER = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


def _access_checks(a: Section, where: _Where) -> None:
    for role in ("viewers", "operators"):
        bad = [u for u in a[role] if not _USER.fullmatch(u)]
        if bad:
            raise where.error(f"zenoh.access.{role}", f"zenoh.access.{role}: user {bad[0]!r} is not a user name "
                                                      "(letters, digits, _ . -, at most 64)")
    both = sorted(set(a.viewers) & set(a.operators))
    if both:
        raise where.error("zenoh.access.operators", f"zenoh.access: user {both[0]!r} is both a viewer and an "
                                                    "operator; list each user under one role", "zenoh.access.viewers")
    if a.enabled and not (a.viewers or a.operators):
        raise where.error("zenoh.access.enabled", "zenoh.access.enabled is true but no user has a role; "
                                                  "list users under zenoh.access.viewers and operators",
                          "zenoh.access.viewers", "zenoh.access.operators")


def _long_number_line(node: Any) -> int | None:
    """The line of the first scalar of more than 4300 digits under `node` (None if there is none)."""
    todo = [node]
    while todo:
        n = todo.pop(0)
        if isinstance(n, yaml.ScalarNode) and sum(c.isdigit() for c in n.value) > 4300:
            return n.start_mark.line + 1
        if isinstance(n, yaml.MappingNode):
            todo.extend(v for pair in n.value for v in pair)
        elif isinstance(n, yaml.SequenceNode):
            todo.extend(n.value)
    return None


def _parse(text: str, source: str) -> tuple[yaml.Node | None, Any]:
    """The YAML node tree (for line numbers) and data of one file."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        return node, yaml.safe_load(text)
    except ValueError as exc:  # an integer of more than 4300 digits: Python's int() refuses to parse it
        line = _long_number_line(node)
        raise ConfigError(f"{source}{f', line {line}' if line else ''}: a number is too long ({exc})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{source}{at}: not valid YAML ({problem})") from None


def _read(p: Path) -> str:
    try:
        return p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such conf file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read conf file ({exc.strerror})") from None


def _shown(p: Path) -> str:
    """A conf file's path as messages give it: from the project root when it is inside."""
    try:
        return str(p.relative_to(PROJECT_ROOT))
    except ValueError:
        return str(p)


def _layers(text: str, source: str, folder: Path, chain: tuple[Path, ...] = ()) -> list[tuple[str, Any, Any]]:
    """(source, node, data) of a conf and of its bases, the deepest base first.

    A conf naming ``base: FILE`` (relative to its own folder) is that file with this one's keys on
    top (`_merged`)."""
    node, data = _parse(text, source)
    if not isinstance(data, dict) or "base" not in data:
        return [(source, node, data)]
    where = _Where(source, node)
    base = data.pop("base")
    if not isinstance(base, str) or not base.strip():
        raise where.error("base", f"base must name another conf file (relative to {folder}), got {base!r}")
    base = base.strip()
    path = (folder / base).resolve()
    if path in chain:
        cycle = " -> ".join(_shown(p) for p in (*chain, path))
        raise where.error("base", f"base {base}: the bases go round in a circle ({cycle})")
    if not path.is_file():
        raise where.error("base", f"base {base}: no such conf file ({path}); a copy of a conf that names a base "
                                  "needs the base beside it, or an absolute base:")
    under = _layers(_read(path), _shown(path), path.parent, (*chain, path))
    if not isinstance(under[-1][2], dict):
        raise where.error("base", f"base {base}: {_shown(path)} is not a conf (empty, or not a mapping of sections)")
    return [*under, (source, node, data)]


def _merged(under: Any, over: Any) -> Any:
    """``over`` on top of ``under``: mappings key by key (recursively); anything else (a number, a
    string, a list) replaces what was under."""
    if not (isinstance(under, dict) and isinstance(over, dict)):
        return over
    out = dict(under)
    for k, v in over.items():
        out[k] = _merged(under[k], v) if k in under else v
    return out


def _file_layers(path: str | Path | None) -> tuple[Path, list[tuple[str, Any, Any]]]:
    """The conf file (default `conf/plwfs.yaml`) and its layers (`_layers`)."""
    p = Path(path) if path is not None else DEFAULT_CONF
    return p, _layers(_read(p), str(p), p.resolve().parent, (p.resolve(),))


def _all_merged(layers: list[tuple[str, Any, Any]]) -> Any:
    data: Any = {}
    for _, _, d in layers:
        data = _merged(data, d)
    return data


def _from_layers(layers: list[tuple[str, Any, Any]]) -> tuple[Section, _Where]:
    source = layers[-1][0]
    if layers[-1][2] is None:
        raise ConfigError(f"{source}: empty conf; expected the sections {', '.join(SCHEMA)}")
    where = _Where(source)
    for src, node, _ in layers:
        if node is not None:
            where.add(src, node)
    conf = _build(SCHEMA, _all_merged(layers), "", where, PROJECT_ROOT)
    _cross_checks(conf, where)
    return conf, where


def loads(text: str, source: str = "<string>", folder: Path | None = None) -> Section:
    """Validate YAML text against the schema and return the conf tree (a ``base:`` is read
    relative to `folder`, default the project's conf folder).

    Raises
    ------
    ConfigError
        One line naming the source, line, key, value and what is allowed.
    """
    return _from_layers(_layers(text, source, folder or DEFAULT_CONF.parent))[0]


def load(path: str | Path | None = None) -> Section:
    """Load and validate a loop conf file (default `conf/plwfs.yaml`), on top of its base if it
    names one (``base: plwfs.yaml``, relative to its own folder).

    Parameters
    ----------
    path : str or Path, optional
        The YAML file. Relative paths inside it are resolved against the project root.
    """
    return load_with_origins(path)[0]


def load_with_origins(path: str | Path | None = None) -> tuple[Section, dict[str, str]]:
    """`load`, and where each key of the file (or of its bases) was set: dotted key -> "FILE, line N".
    A key in none of them has its schema default (``rtc conf`` shows both)."""
    p, layers = _file_layers(path)
    conf, where = _from_layers(layers)
    object.__getattribute__(conf, "_d")["path"] = p.resolve()
    return conf, {k: f"{src}, line {line}" for k, (src, line, _) in where.at.items()}


def raw(path: str | Path | None = None) -> Any:
    """A conf file's plain data with its bases merged in (no ``base`` key), not validated: what a
    tool edits to write a conf of its own (`yaml.safe_dump`) that `load` then checks."""
    return _all_merged(_file_layers(path)[1])


def section_hash(conf: Section, *sections: str) -> str:
    """A short hash of the named sections (dotted names allowed) plus loop.seed.

    Calibration products and the optical-model cache record it, so a product made for another
    conf is refused.
    """
    parts = {"loop.seed": conf.loop.seed}
    for name in sections or ("optics",):
        node: Any = conf
        for piece in name.split("."):
            node = node[piece]
        parts[name] = _plain(node)
        for dotted in HASH_UNLESS_SET:  # keys added since products were made: hashed only when set
            head, _, rest = dotted.partition(".")
            if name == head:
                _drop_default(parts[name], rest.split("."), _schema_key(dotted).default)
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


HASH_UNLESS_SET = ("optics.lantern.port_layout",)  # not the model's optics: an unset one leaves the hash as it was


def _schema_key(dotted: str) -> Key:
    node: Any = SCHEMA
    for piece in dotted.split("."):
        node = node[piece]
    return node


def _drop_default(tree: dict, path: list[str], default: Any) -> None:
    for piece in path[:-1]:
        tree = tree.get(piece, {})
    if tree.get(path[-1], None) == default:
        tree.pop(path[-1], None)


def wfs_signals(conf: Section) -> int:
    """Signals the WFS gives per frame (wfssig's length, cmat's columns): one per lantern port and
    spectral channel (`optics.detector.spectral_channels`, rtc.optics.detector)."""
    return conf.optics.lantern.ports * conf.optics.detector.spectral_channels


def controlled_modes(conf: Section) -> int:
    """Modes the loop controls: the SVD control modes if `control.svd_modes` is set, else the basis count."""
    return conf.control.svd_modes or conf.control.nmodes
