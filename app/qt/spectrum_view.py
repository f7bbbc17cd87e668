"""Live spectrum: the Welch PSD of the last N seconds of any plotted signal.

:func:`attach_spectrum` adds a checkable **Spectrum** button to a
:class:`app.qt.plot_panel.PlotPanel`'s toolbar and a :class:`SpectrumView` beside its
time plots (in a splitter), shown while the button is checked.  The view takes the
signal (any of the plot panel's signals), the axes (each of yaw / roll / pitch, or all
three overlaid) and the length N (2-60 s) and redraws from the panel's
:class:`app.core.telemetry_store.TelemetryStore` on its own timer while visible.
The PSD is :func:`app.core.analysis.spectra.welch_masked` (Hann, 0.64 s segments, 50 %
overlap), on the samples resampled onto the tick grid.

The simulator-truth signals (θ true, α true, base true, ω true) are listed after a separator
and enabled only while the link delivers truth, by the rule the plot panel applies to its
truth traces (:meth:`app.core.telemetry_store.TelemetryStore.has_truth`: truth within 1 s
of the newest telemetry).  A truth signal chosen on ``sim`` stays chosen when the truth
stops (a hardware link after it): nothing is drawn and the view says why, until truth
arrives again.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QPushButton, QSpinBox, QSplitter, QVBoxLayout, QWidget

from app.core.analysis.spectra import SpectrumOptions, find_peaks, welch_masked
from app.qt.plot_panel import NO_TRUTH_TIP, TRUTH_TIP
from protocol.types import AXES

AXIS_PENS = {"YAW": "#4da6ff", "ROLL": "#33cc66", "PITCH": "#ff9933"}
MIN_SAMPLES = 16


def live_psd(t_s: np.ndarray, v: np.ndarray, options: SpectrumOptions | None = None):
    """``(freq_hz, psd, fs_hz)`` of samples ``(t_s, v)`` put on their median sample period; None if too few."""
    t = np.asarray(t_s, float)
    v = np.asarray(v, float)
    if t.size < MIN_SAMPLES:
        return None
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    grid = np.arange(t[0], t[-1] + dt / 2, dt)
    x = np.interp(grid, t, v)
    o = options or SpectrumOptions()
    fs = 1.0 / dt
    if x.size < o.nperseg(fs):
        return None
    s = welch_masked(x, {"all": np.ones(x.size, bool)}, fs, o, "")["all"]
    return s.freq_hz, s.psd, fs


class SpectrumView(QWidget):
    """PSD of the last ``seconds`` of one plotted signal (see the module docstring).

    ``signals`` are the plot panel's :class:`app.qt.plot_panel.PlotSignal` list; values are
    shown in their display units (deg, deg/s, permille).
    """

    def __init__(self, store, signals, parent: QWidget | None = None, refresh_ms: int = 500) -> None:
        super().__init__(parent)
        self.store = store
        self.signals = {s.name: s for s in signals}
        self.truth_available: bool | None = None  # truth signals enabled (None: not decided yet)
        self.peaks: dict[str, list[dict]] = {}  # axis -> largest peaks of the last redraw
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        bar = QHBoxLayout()
        self.signal_combo = QComboBox()
        previous = None
        for s in signals:
            if s.stream == "truth" and previous != "truth":
                self.signal_combo.insertSeparator(self.signal_combo.count())
            self.signal_combo.addItem(s.label, s.name)
            previous = s.stream
        self.signal_combo.setCurrentIndex(max(0, self.signal_combo.findData("gyro")))
        self._offer_truth()
        self.axis_combo = QComboBox()
        self.axis_combo.addItems(["all axes", *[a.lower() for a in AXES]])
        self.seconds_spin = QSpinBox()
        self.seconds_spin.setRange(2, 60)
        self.seconds_spin.setValue(10)
        self.seconds_spin.setSuffix(" s")
        self.seconds_spin.setToolTip("Length of the analysed span: the last N seconds")
        for w in (self.signal_combo, self.axis_combo):
            w.currentIndexChanged.connect(self.redraw)
        self.seconds_spin.valueChanged.connect(self.redraw)
        bar.addWidget(self.signal_combo)
        bar.addWidget(self.axis_combo)
        bar.addWidget(QLabel("last"))
        bar.addWidget(self.seconds_spin)
        layout.addLayout(bar)
        self.plot = pg.PlotWidget(background="#101418")
        self.plot.setLogMode(x=False, y=True)
        self.plot.showGrid(x=True, y=True, alpha=0.25)
        self.plot.setLabel("bottom", "frequency [Hz]")
        self.plot.addLegend(offset=(-4, 4), labelTextSize="8pt")
        layout.addWidget(self.plot, 1)
        self.peak_label = QLabel("")
        self.peak_label.setStyleSheet("font-family: monospace")
        layout.addWidget(self.peak_label)
        self._timer = QTimer(self)
        self._timer.timeout.connect(self._tick)
        if refresh_ms > 0:
            self._timer.start(refresh_ms)

    def _tick(self) -> None:
        if self.isVisible():
            self.redraw()

    def _offer_truth(self) -> None:
        """Enable the truth signals while the link delivers truth (the plot panel's rule)."""
        available = self.store.has_truth()
        if available == self.truth_available:
            return
        self.truth_available = available
        model = self.signal_combo.model()
        for i in range(self.signal_combo.count()):
            sig = self.signals.get(self.signal_combo.itemData(i))
            if sig is not None and sig.stream == "truth":
                model.item(i).setEnabled(available)
                model.item(i).setToolTip(TRUTH_TIP if available else NO_TRUTH_TIP)

    def redraw(self) -> None:
        """Recompute and draw the PSD of the chosen signal over the last N seconds."""
        self._offer_truth()
        sig = self.signals[self.signal_combo.currentData()]
        self.plot.clear()
        self.peaks = {}
        last = self.store.last_t()
        unit = {"angle": "deg", "rate": "deg/s", "motor": "permille"}[sig.column]
        self.plot.setLabel("left", f"{sig.label} PSD [{unit}^2/Hz]")
        if last is None:
            self.peak_label.setText("no telemetry yet")
            return
        if sig.stream == "truth" and not self.truth_available:
            self.peak_label.setText(NO_TRUTH_TIP)
            return
        snap = self.store.snapshot(last - self.seconds_spin.value(), last)
        choice = self.axis_combo.currentIndex()
        axes = AXES if choice == 0 else (AXES[choice - 1],)
        texts = []
        for axis in axes:
            t, v = snap.channel(f"{sig.quantity}.{axis}")
            got = live_psd(t, v * sig.scale)
            if got is None:
                continue
            f, p, _fs = got
            self.plot.plot(f, np.maximum(p, 1e-12), pen=pg.mkPen(AXIS_PENS[axis], width=1.5), name=axis.lower())
            self.peaks[axis.lower()] = find_peaks(f, p, 3)
            top = self.peaks[axis.lower()][:1]
            if top:
                texts.append(f"{axis.lower()} {top[0]['freq_hz']:.1f} Hz")
        self.peak_label.setText(("largest peak: " + ", ".join(texts)) if texts else "too few samples")


def attach_spectrum(panel) -> SpectrumView:
    """Add the checkable Spectrum button and a hidden :class:`SpectrumView` beside ``panel``'s plots.

    Returns the view (also ``panel.spectrum_view``; the button is ``panel.spectrum_button``).
    """
    from app.qt.plot_panel import SIGNALS

    view = SpectrumView(panel.store, SIGNALS, panel)
    view.hide()
    layout = panel.layout()
    index = layout.indexOf(panel.graphics)
    splitter = QSplitter()
    layout.insertWidget(index, splitter, 1)
    splitter.addWidget(panel.graphics)  # moves the time plots into the splitter
    splitter.addWidget(view)
    splitter.setStretchFactor(0, 3)
    splitter.setStretchFactor(1, 1)
    button = QPushButton("Spectrum")
    button.setCheckable(True)
    button.setToolTip("Show the power spectrum of the last N seconds of a plotted signal beside the plots")

    def toggled(on: bool) -> None:
        view.setVisible(on)
        if on:
            view.redraw()

    button.toggled.connect(toggled)
    bar = layout.itemAt(0).layout() if layout.count() and layout.itemAt(0).layout() is not None else None
    if bar is not None:
        bar.insertWidget(max(0, bar.count() - 1), button)  # before the stretching readout
    else:
        layout.insertWidget(0, button)
    panel.spectrum_view, panel.spectrum_button = view, button
    return view
