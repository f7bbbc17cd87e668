"""Simulator panel (links whose traits say ``simulator``): base disturbance, payload, noise,
preset, speed.

Every knob goes through ``app.core.sim_control.SimControl`` on the session worker (never on
the GUI thread): base motion as ``$SIM,BASE`` through the protocol, the rest on the
in-process device, because no real gimbal has those knobs.
"""

from __future__ import annotations

import math

from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QLabel,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from app.core.links import traits_of
from app.core.sim_control import SimControl
from plant.params import DEFAULT_PARAMS_PATH, SEED_FAITHFUL_PARAMS_PATH
from protocol.types import AXES

DEG = 180.0 / math.pi
PRESETS = {"default (gimbal.toml)": DEFAULT_PARAMS_PATH, "seed-faithful": SEED_FAITHFUL_PARAMS_PATH}


def _on_simulator(link: str) -> bool:
    traits = traits_of(link)
    return traits is not None and traits.simulator


class SimPanel(QWidget):
    """Knobs of the simulated gimbal, sent through ``session`` (never on the GUI thread)."""

    speed_changed = Signal(float)  # new simulation speed (x real time), when the user sets one

    def __init__(self, session, bridge, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.applied: dict[str, object] = {}   # last value asked per knob (inspection, tests)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)

        base = QGroupBox("Base disturbance (sinusoid of the platform)")
        grid = QGridLayout(base)
        grid.addWidget(QLabel("amplitude"), 0, 1)
        grid.addWidget(QLabel("frequency"), 0, 2)
        self.amp_spins, self.freq_spins = {}, {}
        for row, axis in enumerate(AXES, start=1):
            amp = _spin(0.0, 57.0, 0.0, 1.0, " deg", f"Amplitude of the base's {axis.lower()} sinusoid",
                        lambda _v, a=axis: self.apply_base(a), decimals=1)
            freq = _spin(0.1, 10.0, 1.0, 0.1, " Hz", f"Frequency of the base's {axis.lower()} sinusoid",
                         lambda _v, a=axis: self.apply_base(a))
            grid.addWidget(QLabel(axis.lower()), row, 0)
            grid.addWidget(amp, row, 1)
            grid.addWidget(freq, row, 2)
            self.amp_spins[axis], self.freq_spins[axis] = amp, freq
        layout.addWidget(base)

        plant = QGroupBox("Plant")
        form = QFormLayout(plant)
        self.mass_spin = _spin(0.0, 3.0, 0.0, 0.05, " kg", "Point mass added to the cradle (body 3) at its origin",
                               self.apply_payload, decimals=3)
        form.addRow("payload mass", self.mass_spin)
        self.noise_spin = _spin(0.0, 10.0, 1.0, 0.5, "",
                                "Multiplies every sensor noise standard deviation (0: clean sensors)",
                                self.apply_noise)
        form.addRow("noise scale", self.noise_spin)
        self.preset_box = QComboBox()
        for name, path in PRESETS.items():
            if path.exists():
                self.preset_box.addItem(name, str(path))
        self.preset_box.setToolTip("Physical parameters of the plant; the firmware keeps its gains")
        self.preset_box.activated.connect(lambda _i: self.apply_preset(self.preset_box.currentData()))
        form.addRow("preset", self.preset_box)
        self.speed_spin = _spin(0.1, 10.0, float(session.open_kwargs.get("speed") or 1.0), 0.5, " ×",
                                "Simulation speed relative to the wall clock", self.apply_speed)
        form.addRow("speed", self.speed_spin)
        layout.addWidget(plant)
        self.calm_button = QPushButton("Stop all base motion")
        self.calm_button.clicked.connect(self.stop_base)
        layout.addWidget(self.calm_button)
        layout.addStretch(1)
        bridge.event_received.connect(self._on_event)

    def _on_event(self, event: str, payload) -> None:
        if event == "capabilities":
            reason = payload.get("SIM")
            self.setEnabled(reason is None)
            self.setToolTip(reason or "")
        elif event == "state" and payload[0] == "connected" and _on_simulator(self.session.link):
            self.reapply()

    def reapply(self) -> None:
        """A new connection is a fresh simulated gimbal: send it every knob that is not at its
        power-up value, so the panel shows what the device runs."""
        for axis in AXES:
            if self.amp_spins[axis].value() > 0:
                self.apply_base(axis)
        if self.preset_box.currentIndex() > 0:
            self.apply_preset(self.preset_box.currentData())
        elif self.mass_spin.value() > 0:
            self.apply_payload(self.mass_spin.value())
        if self.noise_spin.value() != 1.0:
            self.apply_noise(self.noise_spin.value())
        if self.speed_spin.value() != float(self.session.open_kwargs.get("speed") or 1.0):
            self.apply_speed(self.speed_spin.value())

    # -- knobs ---------------------------------------------------------------------------
    def _sim(self, name: str, fn) -> None:
        """``fn(SimControl)`` on the session worker; the newest of a knob replaces an unsent older one."""
        self.session.call(name, lambda client: fn(SimControl.of(client)), coalesce=name)

    def apply_base(self, axis: str) -> None:
        amp_rad = self.amp_spins[axis].value() / DEG
        hz = self.freq_spins[axis].value()
        self.applied[f"base.{axis}"] = (amp_rad, hz)
        self._sim(f"SIM BASE {axis}", lambda sim: sim.set_base_motion(axis, amp_rad, hz))

    def stop_base(self) -> None:
        for axis in AXES:
            self.amp_spins[axis].blockSignals(True)
            self.amp_spins[axis].setValue(0.0)
            self.amp_spins[axis].blockSignals(False)
            self.apply_base(axis)

    def apply_payload(self, mass_kg: float) -> None:
        self.applied["payload_kg"] = mass_kg
        self._sim("payload", lambda sim: sim.set_payload(float(mass_kg)))

    def apply_noise(self, scale: float) -> None:
        self.applied["noise_scale"] = scale
        self._sim("noise", lambda sim: sim.set_noise(float(scale)))

    def apply_preset(self, path: str) -> None:
        self.applied["preset"] = path
        mass = self.mass_spin.value()
        # ParamsError is a ValueError: shown as a message
        self._sim("preset", lambda sim: sim.set_preset(path, payload_kg=mass))

    def apply_speed(self, speed: float) -> None:
        self.applied["speed"] = speed
        self.speed_changed.emit(float(speed))
        self._sim("speed", lambda sim: sim.set_speed(float(speed)))


def _spin(lo: float, hi: float, value: float, step: float, suffix: str, tip: str, slot,
          decimals: int = 2) -> QDoubleSpinBox:
    """A spin box that reports only finished edits (no keyboard tracking)."""
    spin = QDoubleSpinBox()
    spin.setRange(lo, hi)
    spin.setDecimals(decimals)
    spin.setValue(value)
    spin.setSingleStep(step)
    spin.setSuffix(suffix)
    spin.setToolTip(tip)
    spin.setKeyboardTracking(False)
    spin.valueChanged.connect(slot)
    return spin
