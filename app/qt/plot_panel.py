"""Live plots: one row per axis (yaw, roll, pitch), columns angle / rate / motor command.

A QTimer pulls a window from the :class:`TelemetryStore` and draws it after one min/max
decimation over all curves (see ../shared/TOOLCHAIN.md "Plotting": per-curve built-in
downsampling cannot keep up with long windows).  X axes are linked, only the bottom row
draws tick labels, and ``updateMatrix()`` follows ``setXRange`` so a frame paints once.
X is time relative to the newest sample (0 at the right edge): the axes then stay still
while the data scroll, so no axis re-ticks on a live frame; the readout gives device time.

Idle cost (a window left open on a gimbal at rest): a frame is drawn only when a sample
arrived or the view changed; a curve whose drawing would not change (a flat signal at the
same level over the same span, to the pixel: a motor at 0, a constant reference) keeps its
data, so its plot is not repainted; curves are bare ``PlotCurveItem``s told their bounds
(no pass over the data for the scene's bounding rects), solid, 1 px, no antialiasing; the
axes (and their grid lines) paint from a pixmap cache until their ticks change; nothing is
drawn while the window is minimised.

Truth traces (the simulated gimbal's true joint angles and rates, true camera attitude and
true base attitude: ``$TRUTH`` on UART, ``KDN_TRU`` on MAVLink, also when a recording of the
simulator is replayed) are hidden by default; their *Signals* entries are enabled only while
the link delivers truth (:meth:`TelemetryStore.has_truth`).  A hidden truth trace is never
read from the store, so it costs a frame nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QCheckBox,
    QFileDialog,
    QGraphicsItem,
    QHBoxLayout,
    QLabel,
    QMenu,
    QPushButton,
    QSpinBox,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from app.core.telemetry_store import (
    REFERENCE_CHANNELS,
    TELEMETRY_CHANNELS,
    TRUTH_CHANNELS,
    Snapshot,
    TelemetryStore,
    minmax_decimate,
    write_csv,
)
from app.qt.plot_items import Axis, Curve, list_in_legend
from app.qt.status import show_in_window
from protocol.types import AXES

DEG = 180.0 / math.pi
COLUMNS = (("angle", "angle", "deg"), ("rate", "rate", "deg/s"), ("motor", "motor", "‰"))


@dataclass(frozen=True)
class PlotSignal:
    """One plotted quantity (drawn in each axis row)."""

    name: str          # key for show/hide and settings
    label: str
    column: str        # "angle", "rate" or "motor"
    stream: str        # "telemetry", "reference" or "truth" (simulator only, hidden by default)
    quantity: str      # channel prefix in the store
    scale: float       # SI -> display units
    color: str


# references first, so the measured curves are drawn on top of them; truth last, on top of
# the measurement it judges
SIGNALS: tuple[PlotSignal, ...] = (
    PlotSignal("theta_ref", "θ ref", "angle", "reference", "theta_ref_rad", DEG, "#c8c8c8"),
    PlotSignal("theta", "θ joint", "angle", "telemetry", "theta_rad", DEG, "#4da6ff"),
    PlotSignal("attitude", "α estimate", "angle", "telemetry", "attitude_rad", DEG, "#ff9933"),
    PlotSignal("omega_ref", "ω ref", "rate", "reference", "omega_ref_rad_s", DEG, "#c8c8c8"),
    PlotSignal("omega", "ω joint", "rate", "telemetry", "omega_rad_s", DEG, "#33cc66"),
    PlotSignal("gyro", "gyro", "rate", "telemetry", "gyro_rad_s", DEG, "#dd55dd"),
    PlotSignal("motor", "motor", "motor", "telemetry", "motor_permille", 1.0, "#f0d040"),
    PlotSignal("true_theta", "θ true", "angle", "truth", "true_theta_rad", DEG, "#7fffd4"),
    PlotSignal("true_attitude", "α true", "angle", "truth", "true_attitude_rad", DEG, "#ff3355"),
    PlotSignal("true_base", "base true", "angle", "truth", "true_base_attitude_rad", DEG, "#b48cff"),
    PlotSignal("true_omega", "ω true", "rate", "truth", "true_omega_rad_s", DEG, "#00e5ff"),
)
#: the simulator's truth traces: hidden until the user shows them, offered only while truth arrives
TRUTH_SIGNALS: tuple[str, ...] = tuple(sig.name for sig in SIGNALS if sig.stream == "truth")
_CHANNELS = {"telemetry": TELEMETRY_CHANNELS, "reference": REFERENCE_CHANNELS, "truth": TRUTH_CHANNELS}

MIN_SPAN = {"angle": 1.0, "rate": 5.0, "motor": 50.0}  # display units: flat signals stay readable
NO_TRUTH_TIP = "no truth on this link: only the simulated gimbal sends it (sim, kardan sim, their recordings)"
TRUTH_TIP = "the simulator's true value, to judge the measurement and the attitude estimator"
N_BINS = 900  # upper bound on the min/max pairs per curve (bins follow the plot's pixel width)


def _row_min_max(data: np.ndarray) -> tuple[list[float], list[float]]:
    """Min and max of each row as floats (NaN for empty rows)."""
    if data.shape[1] == 0:
        return [math.nan] * data.shape[0], [math.nan] * data.shape[0]
    return data.min(axis=1).tolist(), data.max(axis=1).tolist()


def _scales(stream: str) -> np.ndarray:
    """SI -> display factor of each row of a stream, as a column for broadcasting."""
    channels = _CHANNELS[stream]
    by_quantity = {sig.quantity: sig.scale for sig in SIGNALS if sig.stream == stream}
    return np.array([by_quantity.get(c.split(".")[0], 1.0) for c in channels])[:, None]


def _rows(stream: str) -> dict[str, int]:
    channels = _CHANNELS[stream]
    return {name: i for i, name in enumerate(channels)}


class PlotPanel(QWidget):
    """The live plots of one :class:`TelemetryStore`.

    Parameters
    ----------
    store : TelemetryStore
    redraw_ms : int
        Redraw timer period; 0 leaves the timer stopped (call :meth:`redraw`).
    """

    redrawn = Signal()  # after every frame (for the bench and tests)

    def __init__(self, store: TelemetryStore, redraw_ms: int = 33, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.store = store
        self.window_s = 10.0
        self.paused = False
        self.autoscale = True
        self.hidden: set[str] = set(TRUTH_SIGNALS)  # truth is off by default
        #: the link delivers truth (or the frozen copy holds some): truth traces can be shown
        self.truth_available = False
        self.frames = 0
        self.curve_updates = 0  # setData calls made (the rest were skipped as unchanged)
        self._frozen: Snapshot | None = None
        self._last_frame: tuple | None = None   # what the last frame drew, to skip a repeat
        self._flat: dict[tuple[str, str], tuple[float, float, float]] = {}  # curve -> (level, x0, x1)
        self._y_ranges: dict[tuple[str, str], tuple[float, float]] = {}
        self._tel_rows = _rows("telemetry")
        self._ref_rows = _rows("reference")
        self._tel_scale = _scales("telemetry")
        self._ref_scale = _scales("reference")
        self._truth_rows = _rows("truth")
        self._truth_scale = _scales("truth")
        self._legends: dict[str, pg.LegendItem] = {}  # column -> the legend of its top plot
        self._pad_cache: tuple | None = None
        self._build()
        self._timer = QTimer(self)
        self._timer.timeout.connect(self.redraw)
        if redraw_ms > 0:
            self._timer.start(redraw_ms)

    # -- construction -------------------------------------------------------------------
    def _build(self) -> None:
        bar = QHBoxLayout()
        bar.addWidget(QLabel("Window"))
        self.window_spin = QSpinBox()
        self.window_spin.setRange(5, 60)
        self.window_spin.setSuffix(" s")
        self.window_spin.setValue(int(self.window_s))
        self.window_spin.setToolTip("Length of the scrolling time window (5-60 s)")
        self.window_spin.valueChanged.connect(self.set_window_s)
        bar.addWidget(self.window_spin)
        self.pause_button = QPushButton("Pause")
        self.pause_button.setCheckable(True)
        self.pause_button.setToolTip("Freeze the plots; drag the cursor to read values (Space)")
        self.pause_button.setShortcut("Space")
        self.pause_button.toggled.connect(self.set_paused)
        bar.addWidget(self.pause_button)
        self.autoscale_box = QCheckBox("Autoscale Y")
        self.autoscale_box.setChecked(True)
        self.autoscale_box.toggled.connect(self.set_autoscale)
        bar.addWidget(self.autoscale_box)
        self.signals_button = QToolButton()
        self.signals_button.setText("Signals")
        self.signals_button.setPopupMode(QToolButton.ToolButtonPopupMode.InstantPopup)
        menu = QMenu(self.signals_button)
        menu.setToolTipsVisible(True)
        self.signal_actions = {}
        for sig in SIGNALS:
            if sig.name == TRUTH_SIGNALS[0]:
                menu.addSection("Simulator truth")
            action = menu.addAction(sig.label)
            action.setCheckable(True)
            action.setChecked(sig.name not in self.hidden)
            if sig.stream == "truth":
                action.setEnabled(False)
                action.setToolTip(NO_TRUTH_TIP)
            action.toggled.connect(lambda on, name=sig.name: self.set_signal_visible(name, on))
            self.signal_actions[sig.name] = action
        self.signals_button.setMenu(menu)
        bar.addWidget(self.signals_button)
        png = QPushButton("Export PNG…")
        png.clicked.connect(self._ask_png)
        csv = QPushButton("Export CSV…")
        csv.clicked.connect(self._ask_csv)
        bar.addWidget(png)
        bar.addWidget(csv)
        self.readout = QLabel("")
        self.readout.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        bar.addWidget(self.readout, 1)

        self.graphics = pg.GraphicsLayoutWidget()
        self.graphics.setBackground("#101418")
        self.plots: dict[tuple[str, str], pg.PlotItem] = {}
        self.curves: dict[tuple[str, str], pg.PlotDataItem] = {}
        self.cursors: list[pg.InfiniteLine] = []
        master = None
        for row, axis in enumerate(AXES):
            for col, (column, title, unit) in enumerate(COLUMNS):
                plot = self.graphics.addPlot(row=row, col=col,
                                             axisItems={"left": Axis("left"), "bottom": Axis("bottom")})
                # x grid lines would make every axis re-tick on each scrolled frame
                plot.showGrid(x=row == len(AXES) - 1, y=True, alpha=0.25)
                plot.getAxis("left").setLabel(f"{axis.lower()} {title} [{unit}]")
                plot.getAxis("left").setWidth(58)
                for side in ("left", "bottom"):
                    # "(x0.001)" on a deg axis misleads, and re-labelling costs every frame
                    plot.getAxis(side).enableAutoSIPrefix(False)
                    # ticks and grid change only with the range: blit them, do not repaint them
                    plot.getAxis(side).setCacheMode(QGraphicsItem.CacheMode.DeviceCoordinateCache)
                plot.setMenuEnabled(False)
                plot.hideButtons()
                if row == 0:
                    plot.setTitle({"angle": "Angles", "rate": "Rates", "motor": "Motor command"}[column],
                                  size="9pt")
                if row < len(AXES) - 1:
                    plot.hideAxis("bottom")
                else:
                    plot.setLabel("bottom", "time [s], 0 = newest sample")
                if master is None:
                    master = plot
                else:
                    plot.setXLink(master)
                plot.setMouseEnabled(x=False, y=True)
                plot.disableAutoRange()  # Y is scaled by _autoscale from the decimated data
                legend = (plot.addLegend(offset=(4, 4), labelTextSize="7pt", brush=(16, 20, 24, 190))
                          if row == 0 else None)
                if legend is not None:  # it lies over the curves: blit it when they repaint
                    legend.setCacheMode(QGraphicsItem.CacheMode.DeviceCoordinateCache)
                    self._legends[column] = legend
                for sig in SIGNALS:
                    if sig.column != column:
                        continue
                    # solid 1 px pens, no antialiasing: a dashed or smoothed pen on dense
                    # min/max data costs 40 % of a frame
                    pen = pg.mkPen(sig.color, width=1)
                    # a truth trace joins the legend only while it is shown (_show_curves)
                    named = legend is not None and sig.stream != "truth"
                    curve = Curve(pen=pen, name=sig.label if named else None,
                                   skipFiniteCheck=True, antialias=False)
                    curve.setVisible(sig.name not in self.hidden)
                    plot.addItem(curve)
                    self.curves[(sig.name, axis)] = curve
                if legend is not None:
                    for sample, label in legend.items:
                        sample.setCacheMode(QGraphicsItem.CacheMode.DeviceCoordinateCache)
                        label.setCacheMode(QGraphicsItem.CacheMode.DeviceCoordinateCache)
                cursor = pg.InfiniteLine(angle=90, movable=True, pen=pg.mkPen("#ffffff", width=1))
                cursor.setVisible(False)
                cursor.sigPositionChanged.connect(self._cursor_moved)
                plot.addItem(cursor, ignoreBounds=True)
                self.cursors.append(cursor)
                self.plots[(axis, column)] = plot
                plot.getViewBox().sigYRangeChanged.connect(self._y_range_changed)
        self._master = master
        self._panning = False
        self._t0 = 0.0  # device time of x = 0 (the newest sample drawn)
        master.getViewBox().sigXRangeChanged.connect(self._x_range_changed)

        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addLayout(bar)
        layout.addWidget(self.graphics, 1)

    # -- controls -----------------------------------------------------------------------
    def set_window_s(self, seconds: float) -> None:
        self.window_s = float(min(60.0, max(5.0, seconds)))
        if self.window_spin.value() != int(self.window_s):
            self.window_spin.setValue(int(self.window_s))
        if self.paused:
            self._draw(self._frozen_range())

    def set_autoscale(self, on: bool) -> None:
        self.autoscale = bool(on)
        if self.autoscale_box.isChecked() != self.autoscale:
            self.autoscale_box.setChecked(self.autoscale)
        self._y_ranges.clear()

    def set_signal_visible(self, name: str, visible: bool) -> None:
        """Show or hide a signal in every row (a truth trace is drawn only while
        :attr:`truth_available`; until then it is remembered as wanted)."""
        if visible:
            self.hidden.discard(name)
        else:
            self.hidden.add(name)
        if self.signal_actions[name].isChecked() != visible:
            self.signal_actions[name].setChecked(visible)
        self._show_curves(name)
        self._last_frame = None
        if self.paused:
            self._draw(self._frozen_range())

    def is_drawn(self, name: str) -> bool:
        """Whether the signal's curves are drawn: not hidden, and (truth) truth is available."""
        return name not in self.hidden and (self.truth_available or name not in TRUTH_SIGNALS)

    def _show_curves(self, name: str) -> None:
        """The curves (and legend entry, for truth) of one signal follow :meth:`is_drawn`."""
        drawn = self.is_drawn(name)
        sig = next(s for s in SIGNALS if s.name == name)
        for axis in AXES:
            curve = self.curves[(name, axis)]
            if curve.isVisible() != drawn:
                curve.setVisible(drawn)
            self._flat.pop((name, axis), None)  # its data are stale: set them again
        if sig.stream == "truth" and sig.column in self._legends:
            list_in_legend(self._legends[sig.column], self.curves[(name, AXES[0])], sig.label, drawn)

    def _update_truth_available(self) -> None:
        """Offer the truth traces while truth arrives (or the frozen copy holds some), and
        stop drawing them when it no longer does (a hardware link after ``sim``)."""
        if self._frozen is not None:
            available = self._frozen.t_truth_s.size > 0
        else:
            available = self.store.has_truth()
        if available == self.truth_available:
            return
        self.truth_available = available
        for name in TRUTH_SIGNALS:
            action = self.signal_actions[name]
            action.setEnabled(available)
            action.setToolTip(TRUTH_TIP if available else NO_TRUTH_TIP)
            self._show_curves(name)
        self._last_frame = None

    def set_paused(self, paused: bool) -> None:
        """Freeze on the present window (a copy of it), or go back to live scrolling."""
        self.paused = bool(paused)
        if self.pause_button.isChecked() != self.paused:
            self.pause_button.setChecked(self.paused)
        self.pause_button.setText("Resume" if self.paused else "Pause")
        for plot in self.plots.values():
            plot.setMouseEnabled(x=self.paused, y=True)
        if self.paused:
            t_end = self.store.last_t() or 0.0
            # keep 60 s so the window can still be widened or panned while frozen
            self._frozen = self.store.snapshot(t_end - 60.0, t_end)
            self._update_truth_available()
            lo, hi = self._frozen_range()
            self._t0 = hi
            for cursor in self.cursors:
                cursor.blockSignals(True)
                cursor.setValue(-0.2 * (hi - lo))
                cursor.blockSignals(False)
                cursor.setVisible(True)
            self._draw((lo, hi))
            self._cursor_moved(self.cursors[0])
        else:
            self._frozen = None
            for cursor in self.cursors:
                cursor.setVisible(False)
            self.readout.setText("")

    def _frozen_range(self) -> tuple[float, float]:
        t = self._frozen.t_s if self._frozen is not None else np.zeros(0)
        hi = float(t[-1]) if t.size else 0.0
        return hi - self.window_s, hi

    # -- drawing ------------------------------------------------------------------------
    def redraw(self) -> None:
        """One frame: pull the live window.

        A no-op when paused (the frozen copy stays), while the window is minimised, and when
        neither the data nor the view changed since the last frame.
        """
        if self.paused or self.window().isMinimized():
            return
        t_end = self.store.last_t()
        if t_end is None:
            return
        self._update_truth_available()
        key = (t_end, self.window_s, self.autoscale, self._master.getViewBox().width(),
               self._master.getViewBox().height())
        if key == self._last_frame:
            return
        self._draw((t_end - self.window_s, t_end))
        self._last_frame = key

    def visible_range(self) -> tuple[float, float]:
        """The time window in view, in device time (s)."""
        lo, hi = self._master.getViewBox().viewRange()[0]
        return float(lo) + self._t0, float(hi) + self._t0

    def _snapshot(self, lo: float, hi: float) -> Snapshot:
        if self._frozen is not None:
            return self._frozen.between(lo, hi)
        return self.store.snapshot(lo, hi)

    def _x_range_changed(self, _vb, x_range) -> None:
        # paused: the user pans/zooms the frozen copy; draw the part now in view
        if self.paused and not self._panning:
            self._panning = True
            try:
                self._draw((float(x_range[0]) + self._t0, float(x_range[1]) + self._t0), set_range=False)
            finally:
                self._panning = False

    def _draw(self, x_range: tuple[float, float], set_range: bool = True) -> None:
        lo, hi = x_range
        if self._frozen is None:
            self._t0 = hi
        # one min/max pair per pixel column: more cannot be seen and costs drawing time
        n_bins = int(min(N_BINS, max(100, self._master.getViewBox().width())))
        # the truth stream is read only when a truth trace is drawn
        with_truth = any(self.is_drawn(name) for name in TRUTH_SIGNALS)
        snap = self._snapshot(lo, hi) if self._frozen is not None else None
        if snap is None:
            t, tel, tr, ref = self.store.decimated(lo, hi, n_bins)
        else:
            t, tel = minmax_decimate(snap.t_s, snap.telemetry, n_bins)
            tr, ref = minmax_decimate(snap.t_ref_s, snap.reference, n_bins)
        # display units for all rows at once, and every row's min and max in one pass each
        tel, ref = tel * self._tel_scale, ref * self._ref_scale
        streams = {"telemetry": (self._tel_rows, t - self._t0, tel, *_row_min_max(tel)),
                   "reference": (self._ref_rows, tr - self._t0, ref, *_row_min_max(ref))}
        if with_truth:
            tt, tru = (self.store.decimated_truth(lo, hi, n_bins) if snap is None
                       else minmax_decimate(snap.t_truth_s, snap.truth, n_bins))
            tru = tru * self._truth_scale
            streams["truth"] = (self._truth_rows, tt - self._t0, tru, *_row_min_max(tru))
        # a flat curve redrawn over the same span to within a pixel would paint the same pixels
        px_s = (hi - lo) / max(1.0, float(self._master.getViewBox().width()))
        pads = self._pads(px_s)
        bounds: dict[tuple[str, str], list[float]] = {}
        for sig in SIGNALS:
            if not self.is_drawn(sig.name):
                continue
            rows, tt, data, d_lo, d_hi = streams[sig.stream]
            for axis in AXES:
                row = rows[f"{sig.quantity}.{axis}"]
                y, y_lo, y_hi = data[row], d_lo[row], d_hi[row]
                self._set_curve((sig.name, axis), tt, y, y_lo, y_hi, px_s, pads[(axis, sig.column)])
                if y.size:
                    b = bounds.setdefault((axis, sig.column), [math.inf, -math.inf])
                    b[0], b[1] = min(b[0], y_lo), max(b[1], y_hi)
        if self.autoscale:
            self._autoscale(bounds)
        vb = self._master.getViewBox()
        if set_range and vb.viewRange()[0] != [lo - self._t0, hi - self._t0]:  # live: (-window, 0) holds
            self._panning = True  # our own range change is not a user pan
            try:
                vb.setXRange(lo - self._t0, hi - self._t0, padding=0.0)
            finally:
                self._panning = False
            vb.updateMatrix()  # else the X change and the data change paint twice
        self.frames += 1
        self.redrawn.emit()

    def _pads(self, px_s: float) -> dict[tuple[str, str], tuple[float, float]]:
        """2 px in data units per plot (x, y): the margin of a curve's bounding rect for its pen.
        Kept until a Y range, the plot size or the time per pixel changes."""
        size = (self.graphics.width(), self.graphics.height())
        if self._pad_cache is None or self._pad_cache[0] != (px_s, size):
            out = {}
            for key, plot in self.plots.items():
                vb = plot.getViewBox()
                y0, y1 = vb.viewRange()[1]
                out[key] = (2.0 * px_s, 2.0 * (y1 - y0) / max(1.0, float(vb.height())))
            self._pad_cache = ((px_s, size), out)
        return self._pad_cache[1]

    def _y_range_changed(self, *_args) -> None:
        self._pad_cache = None

    def _set_curve(self, key, x: np.ndarray, y: np.ndarray, y_lo: float, y_hi: float, px_s: float,
                   pad: tuple[float, float]) -> None:
        """Give a curve its new data, unless it is flat at the level and span already drawn."""
        old = self._flat.get(key)
        if y_lo == y_hi and x.size:  # flat (NaN compares unequal: never flat)
            x0, x1 = float(x[0]), float(x[-1])
            if old is not None and old[0] == y_lo and abs(old[1] - x0) < px_s and abs(old[2] - x1) < px_s:
                return
            self._flat[key] = (y_lo, x0, x1)
        elif old is not None:
            del self._flat[key]
        self.curves[key].set_curve(x, y, y_lo, y_hi, pad)
        self.curve_updates += 1

    def _autoscale(self, bounds: dict) -> None:
        """Fit Y to the data, with hysteresis: a range that still fits and is not much too
        wide is kept, so the left axes are not re-laid out on every frame."""
        for key, (lo, hi) in bounds.items():
            if not (math.isfinite(lo) and math.isfinite(hi)):
                continue
            if hi - lo < MIN_SPAN[key[1]]:
                mid = 0.5 * (lo + hi)
                lo, hi = mid - 0.5 * MIN_SPAN[key[1]], mid + 0.5 * MIN_SPAN[key[1]]
            span = hi - lo
            old = self._y_ranges.get(key)
            if old is not None and old[0] <= lo and hi <= old[1] and (hi - lo) >= 0.5 * (old[1] - old[0]):
                continue
            new = (lo - 0.08 * span, hi + 0.08 * span)
            self._y_ranges[key] = new
            vb = self.plots[key].getViewBox()
            vb.setYRange(*new, padding=0.0)
            # the curves' bounding-rect margins follow the new pixel size
            py = 2.0 * (new[1] - new[0]) / max(1.0, float(vb.height()))
            for sig in SIGNALS:
                if sig.column == key[1]:
                    curve = self.curves[(sig.name, key[0])]
                    curve.set_pad((curve.pad[0], py))

    # -- cursor readout -----------------------------------------------------------------------
    def _cursor_moved(self, line) -> None:
        x = float(line.value())
        for cursor in self.cursors:
            if cursor is not line:
                cursor.blockSignals(True)
                cursor.setValue(x)
                cursor.blockSignals(False)
        self.readout.setText(self.readout_text(x + self._t0))

    def readout_text(self, t_s: float) -> str:
        """Values of the visible signals at ``t_s`` (nearest sample), in display units."""
        snap = self._frozen
        if snap is None or snap.t_s.size == 0:
            return ""
        parts = [f"t={t_s:.2f} s ({t_s - self._t0:+.2f})"]
        for axis in AXES:
            vals = []
            for sig in SIGNALS:
                if not self.is_drawn(sig.name):
                    continue
                ts, v = snap.channel(f"{sig.quantity}.{axis}")
                if ts.size == 0:
                    continue
                i = int(np.clip(np.searchsorted(ts, t_s), 0, ts.size - 1))
                name = sig.label if sig.stream == "truth" else sig.label.split()[0]
                vals.append(f"{name} {v[i] * sig.scale:.1f}")
            parts.append(f"{axis.lower()}: " + " ".join(vals))
        return " | ".join(parts)

    # -- export ---------------------------------------------------------------------------------
    def export_png(self, path: str) -> None:
        if not self.graphics.grab().save(path):
            raise OSError(f"cannot write {path}")

    def export_csv(self, path: str) -> int:
        lo, hi = self.visible_range()
        if self._frozen is not None:
            snap = self._snapshot(lo, hi)
        else:
            snap = self.store.snapshot(lo, hi)
        return write_csv(path, snap)

    def _ask_png(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export plots as PNG", "kardan-plots.png", "PNG (*.png)")
        if path:
            self._guarded(lambda: self.export_png(path))

    def _ask_csv(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export visible window as CSV", "kardan-plots.csv",
                                              "CSV (*.csv)")
        if path:
            self._guarded(lambda: self.export_csv(path))

    def _guarded(self, fn) -> None:
        try:
            fn()
        except OSError as exc:
            show_in_window(self, f"export failed: {exc}", error=True)

    # -- settings ------------------------------------------------------------------------------
    def save_state(self) -> dict:
        """Window, autoscale and the hidden signals; truth traces are not kept (they start hidden)."""
        hidden = sorted(name for name in self.hidden if name not in TRUTH_SIGNALS)
        return {"window_s": self.window_s, "autoscale": self.autoscale, "hidden": hidden}

    def restore_state(self, state: dict) -> None:
        if "window_s" in state:
            self.set_window_s(float(state["window_s"]))
        if "autoscale" in state:
            self.set_autoscale(bool(state["autoscale"]))
        for name in state.get("hidden", []):
            if name in self.signal_actions and name not in TRUTH_SIGNALS:
                self.set_signal_visible(name, False)
