"""A robustness sweep result (``kardan robust --out DIR``) in the window: summary, case table, plots.

Opened from the Runs panel's "Open sweep..." button (``RunsPanel.open_sweep``)::

    view = SweepView()
    view.load("robust-seed")      # cases.parquet + summary.json + the PNGs of that folder
"""

from __future__ import annotations

import math
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtGui import QPixmap
from PySide6.QtWidgets import QLabel, QScrollArea, QTableWidget, QTableWidgetItem, QTabWidget, QVBoxLayout, QWidget

PLOTS = (("pass / fail", "passfail.png"), ("worst metric", "worst_heatmap.png"),
         ("distributions", "distributions.png"))


class SweepView(QWidget):
    """Summary line, one row per case (failed cases first), and the sweep's PNGs in tabs."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.folder: Path | None = None
        self.rows: list[dict] = []
        self.summary: dict = {}
        layout = QVBoxLayout(self)
        self.title = QLabel("no sweep loaded")
        self.title.setWordWrap(True)
        layout.addWidget(self.title)
        self.tabs = QTabWidget()
        self.table = QTableWidget(0, 0)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.tabs.addTab(self.table, "cases")
        self.images: dict[str, QLabel] = {}
        for label, _file in PLOTS:
            img = QLabel("not written")
            img.setAlignment(Qt.AlignmentFlag.AlignCenter)
            scroll = QScrollArea()
            scroll.setWidget(img)
            scroll.setWidgetResizable(True)
            self.images[label] = img
            self.tabs.addTab(scroll, label)
        layout.addWidget(self.tabs)

    def load(self, folder: str | Path) -> None:
        """Show the sweep in ``folder``; ValueError (one line) when it is not a sweep result."""
        from app.core.robust.report import read_sweep

        folder = Path(folder)
        self.rows, self.summary = read_sweep(folder)
        self.folder = folder
        s = self.summary
        sets = ", ".join(f"{n} {g['passed']}/{g['cases']}" for n, g in s.get("gain_sets", {}).items())
        worst = s.get("worst_case") or {}
        self.title.setText(f"{folder.name}: {s.get('cases')} cases over {', '.join(s.get('varied', [])) or '-'}; "
                           f"passed: {sets}"
                           + (f"; worst {worst['metric']} = {worst['value']} at {worst['params']}" if worst else ""))
        varied = list(s.get("varied", []))
        lead = ["case", "gain_set", *varied, "passed", "error"]
        rest = [k for k in (self.rows[0] if self.rows else {}) if k not in lead and not k.endswith(".passed")
                and k not in ("sim_s", "wall_s")]
        cols = lead + rest
        rows = sorted(self.rows, key=lambda r: (bool(r.get("passed")), r.get("gain_set") or "", r.get("case", 0)))
        self.table.clear()
        self.table.setColumnCount(len(cols))
        self.table.setRowCount(len(rows))
        self.table.setHorizontalHeaderLabels(cols)
        for i, r in enumerate(rows):
            for j, c in enumerate(cols):
                self.table.setItem(i, j, QTableWidgetItem(_fmt(r.get(c))))
        for label, file in PLOTS:
            pix = QPixmap(str(folder / file))
            img = self.images[label]
            if pix.isNull():
                img.setText("not written")
                img.setPixmap(QPixmap())
            else:
                img.setPixmap(pix)


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, bool):
        return "pass" if v else "FAIL"
    return f"{v:.4g}" if isinstance(v, float) else str(v)
