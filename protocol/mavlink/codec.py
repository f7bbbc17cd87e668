"""MAVLink 2 encoding, parsing, transports and the frame / quaternion conventions.

Everything MAVLink-specific that both ends (the simulated gimbal in ``plant`` and the
ground-station client) share lives here, so the two cannot drift apart.

Dialect: ``ardupilotmega`` (MAVLink 2).  It includes ``common`` and adds the legacy
``MOUNT_STATUS`` / ``MOUNT_CONTROL`` that MAVProxy and old ground stations use.

Frames and angles (see ``docs/mavlink.md``):

* MAVLink: quaternion ``q = [w, x, y, z]`` (Hamilton), rotating the camera's body frame
  (FRD: x forward along the optical axis, y right, z down) into the reference frame (NED,
  earth; or NED turned by the vehicle heading, "vehicle frame").  Euler decomposition is
  aerospace 3-2-1: ``R = Rz(yaw) Ry(pitch) Rx(roll)``; pitch + is up, yaw + is right.
* Seed thesis: ground and camera frames are z-down too (ERRATA section 1) with the camera
  x3 along the optical (roll) axis, y3 the pitch axis, so the axes coincide with FRD/NED.
  Only the Euler order differs: the seed's attitude alpha = (yaw, roll, pitch) composes as
  ``gR3 = Rz(a1) Rx(a2) Ry(a3)`` (Z-X-Y, eq. 2.24).  Conversions therefore always go
  through the rotation matrix; the two Euler triples agree only when roll = 0.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections.abc import Sequence

# Gimbal protocol v2 messages exist only in the MAVLink 2 modules (pitfall 4).
os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

from protocol.types import TICK_S  # noqa: E402

MAV_COMP_ID_GIMBAL = 154
#: ``gimbal_device_id`` we use: manager and device are one component (spec 3.4 item 5).
GIMBAL_DEVICE_ID = 1

# Gimbal manager / device flags (common.xml), spelt out once for readability.
FLAG_RETRACT = 1
FLAG_NEUTRAL = 2
FLAG_ROLL_LOCK = 4
FLAG_PITCH_LOCK = 8
FLAG_YAW_LOCK = 16
FLAG_YAW_IN_VEHICLE_FRAME = 32
FLAG_YAW_IN_EARTH_FRAME = 64
FLAG_ACCEPTS_YAW_IN_EARTH_FRAME = 128

#: DEBUG_FLOAT_ARRAY carrying Kardan's extra telemetry (one per telemetry sample).
TLM_ARRAY_NAME = "KDN_TLM"
TLM_ARRAY_ID = 1
#: DEBUG_FLOAT_ARRAY with the once-a-second status ($S over UART).
STATUS_ARRAY_NAME = "KDN_STS"
STATUS_ARRAY_ID = 2
#: layout of the KDN_TLM ``data`` array (rad, rad/s, permille); tick is time_usec / 10000.
TLM_FIELDS: tuple[str, ...] = (
    "theta_yaw", "theta_roll", "theta_pitch",
    "omega_yaw", "omega_roll", "omega_pitch",
    "gyro_yaw", "gyro_roll", "gyro_pitch",
    "att_yaw", "att_roll", "att_pitch",
    "motor_yaw", "motor_roll", "motor_pitch",
    "theta_ref_yaw", "theta_ref_roll", "theta_ref_pitch",
    "omega_ref_yaw", "omega_ref_roll", "omega_ref_pitch",
)
#: DEBUG_FLOAT_ARRAY with the simulator's true state, right after each KDN_TLM (simulated gimbal
#: only; UART's ``$TRUTH``).
TRUTH_ARRAY_NAME = "KDN_TRU"
TRUTH_ARRAY_ID = 3
#: layout of the KDN_TRU ``data`` array (rad, rad/s; attitudes (yaw, roll, pitch), Z-X-Y)
TRUTH_FIELDS: tuple[str, ...] = (
    "true_theta_yaw", "true_theta_roll", "true_theta_pitch",
    "true_omega_yaw", "true_omega_roll", "true_omega_pitch",
    "true_cam_yaw", "true_cam_roll", "true_cam_pitch",
    "true_base_yaw", "true_base_roll", "true_base_pitch",
)
#: layout of KDN_STS ``data``: mode index into protocol.types.MODES, motors 0/1, vbat V, counters.
STATUS_FIELDS: tuple[str, ...] = ("mode", "motors_on", "vbat_v", "rx_bad", "tx_drop")
TICK_US = round(TICK_S * 1_000_000)  # one 100 Hz control tick in microseconds

NAN = float("nan")


def new_mavlink(system_id: int, component_id: int) -> mav2.MAVLink:
    """A MAVLink 2 codec object (no file: we write the packed bytes ourselves)."""
    mav = mav2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # bad bytes become BAD_DATA messages instead of exceptions
    return mav


_MAX_BUFFER = 1 << 16


class MavParser:
    """Turns received bytes into MAVLink messages, never raising on garbage.

    Our own framing on top of pymavlink's ``decode``: pymavlink's stream parser, after a
    junk byte that looks like a start marker, swallows the claimed length and with it the
    good frame that follows.  Here a candidate that fails (bad CRC, unknown message id
    whose CRC cannot be checked, bad length) costs one byte and the scan resumes right
    after its start marker.  Rejected candidates are counted in :attr:`bad_frames`.

    ``decoder`` is a pymavlink ``MAVLink`` object to decode with; several parsers (one per
    UDP peer) share one so that they share its signing state: with a signing key set on it
    (:func:`protocol.mavlink.signing.setup_signing`) a whole, CRC-valid frame that is
    unsigned, wrongly signed or replayed is dropped and counted in :attr:`bad_signatures`.
    """

    def __init__(self, decoder: mav2.MAVLink | None = None) -> None:
        self._mav = decoder if decoder is not None else new_mavlink(0, 0)
        self._buf = bytearray()
        self.bad_frames = 0
        self.bad_signatures = 0

    def feed(self, data: bytes) -> list:
        """Messages completed by ``data``, oldest first; each keeps its raw bytes (``get_msgbuf``)."""
        buf = self._buf
        buf += data
        out = []
        pos = 0
        n = len(buf)
        while True:
            i2, i1 = buf.find(b"\xfd", pos), buf.find(b"\xfe", pos)
            if i2 < 0 and i1 < 0:
                pos = n
                break
            start = i1 if i2 < 0 else i2 if i1 < 0 else min(i1, i2)
            if n - start < 3:
                pos = start
                break
            length = buf[start + 1]
            if buf[start] == 0xFD:
                size = 12 + length + (13 if buf[start + 2] & 0x01 else 0)
            else:
                size = 8 + length
            if n - start < size:
                pos = start
                break
            frame = bytearray(buf[start:start + size])
            signing = self._mav.signing
            rejected = signing.reject_count
            stream = None
            if signing.secret_key is not None and size > 12 + length:
                # pymavlink stores a stream's timestamp before it checks the signature, so one
                # forged frame with a future timestamp would lock the real sender out as a replay
                stream = (frame[-13], frame[5], frame[6])  # (link id, sysid, compid)
                stamp = signing.stream_timestamps.get(stream)
            try:
                msg = self._mav.decode(frame)
            except Exception:  # MAVError, struct.error, bad field values: all junk to us
                msg = None
                if signing.reject_count != rejected:  # a whole frame, only its signature is wrong
                    if stream is not None:
                        if stamp is None:
                            signing.stream_timestamps.pop(stream, None)
                        else:
                            signing.stream_timestamps[stream] = stamp
                    self.bad_signatures += 1
                    pos = start + size
                    continue
            if msg is None or msg.get_type().startswith("UNKNOWN") or msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                pos = start + 1
                continue
            out.append(msg)
            pos = start + size
        del buf[:pos]
        if len(buf) > _MAX_BUFFER:  # cannot happen with valid lengths; bound it anyway
            del buf[:]
        return out


def param_id_str(raw: str | bytes) -> str:
    """A PARAM_* ``param_id`` as text: up to the first NUL, at most 16 characters."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return raw.split("\x00", 1)[0][:16]


