"""Simulator panel (``sim`` link only): base disturbance, payload, noise, preset, speed.

Base motion goes through the protocol (``$SIM,BASE`` via ``client.sim_base``), like a
test script would; the rest reaches into the in-process device
(``client.transport.device``, a ``plant.device.SimulatedGimbal``) on the session worker,
under the device lock, because no real gimbal has those knobs.
"""

from __future__ import annotations

import math
from pathlib import Path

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
            amp = QDoubleSpinBox()
            amp.setRange(0.0, 57.0)
            amp.setDecimals(1)
            amp.setSuffix(" deg")
            amp.setKeyboardTracking(False)
            freq = QDoubleSpinBox()
            freq.setRange(0.1, 10.0)
            freq.setValue(1.0)
            freq.setSuffix(" Hz")
            freq.setKeyboardTracking(False)
            amp.valueChanged.connect(lambda _v, a=axis: self.apply_base(a))
            freq.valueChanged.connect(lambda _v, a=axis: self.apply_base(a))
            grid.addWidget(QLabel(axis.lower()), row, 0)
            grid.addWidget(amp, row, 1)
            grid.addWidget(freq, row, 2)
            self.amp_spins[axis], self.freq_spins[axis] = amp, freq
        layout.addWidget(base)

        plant = QGroupBox("Plant")
        form = QFormLayout(plant)
        self.mass_spin = QDoubleSpinBox()
        self.mass_spin.setRange(0.0, 3.0)
        self.mass_spin.setDecimals(3)
        self.mass_spin.setSingleStep(0.05)
        self.mass_spin.setSuffix(" kg")
        self.mass_spin.setKeyboardTracking(False)
        self.mass_spin.setToolTip("Point mass added to the cradle (body 3) at its origin")
        self.mass_spin.valueChanged.connect(self.apply_payload)
        form.addRow("payload mass", self.mass_spin)
        self.noise_spin = QDoubleSpinBox()
        self.noise_spin.setRange(0.0, 10.0)
        self.noise_spin.setValue(1.0)
        self.noise_spin.setSingleStep(0.5)
        self.noise_spin.setKeyboardTracking(False)
        self.noise_spin.setToolTip("Multiplies every sensor noise standard deviation (0: clean sensors)")
        self.noise_spin.valueChanged.connect(self.apply_noise)
        form.addRow("noise scale", self.noise_spin)
        self.preset_box = QComboBox()
        for name, path in PRESETS.items():
            if path.exists():
                self.preset_box.addItem(name, str(path))
        self.preset_box.setToolTip("Physical parameters of the plant; the firmware keeps its gains")
        self.preset_box.activated.connect(lambda _i: self.apply_preset(self.preset_box.currentData()))
        form.addRow("preset", self.preset_box)
        self.speed_spin = QDoubleSpinBox()
        self.speed_spin.setRange(0.1, 10.0)
        self.speed_spin.setValue(1.0)
        self.speed_spin.setSingleStep(0.5)
        self.speed_spin.setSuffix(" ×")
        self.speed_spin.setKeyboardTracking(False)
        self.speed_spin.setToolTip("Simulation speed relative to the wall clock")
        self.speed_spin.valueChanged.connect(self.apply_speed)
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
            self._base_params = params._without_payload() if params.payload is not None else params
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

        def run(client):
            runner = getattr(getattr(client, "transport", None), "runner", None)
            if runner is None:
                raise LinkError("this simulator is not paced by the wall clock")
            runner.speed = float(speed)
        self.session.call("speed", run, coalesce="speed")
