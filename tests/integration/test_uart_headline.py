"""The README's first minute on the lock-step simulated gimbal: with the seed's hardware gains
(Table 3.1 hardware column, position K 40) a pitch move leaves the pitch joint in a limit
cycle; POS pitch + K = 20 settles it.  Judged on the encoder telemetry a user sees and on the
simulator's true joint angle."""

import numpy as np
import pytest

from app.core.links import open_client
from protocol.types import Gain, GainKey

#: seed Table 3.1, hardware column: VEL (K, Ti s), Td = 0; position K 40 on every axis
TABLE_3_1_HARDWARE = {("YAW", "P"): (1.5, 0.05), ("YAW", "N"): (1.5, 0.05), ("ROLL", "P"): (0.8, 0.05),
                      ("ROLL", "N"): (0.4, 0.05), ("PITCH", "P"): (0.08, 0.01), ("PITCH", "N"): (0.07, 0.01)}


def pitch_after_a_move(pos_pitch_p_k: float, target_rad: float = 0.3, seed: int = 0):
    """(true pitch deg, telemetry pitch deg) over 4 s, starting 2 s after a JPOS pitch move."""
    client = open_client("sim", seed=seed, record=False)
    try:
        device = client.transport.device
        for (axis, d), (k, ti) in TABLE_3_1_HARDWARE.items():
            client.set_gain(GainKey("VEL", axis, d), Gain(k, ti, 0.0))
            client.set_gain(GainKey("POS", axis, d), Gain(40.0, 0.0, 0.0))
        client.set_gain(GainKey("POS", "PITCH", "P"), Gain(pos_pitch_p_k, 0.0, 0.0))
        telemetry = []
        client.add_listener(lambda e, p: telemetry.append(p.theta_rad[2]) if e == "telemetry" else None)
        client.set_telemetry_rate(100)
        client.set_setpoint("JPOS", (0.0, 0.0, target_rad))
        client.wait_ticks(200)
        start = len(telemetry)
        truth = []
        for _ in range(400):
            client.wait_ticks(1)
            truth.append(device.sim.theta_rad[2])
        return np.degrees(truth), np.degrees(telemetry[start:])
    finally:
        client.close()


def dominant_hz(x_deg, fs_hz=100.0) -> float:
    x = np.asarray(x_deg) - np.mean(x_deg)
    spectrum = np.abs(np.fft.rfft(x))
    return float(np.fft.rfftfreq(len(x), 1.0 / fs_hz)[np.argmax(spectrum[1:]) + 1])


@pytest.mark.parametrize("target_rad", [0.3, -0.3])
def test_seed_hardware_gains_limit_cycle_on_pitch_and_k_20_settles_it(target_rad):
    # measured (seeds 0 and 3, +/-0.3 rad): true 14.0-14.6 deg peak to peak at 9.5 Hz; the
    # encoder telemetry (EMA-filtered) shows 11.3 deg, i.e. about +/-5.6 deg
    truth, telemetry = pitch_after_a_move(40.0, target_rad)
    assert len(telemetry) >= 390
    assert 11.0 < np.ptp(truth) < 18.0, np.ptp(truth)
    assert 8.5 < np.ptp(telemetry) < 14.5, np.ptp(telemetry)
    assert 8.5 <= dominant_hz(truth) <= 10.5 and 8.5 <= dominant_hz(telemetry) <= 10.5
    assert np.mean(truth) == pytest.approx(np.degrees(target_rad), abs=1.5)  # cycling about the target
    # README: double-click the POS pitch + K cell, type 20: the response settles
    truth, telemetry = pitch_after_a_move(20.0, target_rad)
    assert np.ptp(truth) < 1.0 and np.ptp(telemetry) < 1.0, (np.ptp(truth), np.ptp(telemetry))
    assert np.mean(truth) == pytest.approx(np.degrees(target_rad), abs=0.5)
