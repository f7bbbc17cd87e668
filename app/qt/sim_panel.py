"""Simulator panel (``sim`` link only): base disturbance, payload, noise, preset, speed.

Base motion goes through the protocol (``$SIM,BASE`` via ``client.sim_base``), like a
test script would; the rest reaches into the in-process device
(``client.transport.device``, a ``plant.device.SimulatedGimbal``) on the session worker,
under the device lock, because no real gimbal has those knobs.
"""

from __future__ import annotations

import math
from pathlib import Path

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

from protocol.errors import LinkError
from protocol.types import AXES

DEG = 180.0 / math.pi
ASSETS = Path(__file__).resolve().parents[2] / "assets"
PRESETS = {"default (gimbal.toml)": ASSETS / "gimbal.toml",
           "seed-faithful": ASSETS / "gimbal-seed-faithful.toml"}


def sim_device(client):
    """The ``SimulatedGimbal`` behind a sim client, or LinkError naming why there is none."""
    device = getattr(getattr(client, "transport", None), "device", None)
    if device is None or not hasattr(device, "sim"):
        raise LinkError("not an in-process simulated gimbal")
    return device


class SimPanel(QWidget):
    """Knobs of the simulated gimbal, sent through ``session`` (never on the GUI thread)."""

    speed_changed = Signal(float)  # new simulation speed (x real time), when the user sets one

    def __init__(self, session, bridge, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.applied: dict[str, object] = {}   # last value asked per knob (inspection, tests)
        self._base_params = None                # preset without payload, read from the device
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
        elif event == "state" and payload[0] == "connected" and self.session.link == "sim":
            self.reapply()

    def reapply(self) -> None:
        """A new connection is a fresh simulated gimbal: send it every knob that is not at its
        power-up value, so the panel shows what the device runs."""
        self._base_params = None  # read the new device's preset again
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
    def apply_base(self, axis: str) -> None:
        amp_rad = self.amp_spins[axis].value() / DEG
        hz = self.freq_spins[axis].value()
        self.applied[f"base.{axis}"] = (amp_rad, hz)
        self.session.sim_base(axis, amp_rad, hz)

    def stop_base(self) -> None:
        for axis in AXES:
            self.amp_spins[axis].blockSignals(True)
            self.amp_spins[axis].setValue(0.0)
            self.amp_spins[axis].blockSignals(False)
            self.apply_base(axis)

    def _with_device(self, name: str, fn) -> None:
        def run(client):
            device = sim_device(client)
            with device.lock:  # the real-time runner ticks the device on its own thread
                fn(device)
        self.session.call(name, run, coalesce=name)

    def _base(self, device):
        if self._base_params is None:
            params = device.sim.params
            self._base_params = params.without_payload()
        return self._base_params

    def apply_payload(self, mass_kg: float) -> None:
        self.applied["payload_kg"] = mass_kg
        self._with_device("payload", lambda d: d.sim.set_params(self._base(d).with_payload(float(mass_kg))))

    def apply_noise(self, scale: float) -> None:
        self.applied["noise_scale"] = scale

        def run(device):
            device.sim.noise_scale = float(scale)
        self._with_device("noise", run)

    def apply_preset(self, path: str) -> None:
        from plant.params import load_params

        self.applied["preset"] = path
        mass = self.mass_spin.value()

        def run(device):
            params = load_params(path)  # ParamsError is a ValueError: shown as a message
            self._base_params = params
            device.sim.set_params(params.with_payload(mass) if mass > 0 else params)
        self._with_device("preset", run)

    def apply_speed(self, speed: float) -> None:
        self.applied["speed"] = speed
        self.speed_changed.emit(float(speed))

        def run(client):
            runner = getattr(getattr(client, "transport", None), "runner", None)
            if runner is None:
                raise LinkError("this simulator is not paced by the wall clock")
            runner.speed = float(speed)
        self.session.call("speed", run, coalesce="speed")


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
