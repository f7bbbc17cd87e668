"""Runs list, metrics table and A/B overlay of two runs (the same test before and after a
gain change).

Composed anywhere (a tab or a dock)::

    panel = RunsPanel()                   # lists the test runs in the default session folder
    panel = RunsPanel(log_dir=some_dir)   # ... or in another folder
    panel.add_run(session_path)           # e.g. after a GUI-started test finished
    panel.refresh()                       # rescan the folder

A run is a session file that ``kardan test`` (or the engine) wrote, found by its
``<stem>.metrics.json`` beside it.  The table shows that JSON (no decoding); choosing
run A and run B and a test overlays both responses, measured again from the session
files by :func:`app.core.experiments.load_run` (same numbers as live), and shows the
metrics side by side with their difference.  Loading a run decodes its session on the
GUI thread: fine for test runs (seconds to minutes long), not meant for hour-long logs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyqtgraph as pg
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (
    QComboBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QSplitter,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

#: metrics shown as table columns when a run has them (units in the names)
TABLE_KEYS = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_deg",
              "steady_state_error_deg_s", "iae_deg_s", "residual_peak_deg", "residual_rms_deg", "attenuation_db",
              "phase_deg")


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _overlaid(kind) -> bool:
    """Whether tests of ``kind`` draw A/B overlay traces (their kind says; unknown kinds do not)."""
    from app.core.testkinds import TestDefinitionError, get_kind

    try:
        return get_kind(kind).overlays
    except TestDefinitionError:
        return False


def read_run(metrics_path: Path) -> dict:
    """A run's metrics JSON normalised to ``{"session", "name", "passed", "tests": [...]}``."""
    doc = json.loads(Path(metrics_path).read_text(encoding="utf-8"))
    tests = doc.get("tests") or [doc]
    return {"session": doc.get("session"), "name": doc.get("name") or (tests[0].get("name") if tests else "?"),
            "passed": doc.get("passed"), "tests": tests, "metrics_file": str(metrics_path), "file": doc.get("file"),
            "cancelled": doc.get("cancelled")}


