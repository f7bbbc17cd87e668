"""Gimbal manager: who is in control, and setpoints (v2 and legacy mount) -> firmware.

Control follows Gimbal Protocol v2: DO_GIMBAL_MANAGER_CONFIGURE sets the primary and
secondary controller.  While nobody has primary control anyone may steer (MAVProxy, legacy
mount commands); once a primary is set only the primary and the secondary steer, and the
server also refuses parameter writes and storage commands from anyone else
(:meth:`GimbalManager.require_control`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from protocol.errors import CommandRejected
from protocol.mavlink import codec
from protocol.mavlink.codec import (
    FLAG_NEUTRAL,
    FLAG_RETRACT,
    FLAG_YAW_IN_EARTH_FRAME,
    FLAG_YAW_IN_VEHICLE_FRAME,
    FLAG_YAW_LOCK,
    GIMBAL_DEVICE_ID,
    NAN,
    mav2,
)

from .constants import (
    DENIED,
    FOLLOW_UPDATE_RAD,
    MANUAL_RATE_RAD_S,
    MSG_MANAGER_STATUS,
    NOT_IN_CONTROL_NOTE_TICKS,
    Reject,
)


class GimbalManager:
    """Control and setpoints of one server (device thread only)."""

    def __init__(self, server) -> None:
        self.server = server
        self.dev = server.dev
        self.primary: tuple[int, int] = (0, 0)
        self.secondary: tuple[int, int] = (0, 0)
        self.yaw_in_earth = False            # yaw follow (vehicle frame) until told otherwise
        self.mount_mode = mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING
        self._target_q: codec.Quat | None = None   # last attitude target, in its own yaw frame
        self._target_earth = False
        self._follow_alpha: tuple[float, float, float] | None = None
        self._last_note: dict[tuple[int, int], int] = {}

    # -- control -----------------------------------------------------------------------------
    def in_control(self, sender: tuple[int, int]) -> bool:
        # Nobody configured: anyone may steer (MAVProxy, legacy mount commands).  Once a
        # primary is set, only the primary and secondary may (spec 2.2 "Control").
        if self.primary == (0, 0):
            return True
        return sender in (self.primary, self.secondary)

    def require_control(self, sender: tuple[int, int]) -> None:
        if not self.in_control(sender):
            raise Reject(DENIED, self.no_control_why())

    def no_control_why(self) -> str:
        # STATUSTEXT holds 50 characters: "KDN REJECT 255/255 stream " leaves 24 for the reason
        return f"no control: {self.primary[0]}/{self.primary[1]} has"

    def _stream_rejected(self, sender: tuple[int, int], why: str, peer) -> None:
        """A streamed setpoint (no ACK) was refused: say so, rate-limited per sender."""
        last = self._last_note.get(sender)
        if why.startswith("no control") and last is not None and self.server.tick - last < NOT_IN_CONTROL_NOTE_TICKS:
            return
        if len(self._last_note) > 256:  # many senders (spoofed ids): the table stays small
            self._last_note.clear()
        self._last_note[sender] = self.server.tick
        self.server.note(f"KDN REJECT {sender[0]}/{sender[1]} stream {why}", peer)

    @staticmethod
    def _device_id_ok(value: float, own_compid: int) -> bool:
        if not math.isfinite(value):
            return True  # unset: the only gimbal we have
        return int(round(value)) in (0, GIMBAL_DEVICE_ID, own_compid)

    def cmd_configure(self, p, sender, peer) -> None:
        if not self._device_id_ok(p[6], self.server.component_id):
            raise Reject(DENIED, "gimbal device id")
        self.primary = self._resolve_control(p[0], p[1], self.primary, sender)
        self.secondary = self._resolve_control(p[2], p[3], self.secondary, sender)
        # after the ACK: let every GCS see the handover at once
        self.server.after_ack = lambda: self.server.streams.send_message(MSG_MANAGER_STATUS, also=peer)

    @staticmethod
    def _resolve_control(sys_v: float, comp_v: float, current: tuple[int, int],
                         sender: tuple[int, int]) -> tuple[int, int]:
        vals = [int(round(v)) if math.isfinite(v) else -1 for v in (sys_v, comp_v)]
        if -2 in vals:
            return sender
        if -3 in vals:
            return (0, 0) if current == sender else current
        if vals == [-1, -1]:
            return current
        out = [current[i] if vals[i] == -1 else vals[i] for i in range(2)]
        if not all(0 <= v <= 255 for v in out):
            raise Reject(DENIED, "bad control id")
        if (out[0] == 0) != (out[1] == 0):
            out = [0, 0] if out[0] == 0 else out  # sysid 0 means nobody whatever the compid
        return (out[0], out[1])

    # -- setpoints ------------------------------------------------------------------------------
    def vehicle_yaw(self, tlm=None) -> float:
        """Vehicle (base) heading from the device's own estimate: R_base = gR3(alpha) 0R3(theta)^T."""
        tlm = tlm or self.dev.telemetry()
        r_cam = codec.matrix_from_alpha(tlm.attitude_rad)
        r_joint = codec.matrix_from_alpha(tlm.theta_rad)  # 0R3 = Rz Rx Ry, the same Z-X-Y form
        r_base = codec.mat_mul(r_cam, tuple(zip(*r_joint, strict=True)))
        return math.atan2(r_base[1][0], r_base[0][0])

    def _present_q(self, earth: bool) -> codec.Quat:
        tlm = self.dev.telemetry()
        alpha = tlm.attitude_rad
        if not earth:
            alpha = codec.alpha_yaw_shifted(alpha, -self.vehicle_yaw(tlm))
        return codec.quat_from_alpha(alpha)

    def _apply_attitude(self, q: codec.Quat, earth: bool) -> None:
        """Attitude target (quaternion in the vehicle or earth yaw frame) -> firmware ATT."""
        alpha = codec.alpha_from_quat(q)
        if not earth:
            alpha = codec.alpha_yaw_shifted(alpha, self.vehicle_yaw())
        self.dev.set_setpoint("ATT", alpha)  # CommandRejected(RANGE) propagates
        self._target_q, self._target_earth = q, earth
        self._follow_alpha = None if earth else alpha

    def _apply_rates(self, roll_rate: float, pitch_rate: float, yaw_rate: float) -> None:
        # angular_velocity x/y/z are taken as camera-frame (FRD body) rates, the firmware's
        # RATE mode; at level they equal the Euler rates a GCS means.
        rates = [0.0 if math.isnan(v) else v for v in (yaw_rate, roll_rate, pitch_rate)]
        if not all(math.isfinite(v) for v in rates):
            raise Reject(DENIED, "rate not finite")
        self.dev.set_setpoint("RATE", rates)
        self._follow_alpha = None
        self._target_q = None

    def _apply_flags_only(self, flags: int) -> bool:
        """RETRACT / NEUTRAL take precedence over angles; True if one of them was applied."""
        if flags & FLAG_RETRACT:
            self.dev.stop()
            self._follow_alpha = None
            self._target_q = None
            self.mount_mode = mav2.MAV_MOUNT_MODE_RETRACT
            return True
        if flags & FLAG_NEUTRAL:
            self._apply_attitude((1.0, 0.0, 0.0, 0.0), earth=False)
            self.mount_mode = mav2.MAV_MOUNT_MODE_NEUTRAL
            return True
        return False

    @staticmethod
    def _earth_from_flags(flags: int) -> bool:
        if flags & FLAG_YAW_IN_EARTH_FRAME:
            return True
        if flags & FLAG_YAW_IN_VEHICLE_FRAME:
            return False
        return bool(flags & FLAG_YAW_LOCK)  # legacy meaning (spec 2.2 "Frames")

    def _pitchyaw(self, pitch_rad: float, yaw_rad: float, pitch_rate: float, yaw_rate: float,
                  flags: int) -> None:
        """Common core of DO_GIMBAL_MANAGER_PITCHYAW and GIMBAL_MANAGER_SET_PITCHYAW."""
        flags = int(flags) if math.isfinite(flags) else 0
        if self._apply_flags_only(flags):
            return
        for v in (pitch_rad, yaw_rad, pitch_rate, yaw_rate):
            if math.isinf(v):
                raise Reject(DENIED, "value not finite")
        earth = self._earth_from_flags(flags)
        self.yaw_in_earth = earth
        if not (math.isnan(pitch_rad) and math.isnan(yaw_rad)):
            if abs(pitch_rad) > math.pi or abs(yaw_rad) > 2 * math.pi:
                raise Reject(DENIED, "angle out of range")
            if self._target_q is not None and self._target_earth == earth and self.dev.mode() == "ATT":
                base_q = self._target_q  # "NaN = unchanged" keeps our last target ...
            else:
                base_q = self._present_q(earth)  # ... else (stopped, another link steering) the present pose
            roll, pitch, yaw = codec.euler321_from_quat(base_q)
            pitch = pitch if math.isnan(pitch_rad) else pitch_rad
            yaw = yaw if math.isnan(yaw_rad) else yaw_rad
            self._apply_attitude(codec.quat_from_euler321(roll, pitch, yaw), earth)
        elif not (math.isnan(pitch_rate) and math.isnan(yaw_rate)):
            self._apply_rates(0.0, pitch_rate, yaw_rate)
        self.mount_mode = mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING

    def cmd_pitchyaw(self, p, sender, peer) -> None:
        if not self._device_id_ok(p[6], self.server.component_id):
            raise Reject(DENIED, "gimbal device id")
        self.require_control(sender)
        self._pitchyaw(math.radians(p[0]), math.radians(p[1]), math.radians(p[2]), math.radians(p[3]), p[4])

    def _stream(self, msg, sender: tuple[int, int], peer, apply: Callable[[], None]) -> None:
        """Common frame of streamed setpoints (no ACK): device id, control, refusals."""
        if not self._device_id_ok(getattr(msg, "gimbal_device_id", 0), self.server.component_id):
            return
        if not self.in_control(sender):
            self._stream_rejected(sender, self.no_control_why(), peer)
            return
        try:
            apply()
        except Reject as rej:
            self._stream_rejected(sender, rej.why, peer)
        except CommandRejected as exc:
            self._stream_rejected(sender, exc.code, peer)

    def on_set_pitchyaw(self, msg, sender, peer) -> None:
        self._stream(msg, sender, peer, lambda: self._pitchyaw(msg.pitch, msg.yaw, msg.pitch_rate, msg.yaw_rate,
                                                          msg.flags))

    def on_manual_control(self, msg, sender, peer) -> None:
        self._stream(msg, sender, peer, lambda: self._manual(msg))

    def _manual(self, msg) -> None:
        """GIMBAL_MANAGER_SET_MANUAL_CONTROL: unitless -1..1 (angles: of the joint range, rates: of
        MANUAL_RATE_RAD_S)."""
        vals = [msg.pitch, msg.yaw, msg.pitch_rate, msg.yaw_rate]
        if any(math.isfinite(v) and abs(v) > 1.0 for v in vals) or any(math.isinf(v) for v in vals):
            raise Reject(DENIED, "manual outside -1..1")
        lim = self.dev.joint_limits_rad()

        def scale(v: float, axis: str) -> float:
            if math.isnan(v):
                return NAN
            lo, hi = lim[axis]
            return v * (hi if v > 0 else -lo)

        self._pitchyaw(scale(msg.pitch, "PITCH"), scale(msg.yaw, "YAW"),
                       msg.pitch_rate * MANUAL_RATE_RAD_S, msg.yaw_rate * MANUAL_RATE_RAD_S, msg.flags)

    def on_set_attitude(self, msg, sender, peer) -> None:
        self._stream(msg, sender, peer, lambda: self._set_attitude(msg))

    def _set_attitude(self, msg) -> None:
        if self._apply_flags_only(msg.flags):
            return
        earth = self._earth_from_flags(msg.flags)
        self.yaw_in_earth = earth
        q = list(msg.q)
        rates = (msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z)
        if all(math.isfinite(v) for v in q):
            try:
                codec.matrix_from_quat(q)
            except ValueError as exc:
                raise Reject(DENIED, "bad quaternion") from exc
            self._apply_attitude(tuple(q), earth)
        elif any(not math.isnan(v) for v in rates):
            self._apply_rates(*rates)
        self.mount_mode = mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING

    def follow_update(self) -> None:
        """Yaw follow: keep the camera's yaw fixed relative to the moving vehicle."""
        if self._follow_alpha is None or self._target_q is None:
            return
        if self.dev.mode() != "ATT":  # another link (UART) took over, or a stop
            self._follow_alpha = None
            return
        if self.server.tick % 2:
            return
        alpha = codec.alpha_from_quat(self._target_q)
        alpha = codec.alpha_yaw_shifted(alpha, self.vehicle_yaw())
        if abs(codec.wrap_pi(alpha[0] - self._follow_alpha[0])) > FOLLOW_UPDATE_RAD:
            try:
                self.dev.set_setpoint("ATT", alpha)
                self._follow_alpha = alpha
            except CommandRejected:
                pass  # vehicle turned past a joint limit: hold the last reachable target

    # -- legacy mount --------------------------------------------------------------------------
    def _mount(self, pitch_deg: float, roll_deg: float, yaw_deg: float, mode: int) -> None:
        if mode == mav2.MAV_MOUNT_MODE_RETRACT:
            self._apply_flags_only(FLAG_RETRACT)
        elif mode == mav2.MAV_MOUNT_MODE_NEUTRAL:
            self._apply_flags_only(FLAG_NEUTRAL)
        elif mode == mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING:
            vals = [0.0 if math.isnan(v) else v for v in (roll_deg, pitch_deg, yaw_deg)]
            if not all(math.isfinite(v) and abs(v) <= 360 for v in vals):
                raise Reject(DENIED, "angle out of range")
            roll, pitch, yaw = (math.radians(v) for v in vals)
            # legacy mounts: roll/pitch to the horizon, yaw relative to the vehicle
            self._apply_attitude(codec.quat_from_euler321(roll, pitch, yaw), earth=False)
            self.yaw_in_earth = False
            self.mount_mode = mode
        else:
            raise Reject(DENIED, f"mount mode {mode}")

    def cmd_mount_control(self, p, sender, peer) -> None:
        self.require_control(sender)
        mode = int(p[6]) if math.isfinite(p[6]) else mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING
        self._mount(p[0], p[1], p[2], mode)

    def cmd_mount_configure(self, p, sender, peer) -> None:
        self.require_control(sender)
        mode = int(p[0]) if math.isfinite(p[0]) else -1
        if mode not in (mav2.MAV_MOUNT_MODE_RETRACT, mav2.MAV_MOUNT_MODE_NEUTRAL,
                        mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING):
            raise Reject(DENIED, f"mount mode {mode}")
        if mode != mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING:
            self._mount(NAN, NAN, NAN, mode)
        self.mount_mode = mode

    def on_mount_control(self, msg, sender, peer) -> None:
        self._stream(msg, sender, peer, lambda: self._mount(msg.input_a / 100.0, msg.input_b / 100.0,
                                                      msg.input_c / 100.0, mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING))

    def on_mount_configure(self, msg, sender, peer) -> None:
        self._stream(msg, sender, peer, lambda: self.cmd_mount_configure([msg.mount_mode, 0, 0, 0, 0, 0, 0], sender,
                                                                    peer))

    def cmd_arm_disarm(self, p, sender, peer) -> None:
        self.require_control(sender)
        if p[0] == 0:
            self._apply_flags_only(FLAG_RETRACT)
        elif p[0] == 1:
            earth = self.yaw_in_earth
            self._apply_attitude(self._present_q(earth), earth)  # hold where it points now
        else:
            raise Reject(DENIED, "param1 must be 0 or 1")
