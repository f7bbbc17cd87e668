"""The Tune dock (issue 11 part 4): identify, measure loops and tune, each as a job.

Three pages, each running on the session's job lane (progress, Cancel; STOP pre-empts it
with the motors off):

* **Tune** starts :func:`app.core.tuning.autotune.run_tune`.  When it ends the page shows the
  identified plant per axis and direction, the loop margins (velocity loops: measured on the
  gimbal by the tune's loop tests; position loops: computed from the refined model; the
  source column says which), and the proposed set next to the present one with the
  differing terms highlighted.  Its two verification runs (present set, proposed set) are
  added to the Runs panel as run A and run B (the A/B overlay).  Apply (RAM) and Save
  (flash) are enabled only when the verification passed.
* **Friction** (:class:`app.qt.friction_panel.FrictionPanel`): ``identify friction``.
* **Loop** (:class:`app.qt.loop_panel.LoopPanel`): ``kardan loop``, the Bode view with the
  margins, measured on the gains the gimbal runs (after Apply: the proposed set).
"""

from __future__ import annotations

from pathlib import Path

from PySide6.QtGui import QBrush, QColor
from PySide6.QtWidgets import (
    QComboBox,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.qt.job_relay import JobRelay, set_busy

DIFF_BRUSH = QBrush(QColor("#fff2a8"))
MISS_BRUSH = QBrush(QColor("#ffc8c8"))
MARGIN_COLUMNS = ("loop", "source", "crossover [Hz]", "PM [deg]", "GM [dB]", "Ms")


def _num(v) -> str:
    return "n/a" if v is None else f"{v:.3g}"


def margin_source(key: str, out) -> str:
    """Where the margins of ``key`` in ``out.margins`` come from (what the tune did)."""
    if key.startswith("VEL"):
        return "measured, scaled" if key in out.scaled_from_measurement else "measured"
    return "model"


class TunePanel(QWidget):
    """The dock's widget.  ``tune_fn(client, objective=..., progress=..., token=...)`` is
    :func:`run_tune` unless a caller passes another (tests).  ``runs_panel`` (optional) gets
    the verification runs as A/B; its folder records them.  ``locked`` widgets (the setpoint
    and gain editors) are disabled while a job of the dock runs."""

    def __init__(self, session, tune_fn=None, runs_panel=None, locked=(), parent: QWidget | None = None) -> None:
        super().__init__(parent)
        from app.qt.friction_panel import FrictionPanel
        from app.qt.loop_panel import LoopPanel

        self.session = session
        self.tune_fn = tune_fn
        self.runs_panel = runs_panel
        self.locked = list(locked)
        self.outcome = None
        self.job = None
        self._relay = JobRelay(self, self._on_finished)

        self.objective = QComboBox()
        self.objective.addItems(["stabilise", "track"])
        self.tune_button = QPushButton("Tune")
        self.cancel_button = QPushButton("Cancel")
        self.stop_button = QPushButton("STOP")
        self.cancel_button.setEnabled(False)
        self.tune_button.clicked.connect(self.start)
        self.cancel_button.clicked.connect(lambda: self.session.cancel_job("cancelled from the Tune dock"))
        self.stop_button.clicked.connect(self.session.stop)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.status = QLabel("identify the plant, design, verify on the seed tests")
        self.status.setWordWrap(True)
        self.models = QLabel("")
        self.models.setWordWrap(True)
        self.margins = QTableWidget(0, len(MARGIN_COLUMNS))
        self.margins.setHorizontalHeaderLabels(list(MARGIN_COLUMNS))
        self.margins.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.margins.setToolTip("velocity loops: measured on the gimbal (loop test); position loops: "
                                "the refined model's; red: misses PM >= 45 deg, GM >= 6 dB or Ms <= 1.6")
        self.table = QTableWidget(0, 5)
        self.table.setHorizontalHeaderLabels(["gain", "present K", "present Ti", "proposed K", "proposed Ti"])
        self.apply_button = QPushButton("Apply (RAM)")
        self.save_button = QPushButton("Save (flash)")
        for b in (self.apply_button, self.save_button):
            b.setEnabled(False)
        self.apply_button.clicked.connect(lambda: self.apply(save=False))
        self.save_button.clicked.connect(lambda: self.apply(save=True))

        row = QHBoxLayout()
        for w in (QLabel("objective"), self.objective, self.tune_button, self.cancel_button, self.stop_button):
            row.addWidget(w)
        buttons = QHBoxLayout()
        buttons.addWidget(self.apply_button)
        buttons.addWidget(self.save_button)
        page = QWidget()
        lay = QVBoxLayout(page)
        lay.addLayout(row)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.models)
        lay.addWidget(self.margins, 1)
        lay.addWidget(self.table, 1)
        lay.addLayout(buttons)
        self.friction_panel = FrictionPanel(session, runs_panel=runs_panel, locked=locked)
        self.loop_panel = LoopPanel(session, locked=locked)
        self.margins.cellDoubleClicked.connect(lambda r, _c: self.open_bode(r))
        self.tabs = QTabWidget()
        self.tabs.addTab(page, "Tune")
        self.tabs.addTab(self.friction_panel, "Friction")
        self.tabs.addTab(self.loop_panel, "Loop (Bode)")
        outer = QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.addWidget(self.tabs)

    # -- running ---------------------------------------------------------------------------
    def start(self) -> None:
        tune = self.tune_fn
        if tune is None:
            from app.core.tuning.autotune import run_tune as tune
        objective = self.objective.currentText()
        link = getattr(self.session, "link", "sim")
        log_dir = self.runs_panel.log_dir if self.runs_panel is not None else None

        def job_fn(client, job):
            return tune(client, objective=objective, link=link, log_dir=log_dir, progress=job.progress,
                        token=job.token)

        try:
            self.job = self.session.start_job("tune", job_fn, on_done=self._relay.finished.emit,
                                              on_progress=self._relay.progress)
        except RuntimeError as exc:
            self.status.setText(f"cannot tune: {exc}")
            return
        set_busy(self, True)
        for b in (self.apply_button, self.save_button):
            b.setEnabled(False)
        self.status.setText("tuning...")

    def _on_finished(self, job) -> None:
        set_busy(self, False)
        if job.state != "done":
            self.status.setText(f"tune {job.state}: {job.error or getattr(job, 'reason', '') or ''}")
            return
        self.show_outcome(job.result)
        self.to_runs_panel(job.result)

    # -- showing ---------------------------------------------------------------------------
    def show_outcome(self, out) -> None:
        """Fill the dock from a :class:`app.core.tuning.autotune.TuneOutcome`."""
        self.outcome = out
        lines = [f"{name}: K={m['K_rad_s']:.3g} rad/s/duty  d0={m['d0']:.3g}  tau={m['tau_s'] * 1e3:.1f} ms"
                 for name, m in out.models.items()]
        self.models.setText("identified plant: " + "\n".join(lines) if lines else "")
        self._show_margins(out)
        keys = sorted(out.proposed)
        self.table.setRowCount(len(keys))
        for r, key in enumerate(keys):
            a, b = out.present.get(key), out.proposed[key]
            cells = [str(key), f"{a.K:.4g}" if a else "?", f"{a.Ti_s:.4g}" if a else "?", f"{b.K:.4g}",
                     f"{b.Ti_s:.4g}"]
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if c >= 3 and a is not None and ((c == 3 and a.K != b.K) or (c == 4 and a.Ti_s != b.Ti_s)):
                    item.setBackground(DIFF_BRUSH)
                self.table.setItem(r, c, item)
        fails = [f"{row['name']}: {'; '.join(row['failures'])}" for row in out.verify.get("tests", [])
                 if row.get("failures")]
        verdict = "verified: apply or save it" if out.passed else "NOT verified: " + " | ".join(fails)
        a, b = out.verify.get("present_session"), out.verify.get("proposed_session")
        runs = f"A present {Path(a).name}, B proposed {Path(b).name}" if a and b else "none recorded"
        self.status.setText(f"{verdict}  (device {out.device_s:.0f} s; verification runs: {runs})")
        for b in (self.apply_button, self.save_button):
            b.setEnabled(bool(out.passed))

    def _show_margins(self, out) -> None:
        from app.core.tuning.refine import misses

        keys = sorted(out.margins, key=lambda k: (not k.startswith("VEL"), k))
        self.margins.setRowCount(len(keys))
        for r, key in enumerate(keys):
            m = out.margins[key]
            source = margin_source(key, out)
            cells = [key, source, _num(m.get("crossover_hz")), _num(m.get("pm_deg")), _num(m.get("gm_db")),
                     _num(m.get("ms"))]
            missed = source.startswith("measured") and bool(misses(m))
            model = out.margins_model.get(key)
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if missed:
                    item.setBackground(MISS_BRUSH)
                if model is not None and source.startswith("measured"):
                    item.setToolTip(f"the model predicted PM {_num(model.get('pm_deg'))} deg, "
                                    f"GM {_num(model.get('gm_db'))} dB, Ms {_num(model.get('ms'))}")
                self.margins.setItem(r, c, item)
        self.margins.resizeColumnsToContents()

    def open_bode(self, row: int) -> None:
        """The Loop (Bode) page set to the loop of margin row ``row`` (double-click).  A velocity
        loop the tune measured is drawn from that measurement (both directions of the axis, the
        proposed gains); a new measurement there is of the gains the gimbal runs now."""
        item = self.margins.item(row, 0)
        if item is None:
            return
        key = item.text()
        _loop, axis, d = key.split(".")
        self.loop_panel.axis.setCurrentText(axis.lower())
        self.loop_panel.loop.setCurrentText("vel" if _loop == "VEL" else "pos")
        self.loop_panel.direction.setCurrentText("+" if d == "P" else "-")
        responses = getattr(self.outcome, "loop_responses", {}) if self.outcome is not None else {}
        measured = {("+" if dd == "P" else "-"): responses[f"{_loop}.{axis}.{dd}"]
                    for dd in ("P", "N") if f"{_loop}.{axis}.{dd}" in responses}
        if measured:
            self.loop_panel.show_result(_TuneLoop(measured))
            self.loop_panel.status.setText(f"the tune's measurement of {_loop}.{axis} with the proposed gains "
                                           f"({margin_source(key, self.outcome)})")
        self.tabs.setCurrentWidget(self.loop_panel)

    def to_runs_panel(self, out) -> None:
        """Add the verification runs to the Runs panel: the present set's as A, the proposed set's as B."""
        panel = self.runs_panel
        a, b = out.verify.get("present_session"), out.verify.get("proposed_session")
        if panel is None or not a or not b or a == b:
            return
        try:
            run_a = panel.add_run(a)
            run_b = panel.add_run(b)
        except (OSError, ValueError) as exc:
            self.status.setText(f"{self.status.text()}  (Runs panel: {exc})")
            return
        panel.set_ab("A", panel.runs.index(run_a))
        row = panel.runs.index(run_b)
        panel.set_ab("B", row)
        panel.list.setCurrentRow(row)

    def differing_rows(self) -> list[int]:
        """Rows whose proposed terms differ from the present ones (highlighted)."""
        return [r for r in range(self.table.rowCount())
                if any(self.table.item(r, c).background() == DIFF_BRUSH for c in (3, 4))]

    def apply(self, save: bool) -> None:
        """Write the verified set (RAM; ``save`` also flash) through the session."""
        if self.outcome is None or not self.outcome.passed:
            return
        for key, gain in sorted(self.outcome.proposed.items()):
            if self.outcome.present.get(key) != gain:
                self.session.set_gain(key, gain)
        if save:
            self.session.save_gains()
        self.status.setText("applied to RAM" + (" and saved to flash" if save else ""))


class _TuneLoop:
    """A tune's measured velocity-loop responses in the shape of a ``loop`` test result
    (what :meth:`app.qt.loop_panel.LoopPanel.show_result` draws)."""

    def __init__(self, responses: dict) -> None:
        self.series = {"responses": responses}
        self.metrics = {"directions": {d: r.metrics() for d, r in responses.items()}}
