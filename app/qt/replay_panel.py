"""Replay controls: play / pause, seek, speed 0.1x-10x, and "measure this span".

Used as the replay dock of the main window when the link is ``replay:``::

    panel = ReplayPanel(session)          # app.core.session.Session (its .client is the ReplayClient)
    panel.seeked.connect(store_clear)     # optional: clear the live plots after a seek
    dock.setWidget(panel)                 # only when ReplayPanel.applies_to(session.link)

``source`` may also be the :class:`app.core.replay.ReplayClient` itself.  The panel
finds the client on its own timer, so it can be built before the session connects; all
it calls (``play``/``pause``/``seek``/``set_speed``/``position_s``) only flip state under
a lock and never block the GUI thread.  Measuring decodes the session file on a worker
thread and shows the metrics of :func:`app.core.experiments.measure_span`.
"""

from __future__ import annotations

import threading

from PySide6.QtCore import QObject, Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSlider,
    QVBoxLayout,
    QWidget,
)

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)
SLIDER_STEPS = 1000
def _span_modes() -> list[tuple[str, str, str]]:
    """``(label, kind, loop)`` the test kinds offer for measuring a span (their registry)."""
    from app.core.experiments import span_modes

    return span_modes()


class _Relay(QObject):
    done = Signal(object, object)  # result text or None, error text or None