def f32(value: float) -> float:
    """Round a float to what survives a MAVLink float field."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def decimal_f32(value: float) -> float:
    """The shortest decimal (7 significant digits) of a float32 value: 0.0799999982 -> 0.08.

    Gains cross MAVLink as float32; this restores a value typed with up to 7 significant
    digits exactly, so a gain set over MAVLink reads back the same over UART.
    """
    if not math.isfinite(value):
        return value
    return float(f"{value:.7g}")


# ---------------------------------------------------------------------------------------
# Rotations.  Plain ``math`` on tuples: these run per message and must be cheap.
Quat = tuple[float, float, float, float]
Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _rx(a: float) -> Mat3:
    c, s = math.cos(a), math.sin(a)
    return ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c))


def _ry(a: float) -> Mat3:
    c, s = math.cos(a), math.sin(a)
    return ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))


def _rz(a: float) -> Mat3:
    c, s = math.cos(a), math.sin(a)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def mat_mul(a: Mat3, b: Mat3) -> Mat3:
    return tuple(
        tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3)
    )  # type: ignore[return-value]


def matrix_from_alpha(alpha_rad: Sequence[float]) -> Mat3:
    """Seed eq. (2.24): ``gR3 = Rz(yaw) Rx(roll) Ry(pitch)`` for alpha = (yaw, roll, pitch)."""
    yaw, roll, pitch = alpha_rad
    return mat_mul(mat_mul(_rz(yaw), _rx(roll)), _ry(pitch))


def alpha_from_matrix(r: Mat3) -> tuple[float, float, float]:
    """Inverse of :func:`matrix_from_alpha` (as IK 2.30): valid for |roll| < 90 deg."""
    roll = math.asin(max(-1.0, min(1.0, r[2][1])))
    yaw = math.atan2(-r[0][1], r[1][1])
    pitch = math.atan2(-r[2][0], r[2][2])
    return (yaw, roll, pitch)


def matrix_from_euler321(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """Aerospace 3-2-1: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return mat_mul(mat_mul(_rz(yaw_rad), _ry(pitch_rad)), _rx(roll_rad))