class RunsPanel(QWidget):
    """See the module docstring.  ``runs`` holds the loaded run dicts in list order."""

    def __init__(self, log_dir: str | Path | None = None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        from app.core.recording import default_log_dir

        self.log_dir = Path(log_dir) if log_dir is not None else default_log_dir()
        self.runs: list[dict] = []
        self.run_a: dict | None = None
        self.run_b: dict | None = None
        self._loaded: dict[str, list] = {}   # session path -> TestResults (with series)

        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        split = QSplitter(Qt.Orientation.Vertical)
        layout.addWidget(split)

        top = QWidget()
        tl = QHBoxLayout(top)
        tl.setContentsMargins(0, 0, 0, 0)
        left = QVBoxLayout()
        self.list = QListWidget()
        self.list.currentRowChanged.connect(self._show_run)
        left.addWidget(self.list)
        buttons = QHBoxLayout()
        self.a_button, self.b_button = QPushButton("Set A"), QPushButton("Set B")
        self.refresh_button = QPushButton("Refresh")
        self.a_button.clicked.connect(lambda: self.set_ab("A", self.list.currentRow()))
        self.b_button.clicked.connect(lambda: self.set_ab("B", self.list.currentRow()))
        self.refresh_button.clicked.connect(self.refresh)
        self.sweep_button = QPushButton("Open sweep...")  # a `kardan robust --out` folder
        self.sweep_button.clicked.connect(lambda: self.open_sweep())
        for b in (self.a_button, self.b_button, self.refresh_button, self.sweep_button):
            buttons.addWidget(b)
        left.addLayout(buttons)
        tl.addLayout(left, 1)
        self.table = QTableWidget(0, 2 + len(TABLE_KEYS))
        self.table.setHorizontalHeaderLabels(["test", "verdict", *TABLE_KEYS])
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        tl.addWidget(self.table, 3)
        split.addWidget(top)

        bottom = QWidget()
        bl = QVBoxLayout(bottom)
        bl.setContentsMargins(0, 0, 0, 0)
        row = QHBoxLayout()
        self.ab_label = QLabel("A: -   B: -")
        row.addWidget(self.ab_label, 1)
        row.addWidget(QLabel("test"))
        self.test_combo = QComboBox()
        self.test_combo.currentIndexChanged.connect(lambda _i: self.update_overlay())
        row.addWidget(self.test_combo, 1)
        bl.addLayout(row)
        self.plot = pg.PlotWidget()
        self.plot.addLegend()
        self.plot.showGrid(x=True, y=True, alpha=0.3)
        self.plot.setLabel("bottom", "time", units="s")
        bl.addWidget(self.plot, 3)
        self.compare = QTableWidget(0, 4)
        self.compare.setHorizontalHeaderLabels(["metric", "A", "B", "B - A"])
        self.compare.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        bl.addWidget(self.compare, 2)
        split.addWidget(bottom)
        self.refresh()

    def open_sweep(self, folder: str | Path | None = None):
        """Show a robustness sweep folder (asked for when None) in an :class:`app.qt.sweep_view.SweepView`
        window; returns the view (None when cancelled or not a sweep, said in a message box)."""
        from PySide6.QtWidgets import QFileDialog, QMessageBox

        from app.qt.sweep_view import SweepView

        if folder is None:
            folder = QFileDialog.getExistingDirectory(self, "Open a robustness sweep folder")
            if not folder:
                return None
        view = SweepView()
        try:
            view.load(folder)
        except ValueError as exc:
            QMessageBox.warning(self, "Open sweep", str(exc))
            return None
        view.setWindowTitle(f"Sweep {Path(folder).name}")
        view.resize(1000, 700)
        view.show()
        self._sweep_views = [*getattr(self, "_sweep_views", []), view]
        return view

    # -- runs ------------------------------------------------------------------------------
    def refresh(self) -> None:
        """Rescan ``log_dir`` for ``*.metrics.json`` (newest first); keeps added runs."""
        extra = [r for r in self.runs if r.get("added")]
        found = []
        if self.log_dir.is_dir():
            for p in sorted(self.log_dir.glob("*.metrics.json"), key=lambda p: p.stat().st_mtime, reverse=True):
                try:
                    found.append(read_run(p))
                except (OSError, ValueError):
                    continue  # a half-written or foreign file: skip it, never fail the panel
        known = {r["metrics_file"] for r in found}
        self.runs = found + [r for r in extra if r["metrics_file"] not in known]
        self.list.blockSignals(True)
        self.list.clear()
        for r in self.runs:
            verdict = ("CANCELLED" if r.get("cancelled") else "PASS" if r["passed"] else
                       "FAIL" if r["passed"] is False else "?")
            stem = Path(r["session"] or r["metrics_file"]).name
            item = QListWidgetItem(f"{verdict}  {r['name']}  ({len(r['tests'])} tests)  {stem}")
            self.list.addItem(item)
        self.list.blockSignals(False)
        if self.runs:
            self.list.setCurrentRow(0)
            self._show_run(0)

    def add_run(self, session_path: str | Path) -> dict:
        """Add the run of ``session_path`` (its ``.metrics.json`` beside it) and select it."""
        session_path = Path(session_path)
        metrics = session_path.parent / (session_path.with_suffix("").name + ".metrics.json")
        run = read_run(metrics)
        run["added"] = True
        run["session"] = run["session"] or str(session_path)
        self.runs = [r for r in self.runs if r["metrics_file"] != run["metrics_file"]] + [run]
        verdict = "CANCELLED" if run.get("cancelled") else "PASS" if run["passed"] else "FAIL"
        self.list.addItem(QListWidgetItem(f"{verdict}  {run['name']}  "
                                          f"({len(run['tests'])} tests)  {session_path.name}"))
        self.list.setCurrentRow(len(self.runs) - 1)
        return run

    def previous_run_of(self, run: dict) -> int | None:
        """Row of the newest other run of the same test file (by its metrics file's time), or None."""
        def mtime(r):
            try:
                return Path(r["metrics_file"]).stat().st_mtime
            except OSError:
                return 0.0
        rows = [i for i, r in enumerate(self.runs)
                if r.get("file") and r.get("file") == run.get("file") and r["metrics_file"] != run["metrics_file"]]
        return max(rows, key=lambda i: mtime(self.runs[i])) if rows else None

    def _show_run(self, row: int) -> None:
        if not 0 <= row < len(self.runs):
            self.table.setRowCount(0)
            return
        tests = self.runs[row]["tests"]
        self.table.setRowCount(len(tests))
        for i, t in enumerate(tests):
            self.table.setItem(i, 0, QTableWidgetItem(str(t.get("name"))))
            self.table.setItem(i, 1, QTableWidgetItem("PASS" if t.get("passed") else "FAIL"))
            for j, k in enumerate(TABLE_KEYS, start=2):
                self.table.setItem(i, j, QTableWidgetItem(_fmt(t.get(k)) if k in t else ""))
        self.table.resizeColumnsToContents()

    # -- A/B -------------------------------------------------------------------------------
    def set_ab(self, which: str, row: int) -> None:
        """Make run ``row`` run A or B, then refill the test choice and the overlay."""
        if not 0 <= row < len(self.runs):
            return
        if which == "A":
            self.run_a = self.runs[row]
        else:
            self.run_b = self.runs[row]
        names = []
        for r in (self.run_a, self.run_b):
            if r is not None:
                names += [t.get("name") for t in r["tests"] if _overlaid(t.get("kind"))]
        current = self.test_combo.currentText()
        self.test_combo.blockSignals(True)
        self.test_combo.clear()
        self.test_combo.addItems(list(dict.fromkeys(names)))
        if current in names:
            self.test_combo.setCurrentText(current)
        self.test_combo.blockSignals(False)
        a = Path(self.run_a["session"]).name if self.run_a else "-"
        b = Path(self.run_b["session"]).name if self.run_b else "-"
        self.ab_label.setText(f"A: {a}   B: {b}")
        self.update_overlay()

    def _result(self, run: dict | None, name: str):
        if run is None or not run.get("session"):
            return None
        from app.core.experiments import load_run

        key = run["session"]
        if key not in self._loaded:
            try:
                self._loaded[key] = load_run(key)
            except (OSError, ValueError):
                self._loaded[key] = []
        return next((r for r in self._loaded[key] if r.spec.name == name), None)

    def update_overlay(self) -> None:
        """Redraw the A/B overlay and comparison table for the chosen test."""
        self.plot.clear()
        self.compare.setRowCount(0)
        name = self.test_combo.currentText()
        res = {"A": self._result(self.run_a, name), "B": self._result(self.run_b, name)}
        colours = {"A": (40, 90, 230), "B": (220, 50, 40)}
        for tag, r in res.items():
            if r is None or not r.series:
                continue
            for label, t, y, dashed in r.spec.test_kind.overlay(r):
                style = Qt.PenStyle.DashLine if dashed else Qt.PenStyle.SolidLine
                self.plot.plot(t, y, pen=pg.mkPen(colours[tag], width=1 if dashed else 2, style=style),
                               name=f"{tag} {label}")
        keys = []
        for r in res.values():
            if r is not None:
                keys += [k for k, v in r.metrics.items() if isinstance(v, (int, float))]
        keys = list(dict.fromkeys(keys))
        self.compare.setRowCount(len(keys))
        for i, k in enumerate(keys):
            a = res["A"].metrics.get(k) if res["A"] else None
            b = res["B"].metrics.get(k) if res["B"] else None
            diff = b - a if isinstance(a, (int, float)) and isinstance(b, (int, float)) else None
            for j, v in enumerate((k, _fmt(a), _fmt(b), _fmt(diff))):
                self.compare.setItem(i, j, QTableWidgetItem(v))
        self.compare.resizeColumnsToContents()
