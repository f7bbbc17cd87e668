"""An "Export session" button whose menu lists :data:`app.core.export.EXPORT_FORMATS`.

``ExportButton(session_path)`` takes a callable that returns the session file to export
(or None while there is none); each menu entry asks for an output file (the session's
name with the format's extension by default) and writes it on a worker thread, then
shows the files written or the error in ``status`` and the ``finished`` signal.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import QFileDialog, QMenu, QToolButton, QWidget

from app.qt.status import show_in_window


class _Relay(QObject):
    done = Signal(str, bool)  # message, ok


class ExportButton(QToolButton):
    """Tool button "Export session"; one menu action per export format.

    Signals
    -------
    finished(str, bool)
        A message (files written, or the error) and whether the export succeeded.
    """

    finished = Signal(str, bool)

    def __init__(self, session_path: Callable[[], str | Path | None], parent: QWidget | None = None) -> None:
        from app.core.export import EXPORT_FORMATS

        super().__init__(parent)
        self.session_path = session_path
        self.status = ""
        self.setText("Export session")
        self.setToolTip("Export the decoded telemetry, status and events of this session")
        self.setPopupMode(QToolButton.ToolButtonPopupMode.InstantPopup)
        menu = QMenu(self)
        self.format_actions = {}
        for spec in EXPORT_FORMATS:
            action = menu.addAction(f"{spec.name} ({spec.extension})")
            action.setToolTip(spec.description.replace("`", ""))
            action.triggered.connect(lambda _checked=False, name=spec.name: self.ask(name))
            self.format_actions[spec.name] = action
        menu.setToolTipsVisible(True)
        self.setMenu(menu)
        self._relay = _Relay()
        self._relay.done.connect(self._on_done, Qt.ConnectionType.QueuedConnection)

    def ask(self, name: str) -> None:
        """Ask where to write the session as format ``name``, then export it."""
        from app.core.export import export_format

        src = self.session_path()
        if src is None:
            self._on_done("no session to export", False)
            return
        spec = export_format(name)
        default = str(Path(src).with_suffix(spec.extension))
        out, _ = QFileDialog.getSaveFileName(self, f"Export session as {spec.name}", default,
                                             f"{spec.name} (*{spec.extension})")
        if out:
            self.export(name, out)

    def export(self, name: str, out: str | Path, *, wait: bool = False) -> None:
        """Export the session as ``name`` to ``out`` on a worker thread (``wait``: in the caller)."""
        src = self.session_path()
        if src is None:
            self._on_done("no session to export", False)
            return
        self.status = f"exporting {Path(src).name} as {name} ..."
        if wait:
            self._run(src, name, out)
            return
        threading.Thread(target=self._run, args=(src, name, out), daemon=True, name="kardan-export").start()

    def _run(self, src, name: str, out) -> None:
        from app.core.export import export_session

        try:
            files = export_session(src, name, out)
            self._relay.done.emit("exported " + ", ".join(str(f) for f in files), True)
        except (ValueError, OSError) as exc:
            self._relay.done.emit(f"export failed: {exc}", False)

    def _on_done(self, message: str, ok: bool) -> None:
        self.status = message
        self.finished.emit(message, ok)
        show_in_window(self, message, error=not ok)
