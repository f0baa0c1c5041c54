"""The dashboard's one zenoh client: everything the pages show, gathered in one thread.

One `Hub` per dashboard server, whatever the number of open pages: it subscribes to the loop's
telemetry, to the images the gateway publishes for viewers (``conf.dashboard.views``, and the
view of each DM channel a page shows, see rtc/gateway/views.py) and to the batched modal streams
(``modeval``, ``modecmd`` of ``conf.zenoh.streams``); it polls the parameters the controls show,
the liveliness tokens and the dark (for the port fluxes); and every few seconds it computes the
modal PSDs of the current regime. Pages read `snapshot`-style accessors under the hub's lock and
act through `set` and `action` (the gateway's validated paths, as ``rtc set`` does).

The client is opened by `rtc.dashboard.access.open_client`, the CLI's own path, so the zenoh
credentials and the role come from the conf. When the gateway goes away the hub says so
(`link`), and reconnects when it comes back.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np

from rtc.config import controlled_modes
from rtc.dashboard import access
from rtc.dashboard.analysis import ModalRing, Spectrum, spectrum
from rtc.gateway import telemetry
from rtc.runtime.osthread import name_os_thread

__all__ = ["Hub", "Regime", "MODAL", "STALE_S", "CYCLE_S"]

MODAL = ("modeval", "modecmd")  # batched modal streams shown as strip charts (modeval also gives the PSDs)
ALWAYS = ("modeval",)  # subscribed to with no page open too: the PSDs (and the open-loop reference) go on
HELPER_PARAMS = (("disturb", "on"), ("logger", "record"))
STALE_S = 1.0  # s: telemetry older than this means the process (or the gateway) stopped talking
RING_S = 20.0  # s of modal frames kept
PSD_NPERSEG = 1024  # frames per Welch segment (about 1 Hz resolution at 1 kHz)
PSD_MAX_S = 8.0  # s of frames in one PSD
PSD_EVERY_S = 2.0  # s between PSD updates
SETTLE_S = 0.5  # s after a regime change before its frames count
_PARAM_EVERY_S = 2.0  # s: a set made elsewhere (rtc set) shows within this; the page's own sets at once
_LIVE_EVERY_S = 1.0
_PAGES_EVERY_S = 0.1  # s: what a new page (or its new DM channel) shows is subscribed to within this
_DARK_EVERY_S = 5.0
_RECONNECT_S = 2.0
CYCLE_S = 0.1  # s, the hub's cycle: every subscriber drained, then what is due (the pages refresh at this rate)


@dataclasses.dataclass(frozen=True)
class Regime:
    """What the loop's PSD depends on: closed or open, the gains and leaks, the disturbance."""

    closed: bool
    gain: float
    leak: float
    mode_gain: tuple
    mode_leak: tuple
    disturb: bool


