"""The simulated gimbal as a standard MAVLink 2 gimbal: gimbal device and gimbal manager.

``MavlinkGimbalServer(device, conn_str)`` binds a :class:`plant.device.SimulatedGimbal` to a
pymavlink connection string (``udpin:127.0.0.1:14560``, ``udpout:127.0.0.1:14550``, a
serial device or pty).  What it implements, and how MAVLink maps onto the firmware, is in
``docs/mavlink.md``; the short version:

* one component (sysid 1, compid 154, ``MAV_TYPE_GIMBAL``) that is both gimbal device and
  its own gimbal manager; ``gimbal_device_id`` = 1 everywhere (spec 3.4 item 5);
* attitude setpoints -> firmware ``ATT`` (camera attitude alpha, Z-X-Y), rate setpoints ->
  ``RATE`` (camera-frame rates), ``RETRACT`` -> ``stop()`` (motors off);
* PID gains as 36 REAL32 parameters (``protocol.mavlink.params``), flash via
  ``MAV_CMD_PREFLIGHT_STORAGE``; extra telemetry as ``DEBUG_FLOAT_ARRAY`` ``KDN_TLM``.

Threading: a reader thread only parses bytes and queues messages.  Everything that touches
the firmware runs in the device's per-tick hook, on the device's own thread, so no lock is
needed around the firmware and replies and streams are stamped with device time.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable

from protocol.errors import CommandRejected, LinkError
from protocol.mavlink import codec, params
from protocol.mavlink.codec import (
    FLAG_ACCEPTS_YAW_IN_EARTH_FRAME,
    FLAG_NEUTRAL,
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
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD, MODES, ReferenceSample, StatusSample, TelemetrySample

log = logging.getLogger(__name__)

# MAVLink ids used here (named once; pymavlink 2.4.50 lacks MAV_RESULT_NOT_IN_CONTROL, so a
# sender that is not in control gets DENIED plus a STATUSTEXT saying why).
ACCEPTED = mav2.MAV_RESULT_ACCEPTED
DENIED = mav2.MAV_RESULT_DENIED
UNSUPPORTED = mav2.MAV_RESULT_UNSUPPORTED
FAILED = mav2.MAV_RESULT_FAILED
TEMP_REJECTED = mav2.MAV_RESULT_TEMPORARILY_REJECTED

CMD_PITCHYAW = mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW            # 1000
CMD_CONFIGURE = mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE          # 1001
CMD_REQUEST_MESSAGE = mav2.MAV_CMD_REQUEST_MESSAGE                # 512
CMD_SET_INTERVAL = mav2.MAV_CMD_SET_MESSAGE_INTERVAL              # 511
CMD_GET_INTERVAL = mav2.MAV_CMD_GET_MESSAGE_INTERVAL              # 510
CMD_REQUEST_CAPABILITIES = mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES  # 520
CMD_MOUNT_CONTROL = mav2.MAV_CMD_DO_MOUNT_CONTROL                 # 205
CMD_MOUNT_CONFIGURE = mav2.MAV_CMD_DO_MOUNT_CONFIGURE             # 204
CMD_STORAGE = mav2.MAV_CMD_PREFLIGHT_STORAGE                      # 245
CMD_ARM_DISARM = mav2.MAV_CMD_COMPONENT_ARM_DISARM                # 400
CMD_CALIBRATION = mav2.MAV_CMD_PREFLIGHT_CALIBRATION              # 241

MSG_HEARTBEAT = 0
MSG_PARAM_VALUE = 22
MSG_AUTOPILOT_VERSION = 148
MSG_MOUNT_STATUS = 158
MSG_MOUNT_ORIENTATION = 265
MSG_MANAGER_INFO = 280
MSG_MANAGER_STATUS = 281
MSG_DEVICE_INFO = 283
MSG_DEVICE_ATT_STATUS = 285
MSG_DEBUG_FLOAT_ARRAY = 350

#: default stream intervals in 10 ms ticks (None = off until SET_MESSAGE_INTERVAL)
DEFAULT_INTERVALS_TICKS: dict[int, int | None] = {
    MSG_HEARTBEAT: 100,            # 1 Hz, required
    MSG_DEVICE_ATT_STATUS: 10,     # 10 Hz (spec: "e.g. 10 Hz")
    MSG_MANAGER_STATUS: 20,        # 5 Hz
    MSG_MOUNT_STATUS: 20,          # 5 Hz, legacy ground stations
    MSG_MOUNT_ORIENTATION: None,
    MSG_DEBUG_FLOAT_ARRAY: 2,      # KDN_TLM extra telemetry, 50 Hz
}
MAX_STREAM_HZ = 100                # one message per control tick at most

MANAGER_CAP_FLAGS = (
    mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_RETRACT | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_NEUTRAL
    | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_AXIS | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_LOCK
    | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
    | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_FOLLOW
    | mav2.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_LOCK
    | mav2.GIMBAL_MANAGER_CAP_FLAGS_SUPPORTS_YAW_IN_EARTH_FRAME
)
CAPABILITY_BITS = (
    mav2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | 262144  # MAV_PROTOCOL_CAPABILITY_COMPONENT_IMPLEMENTS_GIMBAL_MANAGER (newer than pymavlink 2.4.50)
)
FIRMWARE_VERSION = 1 | (0 << 8) | (0 << 16)    # 1.0.0, encoded Dev<<24|Patch<<16|Minor<<8|Major
PARAMS_PER_TICK = 2                             # PARAM_VALUE pacing for a list request (200/s)
NOT_IN_CONTROL_NOTE_TICKS = 100                 # at most one "no control" STATUSTEXT per sender per s
MANUAL_RATE_RAD_S = 1.0                         # full stick of GIMBAL_MANAGER_SET_MANUAL_CONTROL
MAX_PER_TICK = 200                               # messages handled in one tick at most (20 k/s)
MAX_INBOX = 5000                                # messages queued for the next ticks at most
FOLLOW_UPDATE_RAD = 2e-4                        # re-issue a yaw-follow ATT setpoint past this change


class _Reject(Exception):
    """A command that is answered with a non-ACCEPTED result."""

    def __init__(self, result: int, why: str = "") -> None:
        super().__init__(why)
        self.result = result
        self.why = why


class DeviceAdapter:
    """The few things the server needs from a :class:`plant.device.SimulatedGimbal`.

    The server talks only to this, so binding another device (or a test double) means
    overriding these methods, not touching the protocol logic.  All of them are called on
    the device thread inside its tick hook (the device lock is held).
    """

    def __init__(self, device) -> None:
        self.device = device
        self.fw = device.firmware

    # time and hooks
    def tick(self) -> int:
        return int(self.fw.tick_count)

    def add_tick_hook(self, hook: Callable) -> None:
        self.device.add_tick_hook(hook)  # "after": telemetry of the tick just run

    def remove_tick_hook(self, hook: Callable) -> None:
        self.device.remove_tick_hook(hook)

    # commands (raise CommandRejected)
    def set_setpoint(self, mode: str, values) -> None:
        self.fw.set_setpoint(mode, tuple(float(v) for v in values))

    def stop(self) -> None:
        self.fw.stop()

    def get_gain(self, key):
        return self.fw.get_gain(key)

    def set_gain(self, key, gain) -> None:
        self.fw.set_gain(key, gain)

    def save(self) -> None:
        self.fw.save_gains()

    def load(self) -> None:
        self.fw.load_gains()

    def defaults(self) -> None:
        self.fw.default_gains()

    def calibrate(self, on_done: Callable[[], None]) -> None:
        self.fw.calibrate(on_done)

    # state
    def mode(self) -> str:
        return str(self.fw.mode)

    def telemetry(self) -> TelemetrySample:
        """The firmware's own view of this tick (estimates, not the simulator's truth)."""
        fw = self.fw
        return TelemetrySample(fw.tick_count, fw.joint_angles_rad, fw.joint_rates_rad_s, fw.gyro_rad_s,
                               fw.attitude_rad, tuple(float(d) for d in fw.motor_permille))

    def reference(self) -> ReferenceSample:
        th, om = self.fw.references
        return ReferenceSample(self.fw.tick_count, tuple(th), tuple(om))

    def status(self) -> StatusSample:
        fw = self.fw
        return StatusSample(fw.tick_count, fw.mode, fw.motors_on, fw.vbat_mv / 1000.0, fw.rx_bad & 0xFFFFFFFF,
                            fw.tx_drop & 0xFFFFFFFF)

    def joint_limits_rad(self) -> dict[str, tuple[float, float]]:
        limits = getattr(self.fw, "limits_rad", None)
        if limits is None:
            return dict(DEFAULT_JOINT_LIMITS_RAD)
        return {axis: tuple(lim) for axis, lim in zip(AXES, limits, strict=True)}

    def firmware_id(self) -> str:
        return str(getattr(self.fw, "firmware_id", "kardan-sim"))


class MavlinkGimbalServer:
    """Serve one simulated gimbal on one MAVLink connection.

    Parameters
    ----------
    device
        A :class:`plant.device.SimulatedGimbal` (or a :class:`DeviceAdapter`) that is being
        advanced by someone (real time); the server runs inside its tick hook.
    conn_str
        pymavlink connection string.  ``udpin:`` answers every peer it has heard from.
    system_id, component_id
        Our MAVLink address (component 154 = MAV_COMP_ID_GIMBAL).
    transport
        Optional ready byte transport (``write(bytes)``, ``read(timeout_s)``, ``close()``)
        instead of ``conn_str``; used by tests.
    """

    #: label of the stdout line ``kardan sim`` prints for each link
    kind = "mavlink"

    @property
    def name(self) -> str:
        return self.conn_str or "(transport)"

    def __init__(self, device, conn_str: str | None = None, *, system_id: int = 1,
                 component_id: int = codec.MAV_COMP_ID_GIMBAL, transport=None) -> None:
        if not (1 <= system_id <= 254) or not (1 <= component_id <= 255) or component_id <= 6:
            raise ValueError(f"bad MAVLink ids {system_id}/{component_id}")
        self.dev = device if isinstance(device, DeviceAdapter) else DeviceAdapter(device)
        self.system_id = system_id
        self.component_id = component_id
        self.conn_str = conn_str
        self._transport = transport if transport is not None else codec.MavTransport(conn_str or "")
        self._tx = codec.new_mavlink(system_id, component_id)
        self._tx_lock = threading.Lock()
        self._parser = codec.MavParser()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._started = False
        # manager state
        self.primary: tuple[int, int] = (0, 0)
        self.secondary: tuple[int, int] = (0, 0)
        self.yaw_in_earth = False            # yaw follow (vehicle frame) until told otherwise
        self.mount_mode = mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING
        self._target_q: codec.Quat | None = None   # last attitude target, in its own yaw frame
        self._target_earth = False
        self._follow_alpha: tuple[float, float, float] | None = None
        self._intervals: dict[int, int | None] = dict(DEFAULT_INTERVALS_TICKS)
        self._next_due: dict[int, int] = {}
        self._param_queue: list[tuple[int, tuple[int, int]]] = []
        self._last_note: dict[tuple[int, int], int] = {}
        self._peers: set[tuple[int, int]] = set()
        self._tick = 0
        # counters, for tests and the CLI
        self.rx_messages = 0
        self.ignored_messages = 0
        self.tx_messages = 0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> MavlinkGimbalServer:
        """Start the reader thread and hook into the device's ticks."""
        if self._started:
            return self
        self._started = True
        self._reader = threading.Thread(target=self._read_loop, name="mavlink-gimbal-rx", daemon=True)
        self._reader.start()
        self.dev.add_tick_hook(self.on_tick)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._started:
            self.dev.remove_tick_hook(self.on_tick)
        if self._reader is not None:
            self._reader.join(timeout=1.0)
        self._transport.close()

    def __enter__(self) -> MavlinkGimbalServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def bad_frames(self) -> int:
        return self._parser.bad_frames

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._transport.read(0.05)
            except LinkError as exc:
                if not self._stop.is_set():
                    log.warning("MAVLink server link failed: %s", exc)
                return
            if data:
                self.feed(data)

    def feed(self, data: bytes) -> None:
        """Bytes received from the link; their messages are handled at the next tick."""
        for msg in self._parser.feed(data):
            if self._inbox.qsize() >= MAX_INBOX:  # device paused or a flood: drop, never grow
                self.ignored_messages += 1
                continue
            self._inbox.put(msg)

    # -- sending ---------------------------------------------------------------------------
    def _send(self, msg) -> None:
        with self._tx_lock:
            buf = msg.pack(self._tx)
            self.tx_messages += 1
        try:
            self._transport.write(bytes(buf))
        except LinkError as exc:  # a GCS going away must not stop the gimbal
            log.debug("MAVLink send failed: %s", exc)

    def _ack(self, command: int, result: int, sender: tuple[int, int]) -> None:
        self._send(self._tx.command_ack_encode(command, result, 0, 0, sender[0], sender[1]))

    def _note(self, text: str, severity: int = mav2.MAV_SEVERITY_WARNING) -> None:
        self._send(self._tx.statustext_encode(severity, text[:50].encode("ascii", "replace")))

    # -- the tick hook (device thread) -------------------------------------------------------
    def on_tick(self, _device=None) -> None:
        """Device tick hook: handle queued messages, then send what is due at this tick."""
        self._tick = self.dev.tick()
        for _ in range(MAX_PER_TICK):  # bounded: a flood cannot stall the control loop
            try:
                msg = self._inbox.get_nowait()
            except queue.Empty:
                break
            try:
                self.handle(msg)
            except Exception:  # one bad message must never kill the device thread
                log.exception("MAVLink message %s failed", msg.get_type())
        try:
            self._follow_update()
            self._streams()
            self._pace_params()
        except Exception:
            log.exception("MAVLink streams failed")

    def _streams(self) -> None:
        t = self._tick
        for msg_id, interval in self._intervals.items():
            if not interval:
                continue
            due = self._next_due.get(msg_id)
            if due is None or t >= due or due - t > interval:  # (re)align after start or changes
                self._send_message(msg_id)
                self._next_due[msg_id] = t + interval
        if t % 100 == 0:
            self._send_status_array()

    def _pace_params(self) -> None:
        for _ in range(min(PARAMS_PER_TICK, len(self._param_queue))):
            index, _who = self._param_queue.pop(0)
            self._send_param(params.PARAMS[index])

    # -- dispatch -----------------------------------------------------------------------------
    def handle(self, msg) -> None:
        """Handle one received message (device thread)."""
        self.rx_messages += 1
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if sender == (self.system_id, self.component_id):
            self.ignored_messages += 1  # our own frames echoed back (serial loops, broadcast)
            return
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if ts is not None and ts not in (0, self.system_id):
            self.ignored_messages += 1
            return
        if tc is not None and tc not in (0, self.component_id):
            self.ignored_messages += 1
            return
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.ignored_messages += 1
            return
        handler(self, msg, sender)

    def _on_command(self, msg, sender: tuple[int, int]) -> None:
        is_int = msg.get_type() == "COMMAND_INT"
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            # COMMAND_INT: p5/p6 are the ints x/y, p7 the float z (pitfall 9)
            p += [float(msg.x), float(msg.y), msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        command = msg.command
        handler = _COMMANDS.get(command)
        if handler is None:
            self._ack(command, UNSUPPORTED, sender)
            return
        try:
            result = handler(self, p, sender, is_int)
        except _Reject as rej:
            if rej.why:
                self._note(f"KDN REJECT {sender[0]}/{sender[1]} {command} {rej.why}")
            self._ack(command, rej.result, sender)
            return
        except CommandRejected as exc:
            self._note(f"KDN REJECT {sender[0]}/{sender[1]} {command} {exc.code}")
            self._ack(command, DENIED if exc.code != "BUSY" else TEMP_REJECTED, sender)
            return
        self._ack(command, ACCEPTED if result is None else result, sender)

    # -- control -----------------------------------------------------------------------------
    def _in_control(self, sender: tuple[int, int]) -> bool:
        # Nobody configured: anyone may steer (MAVProxy, legacy mount commands).  Once a
        # primary is set, only the primary and secondary may (spec 2.2 "Control").
        if self.primary == (0, 0):
            return True
        return sender in (self.primary, self.secondary)

    def _require_control(self, sender: tuple[int, int]) -> None:
        if not self._in_control(sender):
            raise _Reject(DENIED, self._no_control_why())

    def _no_control_why(self) -> str:
        # STATUSTEXT holds 50 characters: "KDN REJECT 255/255 stream " leaves 24 for the reason
        return f"no control: {self.primary[0]}/{self.primary[1]} has"

    def _stream_rejected(self, sender: tuple[int, int], why: str) -> None:
        """A streamed setpoint (no ACK) was refused: say so, rate-limited per sender."""
        last = self._last_note.get(sender)
        if why.startswith("no control") and last is not None and self._tick - last < NOT_IN_CONTROL_NOTE_TICKS:
            return
        self._last_note[sender] = self._tick
        self._note(f"KDN REJECT {sender[0]}/{sender[1]} stream {why}")

    @staticmethod
    def _device_id_ok(value: float, own_compid: int) -> bool:
        if not math.isfinite(value):
            return True  # unset: the only gimbal we have
        return int(round(value)) in (0, GIMBAL_DEVICE_ID, own_compid)

    def _cmd_configure(self, p, sender, _is_int) -> None:
        if not self._device_id_ok(p[6], self.component_id):
            raise _Reject(DENIED, "gimbal device id")
        self.primary = self._resolve_control(p[0], p[1], self.primary, sender)
        self.secondary = self._resolve_control(p[2], p[3], self.secondary, sender)
        # after the ACK: let every GCS see the handover at once
        self._pending_after_ack = lambda: self._send_message(MSG_MANAGER_STATUS)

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
            raise _Reject(DENIED, "bad control id")
        if (out[0] == 0) != (out[1] == 0):
            out = [0, 0] if out[0] == 0 else out  # sysid 0 means nobody whatever the compid
        return (out[0], out[1])

    # -- setpoints ------------------------------------------------------------------------------
    def _vehicle_yaw(self, tlm=None) -> float:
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
            alpha = codec.alpha_yaw_shifted(alpha, -self._vehicle_yaw(tlm))
        return codec.quat_from_alpha(alpha)

    def _apply_attitude(self, q: codec.Quat, earth: bool) -> None:
        """Attitude target (quaternion in the vehicle or earth yaw frame) -> firmware ATT."""
        alpha = codec.alpha_from_quat(q)
        if not earth:
            alpha = codec.alpha_yaw_shifted(alpha, self._vehicle_yaw())
        self.dev.set_setpoint("ATT", alpha)  # CommandRejected(RANGE) propagates
        self._target_q, self._target_earth = q, earth
        self._follow_alpha = None if earth else alpha

    def _apply_rates(self, roll_rate: float, pitch_rate: float, yaw_rate: float) -> None:
        # angular_velocity x/y/z are taken as camera-frame (FRD body) rates, the firmware's
        # RATE mode; at level they equal the Euler rates a GCS means.
        rates = [0.0 if math.isnan(v) else v for v in (yaw_rate, roll_rate, pitch_rate)]
        if not all(math.isfinite(v) for v in rates):
            raise _Reject(DENIED, "rate not finite")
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
                raise _Reject(DENIED, "value not finite")
        earth = self._earth_from_flags(flags)
        self.yaw_in_earth = earth
        if not (math.isnan(pitch_rad) and math.isnan(yaw_rad)):
            if abs(pitch_rad) > math.pi or abs(yaw_rad) > 2 * math.pi:
                raise _Reject(DENIED, "angle out of range")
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

    def _cmd_pitchyaw(self, p, sender, _is_int) -> None:
        if not self._device_id_ok(p[6], self.component_id):
            raise _Reject(DENIED, "gimbal device id")
        self._require_control(sender)
        self._pitchyaw(math.radians(p[0]), math.radians(p[1]), math.radians(p[2]), math.radians(p[3]), p[4])

    def _stream(self, msg, sender: tuple[int, int], apply: Callable[[], None]) -> None:
        """Common frame of streamed setpoints (no ACK): device id, control, refusals."""
        if not self._device_id_ok(getattr(msg, "gimbal_device_id", 0), self.component_id):
            return
        if not self._in_control(sender):
            self._stream_rejected(sender, self._no_control_why())
            return
        try:
            apply()
        except _Reject as rej:
            self._stream_rejected(sender, rej.why)
        except CommandRejected as exc:
            self._stream_rejected(sender, exc.code)

    def _on_set_pitchyaw(self, msg, sender) -> None:
        self._stream(msg, sender, lambda: self._pitchyaw(msg.pitch, msg.yaw, msg.pitch_rate, msg.yaw_rate,
                                                          msg.flags))

    def _on_manual_control(self, msg, sender) -> None:
        self._stream(msg, sender, lambda: self._manual(msg))

    def _manual(self, msg) -> None:
        """GIMBAL_MANAGER_SET_MANUAL_CONTROL: unitless -1..1 (angles: of the joint range, rates: of
        MANUAL_RATE_RAD_S)."""
        vals = [msg.pitch, msg.yaw, msg.pitch_rate, msg.yaw_rate]
        if any(math.isfinite(v) and abs(v) > 1.0 for v in vals) or any(math.isinf(v) for v in vals):
            raise _Reject(DENIED, "manual outside -1..1")
        lim = self.dev.joint_limits_rad()

        def scale(v: float, axis: str) -> float:
            if math.isnan(v):
                return NAN
            lo, hi = lim[axis]
            return v * (hi if v > 0 else -lo)

        self._pitchyaw(scale(msg.pitch, "PITCH"), scale(msg.yaw, "YAW"),
                       msg.pitch_rate * MANUAL_RATE_RAD_S, msg.yaw_rate * MANUAL_RATE_RAD_S, msg.flags)

    def _on_set_attitude(self, msg, sender) -> None:
        self._stream(msg, sender, lambda: self._set_attitude(msg))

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
                raise _Reject(DENIED, "bad quaternion") from exc
            self._apply_attitude(tuple(q), earth)
        elif any(not math.isnan(v) for v in rates):
            self._apply_rates(*rates)
        self.mount_mode = mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING

    def _follow_update(self) -> None:
        """Yaw follow: keep the camera's yaw fixed relative to the moving vehicle."""
        if self._follow_alpha is None or self._target_q is None:
            return
        if self.dev.mode() != "ATT":  # another link (UART) took over, or a stop
            self._follow_alpha = None
            return
        if self._tick % 2:
            return
        alpha = codec.alpha_from_quat(self._target_q)
        alpha = codec.alpha_yaw_shifted(alpha, self._vehicle_yaw())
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
                raise _Reject(DENIED, "angle out of range")
            roll, pitch, yaw = (math.radians(v) for v in vals)
            # legacy mounts: roll/pitch to the horizon, yaw relative to the vehicle
            self._apply_attitude(codec.quat_from_euler321(roll, pitch, yaw), earth=False)
            self.yaw_in_earth = False
            self.mount_mode = mode
        else:
            raise _Reject(DENIED, f"mount mode {mode}")

    def _cmd_mount_control(self, p, sender, _is_int) -> None:
        self._require_control(sender)
        mode = int(p[6]) if math.isfinite(p[6]) else mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING
        self._mount(p[0], p[1], p[2], mode)

    def _cmd_mount_configure(self, p, sender, _is_int) -> None:
        self._require_control(sender)
        mode = int(p[0]) if math.isfinite(p[0]) else -1
        if mode not in (mav2.MAV_MOUNT_MODE_RETRACT, mav2.MAV_MOUNT_MODE_NEUTRAL,
                        mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING):
            raise _Reject(DENIED, f"mount mode {mode}")
        if mode != mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING:
            self._mount(NAN, NAN, NAN, mode)
        self.mount_mode = mode

    def _on_mount_control(self, msg, sender) -> None:
        self._stream(msg, sender, lambda: self._mount(msg.input_a / 100.0, msg.input_b / 100.0,
                                                      msg.input_c / 100.0, mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING))

    def _on_mount_configure(self, msg, sender) -> None:
        self._stream(msg, sender, lambda: self._cmd_mount_configure([msg.mount_mode, 0, 0, 0, 0, 0, 0], sender,
                                                                    False))

    def _cmd_arm_disarm(self, p, sender, _is_int) -> None:
        self._require_control(sender)
        if p[0] == 0:
            self._apply_flags_only(FLAG_RETRACT)
        elif p[0] == 1:
            earth = self.yaw_in_earth
            self._apply_attitude(self._present_q(earth), earth)  # hold where it points now
        else:
            raise _Reject(DENIED, "param1 must be 0 or 1")

    # -- messages on request / streams ------------------------------------------------------------
    def _cmd_request_message(self, p, sender, _is_int) -> None:
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id == MSG_PARAM_VALUE:
            index = int(p[1]) if math.isfinite(p[1]) else -1
            if not 0 <= index < params.PARAM_COUNT:
                raise _Reject(DENIED, "param index")
            self._pending_after_ack = lambda: self._send_param(params.PARAMS[index])
            return
        if msg_id not in _MESSAGE_BUILDERS:
            raise _Reject(DENIED)
        target = sender if (math.isfinite(p[6]) and int(p[6]) == 1) else (0, 0)
        # spec: ACK first, then the message
        self._pending_after_ack = lambda: self._send_message(msg_id, target)

    def _cmd_request_capabilities(self, p, sender, _is_int) -> None:
        self._pending_after_ack = lambda: self._send_message(MSG_AUTOPILOT_VERSION)

    def _cmd_set_interval(self, p, sender, _is_int) -> None:
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in DEFAULT_INTERVALS_TICKS:
            raise _Reject(DENIED)
        us = p[1]
        if not math.isfinite(us) or us < -1:
            raise _Reject(DENIED, "interval")
        if us == -1:
            self._intervals[msg_id] = None
        elif us == 0:
            self._intervals[msg_id] = DEFAULT_INTERVALS_TICKS[msg_id]
        else:
            self._intervals[msg_id] = max(1, int(round(us / codec.TICK_US)))
        self._next_due.pop(msg_id, None)

    def _cmd_get_interval(self, p, sender, _is_int) -> None:
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in DEFAULT_INTERVALS_TICKS:
            raise _Reject(DENIED)
        ticks = self._intervals.get(msg_id)
        us = -1 if not ticks else ticks * codec.TICK_US
        self._pending_after_ack = lambda: self._send(self._tx.message_interval_encode(msg_id, us))

    def _cmd_storage(self, p, sender, _is_int) -> None:
        action = int(p[0]) if math.isfinite(p[0]) else -1
        if action == 1:
            self.dev.save()
        elif action in (0, 2):
            self.dev.load() if action == 0 else self.dev.defaults()
            self._queue_all_params(sender)  # values changed: tell every GCS
        else:
            raise _Reject(DENIED, "storage action")

    def _cmd_calibrate(self, p, sender, _is_int):
        # only the gyro (param1 = 1) can be calibrated; the final ACK comes when it is done
        vals = [0.0 if not math.isfinite(v) else v for v in p]
        if vals[0] != 1 or any(vals[1:]):
            raise _Reject(DENIED, "gyro only (param1=1)")
        self._require_control(sender)
        self.dev.calibrate(lambda: self._ack(CMD_CALIBRATION, ACCEPTED, sender))
        return mav2.MAV_RESULT_IN_PROGRESS

    _pending_after_ack: Callable[[], None] | None = None

    def _send_message(self, msg_id: int, target: tuple[int, int] = (0, 0)) -> None:
        _MESSAGE_BUILDERS[msg_id](self, target)

    def _msg_heartbeat(self, _target) -> None:
        state = mav2.MAV_STATE_ACTIVE if self.dev.mode() != "IDLE" else mav2.MAV_STATE_STANDBY
        self._send(self._tx.heartbeat_encode(mav2.MAV_TYPE_GIMBAL, mav2.MAV_AUTOPILOT_INVALID, 0, 0, state))

    def _attitude_out(self):
        """(q in the frame in force, vehicle yaw, telemetry) for the status messages."""
        tlm = self.dev.telemetry()
        vyaw = self._vehicle_yaw(tlm)
        alpha = tlm.attitude_rad if self.yaw_in_earth else codec.alpha_yaw_shifted(tlm.attitude_rad, -vyaw)
        return codec.quat_from_alpha(alpha), vyaw, tlm

    def _device_flags(self) -> int:
        flags = FLAG_ROLL_LOCK | FLAG_PITCH_LOCK | FLAG_ACCEPTS_YAW_IN_EARTH_FRAME
        flags |= (FLAG_YAW_IN_EARTH_FRAME | FLAG_YAW_LOCK) if self.yaw_in_earth else FLAG_YAW_IN_VEHICLE_FRAME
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

    def _msg_device_attitude(self, target) -> None:
        q, vyaw, tlm = self._attitude_out()
        gyro_yaw, gyro_roll, gyro_pitch = tlm.gyro_rad_s
        self._send(self._tx.gimbal_device_attitude_status_encode(
            target[0], target[1], (self._tick * 10) & 0xFFFFFFFF, self._device_flags(), list(q),
            gyro_roll, gyro_pitch, gyro_yaw, self._failure_flags(tlm), vyaw, NAN, GIMBAL_DEVICE_ID))

    def _msg_manager_status(self, _target) -> None:
        self._send(self._tx.gimbal_manager_status_encode(
            (self._tick * 10) & 0xFFFFFFFF, self._device_flags(), GIMBAL_DEVICE_ID,
            self.primary[0], self.primary[1], self.secondary[0], self.secondary[1]))

    def _limits(self) -> tuple[float, ...]:
        lim = self.dev.joint_limits_rad()
        return (*lim["ROLL"], *lim["PITCH"], *lim["YAW"])

    def _msg_manager_info(self, _target) -> None:
        self._send(self._tx.gimbal_manager_information_encode(
            (self._tick * 10) & 0xFFFFFFFF, MANAGER_CAP_FLAGS, GIMBAL_DEVICE_ID, *self._limits()))

    def _msg_device_info(self, _target) -> None:
        fw = self.dev.firmware_id()
        self._send(self._tx.gimbal_device_information_encode(
            (self._tick * 10) & 0xFFFFFFFF, b"Kardan", b"Kardan simulated gimbal",
            fw.encode("ascii", "replace")[:32], FIRMWARE_VERSION, 1, 0,
            MANAGER_CAP_FLAGS & 0xFFFF, 0, *self._limits(), GIMBAL_DEVICE_ID, MANAGER_CAP_FLAGS))

    def _msg_autopilot_version(self, _target) -> None:
        self._send(self._tx.autopilot_version_encode(
            CAPABILITY_BITS, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0))

    def _msg_mount_status(self, target) -> None:
        # legacy mounts report yaw relative to the vehicle, whatever the v2 yaw frame
        tlm = self.dev.telemetry()
        q = codec.quat_from_alpha(codec.alpha_yaw_shifted(tlm.attitude_rad, -self._vehicle_yaw(tlm)))
        roll, pitch, yaw = codec.euler321_from_quat(q)
        mode = mav2.MAV_MOUNT_MODE_RETRACT if self.dev.mode() == "IDLE" else self.mount_mode
        cdeg = [int(round(math.degrees(v) * 100)) for v in (pitch, roll, yaw)]
        self._send(self._tx.mount_status_encode(target[0], target[1], *cdeg, mode))

    def _msg_mount_orientation(self, _target) -> None:
        tlm = self.dev.telemetry()
        vyaw = self._vehicle_yaw(tlm)
        roll, pitch, yaw_abs = codec.euler321_from_quat(codec.quat_from_alpha(tlm.attitude_rad))
        self._send(self._tx.mount_orientation_encode(
            (self._tick * 10) & 0xFFFFFFFF, math.degrees(roll), math.degrees(pitch),
            math.degrees(codec.wrap_pi(yaw_abs - vyaw)), math.degrees(yaw_abs)))

    def _msg_telemetry_array(self, _target) -> None:
        tlm = self.dev.telemetry()
        ref = self.dev.reference()
        data = [*tlm.theta_rad, *tlm.omega_rad_s, *tlm.gyro_rad_s, *tlm.attitude_rad, *tlm.motor_permille,
                *ref.theta_ref_rad, *ref.omega_ref_rad_s]
        self._send(self._tx.debug_float_array_encode(
            int(tlm.tick) * codec.TICK_US, codec.TLM_ARRAY_NAME.encode(), codec.TLM_ARRAY_ID,
            data + [0.0] * (58 - len(data))))

    def _send_status_array(self) -> None:
        st = self.dev.status()
        mode_index = MODES.index(st.mode) if st.mode in MODES else -1
        data = [float(mode_index), 1.0 if st.motors_on else 0.0, float(st.vbat_v),
                float(st.rx_bad), float(st.tx_drop)]
        self._send(self._tx.debug_float_array_encode(
            int(st.tick) * codec.TICK_US, codec.STATUS_ARRAY_NAME.encode(), codec.STATUS_ARRAY_ID,
            data + [0.0] * (58 - len(data))))

    # -- parameters -----------------------------------------------------------------------------
    def _param_value(self, spec: params.ParamSpec) -> float:
        return params.term_value(self.dev.get_gain(spec.key), spec.term)

    def _send_param(self, spec: params.ParamSpec) -> None:
        self._send(self._tx.param_value_encode(
            spec.name.encode("ascii"), codec.f32(self._param_value(spec)), params.MAV_PARAM_TYPE_REAL32,
            params.PARAM_COUNT, spec.index))

    def _queue_all_params(self, who: tuple[int, int]) -> None:
        queued = {i for i, _ in self._param_queue}
        self._param_queue += [(p.index, who) for p in params.PARAMS if p.index not in queued]

    def _on_param_request_list(self, msg, sender) -> None:
        self._queue_all_params(sender)

    def _on_param_request_read(self, msg, sender) -> None:
        if msg.param_index >= 0:
            if msg.param_index >= params.PARAM_COUNT:
                return
            spec = params.PARAMS[msg.param_index]
        else:
            spec = params.lookup(codec.param_id_str(msg.param_id))
            if spec is None:
                return  # unknown name: no answer, as autopilots do
        self._send_param(spec)

    def _on_param_set(self, msg, sender) -> None:
        spec = params.lookup(codec.param_id_str(msg.param_id))
        if spec is None:
            return
        # float32 on the wire: 0.08 arrives as 0.0799999982; keep what the sender typed
        value = codec.decimal_f32(float(msg.param_value))
        try:
            spec.check(value)
            gain = self.dev.get_gain(spec.key)
            self.dev.set_gain(spec.key, params.with_term(gain, spec.term, value))
        except (ValueError, CommandRejected) as exc:
            # spec: answer with the (unchanged) current value; say why for humans
            self._note(f"KDN REJECT {sender[0]}/{sender[1]} {spec.name} {getattr(exc, 'code', 'RANGE')}")
        self._send_param(spec)


def _on_command_entry(server: MavlinkGimbalServer, msg, sender) -> None:
    server._pending_after_ack = None
    server._on_command(msg, sender)
    after, server._pending_after_ack = server._pending_after_ack, None
    if after is not None:
        after()


def _on_heartbeat(server: MavlinkGimbalServer, msg, sender) -> None:
    # Peers are remembered by the transport (udpin answers everyone it heard).  Answer a
    # new one at once: a udpin gimbal's earlier heartbeats never reached it.
    if sender not in server._peers:
        server._peers.add(sender)
        server._send_message(MSG_HEARTBEAT)


_HANDLERS: dict[str, Callable] = {
    "HEARTBEAT": _on_heartbeat,
    "COMMAND_LONG": _on_command_entry,
    "COMMAND_INT": _on_command_entry,
    "GIMBAL_MANAGER_SET_ATTITUDE": MavlinkGimbalServer._on_set_attitude,
    "GIMBAL_MANAGER_SET_PITCHYAW": MavlinkGimbalServer._on_set_pitchyaw,
    "GIMBAL_MANAGER_SET_MANUAL_CONTROL": MavlinkGimbalServer._on_manual_control,
    "MOUNT_CONTROL": MavlinkGimbalServer._on_mount_control,
    "MOUNT_CONFIGURE": MavlinkGimbalServer._on_mount_configure,
    "PARAM_REQUEST_LIST": MavlinkGimbalServer._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkGimbalServer._on_param_request_read,
    "PARAM_SET": MavlinkGimbalServer._on_param_set,
}

_COMMANDS: dict[int, Callable] = {
    CMD_CONFIGURE: MavlinkGimbalServer._cmd_configure,
    CMD_PITCHYAW: MavlinkGimbalServer._cmd_pitchyaw,
    CMD_REQUEST_MESSAGE: MavlinkGimbalServer._cmd_request_message,
    CMD_REQUEST_CAPABILITIES: MavlinkGimbalServer._cmd_request_capabilities,
    CMD_SET_INTERVAL: MavlinkGimbalServer._cmd_set_interval,
    CMD_GET_INTERVAL: MavlinkGimbalServer._cmd_get_interval,
    CMD_MOUNT_CONTROL: MavlinkGimbalServer._cmd_mount_control,
    CMD_MOUNT_CONFIGURE: MavlinkGimbalServer._cmd_mount_configure,
    CMD_STORAGE: MavlinkGimbalServer._cmd_storage,
    CMD_ARM_DISARM: MavlinkGimbalServer._cmd_arm_disarm,
    CMD_CALIBRATION: MavlinkGimbalServer._cmd_calibrate,
}

_MESSAGE_BUILDERS: dict[int, Callable] = {
    MSG_HEARTBEAT: MavlinkGimbalServer._msg_heartbeat,
    MSG_AUTOPILOT_VERSION: MavlinkGimbalServer._msg_autopilot_version,
    MSG_MOUNT_STATUS: MavlinkGimbalServer._msg_mount_status,
    MSG_MOUNT_ORIENTATION: MavlinkGimbalServer._msg_mount_orientation,
    MSG_MANAGER_INFO: MavlinkGimbalServer._msg_manager_info,
    MSG_MANAGER_STATUS: MavlinkGimbalServer._msg_manager_status,
    MSG_DEVICE_INFO: MavlinkGimbalServer._msg_device_info,
    MSG_DEVICE_ATT_STATUS: MavlinkGimbalServer._msg_device_attitude,
    MSG_DEBUG_FLOAT_ARRAY: MavlinkGimbalServer._msg_telemetry_array,
}


def serve(device, conn_str: str, *, system_id: int = 1, component_id: int = codec.MAV_COMP_ID_GIMBAL
          ) -> MavlinkGimbalServer:
    """Start a server for ``device`` on ``conn_str`` (the one call ``kardan sim --mavlink`` needs).

    Raises
    ------
    LinkError
        The connection string cannot be opened (port in use, no such device).
    """
    return MavlinkGimbalServer(device, conn_str, system_id=system_id, component_id=component_id).start()


def main(argv: list[str] | None = None) -> int:
    """``python -m plant.mavlink_device CONN``: a simulated gimbal in real time on one MAVLink link."""
    import argparse
    import signal
    import sys
    import time

    ap = argparse.ArgumentParser(prog="python -m plant.mavlink_device", description=main.__doc__)
    ap.add_argument("conn", help="pymavlink connection string, e.g. udpin:127.0.0.1:14560 or udpout:127.0.0.1:14550")
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--component-id", type=int, default=codec.MAV_COMP_ID_GIMBAL)
    ap.add_argument("--speed", type=float, default=1.0, help="device seconds per wall-clock second")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from plant.device import SimulatedGimbal
    from plant.realtime import RealtimeRunner

    try:
        device = SimulatedGimbal(seed=args.seed)
        server = serve(device, args.conn, system_id=args.system_id, component_id=args.component_id)
        runner = RealtimeRunner(device, speed=args.speed).start()
    except (LinkError, OSError, ValueError) as exc:
        print(f"mavlink_device: error: {exc}", file=sys.stderr)
        return 2
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print(f"MAVLink gimbal {args.system_id}/{args.component_id} on {args.conn}", flush=True)
    try:
        while not stop and runner.running:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    runner.stop()
    server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
