"""The Tests dock: run a test file (or a quick single test) on the connected gimbal.

It opens with ``assets/tests/seed.toml`` loaded; *Open...* loads any test file.  The file's
tests are listed with check boxes (all checked); the quick form adds a single step,
stabilise or sweep test without writing a file.  **Run** starts the checked tests as a
job on the session's job lane (:func:`app.core.testrun.start_test_run`, recorded exactly
as ``kardan test run`` records: session file, metrics JSON, PNGs, in the Runs panel's
folder); nothing blocks the GUI thread.  While it runs the progress bar shows the test
and the time left, the setpoint and gain editors are locked, **Cancel** ends the run
within one control tick with the joints held where they are, and STOP / Esc (the
window's) stops the motors and ends it too.  When it ends each test's verdict and
metrics are listed here and the run is added to the Runs panel, selected, with the
previous run of the same test file as A and this one as B (the A/B overlay).
"""

from __future__ import annotations

import math
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QListWidget,
    QListWidgetItem,
    QProgressBar,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.core.experiments import TestDefinitionError, load_test_file
from app.core.links import traits_of
from app.core.testkinds import TestSpec

#: metrics shown in the results table, when a test has them
RESULT_KEYS = ("rise_time_s", "overshoot_pct", "settling_time_s", "residual_p2p_deg", "limit_cycle",
               "attenuation_db", "residual_peak_deg", "min_attenuation_db")
QUICK_KINDS = ("step", "stabilise", "sweep")


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _time_text(seconds: float | None) -> str:
    if seconds is None:
        return "…"
    return f"{seconds:.0f} s left" if seconds < 120 else f"{seconds / 60:.1f} min left"


