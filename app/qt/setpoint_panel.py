"""Setpoints: mode, three values with spin boxes and sliders, and a hold-to-move pad.

Display units: deg (JPOS, ATT), deg/s (JVEL, RATE), permille (DUTY); the session gets
SI.  JVEL and RATE setpoints expire on the device 0.5 s after the last one, so the pad
re-sends every 100 ms while a key or button is held and sends zero on release, like the
seed's hand controller.

The mode box follows the device: the device's status (``$S``, about once a second) carries
its mode, and when that changes from outside this panel (a Tests-dock run, another client,
the CLI, a STOP) the box shows it without sending anything.  A status still saying the old
mode just after a choice made here does not undo the choice; a choice the device never took
(refused, or dropped as superseded) gives way to the device's mode after
:data:`DISAGREE_STATUSES` statuses.
"""

from __future__ import annotations

import math

from PySide6.QtCore import Qt, QTimer
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSlider,
    QVBoxLayout,
    QWidget,
)

from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD, MODES

DEG = 180.0 / math.pi
RESEND_MS = 100  # well inside the device's 0.5 s setpoint expiry (device time)
RATE_MAX_DEG_S = 180.0
#: statuses in a row whose mode differs from the box before the box takes the device's mode
#: (a status sent just before a chosen MODE reached the device still says the old one)
DISAGREE_STATUSES = 3

# mode -> (unit, per-axis display range, SI per display unit)
MODE_UNITS = {
    "JPOS": ("deg", {ax: (lo * DEG, hi * DEG) for ax, (lo, hi) in DEFAULT_JOINT_LIMITS_RAD.items()}, 1 / DEG),
    "ATT": ("deg", {"YAW": (-180.0, 180.0), "ROLL": (-50.0, 50.0), "PITCH": (-90.0, 57.0)}, 1 / DEG),
    "JVEL": ("deg/s", {ax: (-RATE_MAX_DEG_S, RATE_MAX_DEG_S) for ax in AXES}, 1 / DEG),
    "RATE": ("deg/s", {ax: (-RATE_MAX_DEG_S, RATE_MAX_DEG_S) for ax in AXES}, 1 / DEG),
    "DUTY": ("‰", {ax: (-1000.0, 1000.0) for ax in AXES}, 1.0),
}
HOLD_MODES = ("JVEL", "RATE")

# key -> (axis index, sign): arrows move yaw and pitch, PageUp/PageDown roll
PAD_KEYS = {
    Qt.Key.Key_Left: (0, -1), Qt.Key.Key_Right: (0, +1),
    Qt.Key.Key_Up: (2, +1), Qt.Key.Key_Down: (2, -1),
    Qt.Key.Key_PageUp: (1, +1), Qt.Key.Key_PageDown: (1, -1),
}


class HoldPad(QGroupBox):
    """On-screen buttons plus arrow keys (when focused) that report which moves are held."""

    def __init__(self, on_change, parent: QWidget | None = None) -> None:
        super().__init__("Hold to move (arrows, PgUp/PgDn)", parent)
        self.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        self._on_change = on_change
        self.held: set[tuple[int, int]] = set()
        grid = QGridLayout(self)
        self.buttons = {}
        grid.setContentsMargins(4, 2, 4, 2)
        grid.setVerticalSpacing(2)
        for (axis, sign), (r, c, text) in {
            (2, +1): (0, 1, "▲ pitch+"), (2, -1): (1, 1, "▼ pitch−"),
            (0, -1): (1, 0, "◀ yaw−"), (0, +1): (1, 2, "yaw+ ▶"),
            (1, -1): (0, 0, "⟲ roll−"), (1, +1): (0, 2, "roll+ ⟳"),
        }.items():
            b = QPushButton(text)
            b.setAutoRepeat(False)
            b.pressed.connect(lambda a=axis, s=sign: self.press((a, s)))
            b.released.connect(lambda a=axis, s=sign: self.release((a, s)))
            grid.addWidget(b, r, c)
            self.buttons[(axis, sign)] = b
        self.speed = QDoubleSpinBox()
        self.speed.setRange(1.0, RATE_MAX_DEG_S)
        self.speed.setValue(30.0)
        self.speed.setSuffix(" deg/s")
        self.speed.setToolTip("Rate commanded while a pad key is held")
        grid.addWidget(self.speed, 0, 3, 2, 1)

    def press(self, move: tuple[int, int]) -> None:
        if move not in self.held:
            self.held.add(move)
            self._on_change()

    def release(self, move: tuple[int, int]) -> None:
        if move in self.held:
            self.held.discard(move)
            self._on_change()

    def release_all(self) -> None:
        if self.held:
            self.held.clear()
            self._on_change()

    def vector_deg_s(self) -> tuple[float, float, float]:
        v = [0.0, 0.0, 0.0]
        for axis, sign in self.held:
            v[axis] += sign * self.speed.value()
        return tuple(v)

    def keyPressEvent(self, event) -> None:  # noqa: N802 (Qt override)
        move = PAD_KEYS.get(event.key())
        if move is None:
            return super().keyPressEvent(event)
        if not event.isAutoRepeat():
            self.press(move)
        event.accept()

    def keyReleaseEvent(self, event) -> None:  # noqa: N802 (Qt override)
        move = PAD_KEYS.get(event.key())
        if move is None:
            return super().keyReleaseEvent(event)
        if not event.isAutoRepeat():
            self.release(move)
        event.accept()

    def focusOutEvent(self, event) -> None:  # noqa: N802 (Qt override)
        # a key released while another widget has focus would never arrive: stop now
        self.release_all()
        super().focusOutEvent(event)


