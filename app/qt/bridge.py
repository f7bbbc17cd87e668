"""Session events (worker / reader threads) re-emitted as queued Qt signals on the GUI thread.

Only low-rate events pass here (state, status, gains, errors).  Telemetry never does:
the plot panel pulls it from :class:`app.core.telemetry_store.TelemetryStore`.
"""

from __future__ import annotations

from PySide6.QtCore import QObject, Qt, Signal


class SessionBridge(QObject):
    """Subscribes to a :class:`app.core.session.Session` and re-emits its events."""

    event_received = Signal(str, object)  # event name, payload (see app.core.session)

    def __init__(self, session, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.session = session
        # emitted from other threads: Qt queues it to this object's (GUI) thread
        self._relay = _Relay()
        self._relay.raw.connect(self.event_received, Qt.ConnectionType.QueuedConnection)
        session.add_listener(self._on_event)

    def _on_event(self, event: str, payload) -> None:
        self._relay.raw.emit(event, payload)

    def detach(self) -> None:
        self.session.remove_listener(self._on_event)


class _Relay(QObject):
    raw = Signal(str, object)
