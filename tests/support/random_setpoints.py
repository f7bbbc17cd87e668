"""A program that uses the gimbal "by hand": random JPOS steps on every axis, lock-step.

Each axis holds a setpoint for a random 1.5-3.5 s, then steps by a random 30-60 deg
either way (turned back when it would leave the joint's range), independently of the
other axes, the way an operator or a script moves a gimbal - no test marks in the file.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.types import Gain, GainKey

#: half-ranges kept clear of the joint limits (rad): yaw, roll, pitch
RANGE_RAD = (1.2, 0.6, 0.9)
#: the stable variant of the seed hardware set: POS pitch K 20 instead of 40
STABLE_POS_PITCH_K = 20.0
SEED_POS_K = 40.0


def seed_hardware_gains() -> dict[GainKey, Gain]:
    """Seed Table 3.1 hardware column for VEL, position K = 40 on every axis (Ti = Td = 0)."""
    from plant.fw_gains import SEED_HARDWARE_VEL

    out = {}
    for axis in ("YAW", "ROLL", "PITCH"):
        for d, suffix in (("P", "pos"), ("N", "neg")):
            k, ti = SEED_HARDWARE_VEL[f"{axis.lower()}_{suffix}"]
            out[GainKey("VEL", axis, d)] = Gain(k, ti, 0.0)
            out[GainKey("POS", axis, d)] = Gain(SEED_POS_K, 0.0, 0.0)
    return out


def stable_gains() -> dict[GainKey, Gain]:
    """The seed hardware set with POS pitch K = 20 (both directions): no pitch limit cycle."""
    out = seed_hardware_gains()
    for d in ("P", "N"):
        out[GainKey("POS", "PITCH", d)] = Gain(STABLE_POS_PITCH_K, 0.0, 0.0)
    return out


#: gain sets of the analysis tests: None = the device's own (factory) set
GAIN_SETS = {"factory": None, "seed-hardware": seed_hardware_gains, "stable": stable_gains}


def apply_gains(client, gains: dict[GainKey, Gain] | None) -> None:
    for key, gain in (gains or {}).items():
        client.set_gain(key, gain)


def apply_stable_gains(client) -> None:
    """:func:`stable_gains` on the client."""
    apply_gains(client, stable_gains())


def drive_random_jpos(client, duration_s: float = 60.0, *, seed: int = 0,
                      amplitude_deg: tuple[float, float] = (30.0, 60.0),
                      hold_s: tuple[float, float] = (1.5, 3.5)) -> list[tuple[int, tuple[float, float, float]]]:
    """Send random JPOS steps for ``duration_s`` of device time; returns ``[(tick, setpoint), ...]``."""
    rng = np.random.default_rng(seed)
    target = np.zeros(3)
    next_change = np.zeros(3, int)
    sent = []
    n = int(round(duration_s * 100))
    k = 0
    while k < n:
        for a in range(3):
            if k >= next_change[a]:
                step = math.radians(rng.uniform(*amplitude_deg)) * rng.choice([-1.0, 1.0])
                if abs(target[a] + step) > RANGE_RAD[a]:
                    step = -step
                target[a] += step
                next_change[a] = k + int(rng.uniform(*hold_s) * 100)
        sp = tuple(float(v) for v in target)
        client.set_setpoint("JPOS", sp)
        sent.append((k, sp))
        ticks = int(max(1, min(next_change.min(), n) - k))
        client.wait_ticks(ticks)
        k += ticks
    return sent


def drive_random_jvel(client, duration_s: float = 20.0, *, seed: int = 0,
                      rate_deg_s: tuple[float, float] = (30.0, 60.0),
                      hold_s: tuple[float, float] = (0.6, 1.2)) -> None:
    """JVEL rate steps on all axes together, alternating between rest and a random rate of
    alternating sign (so the joints swing back), resent every 0.2 s (JVEL expires after 0.5 s)."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * 100))
    k, i, sign = 0, 0, 1.0
    while k < n:
        hold = int(rng.uniform(*hold_s) * 100)
        rate = np.zeros(3)
        if i % 2:
            rate = np.radians(rng.uniform(*rate_deg_s, 3)) * sign
            sign = -sign
        for j in range(0, hold, 20):
            client.set_setpoint("JVEL", tuple(float(v) for v in rate))
            client.wait_ticks(min(20, hold - j))
        k += hold
        i += 1


def record_random_session(folder, duration_s: float, *, seed: int, gains: dict[GainKey, Gain] | None = None):
    """Record a lock-step sim session (``seed``) of :func:`drive_random_jpos` into ``folder``,
    with ``gains`` applied first (None: the factory set).  Returns the session path."""
    from app.core.links import open_client

    client = open_client("sim", seed=seed, log_dir=folder)
    try:
        apply_gains(client, gains)
        client.set_telemetry_rate(100)
        drive_random_jpos(client, duration_s, seed=seed)
    finally:
        client.close()
    return client.recorder.path


#: camera attitude half-ranges kept inside what the joints reach (rad): yaw, roll, pitch
ATT_RANGE_RAD = (0.8, 0.4, 0.6)


def drive_random_att(client, duration_s: float = 30.0, *, seed: int = 0,
                     amplitude_deg: tuple[float, float] = (25.0, 45.0),
                     hold_s: tuple[float, float] = (1.5, 3.5)) -> int:
    """Random camera-attitude steps (``ATT``, e.g. over MAVLink) per axis, the setpoint streamed
    every 0.2 s as a ground station does; returns how many setpoints the gimbal refused."""
    from protocol.errors import CommandRejected

    rng = np.random.default_rng(seed)
    target = np.zeros(3)
    next_change = np.zeros(3, int)
    refused = 0
    n = int(round(duration_s * 100))
    k = 0
    while k < n:
        for a in range(3):
            if k >= next_change[a]:
                step = math.radians(rng.uniform(*amplitude_deg)) * rng.choice([-1.0, 1.0])
                if abs(target[a] + step) > ATT_RANGE_RAD[a]:
                    step = -step
                target[a] += step
                next_change[a] = k + int(rng.uniform(*hold_s) * 100)
        try:
            client.set_setpoint("ATT", tuple(float(v) for v in target))
        except CommandRejected:
            refused += 1
        ticks = int(max(1, min(next_change.min() - k, n - k, 20)))
        client.wait_ticks(ticks)
        k += ticks
    return refused
