"""The Loop dock: ``kardan loop`` in the window, a Bode view with the margins.

Measure starts a ``loop`` test (``app/core/testkinds/loop.py``) on the session's job lane
(progress, Cancel; STOP pre-empts it with the motors off); the run is recorded like any test.
The view shows, for the chosen direction, |L| with the crossover and phase-crossover marked,
|S| and |T| (dB), and the phase of L; the label gives crossover, PM, GM and Ms per direction.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QProgressBar, QPushButton, QVBoxLayout, QWidget

from app.qt.job_relay import JobRelay, set_busy


def _fmt(v, unit: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3g}{unit}"


class LoopPanel(QWidget):
    """The dock's widget (see the module docstring)."""

    def __init__(self, session, locked=(), parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.locked = list(locked)  # editors disabled while a measurement runs
        self.result = None
        self.job = None
        self._relay = JobRelay(self, self._on_finished)
        self.axis = QComboBox()
        self.axis.addItems(["pitch", "roll", "yaw"])
        self.loop = QComboBox()
        self.loop.addItems(["vel", "pos"])
        self.direction = QComboBox()
        self.direction.addItems(["+", "-"])
        self.direction.currentTextChanged.connect(lambda _d: self._draw())
        self.measure_button = QPushButton("Measure")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.stop_button = QPushButton("STOP")
        self.measure_button.clicked.connect(self.start)
        self.cancel_button.clicked.connect(lambda: self.session.cancel_job("cancelled from the Loop dock"))
        self.stop_button.clicked.connect(self.session.stop)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.status = QLabel("multisine on the loop reference, margins per direction")
        self.status.setWordWrap(True)
        self.margins = QLabel("")
        self.margins.setWordWrap(True)
        self.gain_plot = pg.PlotWidget(title="loop gain |L|, |S|, |T| [dB]")
        self.phase_plot = pg.PlotWidget(title="phase of L [deg]")
        for p in (self.gain_plot, self.phase_plot):
            p.setLogMode(x=True, y=False)
            p.showGrid(x=True, y=True, alpha=0.3)
        self.phase_plot.setXLink(self.gain_plot)
        self.gain_plot.addLegend()
        self.curves = {"L": self.gain_plot.plot(pen="b", symbol="o", symbolSize=4, name="|L|"),
                       "S": self.gain_plot.plot(pen="r", name="|S|"),
                       "T": self.gain_plot.plot(pen="g", name="|T|"),
                       "phase": self.phase_plot.plot(pen="b", symbol="o", symbolSize=4)}
        self.gain_plot.addItem(pg.InfiniteLine(pos=0, angle=0, pen=pg.mkPen("k", width=1)))
        self.phase_plot.addItem(pg.InfiniteLine(pos=-180, angle=0, pen=pg.mkPen("k", width=1)))
        self.markers = [pg.InfiniteLine(angle=90, pen=pg.mkPen("g", style=pg.QtCore.Qt.PenStyle.DashLine)),
                        pg.InfiniteLine(angle=90, pen=pg.mkPen("r", style=pg.QtCore.Qt.PenStyle.DotLine))]
        for m in self.markers:
            self.gain_plot.addItem(m)
            m.hide()
        row = QHBoxLayout()
        for w in (self.axis, self.loop, self.measure_button, self.cancel_button, self.stop_button,
                  QLabel("direction"), self.direction):
            row.addWidget(w)
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.margins)
        lay.addWidget(self.gain_plot, 2)
        lay.addWidget(self.phase_plot, 1)

    def start(self) -> None:
        from app.core.testkinds import TestSpec
        from app.core.testrun import start_test_run

        spec = TestSpec("loop", axis=self.axis.currentText(), loop=self.loop.currentText())
        try:
            self.job = start_test_run(self.session, [spec], link=getattr(self.session, "link", "sim"),
                                      on_done=self._relay.finished.emit,
                                      on_progress=self._relay.progress)
        except RuntimeError as exc:
            self.status.setText(f"cannot measure: {exc}")
            return
        set_busy(self, True)
        self.status.setText("measuring...")

    def _on_finished(self, job) -> None:
        set_busy(self, False)
        if job.state != "done" or job.result is None or job.result.cancelled:
            self.status.setText(f"loop {job.state}: {job.error or getattr(job, 'reason', '') or ''}")
            return
        self.status.setText(f"session: {job.result.session}")
        self.show_result(job.result.results[0])

    def show_result(self, result) -> None:
        """Show a ``loop`` TestResult (live or measured again from a recording)."""
        self.result = result
        lines = []
        for d, m in result.metrics["directions"].items():
            lines.append(f"{d}: crossover {_fmt(m['crossover_hz'], ' Hz')}, PM {_fmt(m['phase_margin_deg'], ' deg')}, "
                         f"GM {_fmt(m['gain_margin_db'], ' dB')}, Ms {_fmt(m['ms'], '')} "
                         f"({m['bins_used']} lines, {m['bins_rejected']} rejected)")
        self.margins.setText("\n".join(lines))
        self._draw()

    def _draw(self) -> None:
        if self.result is None:
            return
        resp = self.result.series.get("responses", {}).get(self.direction.currentText())
        if resp is None or not len(resp.freq_hz):
            for c in self.curves.values():
                c.setData([], [])
            return
        f = resp.freq_hz
        db = lambda x: 20 * np.log10(np.abs(x))  # noqa: E731
        self.curves["L"].setData(f, db(resp.L))
        self.curves["S"].setData(f, db(resp.S))
        self.curves["T"].setData(f, db(resp.T))
        self.curves["phase"].setData(f, np.degrees(np.unwrap(np.angle(resp.L))))
        for marker, fx in zip(self.markers, (resp.crossover_hz, resp.phase_crossover_hz), strict=True):
            if math.isfinite(fx):
                marker.setPos(math.log10(fx))
                marker.show()
            else:
                marker.hide()
