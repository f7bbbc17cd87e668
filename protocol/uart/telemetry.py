"""Device-to-host telemetry sentences of the UART protocol v1: ``$T``, ``$R``, ``$S`` and the
simulator's ``$TRUTH``, encoded from and decoded to SI samples (``protocol.types``).

Integers on the wire: angles in 1e-4 rad wrapped to +/-pi, rates in 1e-4 rad/s saturated at
+/-999999, motor commands in permille saturated at +/-1000, battery in mV; the tick and the
``$S`` counters modulo 2**32 (clarifications 10, 13).  The encoders are the device's hot path
(100 times a device second); :func:`encode_telemetry_pair` does ``$T`` and ``$R`` in one pass.
:mod:`protocol.uart.messages` re-exports every name here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from protocol.errors import ProtocolError
from protocol.types import MODES, ReferenceSample, StatusSample, TelemetrySample, TruthSample
from protocol.uart.codec import (
    ANGLE_LSB_RAD,
    DUTY_SAT_PERMILLE,
    RATE_LSB_RAD_S,
    RATE_SAT_LSB,
    VOLTAGE_LSB_V,
    encode_frame_unchecked,
)

_TWO_PI = 2.0 * math.pi
_PI = math.pi
_PER_ANGLE_LSB = 1.0 / ANGLE_LSB_RAD
_PER_RATE_LSB = 1.0 / RATE_LSB_RAD_S


def encode_telemetry_t(
    tick: int,
    theta_rad: Sequence[float],
    omega_rad_s: Sequence[float],
    gyro_rad_s: Sequence[float],
    attitude_rad: Sequence[float],
    motor_permille: Sequence[float],
) -> bytes:
    """``$T`` from SI values: angles wrapped to +/-pi, rates saturated at +/-99.9999 rad/s,
    motor commands rounded and saturated to +/-1000 (clarification 13: always <= 128 bytes).
    """
    # Wrapping (codec.wrap_angle_rad) and saturation inlined: this runs 100 times a device second.
    pi, tau, k, sat, dsat = _PI, _TWO_PI, _PER_ANGLE_LSB, RATE_SAT_LSB, DUTY_SAT_PERMILLE
    a = [round(((x + pi) % tau - pi) * k) for x in (*theta_rad, *attitude_rad)]
    r = [v if -sat <= (v := round(x * _PER_RATE_LSB)) <= sat else (sat if v > 0 else -sat)
         for x in (*omega_rad_s, *gyro_rad_s)]
    u = [v if -dsat <= (v := round(x)) <= dsat else (dsat if v > 0 else -dsat) for x in motor_permille]
    return encode_frame_unchecked(
        f"T,{tick & 0xFFFFFFFF},{a[0]},{a[1]},{a[2]},{r[0]},{r[1]},{r[2]},{r[3]},{r[4]},{r[5]},"
        f"{a[3]},{a[4]},{a[5]},{u[0]},{u[1]},{u[2]}")


def encode_telemetry_r(tick: int, theta_ref_rad: Sequence[float], omega_ref_rad_s: Sequence[float]) -> bytes:
    """``$R`` from SI values (angles wrapped to +/-pi, rates saturated like ``$T``)."""
    pi, tau, k, sat = _PI, _TWO_PI, _PER_ANGLE_LSB, RATE_SAT_LSB
    a = [round(((x + pi) % tau - pi) * k) for x in theta_ref_rad]
    r = [v if -sat <= (v := round(x * _PER_RATE_LSB)) <= sat else (sat if v > 0 else -sat) for x in omega_ref_rad_s]
    return encode_frame_unchecked(f"R,{tick & 0xFFFFFFFF},{a[0]},{a[1]},{a[2]},{r[0]},{r[1]},{r[2]}")


def encode_telemetry_pair(
    tick: int,
    theta_rad: Sequence[float],
    omega_rad_s: Sequence[float],
    gyro_rad_s: Sequence[float],
    attitude_rad: Sequence[float],
    motor_permille: Sequence[float],
    theta_ref_rad: Sequence[float],
    omega_ref_rad_s: Sequence[float],
) -> tuple[bytes, bytes]:
    """The ``$T`` and ``$R`` frames of one sample, equal to :func:`encode_telemetry_t` and
    :func:`encode_telemetry_r` of the same values, in one pass (the device's hot path)."""
    pi, tau, k, sat, dsat = _PI, _TWO_PI, _PER_ANGLE_LSB, RATE_SAT_LSB, DUTY_SAT_PERMILLE
    a = [round(((x + pi) % tau - pi) * k) for x in (*theta_rad, *attitude_rad, *theta_ref_rad)]
    r = [v if -sat <= (v := round(x * _PER_RATE_LSB)) <= sat else (sat if v > 0 else -sat)
         for x in (*omega_rad_s, *gyro_rad_s, *omega_ref_rad_s)]
    u = [v if -dsat <= (v := round(x)) <= dsat else (dsat if v > 0 else -dsat) for x in motor_permille]
    tk = tick & 0xFFFFFFFF
    return (encode_frame_unchecked(
        f"T,{tk},{a[0]},{a[1]},{a[2]},{r[0]},{r[1]},{r[2]},{r[3]},{r[4]},{r[5]},{a[3]},{a[4]},{a[5]},"
        f"{u[0]},{u[1]},{u[2]}"),
        encode_frame_unchecked(f"R,{tk},{a[6]},{a[7]},{a[8]},{r[6]},{r[7]},{r[8]}"))


def encode_truth(tick: int, theta_rad: Sequence[float], omega_rad_s: Sequence[float],
                 camera_attitude_rad: Sequence[float], base_attitude_rad: Sequence[float]) -> bytes:
    """``$TRUTH`` (simulator only) from SI values: angles wrapped to +/-pi in 1e-4 rad, rates in
    1e-4 rad/s saturated like ``$T``; at most 110 bytes."""
    pi, tau, k, sat = _PI, _TWO_PI, _PER_ANGLE_LSB, RATE_SAT_LSB
    a = [round(((x + pi) % tau - pi) * k) for x in (*theta_rad, *camera_attitude_rad, *base_attitude_rad)]
    r = [v if -sat <= (v := round(x * _PER_RATE_LSB)) <= sat else (sat if v > 0 else -sat) for x in omega_rad_s]
    return encode_frame_unchecked(
        f"TRUTH,{tick & 0xFFFFFFFF},{a[0]},{a[1]},{a[2]},{r[0]},{r[1]},{r[2]},{a[3]},{a[4]},{a[5]},"
        f"{a[6]},{a[7]},{a[8]}")


def encode_status(tick: int, mode: str, motors_on: bool, vbat_v: float, rx_bad: int, tx_drop: int) -> bytes:
    """``$S``; counters wrap at 32 bits (clarification 10), battery in mV."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}")
    body = (
        f"S,{tick & 0xFFFFFFFF},{mode},{1 if motors_on else 0},{round(vbat_v / VOLTAGE_LSB_V)},"
        f"{rx_bad & 0xFFFFFFFF},{tx_drop & 0xFFFFFFFF}"
    )
    return encode_frame_unchecked(body)


def _int_fields(type_: str, fields: Sequence[str], count: int) -> list[int]:
    """The integer fields of a telemetry sentence; ProtocolError for a wrong count or form."""
    if len(fields) != count:
        raise ProtocolError(f"${type_} needs {count} fields, got {len(fields)}")
    try:
        return [int(x) for x in fields]
    except ValueError:
        raise ProtocolError(f"${type_} field is not an integer") from None


def decode_telemetry_t(fields: Sequence[str]) -> TelemetrySample:
    """``$T`` fields (16, tick first) -> :class:`TelemetrySample` in SI; tick is raw 32-bit."""
    v = _int_fields("T", fields, 16)
    a, r = ANGLE_LSB_RAD, RATE_LSB_RAD_S
    return TelemetrySample(
        v[0],
        (v[1] * a, v[2] * a, v[3] * a),
        (v[4] * r, v[5] * r, v[6] * r),
        (v[7] * r, v[8] * r, v[9] * r),
        (v[10] * a, v[11] * a, v[12] * a),
        (float(v[13]), float(v[14]), float(v[15])),
    )


def decode_telemetry_r(fields: Sequence[str]) -> ReferenceSample:
    """``$R`` fields (7) -> :class:`ReferenceSample` in SI."""
    v = _int_fields("R", fields, 7)
    a, r = ANGLE_LSB_RAD, RATE_LSB_RAD_S
    return ReferenceSample(v[0], (v[1] * a, v[2] * a, v[3] * a), (v[4] * r, v[5] * r, v[6] * r))


def decode_status(fields: Sequence[str]) -> StatusSample:
    """``$S`` fields (6) -> :class:`StatusSample` (battery in V)."""
    if len(fields) != 6:
        raise ProtocolError(f"$S needs 6 fields, got {len(fields)}")
    tick, mode, motors, vbat, rx_bad, tx_drop = fields
    if mode not in MODES or motors not in ("0", "1"):
        raise ProtocolError(f"bad $S mode/motors {mode!r}/{motors!r}")
    try:
        return StatusSample(int(tick), mode, motors == "1", int(vbat) * VOLTAGE_LSB_V, int(rx_bad), int(tx_drop))
    except ValueError:
        raise ProtocolError("$S field is not an integer") from None


def decode_truth(fields: Sequence[str]) -> TruthSample:
    """``$TRUTH`` fields (13, tick first) -> :class:`TruthSample` in SI (simulator only)."""
    v = _int_fields("TRUTH", fields, 13)
    a, r = ANGLE_LSB_RAD, RATE_LSB_RAD_S
    return TruthSample(v[0], (v[1] * a, v[2] * a, v[3] * a), (v[4] * r, v[5] * r, v[6] * r),
                       (v[7] * a, v[8] * a, v[9] * a), (v[10] * a, v[11] * a, v[12] * a))


__all__ = [
    "decode_status", "decode_telemetry_r", "decode_telemetry_t", "decode_truth", "encode_status",
    "encode_telemetry_pair", "encode_telemetry_r", "encode_telemetry_t", "encode_truth",
]
