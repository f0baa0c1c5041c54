"""One dashboard page (a Bokeh document): what the hub knows, drawn and refreshed at 10 Hz.

Every page reads the server's one `Hub` and never talks to zenoh itself; its controls call
`Hub.set` (the gateway's validated parameter path, as ``rtc set``) and `Hub.action` in a worker
thread, and show the answer, or the refusal and its reason, in the message line. Widgets carry
CSS classes ``dash-*`` (the browser tests find them by those).
"""

from __future__ import annotations

import html
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any

import numpy as np
from bokeh.core.property.validation import without_property_validation
from bokeh.layouts import column, row
from bokeh.models import (
    Button,
    ColorBar,
    ColumnDataSource,
    DataRange1d,
    Div,
    GlyphRenderer,
    InlineStyleSheet,
    LabelSet,
    LinearColorMapper,
    Range1d,
    Select,
    TextInput,
)
from bokeh.palettes import Category10_10, Greys256, RdBu11, interp_palette
from bokeh.plotting import figure

from rtc.cli.params import parse_value
from rtc.dashboard import access
from rtc.dashboard.analysis import StripBinner, measured_rejection, model_rejection
from rtc.dashboard.batching import Floats
from rtc.dashboard.hub import CYCLE_S, MODAL, STALE_S, Hub

__all__ = ["build", "PERIOD_MS", "STRIP_S", "STRIP_BIN_FRAMES", "state_view"]

PERIOD_MS = round(1000 * CYCLE_S)  # page refresh, the hub's cycle (telemetry comes at 10 Hz)
STRIP_S = 5.0  # s shown by the strip charts
STRIP_BIN_FRAMES = 20  # frames averaged per strip-chart point (50 points/s at 1 kHz)
CHANNELS = {0: "flat", 1: "loop (ctrl)", 2: "injection", 3: "disturbance", 4: "calibration probe",
            5: "free", 6: "free", 7: "free"}
_COLOURS = {"running": "#1a7f37", "closed": "#1a7f37", "open": "#0969da", "waiting": "#bf8700",
            "held": "#d4670a", "starting": "#6e7781", "error": "#cf222e", "stopped": "#cf222e",
            "watchdog": "#cf222e", "dead": "#cf222e", "silent": "#cf222e"}
_DIVERGING = interp_palette(RdBu11[::-1], 256)  # blue negative, red positive
_EXECUTOR = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dash-control")
_CSS = """
table.dash {border-collapse: collapse; font: 13px monospace;}
table.dash td, table.dash th {padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: right;}
table.dash td:first-child, table.dash th:first-child {text-align: left;}
.badge {color: white; padding: 1px 6px; border-radius: 3px; font-weight: bold;}
"""  # one style sheet per page, sent with the document, not with every refresh of the table
_READOUT_S = 0.5  # s between two refreshes of a number shown beside an image (the DM peak)
_RESCALE = 0.1  # a colour scale follows its image only when the image's range moved by more than this fraction


def state_view(proc: str, rec: dict | None, age: float | None, token: bool) -> tuple[str, str]:
    """(label, colour key) of a process at a glance: closed/open for ctrl, watchdog, held, silent, dead."""
    if rec is None:
        return ("no telemetry", "silent") if token else ("dead", "dead")
    if age is not None and age > STALE_S:
        return f"stopped (silent {age:.1f} s)", "silent"
    if not rec.get("alive") or not token:
        return "dead", "dead"
    state, reason = rec.get("state", "?"), rec.get("reason") or ""
    if "watchdog" in reason:
        return "WATCHDOG (opened)", "watchdog"
    if proc == "ctrl" and state in ("running", "open"):
        return ("closed", "closed") if state == "running" else ("open", "open")
    return state, state if state in _COLOURS else "starting"


