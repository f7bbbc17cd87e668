"""The replay panel's "Analyse" view: step response and spectra of the chosen span.

:func:`add_analyse_view` puts an **Analyse** button into the replay panel's "Measure a
span" form.  It analyses the span (from / to) of the replayed session with
:func:`app.core.analysis.analyse` on a worker thread (the session is decoded once) and
shows an :class:`AnalyseView` window: the estimated step response of the chosen axis with
its spread band and metrics, and the Welch spectra (gyro rate, encoder rate, duty) at
rest and moving, with the buzz numbers.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

QUANTITIES = (("gyro", "gyro rate"), ("encoder_rate", "encoder rate"), ("duty", "motor duty"))
REGIME_PENS = {"rest": "#4da6ff", "moving": "#ff7050", "all": "#c8c8c8"}


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


class AnalyseView(QWidget):
    """Step response (mean +/- 1 sd) and spectra of one axis of an :class:`app.core.analysis.Analysis`."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.analysis = None
        self.axis = "pitch"
        layout = QVBoxLayout(self)
        row = QHBoxLayout()
        row.addWidget(QLabel("spectrum of"))
        self.quantity_combo = QComboBox()
        for key, label in QUANTITIES:
            self.quantity_combo.addItem(label, key)
        self.quantity_combo.currentIndexChanged.connect(self._draw_spectra)
        row.addWidget(self.quantity_combo)
        self.summary = QLabel("")
        self.summary.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.summary.setStyleSheet("font-family: monospace")
        row.addWidget(self.summary, 1)
        layout.addLayout(row)
        self.graphics = pg.GraphicsLayoutWidget()
        self.graphics.setBackground("#101418")
        self.step_plot = self.graphics.addPlot(row=0, col=0, title="step response")
        self.step_plot.setLabel("bottom", "time since the reference change [s]")
        self.step_plot.setLabel("left", "response [1]")
        self.step_plot.showGrid(x=True, y=True, alpha=0.25)
        self.step_plot.addLegend(offset=(-4, -4), labelTextSize="8pt")
        self.spec_plot = self.graphics.addPlot(row=0, col=1, title="spectrum")
        self.spec_plot.setLabel("bottom", "frequency [Hz]")
        self.spec_plot.setLogMode(x=False, y=True)
        self.spec_plot.showGrid(x=True, y=True, alpha=0.25)
        self.spec_plot.addLegend(offset=(-4, 4), labelTextSize="8pt")
        layout.addWidget(self.graphics, 1)
        self.resize(1000, 420)

    def show_analysis(self, analysis, axis: str) -> None:
        """Draw ``axis`` of ``analysis`` (its span, step estimate, spectra, buzz)."""
        self.analysis, self.axis = analysis, axis
        a = analysis.axes[axis]
        m = a.step.metrics
        b = a.buzz
        self.summary.setText(
            f"{axis} {analysis.span_s[0]:.2f}..{analysis.span_s[1]:.2f} s  "
            f"rise {_fmt(m['rise_time_s'], '.3f')} s  overshoot {_fmt(m['overshoot_pct'], '.1f')} %  "
            f"settling {_fmt(m['settling_time_s'], '.3f')} s  ({len(a.step.windows)}/{a.step.windows_total} "
            f"windows)  buzz {_fmt(b['sign_flips_per_s'], '.1f')} flips/s, "
            f"{_fmt(b['duty_rms_permille'], '.0f')} permille rms, {_fmt(b['joint_p2p_counts'], '.1f')} counts p2p")
        self.setWindowTitle(f"Analyse: {axis}, {analysis.span_s[0]:.2f}..{analysis.span_s[1]:.2f} s")
        self._draw_step()
        self._draw_spectra()

    def _draw_step(self) -> None:
        p = self.step_plot
        p.clear()
        e = self.analysis.axes[self.axis].step
        if not e.usable:
            p.setTitle("step response: no usable window (" + "; ".join(e.notes) + ")")
            return
        p.setTitle(f"{self.analysis.loop} step response, mean +/- 1 sd of {len(e.windows)} windows")
        lo = pg.PlotDataItem(e.t_s, e.mean - e.std, pen=None)
        hi = pg.PlotDataItem(e.t_s, e.mean + e.std, pen=None)
        p.addItem(pg.FillBetweenItem(lo, hi, brush=(77, 166, 255, 60)))
        p.plot(e.t_s, e.mean, pen=pg.mkPen("#4da6ff", width=2), name="mean")
        p.plot(e.t_s, np.ones_like(e.t_s), pen=pg.mkPen("#888888", width=1, style=Qt.PenStyle.DashLine))

    def _draw_spectra(self) -> None:
        if self.analysis is None:
            return
        p = self.spec_plot
        p.clear()
        q = self.quantity_combo.currentData()
        by = self.analysis.axes[self.axis].spectra[q]
        for reg in ("rest", "moving"):
            s = by[reg]
            if s.segments:
                p.plot(s.freq_hz, np.maximum(s.psd, 1e-12), pen=pg.mkPen(REGIME_PENS[reg], width=1.5),
                       name=f"{reg} ({s.seconds:.0f} s)")
        peaks = by["rest"].peaks(1)
        top = f", rest peak {peaks[0]['freq_hz']:.1f} Hz" if peaks else ""
        p.setTitle(f"{self.axis} {self.quantity_combo.currentText()} PSD [{by['rest'].unit}]{top}")


