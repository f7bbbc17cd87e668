"""MAVLink ids, default stream intervals and limits of the simulated gimbal's server."""

from __future__ import annotations

from protocol.mavlink.codec import mav2
from protocol.types import TICK_HZ

# pymavlink 2.4.50 lacks MAV_RESULT_NOT_IN_CONTROL, so a sender that is not in control gets
# DENIED plus a STATUSTEXT saying why.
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
#: longest interval SET_MESSAGE_INTERVAL takes: what MESSAGE_INTERVAL's int32 can report
MAX_INTERVAL_US = 2**31 - 1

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
MAX_PER_TICK = 200                              # messages handled in one tick at most (20 k/s)
MAX_INBOX = 5000                                # messages queued for the next ticks at most
FOLLOW_UPDATE_RAD = 2e-4                        # re-issue a yaw-follow ATT setpoint past this change
PEER_TIMEOUT_S = 5.0                            # a UDP peer silent this long (device time) is forgotten
PEER_TIMEOUT_TICKS = round(PEER_TIMEOUT_S * TICK_HZ)
MAX_PEERS = 64                                  # UDP peers remembered at once; more are not heard


class Reject(Exception):
    """A command that is answered with a non-ACCEPTED result."""

    def __init__(self, result: int, why: str = "") -> None:
        super().__init__(why)
        self.result = result
        self.why = why
