"""What the gimbal sends by itself or on request: stream scheduling and message builders.

Intervals are per message id and shared by every peer (one gimbal, one schedule); who
receives a stream is :mod:`plant.mavgimbal.link`'s business.  SET_MESSAGE_INTERVAL takes
intervals in microseconds, rounded to 10 ms control ticks (at most one message per tick),
up to :data:`MAX_INTERVAL_US` (what MESSAGE_INTERVAL can report back); -1 is off, 0 the
default.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from protocol.mavlink import codec, params
from protocol.mavlink.codec import (
    FLAG_ACCEPTS_YAW_IN_EARTH_FRAME,
    FLAG_PITCH_LOCK,
    FLAG_RETRACT,
    FLAG_ROLL_LOCK,
    FLAG_YAW_IN_EARTH_FRAME,
    FLAG_YAW_IN_VEHICLE_FRAME,
    FLAG_YAW_LOCK,
    GIMBAL_DEVICE_ID,
    NAN,
    mav2,
)
from protocol.types import AXES, MODES

from .constants import (
    CAPABILITY_BITS,
    DEFAULT_INTERVALS_TICKS,
    DENIED,
    FIRMWARE_VERSION,
    MANAGER_CAP_FLAGS,
    MAX_INTERVAL_US,
    MSG_AUTOPILOT_VERSION,
    MSG_DEBUG_FLOAT_ARRAY,
    MSG_DEVICE_ATT_STATUS,
    MSG_DEVICE_INFO,
    MSG_HEARTBEAT,
    MSG_MANAGER_INFO,
    MSG_MANAGER_STATUS,
    MSG_MOUNT_ORIENTATION,
    MSG_MOUNT_STATUS,
    MSG_PARAM_VALUE,
    Reject,
)


def _msg_id(value: float) -> int:
    return int(value) if math.isfinite(value) and abs(value) < 2**31 else -1


class Streams:
    """Stream schedule and message builders of one server (device thread only)."""

    def __init__(self, server) -> None:
        self.server = server
        self.dev = server.dev
        self.manager = server.manager
        self.intervals: dict[int, int | None] = dict(DEFAULT_INTERVALS_TICKS)
        self._next_due: dict[int, int] = {}
        self._builders: dict[int, Callable] = {
            MSG_HEARTBEAT: self._msg_heartbeat,
            MSG_AUTOPILOT_VERSION: self._msg_autopilot_version,
            MSG_MOUNT_STATUS: self._msg_mount_status,
            MSG_MOUNT_ORIENTATION: self._msg_mount_orientation,
            MSG_MANAGER_INFO: self._msg_manager_info,
            MSG_MANAGER_STATUS: self._msg_manager_status,
            MSG_DEVICE_INFO: self._msg_device_info,
            MSG_DEVICE_ATT_STATUS: self._msg_device_attitude,
            MSG_DEBUG_FLOAT_ARRAY: self._msg_telemetry_array,
        }

    @property
    def tx(self):
        return self.server.link.tx

    def on_tick(self, tick: int) -> None:
        for msg_id, interval in self.intervals.items():
            if not interval:
                continue
            due = self._next_due.get(msg_id)
            if due is None or tick >= due or due - tick > interval:  # (re)align after start or changes
                self.send_message(msg_id)
                self._next_due[msg_id] = tick + interval
                if msg_id == MSG_DEBUG_FLOAT_ARRAY:
                    self._send_truth()  # the same tick's true state right behind its KDN_TLM
        if tick % 100 == 0:
            self.server.link.send_streams(self._status_array())

    def send_message(self, msg_id: int, target: tuple[int, int] = (0, 0), *, also=None, only=None) -> None:
        """Build message ``msg_id`` now; to the streaming peers (+ ``also``), or ``only`` one peer."""
        msg = self._builders[msg_id](target)
        link = self.server.link
        if msg_id == MSG_HEARTBEAT and only is None:
            link.send_all(msg)  # every peer heard learns the gimbal is there
        elif only is not None:
            link.reply(msg, only)
        else:
            link.send_streams(msg, also)

    # -- commands ------------------------------------------------------------------------------
    def cmd_request_message(self, p, sender, peer) -> None:
        msg_id = _msg_id(p[0])
        if msg_id == MSG_PARAM_VALUE:
            index = _msg_id(p[1])
            if not 0 <= index < params.PARAM_COUNT:
                raise Reject(DENIED, "param index")
            self.server.after_ack = lambda: self.server.params.send_param(params.PARAMS[index], only=peer)
            return
        if msg_id not in self._builders:
            raise Reject(DENIED)
        target = sender if (math.isfinite(p[6]) and int(p[6]) == 1) else (0, 0)
        # spec: ACK first, then the message (to the requester)
        self.server.after_ack = lambda: self.send_message(msg_id, target, only=peer)

    def cmd_request_capabilities(self, p, sender, peer) -> None:
        self.server.after_ack = lambda: self.send_message(MSG_AUTOPILOT_VERSION, only=peer)

    def cmd_set_interval(self, p, sender, peer) -> None:
        msg_id = _msg_id(p[0])
        if msg_id not in DEFAULT_INTERVALS_TICKS:
            raise Reject(DENIED)
        us = p[1]
        if not math.isfinite(us) or us < -1 or us > MAX_INTERVAL_US:
            raise Reject(DENIED, "interval")
        if us == -1:
            self.intervals[msg_id] = None
        elif us == 0:
            self.intervals[msg_id] = DEFAULT_INTERVALS_TICKS[msg_id]
        else:
            self.intervals[msg_id] = max(1, int(round(us / codec.TICK_US)))
        self._next_due.pop(msg_id, None)

    def cmd_get_interval(self, p, sender, peer) -> None:
        msg_id = _msg_id(p[0])
        if msg_id not in DEFAULT_INTERVALS_TICKS:
            raise Reject(DENIED)
        ticks = self.intervals.get(msg_id)
        us = -1 if not ticks else min(ticks * codec.TICK_US, MAX_INTERVAL_US)
        self.server.after_ack = lambda: self.server.link.reply(self.tx.message_interval_encode(msg_id, us), peer)

    # -- builders --------------------------------------------------------------------------------
    def _msg_heartbeat(self, _target):
        state = mav2.MAV_STATE_ACTIVE if self.dev.mode() != "IDLE" else mav2.MAV_STATE_STANDBY
        return self.tx.heartbeat_encode(mav2.MAV_TYPE_GIMBAL, mav2.MAV_AUTOPILOT_INVALID, 0, 0, state)

    def _attitude_out(self):
        """(q in the frame in force, vehicle yaw, telemetry) for the status messages."""
        tlm = self.dev.telemetry()
        vyaw = self.manager.vehicle_yaw(tlm)
        alpha = tlm.attitude_rad if self.manager.yaw_in_earth else codec.alpha_yaw_shifted(tlm.attitude_rad, -vyaw)
        return codec.quat_from_alpha(alpha), vyaw, tlm

    def _device_flags(self) -> int:
        flags = FLAG_ROLL_LOCK | FLAG_PITCH_LOCK | FLAG_ACCEPTS_YAW_IN_EARTH_FRAME
        flags |= (FLAG_YAW_IN_EARTH_FRAME | FLAG_YAW_LOCK) if self.manager.yaw_in_earth else FLAG_YAW_IN_VEHICLE_FRAME
        if self.dev.mode() == "IDLE":
            flags |= FLAG_RETRACT
        return flags

    def _failure_flags(self, tlm) -> int:
        out = 0
        limits = self.dev.joint_limits_rad()
        bits = {"YAW": mav2.GIMBAL_DEVICE_ERROR_FLAGS_AT_YAW_LIMIT,
                "ROLL": mav2.GIMBAL_DEVICE_ERROR_FLAGS_AT_ROLL_LIMIT,
                "PITCH": mav2.GIMBAL_DEVICE_ERROR_FLAGS_AT_PITCH_LIMIT}
        for axis, theta in zip(AXES, tlm.theta_rad, strict=True):
            lo, hi = limits.get(axis, (-math.inf, math.inf))
            if theta <= lo + 0.01 or theta >= hi - 0.01:
                out |= bits[axis]
        return out

    def _msg_device_attitude(self, target):
        q, vyaw, tlm = self._attitude_out()
        gyro_yaw, gyro_roll, gyro_pitch = tlm.gyro_rad_s
        return self.tx.gimbal_device_attitude_status_encode(
            target[0], target[1], (self.server.tick * 10) & 0xFFFFFFFF, self._device_flags(), list(q),
            gyro_roll, gyro_pitch, gyro_yaw, self._failure_flags(tlm), vyaw, NAN, GIMBAL_DEVICE_ID)

    def _msg_manager_status(self, _target):
        return self.tx.gimbal_manager_status_encode(
            (self.server.tick * 10) & 0xFFFFFFFF, self._device_flags(), GIMBAL_DEVICE_ID,
            self.manager.primary[0], self.manager.primary[1], self.manager.secondary[0], self.manager.secondary[1])

    def _limits(self) -> tuple[float, ...]:
        lim = self.dev.joint_limits_rad()
        return (*lim["ROLL"], *lim["PITCH"], *lim["YAW"])

    def _msg_manager_info(self, _target):
        return self.tx.gimbal_manager_information_encode(
            (self.server.tick * 10) & 0xFFFFFFFF, MANAGER_CAP_FLAGS, GIMBAL_DEVICE_ID, *self._limits())

    def _msg_device_info(self, _target):
        fw = self.dev.firmware_id()
        return self.tx.gimbal_device_information_encode(
            (self.server.tick * 10) & 0xFFFFFFFF, b"Kardan", b"Kardan simulated gimbal",
            fw.encode("ascii", "replace")[:32], FIRMWARE_VERSION, 1, 0,
            MANAGER_CAP_FLAGS & 0xFFFF, 0, *self._limits(), GIMBAL_DEVICE_ID, MANAGER_CAP_FLAGS)

    def _msg_autopilot_version(self, _target):
        return self.tx.autopilot_version_encode(
            CAPABILITY_BITS, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    def _msg_mount_status(self, target):
        # legacy mounts report yaw relative to the vehicle, whatever the v2 yaw frame
        tlm = self.dev.telemetry()
        q = codec.quat_from_alpha(codec.alpha_yaw_shifted(tlm.attitude_rad, -self.manager.vehicle_yaw(tlm)))
        roll, pitch, yaw = codec.euler321_from_quat(q)
        mode = mav2.MAV_MOUNT_MODE_RETRACT if self.dev.mode() == "IDLE" else self.manager.mount_mode
        cdeg = [int(round(math.degrees(v) * 100)) for v in (pitch, roll, yaw)]
        return self.tx.mount_status_encode(target[0], target[1], *cdeg, mode)

    def _msg_mount_orientation(self, _target):
        tlm = self.dev.telemetry()
        vyaw = self.manager.vehicle_yaw(tlm)
        roll, pitch, yaw_abs = codec.euler321_from_quat(codec.quat_from_alpha(tlm.attitude_rad))
        return self.tx.mount_orientation_encode(
            (self.server.tick * 10) & 0xFFFFFFFF, math.degrees(roll), math.degrees(pitch),
            math.degrees(codec.wrap_pi(yaw_abs - vyaw)), math.degrees(yaw_abs))

    def _msg_telemetry_array(self, _target):
        tlm = self.dev.telemetry()
        ref = self.dev.reference()
        data = [*tlm.theta_rad, *tlm.omega_rad_s, *tlm.gyro_rad_s, *tlm.attitude_rad, *tlm.motor_permille,
                *ref.theta_ref_rad, *ref.omega_ref_rad_s]
        return self.tx.debug_float_array_encode(
            int(tlm.tick) * codec.TICK_US, codec.TLM_ARRAY_NAME.encode(), codec.TLM_ARRAY_ID,
            data + [0.0] * (58 - len(data)))

    def _send_truth(self) -> None:
        truth = self.dev.truth()
        if truth is None:
            return
        data = [*truth.theta_rad, *truth.omega_rad_s, *truth.camera_attitude_rad, *truth.base_attitude_rad]
        self.server.link.send_streams(self.tx.debug_float_array_encode(
            int(truth.tick) * codec.TICK_US, codec.TRUTH_ARRAY_NAME.encode(), codec.TRUTH_ARRAY_ID,
            data + [0.0] * (58 - len(data))))

    def _status_array(self):
        st = self.dev.status()
        mode_index = MODES.index(st.mode) if st.mode in MODES else -1
        data = [float(mode_index), 1.0 if st.motors_on else 0.0, float(st.vbat_v),
                float(st.rx_bad), float(st.tx_drop)]
        return self.tx.debug_float_array_encode(
            int(st.tick) * codec.TICK_US, codec.STATUS_ARRAY_NAME.encode(), codec.STATUS_ARRAY_ID,
            data + [0.0] * (58 - len(data)))

