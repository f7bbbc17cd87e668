"""The window's "Export session" menu: the export registry's formats, each exporting."""

from __future__ import annotations

import pytest
from PySide6.QtWidgets import QFileDialog

from app.core import export as ex
from app.qt.export_menu import ExportButton
from tests.support.synthetic import write_synthetic_session

pytestmark = pytest.mark.gui


def test_window_export_menu_lists_the_registry_and_exports(tmp_path, qtbot, monkeypatch):
    session_path = write_synthetic_session(tmp_path / "s.kdlog", 300)
    button = ExportButton(lambda: session_path)
    qtbot.addWidget(button)
    assert list(button.format_actions) == [f.name for f in ex.EXPORT_FORMATS]
    assert [a.text() for a in button.menu().actions()] == [f"{f.name} ({f.extension})" for f in ex.EXPORT_FORMATS]
    asked = []

    def fake_dialog(_parent, _title, default, _filter):
        asked.append(default)
        return str(tmp_path / "picked.h5"), ""

    monkeypatch.setattr(QFileDialog, "getSaveFileName", fake_dialog)
    with qtbot.waitSignal(button.finished, timeout=30_000) as sig:
        button.format_actions["h5"].trigger()
    assert asked == [str(session_path.with_suffix(".h5"))]
    assert sig.args[1] is True and (tmp_path / "picked.h5").stat().st_size > 0
    with qtbot.waitSignal(button.finished, timeout=30_000) as sig:
        button.export("csv", tmp_path / "missing-dir" / "o.csv")
    assert sig.args[1] is False and "does not exist" in sig.args[0]
    none = ExportButton(lambda: None)
    qtbot.addWidget(none)
    with qtbot.waitSignal(none.finished, timeout=30_000) as sig:
        none.format_actions["csv"].trigger()
    assert sig.args == ["no session to export", False]
