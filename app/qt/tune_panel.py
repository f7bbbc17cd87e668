"""The Tune dock (issue 11 part 4): run ``kardan tune`` as a job and apply what it verified.

Tune starts :func:`app.core.tuning.autotune.run_tune` on the session's job lane (progress,
Cancel; STOP pre-empts it with the motors off).  When it ends the dock shows the identified
plant per axis and direction, the velocity-loop margins (measured on the gimbal), and the
proposed set next to the present one with the differing terms highlighted.  The two
verification runs are recorded sessions (the Runs panel's A/B pair).  Apply (RAM) and
Save (flash) are enabled only when the verification passed.
"""

from __future__ import annotations

from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QBrush, QColor
from PySide6.QtWidgets import (
    QComboBox,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

DIFF_BRUSH = QBrush(QColor("#fff2a8"))


class _Relay(QObject):
    progressed = Signal(float, str)
    finished = Signal(object)


class TunePanel(QWidget):
    """The dock's widget.  ``tune_fn(client, objective=..., progress=..., token=...)`` is
    :func:`run_tune` unless a caller passes another (tests)."""

    def __init__(self, session, tune_fn=None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.tune_fn = tune_fn
        self.outcome = None
        self.job = None
        self._relay = _Relay(self)
        self._relay.progressed.connect(self._on_progress)
        self._relay.finished.connect(self._on_finished)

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
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.models)
        lay.addWidget(self.table, 1)
        lay.addLayout(buttons)

    # -- running ---------------------------------------------------------------------------
    def start(self) -> None:
        tune = self.tune_fn
        if tune is None:
            from app.core.tuning.autotune import run_tune as tune
        objective = self.objective.currentText()
        link = getattr(self.session, "link", "sim")

        def job_fn(client, job):
            return tune(client, objective=objective, link=link, progress=job.progress, token=job.token)

        try:
            self.job = self.session.start_job("tune", job_fn, on_done=self._relay.finished.emit,
                                              on_progress=lambda j: self._relay.progressed.emit(j.fraction, j.label))
        except RuntimeError as exc:
            self.status.setText(f"cannot tune: {exc}")
            return
        self.tune_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        for b in (self.apply_button, self.save_button):
            b.setEnabled(False)
        self.status.setText("tuning...")

    def _on_progress(self, fraction: float, label: str) -> None:
        self.progress.setValue(int(fraction * 1000))
        self.status.setText(label)

    def _on_finished(self, job) -> None:
        self.tune_button.setEnabled(True)
        self.cancel_button.setEnabled(False)
        if job.state != "done":
            self.status.setText(f"tune {job.state}: {job.error or getattr(job, 'reason', '') or ''}")
            return
        self.show_outcome(job.result)

    # -- showing ---------------------------------------------------------------------------
    def show_outcome(self, out) -> None:
        """Fill the dock from a :class:`app.core.tuning.autotune.TuneOutcome`."""
        self.outcome = out
        lines = [f"{name}: K={m['K_rad_s']:.3g} rad/s/duty  d0={m['d0']:.3g}  tau={m['tau_s'] * 1e3:.1f} ms"
                 for name, m in out.models.items()]
        lines += [f"{k}: PM {m['pm_deg']} deg, GM {m['gm_db']} dB, Ms {m['ms']} (model)"
                  for k, m in out.margins.items() if k.startswith("VEL")]
        self.models.setText("\n".join(lines))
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
        self.status.setText(f"{verdict}  (device {out.device_s:.0f} s; A/B runs: "
                            f"{', '.join(s.rsplit('/', 1)[-1] for s in out.sessions)})")
        for b in (self.apply_button, self.save_button):
            b.setEnabled(bool(out.passed))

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
