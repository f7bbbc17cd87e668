"""The Tune dock's friction page: ``kardan identify friction`` in the window.

Identify starts one ``friction`` test per checked axis (``app/core/testkinds/friction.py``,
the runs ``kardan identify friction`` makes) through :func:`app.core.testrun.start_test_run`
on the session's job lane: progress, Cancel (the joints held), STOP (motors off).  The run
is recorded like any test (session, ``<session>.metrics.json``) in the Runs panel's folder
and added to the Runs panel.  The motor model comes from a params file (default
``assets/gimbal.toml``, *Params…* picks another), the supply voltage from the device.

When it ends the table gives per axis and direction the Coulomb level tau_f and the viscous
mu with their standard errors, the breakaway torque (duty ramp) and the axis's fit residual;
below it the ``[friction.*]`` tables a params file accepts (*Copy*, *Save TOML…*, or
*Save params…*: a whole params file, the chosen one with these tables replaced).
"""

from __future__ import annotations

import math
from pathlib import Path

from PySide6.QtWidgets import (
    QApplication,
    QCheckBox,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.qt.job_relay import JobRelay, set_busy

AXES = ("yaw", "roll", "pitch")
COLUMNS = ("axis", "dir", "tau_f [N m]", "± se", "mu [N m s/rad]", "± se", "breakaway [N m]", "± se",
           "residual [N m]")


def _num(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4g}"


def fits_of(results) -> list:
    """The :class:`app.core.tuning.friction.FrictionFit` of each finished ``friction`` result."""
    from app.core.tuning.friction import FrictionFit

    return [FrictionFit.from_metrics(r.spec.axis, r.metrics) for r in results if r.cancelled is None]


class FrictionPanel(QWidget):
    """See the module docstring.  ``runs_panel`` (optional) is where the run appears and
    whose folder records it; ``locked`` widgets (the setpoint and gain editors) are disabled
    while the job runs."""

    def __init__(self, session, runs_panel=None, locked=(), parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.runs_panel = runs_panel
        self.locked = list(locked)
        self.params_path: str | None = None
        self.job = None
        self.outcome = None
        self.results: list = []
        self.toml = ""
        self._relay = JobRelay(self, self._on_finished)

        self.axis_boxes = {a: QCheckBox(a) for a in AXES}
        for box in self.axis_boxes.values():
            box.setChecked(True)
        self.params_button = QPushButton("Params…")
        self.params_button.setToolTip("params file with the motor and gear constants (default assets/gimbal.toml)")
        self.params_button.clicked.connect(self._ask_params)
        self.identify_button = QPushButton("Identify")
        self.identify_button.setToolTip("constant-rate JVEL passes both ways and slow duty ramps, "
                                        "at most 60 s of device time per axis")
        self.identify_button.clicked.connect(self.start)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(lambda: self.session.cancel_job("cancelled from the Tune dock"))
        self.stop_button = QPushButton("STOP")
        self.stop_button.clicked.connect(self.session.stop)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.status = QLabel("friction per axis and direction (motor model: assets/gimbal.toml)")
        self.status.setWordWrap(True)
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(list(COLUMNS))
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.toml_view = QPlainTextEdit()
        self.toml_view.setReadOnly(True)
        self.toml_view.setPlaceholderText("[friction.<axis>] tables appear here")
        self.copy_button = QPushButton("Copy")
        self.save_button = QPushButton("Save TOML…")
        self.params_out_button = QPushButton("Save params…")
        self.params_out_button.setToolTip("the params file with its [friction.*] tables replaced by these")
        self.copy_button.clicked.connect(self.copy_toml)
        self.save_button.clicked.connect(lambda: self.save_toml())
        self.params_out_button.clicked.connect(lambda: self.save_params())
        for b in (self.copy_button, self.save_button, self.params_out_button):
            b.setEnabled(False)

        row = QHBoxLayout()
        for w in (*self.axis_boxes.values(), self.params_button, self.identify_button, self.cancel_button,
                  self.stop_button):
            row.addWidget(w)
        out_row = QHBoxLayout()
        for w in (self.copy_button, self.save_button, self.params_out_button):
            out_row.addWidget(w)
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.table, 2)
        lay.addWidget(self.toml_view, 1)
        lay.addLayout(out_row)

    # -- running ---------------------------------------------------------------------------
    def _ask_params(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Params file (motor and gear constants)", "",
                                              "Params files (*.toml)")
        if path:
            self.params_path = path
            self.status.setText(f"motor model: {path}")

    def axes(self) -> list[str]:
        return [a for a, box in self.axis_boxes.items() if box.isChecked()]

    def specs(self) -> list:
        """One ``friction`` TestSpec per checked axis (ValueError naming a bad params file)."""
        from app.core.testkinds import TestSpec
        from app.core.tuning.motor import axis_motor

        return [TestSpec("friction", axis=a, params={"motor": axis_motor(a, self.params_path).as_dict()})
                for a in self.axes()]

    def start(self):
        """Start the identification job; returns it (None, the reason shown, when it cannot start)."""
        from app.core.testrun import start_test_run

        if not self.axes():
            self.status.setText("no axis is checked")
            return None
        try:
            specs = self.specs()
        except ValueError as exc:
            self.status.setText(f"params: {exc}")
            return None
        log_dir = self.runs_panel.log_dir if self.runs_panel is not None else None
        try:
            self.job = start_test_run(self.session, specs, link=getattr(self.session, "link", "sim"),
                                      log_dir=log_dir, title="identify friction", plots=False,
                                      on_done=self._relay.finished.emit,
                                      on_progress=self._relay.progress)
        except RuntimeError as exc:
            self.status.setText(f"cannot identify: {exc}")
            return None
        set_busy(self, True)
        self.status.setText(f"identifying {', '.join(self.axes())} …")
        return self.job

    def _on_finished(self, job) -> None:
        set_busy(self, False)
        outcome = job.result
        if job.state == "failed" or outcome is None:
            self.status.setText(f"identify friction failed: {job.error or getattr(job, 'reason', '')}")
            return
        self.outcome = outcome
        self.show_results(outcome.results)
        done = ", ".join(r.spec.axis for r in outcome.results if r.cancelled is None) or "no axis"
        text = f"identified {done} — {Path(outcome.session).name}"
        if outcome.cancelled:
            text = f"{'STOPPED' if outcome.cancelled == 'STOP' else 'cancelled'} ({outcome.cancelled}); " + text
        self.status.setText(text)
        if self.runs_panel is not None:
            self.runs_panel.add_run(outcome.session)

    # -- showing ---------------------------------------------------------------------------
    def show_results(self, results) -> None:
        """Fill the table and the TOML from ``friction`` TestResults (cancelled ones skipped)."""
        from app.core.tuning.friction import friction_toml

        self.results = [r for r in results if r.cancelled is None]
        rows = []
        for r in self.results:
            m = r.metrics
            for d, sign in (("pos", "+"), ("neg", "-")):
                rows.append((r.spec.axis, sign, m[f"tau_f_{d}_nm"], m[f"tau_f_{d}_se_nm"], m[f"mu_{d}_nm_s_rad"],
                             m[f"mu_{d}_se_nm_s_rad"], m.get(f"breakaway_{d}_nm"), m.get(f"breakaway_{d}_se_nm"),
                             m["residual_rms_nm"]))
        self.table.setRowCount(len(rows))
        for i, row in enumerate(rows):
            for j, v in enumerate(row):
                self.table.setItem(i, j, QTableWidgetItem(v if isinstance(v, str) else _num(v)))
        self.table.resizeColumnsToContents()
        self.toml = friction_toml(fits_of(self.results)) if self.results else ""
        self.toml_view.setPlainText(self.toml)
        for b in (self.copy_button, self.save_button, self.params_out_button):
            b.setEnabled(bool(self.toml))

    def copy_toml(self) -> None:
        QApplication.clipboard().setText(self.toml)
        self.status.setText("[friction.*] tables copied")

    def save_toml(self, path: str | Path | None = None) -> Path | None:
        """Write the ``[friction.*]`` tables to ``path`` (asked for when None)."""
        if not self.toml:
            return None
        if path is None:
            path, _ = QFileDialog.getSaveFileName(self, "Save the [friction.*] tables", "friction.toml",
                                                  "TOML (*.toml)")
            if not path:
                return None
        try:
            Path(path).write_text(self.toml, encoding="utf-8")
        except OSError as exc:
            self.status.setText(f"cannot write {path}: {exc}")
            return None
        self.status.setText(f"[friction.*] tables written to {path}")
        return Path(path)

    def save_params(self, path: str | Path | None = None) -> Path | None:
        """Write ``path``: the params file (chosen or default) with these friction tables."""
        from app.core.tuning.friction import write_params_with_friction
        from assets import asset_path

        if not self.toml:
            return None
        if path is None:
            path, _ = QFileDialog.getSaveFileName(self, "Save a params file with these friction tables",
                                                  "gimbal-identified.toml", "Params files (*.toml)")
            if not path:
                return None
        base = self.params_path or asset_path("gimbal.toml")
        try:
            out = write_params_with_friction(base, self.toml, path)
        except (OSError, ValueError) as exc:
            self.status.setText(f"cannot write {path}: {exc}")
            return None
        self.status.setText(f"params file written: {out} (from {base})")
        return out
