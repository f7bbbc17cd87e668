"""The Runs panel opens a robustness sweep folder: summary, case table (failures first), plots."""

from __future__ import annotations

import pytest

from app.core.robust.report import write_all
from app.core.testkinds import TestSpec


def _rows():
    rows = []
    for i, (m, v) in enumerate([(0.0, 14.0), (0.5, 14.0), (0.0, 17.0), (0.5, 17.0)]):
        over = 2.0 + 10 * m  # fails (max 5) with the payload
        rows.append({"case": i, "gain_set": "a", "payload_kg": m, "vbat_v": v, "step.overshoot_pct": over,
                     "step.passed": over <= 5, "passed": over <= 5, "error": None})
    return rows


def test_runs_panel_opens_a_sweep(qtbot, tmp_path):
    from app.qt.runs_panel import RunsPanel

    spec = TestSpec(kind="step", axis="roll", name="step", limits={"overshoot_pct": {"max": 5}})
    write_all(_rows(), [spec], ["payload_kg", "vbat_v"], tmp_path / "sw")
    panel = RunsPanel(log_dir=tmp_path)
    qtbot.addWidget(panel)
    view = panel.open_sweep(tmp_path / "sw")
    qtbot.addWidget(view)
    assert "a 2/4" in view.title.text() and "step.overshoot_pct" in view.title.text()
    t = view.table
    headers = [t.horizontalHeaderItem(j).text() for j in range(t.columnCount())]
    assert headers[:4] == ["case", "gain_set", "payload_kg", "vbat_v"]
    assert t.rowCount() == 4 and t.item(0, headers.index("passed")).text() == "FAIL"
    assert t.item(0, headers.index("payload_kg")).text() == "0.5"
    assert not view.images["pass / fail"].pixmap().isNull()


def test_a_folder_that_is_no_sweep_is_refused(qtbot, tmp_path):
    from app.qt.sweep_view import SweepView

    with pytest.raises(ValueError, match="not a sweep result"):
        SweepView().load(tmp_path)