class ReplayPanel(QWidget):
    """Play/pause/seek/speed of a replay link plus span measurement (see the module docstring).

    Signals
    -------
    seeked(float)
        Device seconds from the session start, after a seek by the user.
    """

    seeked = Signal(float)

    def __init__(self, source, parent: QWidget | None = None, poll_ms: int = 200) -> None:
        super().__init__(parent)
        self.source = source
        self._dragging = False
        self._series = None            # decoded telemetry for measuring, built once
        self._series_lock = threading.Lock()
        self.last_result = None        # the last measured TestResult (tests, other panels)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)

        row = QHBoxLayout()
        self.play_button = QPushButton("Play")
        self.play_button.setCheckable(True)
        self.play_button.toggled.connect(self._on_play_toggled)
        row.addWidget(self.play_button)
        self.slider = QSlider(Qt.Orientation.Horizontal)
        self.slider.setRange(0, SLIDER_STEPS)
        self.slider.sliderPressed.connect(lambda: setattr(self, "_dragging", True))
        self.slider.sliderReleased.connect(self._on_slider_released)
        row.addWidget(self.slider, 1)
        self.time_label = QLabel("- / - s")
        row.addWidget(self.time_label)
        self.speed_combo = QComboBox()
        for s in SPEEDS:
            self.speed_combo.addItem(f"{s:g}x", s)
        self.speed_combo.setCurrentIndex(SPEEDS.index(1.0))
        self.speed_combo.currentIndexChanged.connect(self._on_speed)
        row.addWidget(self.speed_combo)
        from app.qt.export_menu import ExportButton  # the export formats' registry as a menu

        self.export_button = ExportButton(lambda: self.client().session.path if self.client() else None)
        row.addWidget(self.export_button)
        layout.addLayout(row)

        box = QGroupBox("Measure a span with the test metrics")
        form = QFormLayout(box)
        self.from_spin, self.to_spin = QDoubleSpinBox(), QDoubleSpinBox()
        for spin in (self.from_spin, self.to_spin):
            spin.setDecimals(2)
            spin.setSuffix(" s")
            spin.setRange(0.0, 1e6)
        self.kind_combo = QComboBox()
        for label, kind, loop in _span_modes():
            self.kind_combo.addItem(label, (kind, loop))
        self.axis_combo = QComboBox()
        self.axis_combo.addItems(["yaw", "roll", "pitch"])
        self.freq_spin = QDoubleSpinBox()
        self.freq_spin.setRange(0.0, 10.0)
        self.freq_spin.setDecimals(3)
        self.freq_spin.setSuffix(" Hz")
        self.freq_spin.setSpecialValueText("auto")
        self.measure_button = QPushButton("Measure")
        self.measure_button.clicked.connect(self.measure)
        self.result_label = QLabel("")
        self.result_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.result_label.setStyleSheet("font-family: monospace")
        form.addRow("from", self.from_spin)
        form.addRow("to", self.to_spin)
        form.addRow("test", self.kind_combo)
        form.addRow("axis", self.axis_combo)
        form.addRow("frequency", self.freq_spin)
        form.addRow(self.measure_button)
        form.addRow(self.result_label)
        from app.qt.analyse_view import add_analyse_view  # "Analyse": step response + spectra of the span

        add_analyse_view(self, form)
        layout.addWidget(box)
        layout.addStretch(1)

        self._relay = _Relay()
        self._relay.done.connect(self._on_measured, Qt.ConnectionType.QueuedConnection)
        self._timer = QTimer(self)
        self._timer.timeout.connect(self.refresh)
        self._timer.start(poll_ms)
        self.refresh()

    @staticmethod
    def applies_to(link: str) -> bool:
        """True for ``replay:`` links: the only ones this panel controls."""
        from app.core.links import traits_of

        traits = traits_of(link)
        return traits is not None and traits.replay

    # -- the client ----------------------------------------------------------------------
    def client(self):
        """The ReplayClient, or None while not connected (or not a replay link)."""
        from app.core.replay import ReplayClient

        c = self.source if isinstance(self.source, ReplayClient) else getattr(self.source, "client", None)
        return c if isinstance(c, ReplayClient) else None

    def refresh(self) -> None:
        """Update the slider and time from the playback position (timer)."""
        c = self.client()
        self.setEnabled(c is not None)
        if c is None:
            return
        dur = max(c.duration_s, 1e-9)
        pos = c.position_s
        if not self._dragging:
            self.slider.blockSignals(True)
            self.slider.setValue(int(round(pos / dur * SLIDER_STEPS)))
            self.slider.blockSignals(False)
        self.time_label.setText(f"{pos:7.2f} / {c.duration_s:.2f} s")
        if self.to_spin.value() == 0.0 and c.duration_s > 0:
            self.to_spin.setValue(c.duration_s)
        playing = not c.transport.paused
        if self.play_button.isChecked() != playing:
            self.play_button.blockSignals(True)
            self.play_button.setChecked(playing)
            self.play_button.blockSignals(False)
        self.play_button.setText("Pause" if playing else "Play")

    # -- controls --------------------------------------------------------------------------
    def _on_play_toggled(self, checked: bool) -> None:
        c = self.client()
        if c is None:
            return
        c.play() if checked else c.pause()
        self.play_button.setText("Pause" if checked else "Play")

    def _on_slider_released(self) -> None:
        self._dragging = False
        c = self.client()
        if c is not None:
            self.seek(self.slider.value() / SLIDER_STEPS * c.duration_s)

    def seek(self, t_s: float) -> None:
        """Seek to device second ``t_s`` and emit ``seeked``."""
        c = self.client()
        if c is None:
            return
        c.seek(t_s)
        self.seeked.emit(float(t_s))
        self.refresh()

    def _on_speed(self, _index: int) -> None:
        c = self.client()
        if c is not None:
            c.set_speed(float(self.speed_combo.currentData()))

    # -- measuring -------------------------------------------------------------------------
    def measure(self, *, wait: bool = False) -> None:
        """Measure the chosen span on a worker thread; the result shows in the panel.

        ``wait=True`` runs it in the caller (tests)."""
        c = self.client()
        if c is None:
            return
        kind, loop = self.kind_combo.currentData()
        args = (self.from_spin.value(), self.to_spin.value())
        kw = {"kind": kind, "loop": loop, "axis": self.axis_combo.currentText(),
              "freq_hz": self.freq_spin.value() or None}
        self.result_label.setText("measuring ...")
        if wait:
            self._measure(c.session, args, kw)
            return
        threading.Thread(target=self._measure, args=(c.session, args, kw), daemon=True,
                         name="kardan-measure").start()

    def _measure(self, session, args, kw) -> None:
        from app.core.experiments import Series, measure_span, metrics_text
        from app.core.recording import decode_telemetry

        try:
            with self._series_lock:
                if self._series is None:
                    self._series = Series.from_telemetry(decode_telemetry(session))
            result = measure_span(self._series, *args, **kw)
            self._relay.done.emit(result, metrics_text(result))
        except (ValueError, OSError) as exc:
            self._relay.done.emit(None, f"cannot measure: {exc}")

    def _on_measured(self, result, text) -> None:
        self.last_result = result
        self.result_label.setText(text)