def euler321_from_matrix(r: Mat3) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of ``R = Rz Ry Rx``; valid for |pitch| < 90 deg."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2][0])))
    roll = math.atan2(r[2][1], r[2][2])
    yaw = math.atan2(r[1][0], r[0][0])
    return (roll, pitch, yaw)


def quat_from_matrix(r: Mat3) -> Quat:
    """Unit quaternion [w, x, y, z] with w >= 0 (Shepperd's method, robust near 180 deg)."""
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2]) * 2.0
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2]) * 2.0
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1]) * 2.0
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def matrix_from_quat(q: Sequence[float]) -> Mat3:
    """Rotation matrix of a (not necessarily unit) quaternion [w, x, y, z].

    Raises
    ------
    ValueError
        If q is not finite or has (near) zero norm.
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"not a rotation quaternion: {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_from_alpha(alpha_rad: Sequence[float]) -> Quat:
    """MAVLink quaternion of the seed attitude alpha = (yaw, roll, pitch)."""
    return quat_from_matrix(matrix_from_alpha(alpha_rad))


def alpha_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """Seed attitude alpha = (yaw, roll, pitch) of a MAVLink quaternion."""
    return alpha_from_matrix(matrix_from_quat(q))


def quat_from_euler321(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    return quat_from_matrix(matrix_from_euler321(roll_rad, pitch_rad, yaw_rad))


def euler321_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, as MAVSDK and QGroundControl show a gimbal quaternion."""
    return euler321_from_matrix(matrix_from_quat(q))


def alpha_yaw_shifted(alpha_rad: Sequence[float], dyaw_rad: float) -> tuple[float, float, float]:
    """Attitude turned about the vertical (z down) by ``dyaw_rad``: Rz(dyaw) gR3.

    For the Z-X-Y order this just adds to alpha's yaw; kept as a function so the frame
    change (vehicle <-> earth) reads as one.
    """
    yaw, roll, pitch = alpha_rad
    return (wrap_pi(yaw + dyaw_rad), roll, pitch)


def wrap_pi(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class TlogWriter:
    """Write a MAVLink telemetry log (``.tlog``): per frame an 8-byte big-endian
    microsecond UNIX timestamp followed by the raw frame, as mavutil / mavlogdump /
    MAVExplorer read it.

    Usable directly as a :class:`protocol.client.GimbalClient` listener: it writes the
    ``raw`` events (both directions) and ignores the rest.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        # raw events carry monotonic times; tlogs want wall-clock microseconds
        self._mono_to_unix_s = time.time() - time.monotonic()
        self._last_us = 0
        self.frames = 0

    def write_frame(self, data: bytes, t_unix_s: float | None = None) -> None:
        self._write(data, time.time() if t_unix_s is None else t_unix_s, in_order=False)

    def __call__(self, event: str, payload) -> None:
        if event != "raw":
            return
        _direction, data, t_mono_s = payload
        # a live client stamps on two threads (requests on the caller's, replies on its
        # reader's): a reply may come here just before the request stamped a moment earlier
        self._write(data, t_mono_s + self._mono_to_unix_s, in_order=True)

    def _write(self, data: bytes, t_unix_s: float, *, in_order: bool) -> None:
        stamp_us = int(t_unix_s * 1e6)
        with self._lock:
            if self._f.closed:
                return
            if in_order:  # never before the raw event written last
                stamp_us = self._last_us = max(self._last_us, stamp_us)
            self._f.write(struct.pack(">Q", stamp_us) + bytes(data))
            self.frames += 1

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# transports live in protocol.mavlink.transport; re-exported for existing imports
from protocol.mavlink.transport import MavTransport  # noqa: E402,F401