def _num(v: Any, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _single(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Curves in float32: half the bytes of a message, and more digits than a log-log plot shows."""
    return {k: np.asarray(v, np.float32) for k, v in columns.items()}


def _badge(text: str, key: str) -> str:
    return f'<span class="badge" style="background:{_COLOURS.get(key, "#6e7781")}">{html.escape(text)}</span>'


class Page:
    """The widgets and figures of one document, and their refresh."""

    def __init__(self, hub: Hub, doc: Any):
        self.hub, self.doc, self.conf = hub, doc, hub.conf
        conf = self.conf
        self.stroke = float(conf.optics.dm.stroke_um)
        self.tau_s, self.tau_from = hub.tau_s, hub.tau_from
        self.spots, self.radii = hub.spots, hub.radii
        self.nports = len(self.spots)
        self._seen: dict[str, int] = {}
        self._binner = StripBinner(MODAL, STRIP_BIN_FRAMES, int(STRIP_S * hub.rate_hz / STRIP_BIN_FRAMES) + 10,
                                   squares=("modeval",))  # (the residual RMS)
        self._strip_last = 0  # bin counter of the last point shown (its clock)
        self._boxes: tuple | None = None  # what the input boxes show
        # each input box's text and the mode chosen, kept by their on_change: reading a Bokeh property
        # at every refresh cost more than the rest of the boxes' refresh
        self._typed: dict[str, str] = {}
        self._mode = 0
        self._dm_warn, self._dm_info_due = None, 0.0  # the DM peak readout: its warning, its next refresh
        self._psd_version = -1
        self._channel = 1
        self._quiet = False  # set while the page itself rewrites an input box
        self._enabled: bool | None = None  # what the controls show (enabled or not), None before the first refresh
        self._text: dict[str, str] = {}  # what `_set_text` set, by key
        self.mappers: dict[str, LinearColorMapper] = {}  # image -> its colour mapper
        self._scales: dict[str, tuple[float, float]] = {}  # image -> the (low, high) its mapper shows
        self.css = InlineStyleSheet(css=_CSS)
        hub.want_page(+1)
        hub.want_channel(self._channel, +1)
        self.img_src = {name: ColumnDataSource({"image": [np.zeros(shape, np.float32)]})
                        for name, shape in self._image_shapes().items()}  # a table per image: only a new one is sent
        self.root = column(self._header(), self._procs(), row(self._wfs(), self._dm()),
                           row(self._strips(), self._spectra()), self._controls())
        self._one_way(self.root)
        doc.add_root(self.root)
        doc.title = f"plwfs-rtc {hub.loop}"
        doc.add_periodic_callback(self.tick, self._period_ms(doc))
        doc.on_session_destroyed(self._closed)

    def _closed(self, ctx: Any) -> None:
        """The page's session ended (the browser went): the hub stops what only this page showed."""
        self.hub.want_channel(self._channel, -1)
        self.hub.want_page(-1)

    def _image_shapes(self) -> dict[str, tuple[int, int]]:
        n = int(self.conf.optics.dm.actuators)
        return {"wfs": tuple(int(v) for v in self.conf.optics.detector.shape), "dm": (n, n), "ch": (n, n)}

    @staticmethod
    def _one_way(root: Any) -> None:
        """Nothing the browser computes (auto ranges, plot sizes) is sent back: only the controls'
        values are (a strip chart's following range was a message from the browser at every refresh).
        And no glyph models for states the page never shows (muted, not selected): BokehJS makes
        them when needed, and every model of the document is walked by every message."""
        for model in root.references():
            if isinstance(model, GlyphRenderer):
                model.nonselection_glyph, model.muted_glyph = "auto", "auto"
        for model in root.references():
            if not isinstance(model, (Button, Select, TextInput)):
                model.syncable = False

    @staticmethod
    def _period_ms(doc: Any) -> int:
        """The page's refresh period: `PERIOD_MS`, or ``?period_ms=N`` (100..5000) for a slow link or browser."""
        try:
            raw = doc.session_context.request.arguments.get("period_ms", [b""])[0]
            return min(5000, max(PERIOD_MS, int(raw))) if raw else PERIOD_MS
        except (AttributeError, ValueError, TypeError):
            return PERIOD_MS

    # ------------------------------------------------------------------ layout
    def _header(self):
        self.header = Div(text="", css_classes=["dash-header"], width=1300, stylesheets=[self.css])
        return self.header

    def _procs(self):
        # the residual and the process table change at every refresh: one Div, one message
        self.proc_div = Div(text="", css_classes=["dash-procs"], width=1300, stylesheets=[self.css])
        return self.proc_div

    def _image_fig(self, title: str, col: str, palette, low: float, high: float, css: str, units: str):
        """The figure of image `col` ("wfs", "dm", "ch"), its colours from `low` to `high` (its mapper
        in `mappers`, rescaled by `_rescale`)."""
        mapper = self.mappers[col] = LinearColorMapper(palette=palette, low=low, high=high)
        self._scales[col] = (low, high)
        h, w = self._image_shapes()[col]
        fig = figure(title=title, width=360, height=340, x_range=Range1d(0, w), y_range=Range1d(h, 0),
                     tools="hover,reset,save", toolbar_location="right", match_aspect=True,
                     css_classes=[css], tooltips=[("row, col", "$y{0}, $x{0}"), (units, "@image")])
        fig.image(image="image", x=0, y=0, dw=w, dh=h, color_mapper=mapper, source=self.img_src[col])  # row 0 at the top
        fig.add_layout(ColorBar(color_mapper=mapper, title=units, width=10), "right")
        return fig

    def _wfs(self):
        fig = self._image_fig("WFS camera (ADU) and the lantern's ports", "wfs", Greys256, 0.0, 1.0, "dash-wfs", "ADU")
        ports = ColumnDataSource({"x": self.spots[:, 1] + 0.5, "y": self.spots[:, 0] + 0.5, "r": self.radii,
                                  "label": [str(k) for k in range(self.nports)]})
        fig.circle(x="x", y="y", radius="r", fill_alpha=0, line_color="#ff4040", line_width=1, source=ports)
        fig.add_layout(LabelSet(x="x", y="y", text="label", source=ports, text_color="#ff8080", text_font_size="8pt",
                                x_offset=4, y_offset=4))
        self._ports = list(range(self.nports))
        self.flux_src = ColumnDataSource({"port": self._ports, "flux": np.zeros(self.nports, np.float32)})
        ff = figure(title="port fluxes (photo-electrons, dark subtracted)", width=360, height=340,
                    tools="hover,save", toolbar_location="right", css_classes=["dash-flux"],
                    tooltips=[("port", "@port"), ("flux", "@flux{0.0}")])
        ff.vbar(x="port", top="flux", width=0.8, source=self.flux_src, color="#d4670a")
        ff.xaxis.axis_label = "port"
        return row(fig, ff)

    def _dm(self):
        s = self.stroke
        # colour scales symmetric about 0 and fitted to each map (a 10 nm shape on a 1 um stroke shows);
        # the stroke limits are in the titles and the peak line
        tot = self._image_fig(f"DM total (um; stroke +-{s:g} um)", "dm", _DIVERGING, -s, s, "dash-dm", "um")
        ch = self._image_fig("DM channel", "ch", _DIVERGING, -s, s, "dash-dmch", "um")
        self.tot_fig, self.ch_fig = tot, ch
        self.channel_select = Select(title="DM channel", value=f"{self._channel:02d}", width=200,
                                     options=[(f"{c:02d}", f"{c:02d} {what}") for c, what in CHANNELS.items()],
                                     css_classes=["dash-channel"])
        self.channel_select.on_change("value", self._on_channel)
        self.dm_info = Div(text="", css_classes=["dash-dminfo"], width=300)
        return column(row(tot, ch), row(self.channel_select, self.dm_info))

    def _strip(self, title: str, y_label: str, css: str, columns: dict[str, str]):
        """A strip chart of the page's one strip table: a line per {column: legend} of `columns`."""
        fig = figure(title=title, width=420, height=230, x_range=DataRange1d(follow="end", follow_interval=STRIP_S,
                                                                             range_padding=0),
                     tools="save,reset", css_classes=[css])
        for k, (col, label) in enumerate(columns.items()):
            legend = {"legend_label": label} if len(columns) > 1 else {}
            fig.line(x="t", y=col, source=self.strip_src, color=Category10_10[k % 10], **legend)
        fig.xaxis.axis_label = "s (camera clock)"
        fig.yaxis.axis_label = y_label
        if len(columns) > 1:
            fig.legend.location, fig.legend.label_text_font_size = "top_left", "7pt"
            fig.legend.orientation = "horizontal"
        return fig

    def _strips(self):
        # one table for the three charts (a column per stream and mode, and the RMS): one message a refresh
        self.strip_cols = []  # in the order `_draw_strips` fills them: each stream's modes, the RMS after modeval's
        for name in MODAL:
            self.strip_cols += [f"{name}_m{k}" for k in range(self.hub.nmodes)] + (["rms"] if name == "modeval" else [])
        self.strip_src = ColumnDataSource({"t": [], **{c: [] for c in self.strip_cols}})
        self.strip_figs = {}
        for name, what in (("modeval", "modal residual (modeval)"), ("modecmd", "modal command (modecmd)")):
            self.strip_figs[name] = self._strip(what, "rad", f"dash-{name}",
                                                {f"{name}_m{k}": f"m{k}" for k in range(self.hub.nmodes)})
        self.rms_fig = self._strip("residual RMS (modeval)", "rad RMS", "dash-rms", {"rms": "rms"})
        return column(self.strip_figs["modeval"], self.strip_figs["modecmd"], self.rms_fig)

    def _spectra(self):
        self.psd_mode = Select(title="PSD of", value="mean", width=200, css_classes=["dash-psdmode"],
                               options=[("mean", "mean of the modes")] + [(str(k), f"mode {k}")
                                                                          for k in range(self.hub.nmodes)])
        self.psd_mode.on_change("value", lambda attr, old, new: self._draw_psd(force=True))
        self.psd_src = ColumnDataSource({"f": [], "closed": [], "open": []})
        self.rej_src = ColumnDataSource({"f": [], "measured": [], "model": []})
        pf = figure(title="closed-loop modal PSD (modeval)", width=460, height=330, x_axis_type="log",
                    y_axis_type="log", tools="save,reset,hover", css_classes=["dash-psd"])
        pf.line("f", "closed", source=self.psd_src, color="#1a7f37", legend_label="this regime")
        pf.line("f", "open", source=self.psd_src, color="#6e7781", legend_label="open loop (last)")
        pf.xaxis.axis_label, pf.yaxis.axis_label = "Hz", "rad^2/Hz"
        rf = figure(title="rejection |h_rej|^2 = PSD closed / PSD open", width=460, height=330, x_axis_type="log",
                    y_axis_type="log", tools="save,reset,hover", css_classes=["dash-rej"])
        rf.line("f", "measured", source=self.rej_src, color="#d4670a", legend_label="measured")
        rf.line("f", "model", source=self.rej_src, color="black", line_dash="dashed", legend_label="model (app. B)")
        rf.xaxis.axis_label = "Hz"
        for f in (pf, rf):
            f.legend.location, f.legend.label_text_font_size = "bottom_left", "8pt"
        self.psd_info = Div(text='<span id="psdinfo">waiting for a few seconds of modal telemetry ...</span>', width=460,
                            css_classes=["dash-psdinfo"])
        return column(self.psd_mode, pf, rf, self.psd_info)

    def _controls(self):
        b = {}
        for key, label, kind in (("close", "close loop", "success"), ("open", "open loop", "primary"),
                                 ("zero", "zero integrator", "warning"), ("inject", "inject", "default"),
                                 ("clear", "clear channel 02", "default"), ("dist_on", "start disturbance", "default"),
                                 ("dist_off", "stop disturbance", "default"), ("record", "start recording", "default"),
                                 ("calib", "run calibration", "danger")):
            b[key] = Button(label=label, button_type=kind, width=150, css_classes=[f"dash-{key}"])
        b["close"].on_click(lambda: self._do("close loop", self.hub.set, "ctrl", "loop", True))
        b["open"].on_click(lambda: self._do("open loop", self.hub.set, "ctrl", "loop", False))
        b["zero"].on_click(lambda: self._do("zero integrator", self.hub.set, "ctrl", "zero", True))
        b["inject"].on_click(self._on_inject)
        b["clear"].on_click(lambda: self._do("clear channel 02", self.hub.action, "clear"))
        b["dist_on"].on_click(lambda: self._do("start disturbance", self._disturb, True))
        b["dist_off"].on_click(lambda: self._do("stop disturbance", self._disturb, False))
        b["record"].on_click(lambda: self._do("start recording", self._record))
        b["calib"].on_click(lambda: self._do("run calibration", self.hub.action, "calib"))
        self.buttons = b
        self.inputs = {}
        for key, title in (("gain", "gain"), ("leak", "leak"), ("mode_gain", "mode gain x"),
                           ("mode_leak", "mode leak x"), ("amplitude", "amplitude (rad RMS)")):
            box = TextInput(title=title, value="", width=150, css_classes=[f"dash-{key}"])
            box.on_change("value", partial(self._on_box, key))
            self.inputs[key] = box
        self.inputs["amplitude"].value = "0.1"
        self._typed = {key: box.value for key, box in self.inputs.items()}
        self.mode_select = Select(title="mode", value=str(self._mode), width=90, css_classes=["dash-mode"],
                                  options=[str(k) for k in range(self.hub.nmodes)])
        self.mode_select.on_change("value", self._on_mode)
        self.noll_select = Select(title="Zernike (Noll)", value="2", width=120, css_classes=["dash-noll"],
                                  options=[str(k) for k in range(2, 22)])
        self.msg = Div(text='<span id="msg">ready</span>', width=900, css_classes=["dash-msg"])
        self.calib_div = Div(text="", width=420, css_classes=["dash-calibprog"])
        self.role_div = Div(text="", width=400, css_classes=["dash-role"])
        return column(
            Div(text="<b>controls</b> (each through the gateway's validated parameter path, as <tt>rtc set</tt>)"),
            row(b["close"], b["open"], b["zero"], self.inputs["gain"], self.inputs["leak"]),
            row(self.mode_select, self.inputs["mode_gain"], self.inputs["mode_leak"], self.noll_select,
                self.inputs["amplitude"], b["inject"], b["clear"]),
            row(b["dist_on"], b["dist_off"], b["record"], b["calib"], self.calib_div),
            self.msg, self.role_div)

    # ------------------------------------------------------------------ controls
    def _controls_enabled(self, enabled: bool) -> None:
        if enabled == self._enabled:
            return  # reading 16 widgets' `disabled` at every refresh cost more than the rest of the table
        self._enabled = enabled
        for w in [*self.buttons.values(), *self.inputs.values(), self.mode_select, self.noll_select]:
            w.disabled = not enabled

    def _show(self, text: str, ok: bool) -> None:
        colour = "#1a7f37" if ok else "#cf222e"
        cls = "ok" if ok else "refused"
        self.msg.text = f'<span id="msg" class="{cls}" style="color:{colour}">{html.escape(text)}</span>'

    def _do(self, what: str, fn, *args, after=None, **kwargs) -> None:
        """Run a control in a worker thread; show its answer or refusal on this page."""
        if not access.may_act(self.hub.role):
            self._show(f"{what}: refused: role {self.hub.role} may not act", False)
            return
        self._show(f"{what} ...", True)

        def work():
            try:
                out = fn(*args, **kwargs)
                text, ok = f"{what}: {self._describe(out)}", True
            except Exception as exc:
                text, ok = f"{what}: refused: {exc}", False
            self.doc.add_next_tick_callback(partial(self._done, text, ok, after))
        _EXECUTOR.submit(work)

    def _done(self, text: str, ok: bool, after) -> None:
        self._show(text, ok)
        if after is not None:
            after(ok)

    @staticmethod
    def _describe(out: Any) -> str:
        if isinstance(out, dict) and "value" in out and "name" in out:
            return f"{out['name']} = {out['value']}"
        if isinstance(out, dict) and "state" in out:
            return f"{out['state']} {out.get('message') or ''}".strip()
        return str(out)

    def _on_mode(self, attr, old, new) -> None:
        self._mode = int(new)
        self._refresh_boxes(force=True)

    def _on_box(self, key: str, attr, old, new) -> None:
        self._typed[key] = new
        if self._quiet or key == "amplitude" or new.strip() == "":
            return
        try:
            value = parse_value(new.strip())  # what `rtc set` does with its VALUE
        except Exception as exc:
            self._show(f"{key}: refused: {exc}", False)
            self._refresh_boxes(force=True)
            return
        if key in ("gain", "leak"):
            self._do(f"set ctrl.{key}", self.hub.set, "ctrl", key, value, after=lambda ok: self._refresh_boxes(force=True))
        else:
            k = self._mode
            vec = list(self.hub.params.get(("ctrl", key)) or [])
            if k >= len(vec):
                self._show(f"{key}: refused: ctrl.{key} is not known yet", False)
                return
            vec[k] = value
            self._do(f"set ctrl.{key}[{k}]", self.hub.set, "ctrl", key, vec,
                     after=lambda ok: self._refresh_boxes(force=True))

    def _on_inject(self) -> None:
        try:
            amp = float(self.inputs["amplitude"].value)
        except ValueError:
            self._show(f"inject: refused: amplitude {self.inputs['amplitude'].value!r} is not a number", False)
            return
        self._do("inject", self.hub.action, "inject", mode=int(self.noll_select.value), amplitude=amp)

    def _disturb(self, on: bool) -> dict:
        if "disturb" in self.hub.live:
            return self.hub.set("disturb", "on", on)
        if not on:
            return {"state": "done", "message": "the disturbance is not running"}
        return self.hub.action("start", proc="disturb")

    def _record(self) -> dict:
        if "logger" not in self.hub.live:
            self.hub.action("start", proc="logger")
            deadline = time.monotonic() + 10.0
            while "logger" not in self.hub.client().live() and time.monotonic() < deadline:
                time.sleep(0.1)
        rec = self.hub.set("logger", "record", True)
        return {"state": "recording", "message": f"{rec['name']} = {rec['value']} (files under the run folder's rec/)"}

    def _on_channel(self, attr, old, new) -> None:
        self.hub.want_channel(self._channel, -1)
        self._channel = int(new)
        self.hub.want_channel(self._channel, +1)
        self._seen.pop(f"dmdisp{self._channel:02d}", None)

    def _refresh_boxes(self, force: bool = False) -> None:
        """Show the current values in the boxes the user is not typing in (all of them when forced)."""
        p = self.hub.params
        k = self._mode
        want = {"gain": p.get(("ctrl", "gain")), "leak": p.get(("ctrl", "leak"))}
        for key in ("mode_gain", "mode_leak"):
            vec = p.get(("ctrl", key))
            want[key] = vec[k] if vec is not None and k < len(vec) else None
        shown = (k, tuple(want.items()), tuple(self._typed[key] == "" for key in want))
        if not force and shown == self._boxes:
            return  # nothing new to show: no property set, no message
        self._boxes = shown
        self._quiet = True
        try:
            for key, v in want.items():
                box = self.inputs[key]
                text = "" if v is None else f"{v:.6g}"
                box.title = f"{key.replace('_', ' ')} (now {text or '?'})"
                if force or self._typed[key] == "":
                    box.value = text  # (its on_change keeps `_typed`)
        finally:
            self._quiet = False

    # ------------------------------------------------------------------ refresh
    def _set_text(self, model: Any, key: str, text: str) -> None:
        """Set `model`'s ``text`` (a Div, a title) only when it changed (kept under `key`)."""
        if self._text.get(key) != text:
            self._text[key] = text
            model.text = text

    @without_property_validation  # the refresh sets values made here, of the right types: not checked again
    def tick(self) -> None:
        hub = self.hub
        now = time.monotonic()
        with hub.lock:
            tele = {p: (dict(r), now - t) for p, (r, t) in hub.telemetry.items()}
            live, link, role, role_from = set(hub.live), hub.link, hub.role, hub.role_from
            images = dict(hub.images)
            calib = hub.calib
            fluxes = hub.fluxes
        self._draw_header(tele, live, link, role, role_from)
        self._draw_procs(tele, live)
        self._draw_images(images, fluxes)
        self._draw_strips()
        self._draw_psd()
        self._draw_calib(calib)
        self._controls_enabled(access.may_act(role) and link == "connected")
        self._refresh_boxes()

    def _draw_header(self, tele, live, link, role, role_from) -> None:
        ages = [age for _, age in tele.values()]
        newest = min(ages) if ages else None
        rt = [p for p in ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb")]
        running = [p for p in rt if p in tele and tele[p][1] <= STALE_S and tele[p][0].get("alive") and p in live]
        if link != "connected" and (newest is None or newest > STALE_S):
            banner, key = f"STOPPED: gateway unreachable ({link})", "stopped"
        elif newest is None:
            banner, key = "waiting for telemetry ...", "starting"
        elif newest > STALE_S:
            banner, key = f"STOPPED: no telemetry for {newest:.1f} s", "stopped"
        elif len(running) < len(rt):
            missing = ", ".join(p for p in rt if p not in running)
            banner, key = f"LOOP STOPPED: {missing} not running", "stopped"
        else:
            ctrl = state_view("ctrl", tele["ctrl"][0], tele["ctrl"][1], True)[0]
            banner, key = f"LIVE: loop {ctrl}", "running"
        role_text = (f"role <b>{html.escape(role)}</b> ({html.escape(role_from)})"
                     + ("" if access.may_act(role) else ": controls disabled"))
        text = (f'<span style="font-size:20px">plwfs-rtc &mdash; loop <b id="loopname">{html.escape(self.hub.loop)}'
                f'</b></span> &nbsp; <span id="banner" data-state="{key}">{_badge(banner, key)}</span>'
                f' &nbsp; <span id="role">{role_text}</span>')
        self._set_text(self.header, "header", text)

    def _draw_procs(self, tele, live) -> None:
        head = ("process", "state", "Hz", "iter us med/p99/max", "missed", "latency ms", "frames", "age s", "reason")
        rows = []
        for proc in sorted(set(tele) | live):
            rec, age = tele.get(proc, (None, None))
            label, key = state_view(proc, rec, age, proc in live)
            rec = rec or {}
            lat = rec.get("latency_ms", (rec.get("extra") or {}).get("latency_ms"))
            iters = "/".join(_num(rec.get(k)) for k in ("iter_us_median", "iter_us_p99", "iter_us_max"))
            cells = (_num(rec.get("rate_hz")), iters, str(rec.get("missed_frames", "-")), _num(lat, ".2f"),
                     str(rec.get("loop_count", "-")), _num(age, ".1f"), html.escape(rec.get("reason") or ""))
            rows.append(f'<tr data-proc="{proc}" data-state="{key}"><td>{proc}</td><td>{_badge(label, key)}</td>'
                        + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        res = tele.get("mvm", ({}, 0))[0].get("extra", {}).get("residual_rms")  # mvm's: the RMS of modeval
        text = (f'<div id="residual">residual (modeval) {_num(res, ".4f")} rad RMS</div>'
                f'<table class="dash" id="procs"><tr>{"".join(f"<th>{h}</th>" for h in head)}</tr>'
                + "".join(rows) + "</table>")
        self._set_text(self.proc_div, "procs", text)

    def _rescale(self, col: str, low: float, high: float) -> bool:
        """Fit the colour scale of image `col` to [low, high] when either end moved by more than
        `_RESCALE` of the span (one message then, none at the other frames of a steady image); True
        if it moved. The ends shown are kept here (a Bokeh property read costs more than this test)."""
        lo0, hi0 = self._scales[col]
        span = max(hi0 - lo0, 1e-12)
        if abs(low - lo0) <= _RESCALE * span and abs(high - hi0) <= _RESCALE * span:
            return False
        self.mappers[col].update(low=low, high=high)
        self._scales[col] = (low, high)
        return True

    def _new_image(self, images: dict, name: str) -> np.ndarray | None:
        """The frame of view `name` if this page has not shown it yet."""
        got = images.get(name)
        if got is None or self._seen.get(name) == got[0]:
            return None
        self._seen[name] = got[0]
        return got[2]

    def _draw_images(self, images, fluxes) -> None:
        new = {}
        frame = self._new_image(images, "wfsim")
        if frame is not None:
            new["wfs"] = [frame]
            flat = frame.ravel()
            k = len(flat) // 100  # the 1st percentile, by np.partition (a tenth of np.percentile's time)
            lo, hi = float(np.partition(flat, k)[k]), float(flat.max())
            self._rescale("wfs", lo, max(hi, lo + 1e-6))
            if fluxes is not None:
                self.flux_src.data.update(flux=Floats(fluxes.tolist()))  # 19 numbers inline; the ports stay
        frame = self._new_image(images, "dmdisp")
        if frame is not None:
            new["dm"] = [frame]
            peak = float(np.abs(frame).max())
            if self._rescale("dm", -max(peak, 1e-4), max(peak, 1e-4)):
                self.tot_fig.title.text = (f"DM total, um (colour +-{self._scales['dm'][1]:.3g}; "
                                           f"stroke +-{self.stroke:g})")
            warn = peak > 0.8 * self.stroke
            now = time.monotonic()
            if warn != self._dm_warn or now >= self._dm_info_due:  # a readout: 2 Hz is enough, a warning at once
                self._dm_warn, self._dm_info_due = warn, now + _READOUT_S
                self._set_text(self.dm_info, "dminfo",
                               f'<span id="dmpeak" style="color:{"#cf222e" if warn else "black"}">DM peak {peak:.3f} um '
                               f'of the stroke +-{self.stroke:g} um</span>')
        frame = self._new_image(images, f"dmdisp{self._channel:02d}")
        if frame is not None:
            new["ch"] = [frame]
            peak = float(np.abs(frame).max())
            self._rescale("ch", -max(peak, 1e-4), max(peak, 1e-4))
            self._set_text(self.ch_fig.title, "chtitle", f"channel {self._channel:02d} ({CHANNELS[self._channel]}), "
                           f"um, colour +-{self._scales['ch'][1]:.3g}")
        for col, frame in new.items():
            self.img_src[col].data = {"image": frame}

    def _draw_strips(self) -> None:
        """The new strip-chart points: one `stream` of the page's strip table (rows beyond `STRIP_S` roll off)."""
        hub, rate = self.hub, self.hub.rate_hz
        with hub.lock:
            cnt, got = self._binner.take(hub.rings)
        if not len(cnt):
            return
        if self._strip_last and abs(int(cnt[0]) - self._strip_last) > STRIP_S * rate:  # a long gap: start afresh
            self.strip_src.data = {k: [] for k in self.strip_src.data}
        self._strip_last = int(cnt[-1])
        table = np.full((len(self.strip_cols) + 1, len(cnt)), np.nan)  # "t", then `strip_cols` (NaN: no data)
        table[0] = cnt / rate
        row, nm = 1, hub.nmodes
        for name in MODAL:
            means, sq = got.get(name, (None, None))
            if means is not None:
                k = min(nm, means.shape[1])
                table[row:row + k] = means[:, :k].T
            row += nm
            if name == "modeval":
                if sq is not None:
                    table[row] = np.sqrt(sq.sum(axis=1))
                row += 1
        # a few points a column: lists encoded in one pass (an array would be base64 of a few bytes)
        new = {k: Floats(v) for k, v in zip(("t", *self.strip_cols), table.tolist())}
        self.strip_src.stream(new, rollover=int(STRIP_S * rate / STRIP_BIN_FRAMES) + 10)

    def _draw_psd(self, force: bool = False) -> None:
        hub = self.hub
        with hub.lock:
            version, closed, open_, regime = hub.psd_version, hub.closed_psd, hub.open_psd, hub.regime
            open_regime = hub.open_regime
        if version == self._psd_version and not force:
            return
        self._psd_version = version
        pick = self.psd_mode.value
        sel = slice(None) if pick == "mean" else int(pick)

        def curve(spec):
            if spec is None:
                return None
            p = spec.p[1:, sel]
            return p.mean(axis=1) if p.ndim == 2 else p

        main = closed if closed is not None else (open_ if regime is not None and not regime.closed else None)
        ref = curve(open_)
        f = (main or open_).f[1:] if (main or open_) is not None else np.zeros(0)
        c = curve(main)
        # arrays (inline in the message, rtc.dashboard.batching): 500 floats a column as lists were
        # 1500 Python-encoded items a curve, most of a message's encoding
        nan = np.full(len(f), np.nan)
        self.psd_src.data = _single({"f": f, "closed": c if c is not None else nan,
                                     "open": ref if ref is not None and len(ref) == len(f) else nan})
        info = []
        if regime is not None:
            g = np.asarray(regime.mode_gain, float) * regime.gain
            lk = np.asarray(regime.mode_leak, float) * regime.leak
            gk, lk_ = (float(g.mean()), float(lk.mean())) if pick == "mean" else (float(g[int(pick)]), float(lk[int(pick)]))
            state = "closed" if regime.closed else "open"
            info.append(f"now: loop {state}, gain {gk:.3g}, leak {lk_:.4g}, tau {1e3 * self.tau_s:.2f} ms "
                        f"({html.escape(self.tau_from)})")
        if closed is not None and open_ is not None and regime is not None and regime.closed:
            fr, ratio = measured_rejection(closed, open_)
            r = ratio[:, sel]
            r = r.mean(axis=1) if r.ndim == 2 else r
            model = model_rejection(fr, gk, lk_, hub.rate_hz, self.tau_s)
            self.rej_src.data = _single({"f": fr, "measured": r,
                                         "model": model if model is not None else np.full(len(fr), np.nan)})
            info.append(f"closed PSD from {closed.frames} frames; open-loop reference from {open_.frames} frames "
                        f"(gain {open_regime.gain:g}, disturbance {'on' if open_regime.disturb else 'off'})")
        else:
            self.rej_src.data = {"f": [], "measured": [], "model": []}
            info.append("rejection: needs an open-loop PSD (open the loop for a few seconds) and then a closed one")
        self._set_text(self.psd_info, "psdinfo", f'<span id="psdinfo">{"<br>".join(info)}</span>')

    def _draw_calib(self, calib: dict | None) -> None:
        if not calib or calib.get("state") == "idle":
            text = '<span id="calib">calibration: idle</span>'
        else:
            pct = 100 * float(calib.get("progress") or 0)
            text = (f'<span id="calib" data-state="{calib["state"]}">calibration {calib["state"]}: {calib.get("step", "")} '
                    f'{pct:.0f}% ({_num(calib.get("elapsed_s"))} s)</span>'
                    f'<div style="width:300px;height:8px;background:#ddd"><div style="width:{pct:.0f}%;height:8px;'
                    f'background:#0969da"></div></div><small>{html.escape(calib.get("message") or "")}</small>')
        self._set_text(self.calib_div, "calib", text)


def build(hub: Hub, doc: Any) -> None:
    """Bokeh FunctionHandler body: make one page of `hub` in `doc`."""
    Page(hub, doc)