class Hub:
    """The loop as the dashboard sees it (thread-safe; `start` once, `close` at the end).

    Parameters
    ----------
    conf : Section
        The loop conf (loop name, gateway endpoint, credentials, streams, rate, geometry).
    connect : list of str, optional
        Zenoh endpoints (the gateway or a router) instead of the conf's ``zenoh.listen``.
    viewer : bool
        View only: the role is ``viewer`` whatever the session's (a wall display).
    """

    def __init__(self, conf: Any, connect: list[str] | None = None, viewer: bool = False):
        self.conf = conf
        self.loop = conf.loop.name
        self.rate_hz = float(conf.loop.rate_hz)
        self.nmodes = controlled_modes(conf)
        self._connect = connect
        self._viewer = viewer
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._client = None
        self._opened = 0.0
        self.role, self.role_from = "unknown", ""
        self.link = "connecting"  # connected | unreachable: <why> | connecting
        self.last_error = ""  # the last failed poll (shown on the page), e.g. a query timeout
        self.telemetry: dict[str, tuple[dict, float]] = {}  # proc -> (record, monotonic time received)
        self.live: set[str] = set()
        self.images: dict[str, tuple[int, dict, np.ndarray]] = {}  # view -> (version, header, frame)
        self.rings = {n: ModalRing(int(RING_S * self.rate_hz)) for n in MODAL}
        self.params: dict[tuple[str, str], Any] = {}
        self.param_records: dict[tuple[str, str], dict] = {}
        self.pages = 0  # pages open
        self.wanted_channels: dict[int, int] = {}  # DM channel -> pages showing it
        self._page_subs: set[str] = set()  # streams subscribed to only while a page is open (in `_subs`)
        self.dark: np.ndarray | None = None
        self.calib: dict | None = None
        self.regime: Regime | None = None
        self.regime_cnt = 0  # frames of the current regime count from this counter on
        self.closed_psd: Spectrum | None = None
        self.open_psd: Spectrum | None = None
        self.open_regime: Regime | None = None
        self.psd_version = 0
        self.stream_messages = 0
        self.fluxes: np.ndarray | None = None  # port fluxes of the latest camera frame (dark subtracted)
        from rtc.calib.portmap import port_geometry
        from rtc.exp.dynamic import loop_latency

        # (ports, 2) row, col of the lantern's outputs on the camera, their footprints' radii (px) and masks:
        # the measured port map if the calibration folder has one, else the detector geometry's
        self.spots, self.radii, self._photometry, self.ports_from = port_geometry(conf)
        self._no_ref = np.zeros(self._photometry.nports, np.float32)
        self.port_fluxes(np.zeros(self._photometry.frame_shape, np.float32))  # compiled (or off numba's cache) now, not live
        from scipy.signal import welch  # noqa: F401  the PSDs': imported now (seconds under load), not at the first live one
        self.tau_s, self.tau_from = loop_latency(conf)  # the appendix-B model's latency
        self._thread = threading.Thread(target=self._run, name="dashboard-hub", daemon=True)

    # ------------------------------------------------------------------ life
    def start(self) -> Hub:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._drop_client()

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client.close()
            except Exception:
                pass

    def _open(self) -> bool:
        try:
            client = access.open_client(self.conf, self._connect)
        except Exception as exc:
            with self.lock:
                self.link = f"unreachable: {exc}"
            return False
        self._subs = {"telemetry": client.subscribe_telemetry("*", capacity=256)}
        # FIFO subscribers block the session when full: room for a minute of messages, drained every cycle
        for name in ALWAYS:
            self._subs[name] = client.subscribe_stream(name, capacity=1024)
        self._page_subs = set()  # (the old client's subscribers went with it; `_follow_pages` makes them again)
        with self.lock:
            self._client = client
            self._opened = time.monotonic()
            self.role, self.role_from = (("viewer", "view-only dashboard (--viewer)") if self._viewer
                                         else access.role(client, self.conf))
            self.link = "connected"
        return True

    def _run(self) -> None:
        name_os_thread(self._thread.name)  # its CPU apart from the page's (bench.dashboard)
        due: dict[str, float] = {}
        next_cycle = time.monotonic()
        while not self._stop.is_set():
            if self._client is None and not self._open():
                self._stop.wait(_RECONNECT_S)
                continue
            now = time.monotonic()
            self._step("receive", self._drain)
            for what, every, fn in (("params", _PARAM_EVERY_S, self._poll_params),
                                    ("live", _LIVE_EVERY_S, self._poll_live),
                                    ("pages", _PAGES_EVERY_S, self._follow_pages),
                                    ("dark", _DARK_EVERY_S, self._poll_dark),
                                    ("psd", PSD_EVERY_S, self._update_psd)):
                if now >= due.get(what, 0.0):
                    due[what] = now + every
                    self._step(what, fn)
            if self._silent_for() > 3 * _RECONNECT_S:  # gateway gone (or restarted): a fresh session
                self._drop_client()
                with self.lock:
                    self.link = "unreachable: no telemetry from the gateway"
                continue
            # one cycle per page refresh, whatever the message rate: the subscribers' FIFOs hold what
            # came meanwhile (a cycle a message cost more than the messages themselves)
            next_cycle = max(next_cycle + CYCLE_S, time.monotonic())
            self._stop.wait(next_cycle - time.monotonic())

    def _step(self, what: str, fn, *args: Any) -> Any:
        """Run one part of the cycle; a failure (a query timing out on a busy machine, a bad message)
        is kept in `last_error` and the cycle goes on: only silence means the gateway is gone."""
        try:
            return fn(*args)
        except Exception as exc:
            with self.lock:
                self.last_error = f"{what}: {type(exc).__name__}: {exc}"
            return None

    def _silent_for(self) -> float:
        with self.lock:
            newest = max((t for _, t in self.telemetry.values()), default=self._opened)
        return time.monotonic() - max(newest, self._opened)

    # ------------------------------------------------------------------ receiving
    def _drain(self) -> int:
        """Every message waiting, one subscriber after the other. A message that fails to decode or
        to draw is lost alone (kept in `last_error`): the other subscribers are still drained, or
        their FIFOs would fill and block the session."""
        n = self._step("receive telemetry", self._drain_telemetry) or 0
        for name in (*ALWAYS, *sorted(self._page_subs)):
            if name in MODAL:
                n += self._step(f"receive {name}", self._drain_stream, name, self._put_modal) or 0
            else:
                n += self._step(f"receive {name}", self._drain_stream, name, self._put_image, True) or 0
        return n

    def _drain_telemetry(self) -> int:
        sub, n = self._subs["telemetry"], 0
        while (sample := sub.try_recv()) is not None:
            n += 1
            rec = telemetry.decode(sample.payload.to_bytes())
            with self.lock:
                moved = rec["proc"] == "ctrl" and rec.get("state") != self._ctrl_state()
                self.telemetry[rec["proc"]] = (rec, time.monotonic())
                if moved:  # ctrl opened or closed (the page, the CLI, the watchdog): a new regime now
                    self._track_regime()
        return n

    def _drain_stream(self, name: str, put, newest_only: bool = False) -> int:
        """Every waiting message of stream `name` to `put`; ``newest_only``: only the newest one is
        decoded (an image superseded within a cycle is never shown)."""
        client, sub, n, newest = self._client, self._subs[name], 0, None
        while (sample := sub.try_recv()) is not None:
            n += 1
            if newest_only:
                newest = sample
            else:
                put(name, *client.decode_stream(sample))
        if newest is not None:
            put(name, *client.decode_stream(newest))
        return n

    def _put_modal(self, name: str, head: dict, frames: np.ndarray) -> None:
        with self.lock:
            self.rings[name].append(int(head["first_cnt"]), frames.reshape(len(frames), -1))
            self.stream_messages += 1

    def port_fluxes(self, frame: np.ndarray) -> np.ndarray:
        """Port fluxes of camera frame `frame` minus the loop's dark (zero until read): wfsproc's
        photometry (`rtc.frame.wfs.Photometry`, the measured port map's matched filters or `spot_masks`), not
        normalised."""
        dark = self.dark
        if dark is None or dark.shape != frame.shape:
            dark = np.zeros(frame.shape, np.float32)
        out = np.zeros(self._photometry.nports, np.float32)
        total = self._photometry.compute_into(frame, dark, self._no_ref, out)  # out = flux / total - 0
        return out * np.float32(total)

    def _put_image(self, name: str, head: dict, frames: np.ndarray) -> None:
        with self.lock:  # (only this thread writes the images)
            version, old, _ = self.images.get(name, (0, None, None))
        if old is not None and head.get("first_time_ns") is not None and all(
                old.get(k) == head.get(k) for k in ("stream", "first_cnt", "first_time_ns")):
            return  # the frame shown already (a keepalive, a static DM channel polled again): nothing new
        frame = np.array(frames[-1], np.float32)  # a writable copy (a decoded message is read-only)
        flux = self.port_fluxes(frame) if name == "wfsim" else None
        with self.lock:
            self.images[name] = (version + 1, head, frame)
            if flux is not None:
                self.fluxes = flux

    def _poll_params(self) -> None:
        client = self._client
        recs = {}
        for proc in ("ctrl", *(p for p, _ in HELPER_PARAMS if p in self.live)):  # one query per process
            try:
                recs.update({(proc, r["name"]): r for r in client.params(proc)})
            except Exception:
                pass
        calib = None
        try:
            calib = client.action_status("calib")
        except Exception:
            pass
        with self.lock:
            self.param_records.update(recs)
            for key, rec in recs.items():
                self.params[key] = rec["value"]
            for proc, name in HELPER_PARAMS:
                if proc not in self.live:
                    self.params.pop((proc, name), None)
            self.calib = calib
            self._track_regime()

    def _poll_live(self) -> None:
        live = set(self._client.live())
        with self.lock:
            self.live = live

    def _follow_pages(self) -> None:
        """While a page is open, subscribe to what only pages show: the images of
        ``dashboard.views``, the modal streams but `ALWAYS` (the strip charts), and the view of
        each DM channel a page shows; drop them when no page shows them any more (the gateway reads
        and publishes a stream only while someone subscribes: with no page open, it and the hub
        spend nothing on them). What was kept of a dropped stream is forgotten, so a page opened
        later starts from its new frames."""
        with self.lock:
            wanted = {f"dmdisp{c:02d}" for c, n in self.wanted_channels.items() if n > 0}
            if self.pages > 0:
                wanted |= {*self.conf.dashboard.views, *MODAL}
        wanted -= set(ALWAYS)
        client = self._client
        for name in sorted(wanted - self._page_subs):
            self._subs[name] = client.subscribe_stream(name, capacity=1024 if name in MODAL else 64)
            self._page_subs.add(name)
        for name in sorted(self._page_subs - wanted):
            self._page_subs.discard(name)
            client.unsubscribe(self._subs.pop(name))
            with self.lock:
                if name in MODAL:
                    self.rings[name] = ModalRing(self.rings[name].capacity)
                self.images.pop(name, None)

    def _poll_dark(self) -> None:
        try:
            _, frame = self._client.view("wfsdark")
        except Exception:
            return
        with self.lock:
            self.dark = np.array(frame, np.float32)

    # ------------------------------------------------------------------ PSDs
    def _track_regime(self) -> None:
        """(Under the lock.) A change of loop state, gain, leak or disturbance starts a new regime."""
        p = self.params
        if ("ctrl", "loop") not in p:
            return
        closed = bool(p[("ctrl", "loop")]) and self._ctrl_state() == "running"
        regime = Regime(closed, float(p[("ctrl", "gain")]), float(p[("ctrl", "leak")]),
                        tuple(p[("ctrl", "mode_gain")]), tuple(p[("ctrl", "mode_leak")]),
                        bool(p.get(("disturb", "on"), False)) and "disturb" in self.live)
        if regime != self.regime:
            self.regime = regime
            self.regime_cnt = self.rings["modeval"].last_cnt + int(SETTLE_S * self.rate_hz)
            self.closed_psd = None

    def _ctrl_state(self) -> str:
        rec = self.telemetry.get("ctrl")
        return rec[0].get("state", "") if rec else ""

    def _update_psd(self) -> None:
        with self.lock:
            if self.regime is None:
                return
            cnt, vals = self.rings["modeval"].run(self.regime_cnt)
            regime = self.regime
        spec = spectrum(cnt, vals, self.rate_hz, PSD_NPERSEG, int(PSD_MAX_S * self.rate_hz))
        if spec is None:
            return
        with self.lock:
            if regime != self.regime:
                return
            if regime.closed:
                self.closed_psd = spec
            else:  # open loop: the reference of the rejection (kept when the loop closes)
                self.open_psd, self.open_regime = spec, regime
            self.psd_version += 1

    # ------------------------------------------------------------------ for the pages
    def want_page(self, delta: int) -> None:
        """A page opens (+1) or closes (-1)."""
        with self.lock:
            self.pages = max(0, self.pages + delta)

    def want_channel(self, channel: int, delta: int) -> None:
        """A page starts (+1) or stops (-1) showing DM channel `channel`."""
        with self.lock:
            self.wanted_channels[channel] = max(0, self.wanted_channels.get(channel, 0) + delta)

    def client(self):
        """The current client, or raise if the gateway is unreachable."""
        client = self._client
        if client is None:
            from rtc.gateway.errors import UnreachableError

            raise UnreachableError(f"the gateway of loop {self.loop} is unreachable ({self.link})")
        return client

    def set(self, proc: str, name: str, value: Any) -> dict:
        """`Client.set` (validated by the gateway: the same path as ``rtc set``); the applied record."""
        rec = self.client().set(proc, name, value)
        with self.lock:
            self.params[(proc, name)] = rec["value"]
            self.param_records[(proc, name)] = rec
            self._track_regime()
        return rec

    def action(self, name: str, **args: Any) -> dict:
        """`Client.action`: an action on the RTC machine; its status record."""
        return self.client().action(name, **args)
