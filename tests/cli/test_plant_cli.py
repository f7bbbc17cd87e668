"""``kardan plant step`` prints what first-principles physics predicts for the shipped preset.

The expected figures are computed here from the parameter file's numbers (read as plain TOML,
not through ``plant.params``): a geared DC motor against Table 2.1 friction.
"""

import csv
import math
import tomllib

import pytest

from tests.support.cli import run
from tests.support.paths import REPO_ROOT

PARAMS = tomllib.loads((REPO_ROOT / "assets" / "gimbal.toml").read_text())


def steady_speed(axis: str, volts: float, friction: bool = True) -> float:
    """Joint speed where the motor torque N Kt eta (V - Ke N w) / R meets tau_f + mu w (no gravity)."""
    motor, n = PARAMS["motor"]["common"], PARAMS["motor"][axis]["gear_ratio"]
    side = "pos" if volts > 0 else "neg"
    tau_f = PARAMS["friction"][axis][f"tau_f_{side}"] if friction else 0.0
    mu = PARAMS["friction"][axis][f"mu_{side}"] if friction else 0.0
    gain = n * motor["Kt"] * motor["gear_efficiency"] / motor["R"]
    return math.copysign((gain * abs(volts) - tau_f) / (gain * motor["Ke"] * n + mu), volts)


def damping(axis: str) -> float:
    motor, n = PARAMS["motor"]["common"], PARAMS["motor"][axis]["gear_ratio"]
    back_emf = n * n * motor["Kt"] * motor["Ke"] * motor["gear_efficiency"] / motor["R"]
    return back_emf + PARAMS["friction"][axis]["mu_pos"]


def step(capsys, *argv):
    code, out, err = run(capsys, "plant", "step", *argv)
    assert code == 0, err
    fig = {}
    for line in out.splitlines()[1:]:
        name, _, rest = line.strip().partition("  ")
        fig[name] = rest.strip()
    return out, {k: float(v.split()[0]) for k, v in fig.items() if k != "trace"}


@pytest.mark.parametrize("volts", [17.0, -17.0])
def test_yaw_full_voltage_speed_and_time_constant(capsys, volts):
    out, fig = step(capsys, "--axis", "yaw", "--volts", str(volts), "--duration", "1")
    assert "yaw: 0 V -> " in out and "friction on" in out
    expected = steady_speed("yaw", volts)
    assert abs(expected) == pytest.approx(1.52, abs=0.01)  # README: full-voltage yaw 1.52 rad/s
    assert fig["steady speed"] == pytest.approx(expected, rel=0.005)
    assert fig["speed before step"] == 0.0
    # first order: tau = J / b with J the armature plus at most 0.015 kg m^2 of links about yaw
    armature = PARAMS["armature"]["yaw"]
    tau_ms = fig["63 % rise time"]
    assert 1e3 * armature / damping("yaw") <= tau_ms <= 1e3 * (armature + 0.015) / damping("yaw")
    # the joint turns at that speed for the second, less the lag of one time constant
    assert fig["final angle"] == pytest.approx(expected * (1.0 - tau_ms * 1e-3), rel=0.02)


def test_without_friction_the_speed_is_the_back_emf_limit(capsys):
    _, fig = step(capsys, "--axis", "yaw", "--volts", "17", "--duration", "1", "--no-friction")
    motor = PARAMS["motor"]
    assert fig["steady speed"] == pytest.approx(17.0 / (motor["common"]["Ke"] * motor["yaw"]["gear_ratio"]),
                                                rel=0.005)


def test_pitch_at_8_5_volts_near_level_and_the_csv_trace(capsys, tmp_path):
    # 60 ms: six time constants, and the joint is still within 0.25 rad of level (small gravity torque)
    path = tmp_path / "pitch.csv"
    out, fig = step(capsys, "--axis", "pitch", "--volts", "8.5", "--duration", "0.06", "--csv", str(path))
    # gravity on the camera cradle (the only body pitch moves) is at most m3 g |com3| against the motor
    body3 = PARAMS["body3"]
    gravity_nm = body3["mass"] * 9.81 * math.hypot(*body3["com"])
    slowest = steady_speed("pitch", 8.5) - gravity_nm / damping("pitch")
    assert slowest <= fig["steady speed"] <= steady_speed("pitch", 8.5)
    assert fig["steady speed"] == pytest.approx(4.08, abs=0.1)  # README: pitch at 8.5 V near theta = 0
    assert 0.1 < fig["final angle"] < 0.25
    rows = list(csv.reader(path.open()))
    assert rows[0][:5] == ["t_s", "volts_v", "theta_yaw_rad", "theta_roll_rad", "theta_pitch_rad"]
    assert len(rows) == 1 + 61 and f"({len(rows) - 1} rows at 1000 Hz)" in out
    assert float(rows[-1][0]) == pytest.approx(0.06) and float(rows[-1][1]) == 8.5
    assert float(rows[-1][4]) == pytest.approx(fig["final angle"], abs=1e-4)
    assert float(rows[-1][0]) - float(rows[-2][0]) == pytest.approx(0.001)
