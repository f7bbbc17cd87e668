"""The motor model of an axis as a user knows it: the DC motor and gear constants of a params
file (default ``assets/gimbal.toml``, seed (2.66)-(2.70)), the supply voltage from the device.

Joint torque of axis k at duty u (permille), supply V and joint rate omega, quasi-static
current (L/R is tens of microseconds against a 10 ms tick)::

    tau = eta Kt a (V u / 1000 - Ke a omega) / R
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from protocol.types import AXES


@dataclass(frozen=True)
class AxisMotor:
    """Motor constants of one axis (SI): torque and back-EMF constants, winding resistance,
    gear efficiency and ratio; ``V_nominal`` is the params file's supply (used only when the
    device reports none)."""

    Kt: float
    Ke: float
    R: float
    gear_efficiency: float
    gear_ratio: float
    V_nominal: float

    @property
    def torque_per_volt(self) -> float:
        """N m of joint torque per volt across the winding at rest."""
        return self.gear_efficiency * self.Kt * self.gear_ratio / self.R

    @property
    def back_emf_v_s(self) -> float:
        """Volts of back-EMF per rad/s of joint rate."""
        return self.Ke * self.gear_ratio

    def torque_nm(self, duty_permille, vbat_v: float, omega_rad_s) -> np.ndarray:
        """Joint torque the motor gives (see the module docstring)."""
        u = np.asarray(duty_permille, float) * 1e-3 * vbat_v
        return self.torque_per_volt * (u - self.back_emf_v_s * np.asarray(omega_rad_s, float))

    def duty_for_torque(self, torque_nm: float, vbat_v: float, omega_rad_s: float = 0.0) -> float:
        """Duty (permille, unrounded) that gives ``torque_nm`` at ``omega_rad_s``."""
        return 1000.0 * (torque_nm / self.torque_per_volt + self.back_emf_v_s * omega_rad_s) / vbat_v

    def no_load_rate_rad_s(self, vbat_v: float) -> float:
        """Joint rate at full duty without any load torque."""
        return vbat_v / self.back_emf_v_s

    def as_dict(self) -> dict:
        return asdict(self)


def axis_motor(axis: str, params_path: str | Path | None = None) -> AxisMotor:
    """The motor model of ``axis`` from a params file (``plant.params.load_params``; ParamsError
    naming the file and key for a bad one).  Only the motor, gear and supply tables are used."""
    from plant.params import load_params

    p = load_params(params_path)
    i = AXES.index(axis.upper())
    m = p.motor
    return AxisMotor(m.Kt, m.Ke, m.R, m.gear_efficiency, float(m.gear_ratio[i]), p.V_batt)


def supply_voltage(client, status_samples: list, default_v: float, *, wait_ticks: int = 110) -> tuple[float, str]:
    """The supply voltage the device reports in its status (``$S`` / MAVLink), waiting up to
    ``wait_ticks`` for one; ``(volts, source)`` with source ``"device"`` or ``"params"``."""
    waited = 0
    while not status_samples and waited < wait_ticks:
        client.wait_ticks(10)
        waited += 10
    good = [s.vbat_v for s in status_samples if s.vbat_v > 0]
    if good:
        return float(good[-1]), "device"
    return float(default_v), "params"