class SetpointPanel(QWidget):
    """Mode and setpoint controls that drive ``session`` (an :class:`app.core.session.Session`).

    Parameters
    ----------
    session : Session
    store : TelemetryStore, optional
        Used to start JPOS / ATT spin boxes from where the gimbal is.
    """

    def __init__(self, session, store=None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.store = store
        self.sent: list[tuple] = []  # what this panel asked for, newest last (for tests/inspection)
        self.device_mode_name: str | None = None  # the mode of the newest device status
        self._requested: list[str] = []  # modes chosen here that no status has confirmed yet
        self._disagree = 0  # statuses in a row whose mode differs from the box
        self._build()
        self._resend = QTimer(self)
        self._resend.setInterval(RESEND_MS)
        self._resend.timeout.connect(self._send_pad)
        self._set_units(self.mode)

    @property
    def mode(self) -> str:
        return self.mode_box.currentText()

    def _build(self) -> None:
        top = QHBoxLayout()
        top.addWidget(QLabel("Mode"))
        self.mode_box = QComboBox()
        self.mode_box.addItems(list(MODES))
        self.mode_box.setToolTip("Switching mode starts it from the present state (no jump)")
        self.mode_box.currentTextChanged.connect(self._mode_chosen)
        top.addWidget(self.mode_box)
        self.device_mode = QLabel("device: ?")
        top.addWidget(self.device_mode, 1)
        self.send_button = QPushButton("Send")
        self.send_button.setToolTip("Send the three values (JVEL/RATE/DUTY expire after 0.5 s)")
        self.send_button.clicked.connect(self.send_values)
        top.addWidget(self.send_button)

        grid = QGridLayout()
        self.spins: list[QDoubleSpinBox] = []
        self.sliders: list[QSlider] = []
        self.unit_labels: list[QLabel] = []
        for i, axis in enumerate(AXES):
            grid.addWidget(QLabel(axis.lower()), i, 0)
            spin = QDoubleSpinBox()
            spin.setDecimals(1)
            spin.setKeyboardTracking(False)  # valueChanged only when typing is finished
            slider = QSlider(Qt.Orientation.Horizontal)
            spin.valueChanged.connect(lambda v, s=slider: self._sync_slider(s, v))
            spin.editingFinished.connect(self._value_edited)
            slider.valueChanged.connect(lambda v, s=spin: self._sync_spin(s, v))
            slider.sliderReleased.connect(self._value_edited)
            unit = QLabel("")
            grid.addWidget(spin, i, 1)
            grid.addWidget(slider, i, 2)
            grid.addWidget(unit, i, 3)
            self.spins.append(spin)
            self.sliders.append(slider)
            self.unit_labels.append(unit)
        grid.setColumnStretch(2, 1)
        grid.setVerticalSpacing(2)
        self.zero_button = QPushButton("Zero")
        self.zero_button.setToolTip("Set the three values to 0 (not sent until Send)")
        self.zero_button.clicked.connect(self._zero)
        top.insertWidget(top.count() - 1, self.zero_button)

        self.cal_button = QPushButton("Calibrate gyro")
        self.cal_button.setToolTip("$CAL: gyro bias calibration, about 1 s; IDLE only, keep the gimbal still")
        self.cal_button.clicked.connect(self.calibrate)
        top.insertWidget(top.count() - 2, self.cal_button)
        self.pad = HoldPad(self._pad_changed)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        layout.addLayout(top)
        layout.addLayout(grid)
        layout.addWidget(self.pad)

    # -- units ---------------------------------------------------------------------------
    def _set_units(self, mode: str) -> None:
        spec = MODE_UNITS.get(mode)
        for i, axis in enumerate(AXES):
            spin, slider, unit = self.spins[i], self.sliders[i], self.unit_labels[i]
            enabled = spec is not None
            spin.setEnabled(enabled)
            slider.setEnabled(enabled)
            if not enabled:
                unit.setText("")
                continue
            name, ranges, _ = spec
            lo, hi = ranges[axis]
            spin.blockSignals(True)
            slider.blockSignals(True)
            spin.setRange(lo, hi)
            slider.setRange(int(round(lo * 10)), int(round(hi * 10)))
            spin.setValue(min(hi, max(lo, 0.0)))
            slider.setValue(int(round(spin.value() * 10)))
            spin.blockSignals(False)
            slider.blockSignals(False)
            unit.setText(name)
        self.send_button.setEnabled(spec is not None)
        hold = mode in HOLD_MODES
        self.pad.setEnabled(hold)
        self.pad.setToolTip("" if hold else "choose JVEL or RATE to move by holding keys")

    def _sync_slider(self, slider: QSlider, value: float) -> None:
        slider.blockSignals(True)
        slider.setValue(int(round(value * 10)))
        slider.blockSignals(False)

    def _sync_spin(self, spin: QDoubleSpinBox, value: int) -> None:
        spin.blockSignals(True)
        spin.setValue(value / 10.0)
        spin.blockSignals(False)

    def values_display(self) -> tuple[float, float, float]:
        return tuple(s.value() for s in self.spins)

    def set_values_display(self, values) -> None:
        for spin, slider, v in zip(self.spins, self.sliders, values, strict=True):
            spin.blockSignals(True)
            spin.setValue(float(v))
            spin.blockSignals(False)
            self._sync_slider(slider, spin.value())

    def _zero(self) -> None:
        self.set_values_display((0.0, 0.0, 0.0))

    # -- actions ---------------------------------------------------------------------------
    def _mode_chosen(self, mode: str) -> None:
        self.pad.release_all()
        self._set_units(mode)
        self._prefill(mode)
        self.session.set_mode(mode)
        self.sent.append(("MODE", mode))
        self._requested = [*self._requested[-3:], mode]
        self._disagree = 0

    def _prefill(self, mode: str) -> None:
        """Start position modes from the present pose, so Send without edits holds still."""
        if self.store is None or mode not in ("JPOS", "ATT"):
            return
        t = self.store.last_t()
        if t is None:
            return
        snap = self.store.snapshot(t, t)
        if snap.t_s.size == 0:
            return
        name = "theta_rad" if mode == "JPOS" else "attitude_rad"
        self.set_values_display([snap.channel(f"{name}.{ax}")[1][-1] * DEG for ax in AXES])

    def _value_edited(self) -> None:
        # JVEL/RATE values expire in 0.5 s, so only position-like modes follow edits live
        if self.mode in ("JPOS", "ATT"):
            self.send_values()

    def send_values(self) -> None:
        mode = self.mode
        spec = MODE_UNITS.get(mode)
        if spec is None:
            return
        si = tuple(v * spec[2] for v in self.values_display())
        self.session.set_setpoint(mode, si)
        self.sent.append(("SP", mode, si))

    def _pad_changed(self) -> None:
        if self.mode not in HOLD_MODES:
            return
        self._send_pad()
        if self.pad.held:
            self._resend.start()
        else:
            self._resend.stop()

    def _send_pad(self) -> None:
        si = tuple(v / DEG for v in self.pad.vector_deg_s())
        self.session.set_setpoint(self.mode, si)
        self.sent.append(("SP", self.mode, si))
        if not self.pad.held:
            self._resend.stop()

    def calibrate(self) -> None:
        self.session.call("CAL", lambda c: c.calibrate())
        self.sent.append(("CAL",))

    def set_time_scale(self, speed: float) -> None:
        """A simulator running ``speed`` x real time expires setpoints sooner in wall time:
        re-send proportionally faster (no faster than every 20 ms)."""
        self._resend.setInterval(max(20, int(RESEND_MS / max(1.0, float(speed)))))

    def stopped(self) -> None:
        """After STOP: forget held keys and show IDLE without sending another MODE."""
        self._requested.clear()
        self.show_mode("IDLE")

    def show_mode(self, mode: str) -> None:
        """Put ``mode`` in the box without sending it (no MODE, no setpoint): held pad keys are
        forgotten and their re-sending stops, the units follow, JPOS / ATT values start from
        the present pose."""
        self._resend.stop()
        self.pad.held.clear()
        self.mode_box.blockSignals(True)
        self.mode_box.setCurrentText(mode)
        self.mode_box.blockSignals(False)
        self._set_units(mode)
        self._prefill(mode)

    def show_device_mode(self, mode: str, motors_on: bool) -> None:
        """One device status: shown beside the box, and the box follows a mode change made
        outside this panel (see the module docstring)."""
        self.device_mode.setText(f"device: {mode}, motors {'on' if motors_on else 'off'}")
        previous, self.device_mode_name = self.device_mode_name, mode
        self._disagree = self._disagree + 1 if mode != self.mode else 0
        follow = self._disagree >= DISAGREE_STATUSES
        changed = mode != previous  # the device changed mode (or this is its first status)
        if changed and mode in self._requested:  # it took a mode chosen here; a later choice may be on its way
            del self._requested[: self._requested.index(mode) + 1]
            follow = follow or not self._requested
        elif changed and (previous is not None or not self._requested):
            self._requested.clear()  # changed from outside: a choice still pending was overridden
            follow = True
        if follow and mode != self.mode and self.mode_box.findText(mode) >= 0:
            self.show_mode(mode)
            self._disagree = 0

    def apply_capabilities(self, caps: dict) -> None:
        reason = caps.get("CAL")
        self.cal_button.setEnabled(reason is None)
        self.cal_button.setToolTip(reason or self.cal_button.toolTip())
        model = self.mode_box.model()
        for i, mode in enumerate(MODES):
            reason = caps.get(mode)
            item = model.item(i)
            if item is not None:
                item.setEnabled(reason is None)
                item.setToolTip(reason or "")