class TestsPanel(QWidget):
    """See the module docstring.

    Parameters
    ----------
    session : app.core.session.Session
    bridge : app.qt.bridge.SessionBridge
        Job events arrive through it on the GUI thread.
    runs_panel : app.qt.runs_panel.RunsPanel, optional
        Where finished runs appear; its folder is where runs are recorded.
    locked : list of QWidget
        Editors disabled while a run is under way (setpoints, gains).
    """

    __test__ = False  # not a pytest test class

    def __init__(self, session, bridge, *, runs_panel=None, locked=(), test_file: str | Path | None = None,
                 log_dir: str | Path | None = None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.runs_panel = runs_panel
        self.locked = list(locked)
        self.log_dir = Path(log_dir) if log_dir is not None else (runs_panel.log_dir if runs_panel else None)
        self.file: Path | None = None
        self.meta: dict = {}
        self.specs: list[TestSpec] = []
        self.job = None
        self.outcome = None
        self._build()
        bridge.event_received.connect(self._on_event)
        if test_file is None:
            from assets import asset_path

            test_file = asset_path("tests", "seed.toml")
        self.load_file(test_file)

    # -- layout ------------------------------------------------------------------------------
    def _build(self) -> None:
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        row = QHBoxLayout()
        self.file_label = QLabel("no test file")
        self.file_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.open_button = QPushButton("Open…")
        self.open_button.setToolTip("Load a TOML test file")
        self.open_button.clicked.connect(self._ask_file)
        row.addWidget(self.file_label, 1)
        row.addWidget(self.open_button)
        layout.addLayout(row)
        self.list = QListWidget()
        layout.addWidget(self.list, 2)

        quick = QGroupBox("Quick test")
        form = QFormLayout(quick)
        self.kind_combo = QComboBox()
        self.kind_combo.addItems(QUICK_KINDS)
        self.axis_combo = QComboBox()
        self.axis_combo.addItems(["yaw", "roll", "pitch"])
        self.axis_combo.setCurrentText("pitch")
        self.loop_combo = QComboBox()
        self.loop_combo.addItems(["pos", "vel", "att"])
        self.amp_spin = QDoubleSpinBox()
        self.amp_spin.setRange(-360.0, 360.0)
        self.amp_spin.setValue(20.0)
        self.amp_spin.setSuffix(" deg")
        self.freq_spin = QDoubleSpinBox()
        self.freq_spin.setRange(0.05, 10.0)
        self.freq_spin.setValue(2.0)
        self.freq_spin.setSuffix(" Hz")
        self.freqs_edit = QLineEdit("0.5,1,2,4")
        self.add_button = QPushButton("Add")
        self.add_button.setToolTip("Add this test to the list (checked)")
        self.add_button.clicked.connect(self.add_quick)
        form.addRow("kind", self.kind_combo)
        form.addRow("axis", self.axis_combo)
        form.addRow("loop (step)", self.loop_combo)
        form.addRow("amplitude", self.amp_spin)
        form.addRow("frequency (stabilise)", self.freq_spin)
        form.addRow("frequencies (sweep)", self.freqs_edit)
        form.addRow("", self.add_button)
        layout.addWidget(quick)

        row = QHBoxLayout()
        self.run_button = QPushButton("Run")
        self.run_button.setToolTip("Run the checked tests on the connected gimbal")
        self.run_button.clicked.connect(self.run)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("End the run within one control tick; the joints hold where they are")
        self.cancel_button.clicked.connect(self.cancel)
        self.cancel_button.setEnabled(False)
        row.addWidget(self.run_button)
        row.addWidget(self.cancel_button)
        layout.addLayout(row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setFormat("idle")
        self.progress.setTextVisible(True)
        layout.addWidget(self.progress)
        self.status_label = QLabel("")
        self.status_label.setWordWrap(True)
        layout.addWidget(self.status_label)
        self.results = QTableWidget(0, 2 + len(RESULT_KEYS))
        self.results.setHorizontalHeaderLabels(["test", "verdict", *RESULT_KEYS])
        self.results.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout.addWidget(self.results, 2)

    # -- the list of tests ---------------------------------------------------------------------
    def _ask_file(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load a test file", str(self.file.parent if self.file else ""),
                                              "Test files (*.toml)")
        if path:
            self.load_file(path)

    def load_file(self, path: str | Path) -> bool:
        """Load a test file (its tests replace the list, all checked); False with the reason shown."""
        try:
            meta, specs = load_test_file(path)
        except TestDefinitionError as exc:
            self.status_label.setText(str(exc))
            return False
        self.file, self.meta, self.specs = Path(path), meta, list(specs)
        self.file_label.setText(f"{self.file.name} — {meta.get('name') or ''}".rstrip(" —"))
        self.file_label.setToolTip(str(self.file))
        self.list.clear()
        for spec in self.specs:
            self._add_item(spec)
        self.status_label.setText(f"{len(specs)} tests loaded from {self.file.name}")
        return True

    def _add_item(self, spec: TestSpec) -> None:
        item = QListWidgetItem(spec.name)
        item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
        item.setCheckState(Qt.CheckState.Checked)
        self.list.addItem(item)

    def quick_spec(self) -> TestSpec:
        """The quick form as a spec (raises TestDefinitionError with the reason)."""
        kind = self.kind_combo.currentText()
        amp = math.radians(self.amp_spin.value())
        kw = {"kind": kind, "axis": self.axis_combo.currentText(), "amplitude_rad": amp}
        if kind == "step":
            kw.update(loop=self.loop_combo.currentText(), duration_s=1.5 if self.loop_combo.currentText() == "vel"
                      else 3.0)
        elif kind == "stabilise":
            kw["freq_hz"] = self.freq_spin.value()
        else:
            try:
                kw["freqs_hz"] = tuple(float(f) for f in self.freqs_edit.text().split(",") if f.strip())
            except ValueError:
                raise TestDefinitionError(f"frequencies {self.freqs_edit.text()!r}: comma-separated numbers") from None
        spec = TestSpec(**kw)
        spec.test_kind.check_runnable(spec)
        return spec

    def add_quick(self) -> TestSpec | None:
        try:
            spec = self.quick_spec()
        except TestDefinitionError as exc:
            self.status_label.setText(f"quick test: {exc}")
            return None
        self.specs.append(spec)
        self._add_item(spec)
        self.status_label.setText(f"added: {spec.name}")
        return spec

    def checked_specs(self) -> list[TestSpec]:
        return [s for i, s in enumerate(self.specs) if self.list.item(i).checkState() == Qt.CheckState.Checked]

    # -- running -----------------------------------------------------------------------------
    def why_not(self) -> str | None:
        """Why Run cannot start now, or None."""
        traits = traits_of(self.session.link)
        if traits is not None and traits.replay:
            return "a recording cannot run tests: open a gimbal link (the Runs panel compares recorded runs)"
        if self.session.state != "connected":
            return "not connected"
        if self.session.job is not None:
            return "a run is under way"
        if not self.checked_specs():
            return "no test is checked"
        return None

    def run(self):
        """Start the checked tests; returns the job (None, with the reason shown, if it cannot start)."""
        from app.core.testrun import start_test_run

        reason = self.why_not()
        if reason is not None:
            self.status_label.setText(reason)
            return None
        specs = self.checked_specs()
        title = str(self.file) if self.file is not None else None
        try:
            self.job = start_test_run(self.session, specs, link=self.session.link, log_dir=self.log_dir,
                                      title=title, file_meta=self.meta)
        except RuntimeError as exc:
            self.status_label.setText(str(exc))
            return None
        self._running(True)
        self.results.setRowCount(0)
        self.progress.setValue(0)
        self.progress.setFormat(f"{specs[0].name}: starting")
        self.status_label.setText(f"running {len(specs)} tests …")
        return self.job

    def cancel(self) -> None:
        if self.session.job is not None:
            self.session.cancel_job()
            self.status_label.setText("cancelling …")

    def _running(self, on: bool) -> None:
        self.run_button.setEnabled(not on)
        self.cancel_button.setEnabled(on)
        self.open_button.setEnabled(not on)
        self.add_button.setEnabled(not on)
        self.list.setEnabled(not on)
        for w in self.locked:  # a tune under way must not be disturbed
            w.setEnabled(not on)

    def _on_event(self, event: str, payload) -> None:
        if payload is not self.job or self.job is None:
            return
        if event == "job_progress":
            self.progress.setValue(int(payload.fraction * 1000))
            self.progress.setFormat(f"{payload.label[:40]} — {_time_text(payload.time_left_s)}")
        elif event == "job_ended":
            self._finished(payload)

    def _finished(self, job) -> None:
        self._running(False)
        if self.session.telemetry_hz is not None:  # the engine ran at 100 Hz
            self.session.set_telemetry_rate(self.session.telemetry_hz)
        outcome = job.result
        self.outcome = outcome
        if job.state == "failed" or outcome is None:
            self.progress.setFormat("failed")
            self.status_label.setText(f"the run failed: {job.error}")
            return
        self.progress.setValue(1000 if outcome.cancelled is None else self.progress.value())
        self._show_results(outcome)
        n_pass = sum(r.passed for r in outcome.results)
        verdict = "PASS" if outcome.passed else "FAIL"
        if outcome.cancelled:
            verdict = "STOPPED" if outcome.cancelled == "STOP" else "CANCELLED"
        self.progress.setFormat(verdict)
        late = f" ({job.reason} after the tests had ended)" if job.token.cancelled and not outcome.cancelled else ""
        self.status_label.setText(f"{verdict}{late}: {n_pass}/{len(outcome.results)} tests passed — "
                                  f"{outcome.session.name}")
        self._to_runs_panel(outcome)

    def _show_results(self, outcome) -> None:
        self.results.setRowCount(len(outcome.results))
        for i, r in enumerate(outcome.results):
            verdict = "CANCELLED" if r.cancelled else "PASS" if r.passed else "FAIL"
            self.results.setItem(i, 0, QTableWidgetItem(r.spec.name))
            item = QTableWidgetItem(verdict)
            if r.failures:
                item.setToolTip("\n".join(r.failures))
            self.results.setItem(i, 1, item)
            for j, key in enumerate(RESULT_KEYS, start=2):
                self.results.setItem(i, j, QTableWidgetItem(_fmt(r.metrics.get(key)) if key in r.metrics else ""))
        self.results.resizeColumnsToContents()

    def _to_runs_panel(self, outcome) -> None:
        panel = self.runs_panel
        if panel is None:
            return
        run = panel.add_run(outcome.session)
        row = panel.runs.index(run)
        previous = panel.previous_run_of(run)
        if previous is not None:
            panel.set_ab("A", previous)
        panel.set_ab("B", row)
        panel.list.setCurrentRow(row)