class _Relay(QObject):
    done = Signal(object, object)  # Analysis or None, error text or None


class AnalyseRunner:
    """Runs the analysis of a replay panel's span and shows it (built by :func:`add_analyse_view`)."""

    def __init__(self, panel) -> None:
        self.panel = panel
        self.view: AnalyseView | None = None
        self.last = None
        self.error: str | None = None
        self._signals = None
        self._lock = threading.Lock()
        self._relay = _Relay()
        self._relay.done.connect(self._on_done, Qt.ConnectionType.QueuedConnection)
        self.button = QPushButton("Analyse")
        self.button.setToolTip("Step response from the span's setpoint changes, spectra at rest / moving, "
                               "buzz (docs/analysis.md)")
        self.button.clicked.connect(lambda: self.analyse())

    def analyse(self, *, wait: bool = False) -> None:
        """Analyse the panel's from / to span; ``wait=True`` runs in the caller (tests)."""
        c = self.panel.client()
        if c is None:
            return
        args = (c.session, self.panel.from_spin.value(), self.panel.to_spin.value(),
                self.panel.axis_combo.currentText())
        self.panel.result_label.setText("analysing ...")
        if wait:
            self._run(*args)
            return
        threading.Thread(target=self._run, args=args, daemon=True, name="kardan-analyse").start()

    def _run(self, session, t_from: float, t_to: float, axis: str) -> None:
        from app.core.analysis import analyse
        from app.core.analysis.signals import from_session
        from app.core.recording import decode_telemetry

        try:
            with self._lock:
                if self._signals is None:
                    self._signals = from_session(session, decode_telemetry(session))
            result = analyse(self._signals, axes=(axis,), t_from_s=t_from, t_to_s=t_to if t_to > t_from else None)
            self._relay.done.emit((result, axis), None)
        except (ValueError, OSError) as exc:
            self._relay.done.emit(None, f"cannot analyse: {exc}")

    def _on_done(self, payload, error) -> None:
        self.error = error
        if error is not None:
            self.panel.result_label.setText(error)
            return
        result, axis = payload
        self.last = result
        if self.view is None:
            self.view = AnalyseView(self.panel)
            self.view.setWindowFlag(Qt.WindowType.Window, True)
        self.view.show_analysis(result, axis)
        self.view.show()
        self.view.raise_()
        self.panel.result_label.setText(self.view.summary.text().replace("  ", "\n"))


def add_analyse_view(panel, form) -> AnalyseRunner:
    """Add the Analyse button to a replay panel's span form; the runner is ``panel.analyse_runner``."""
    runner = AnalyseRunner(panel)
    form.addRow(runner.button)
    panel.analyse_runner = runner
    return runner
