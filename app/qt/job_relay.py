"""What the Tune dock's pages (Tune, Friction, Loop) share to run a job on the session's lane:
the relay that carries a job's progress and end from its thread to the GUI thread, and the
busy state of a page while its job runs."""

from __future__ import annotations

from PySide6.QtCore import QObject, Signal


class JobRelay(QObject):
    """``progress`` is the job's ``on_progress``, ``finished.emit`` its ``on_done``; on the
    GUI thread the page's ``progress`` bar and ``status`` label follow, and ``on_finished``
    gets the job."""

    progressed = Signal(float, str)
    finished = Signal(object)

    def __init__(self, panel, on_finished) -> None:
        super().__init__(panel)
        self.progressed.connect(lambda fraction, label: (panel.progress.setValue(int(fraction * 1000)),
                                                         panel.status.setText(label)))
        self.finished.connect(on_finished)

    def progress(self, job) -> None:
        self.progressed.emit(job.fraction, job.label)


def set_busy(panel, on: bool) -> None:
    """A page's job started (``on``) or ended: its start button, Cancel and the ``locked``
    editors follow; at the end the session's telemetry rate is sent again (a test engine
    runs at 100 Hz)."""
    for name in ("identify_button", "measure_button", "tune_button"):
        if hasattr(panel, name):
            getattr(panel, name).setEnabled(not on)
    panel.cancel_button.setEnabled(on)
    for w in panel.locked:  # a job under way must not be disturbed
        w.setEnabled(not on)
    hz = getattr(panel.session, "telemetry_hz", None)
    if not on and hz is not None:
        panel.session.set_telemetry_rate(hz)
