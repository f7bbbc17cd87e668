"""The MAVLink gimbal server against the real simulated gimbal, advanced tick by tick.

No sockets and no wall clock here: messages are fed straight into the server and the
device is advanced by hand, so every count below is exact.
"""

from __future__ import annotations

import math
import random

import pytest

from protocol.mavlink import codec, params
from protocol.mavlink.codec import NAN, mav2
from protocol.types import Gain, GainKey

GIMBAL = (1, 154)


def _of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def _acks(msgs, command=None):
    return [m for m in _of(msgs, "COMMAND_ACK") if command is None or m.command == command]


def _cmd(ls, command, *p, peer=None, ticks=1, target=GIMBAL):
    mav = peer or ls.peer()
    pv = list(p) + [0.0] * (7 - len(p))
    return ls.send(mav.command_long_encode(target[0], target[1], command, 0, *pv), peer=mav, ticks=ticks)


def _settle_attitude(ls, ticks=200):
    ls.run(ticks)
    return ls.device.firmware.attitude_rad


def test_streams_and_rates(lockstep):
    msgs = lockstep.run(100)
    hb = _of(msgs, "HEARTBEAT")
    assert len(hb) == 1
    assert (hb[0].type, hb[0].autopilot) == (mav2.MAV_TYPE_GIMBAL, mav2.MAV_AUTOPILOT_INVALID)
    assert (hb[0].get_srcSystem(), hb[0].get_srcComponent()) == GIMBAL
    att = _of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")
    assert len(att) == 10
    assert all(m.flags & codec.FLAG_YAW_IN_VEHICLE_FRAME and m.gimbal_device_id == 1 for m in att)
    assert len(_of(msgs, "GIMBAL_MANAGER_STATUS")) == 5
    arrays = _of(msgs, "DEBUG_FLOAT_ARRAY")
    tlm = [m for m in arrays if m.array_id == codec.TLM_ARRAY_ID]
    sts = [m for m in arrays if m.array_id == codec.STATUS_ARRAY_ID]
    assert len(tlm) == 50 and len(sts) == 1
    ticks = [m.time_usec // codec.TICK_US for m in tlm]
    assert all(b - a == 2 for a, b in zip(ticks, ticks[1:], strict=False))
    # time_boot_ms is device time
    now_ms = lockstep.device.firmware.tick_count * 10
    stamps = [m.time_boot_ms for m in att]
    assert all(b - a == 100 for a, b in zip(stamps, stamps[1:], strict=False))
    assert now_ms - 100 < stamps[-1] <= now_ms
    # the array carries the firmware's joint angles
    fw = lockstep.device.firmware
    assert tlm[-1].data[0:3] == pytest.approx(list(fw.joint_angles_rad), abs=1e-6)


@pytest.mark.parametrize("msg_id,kind", [(280, "GIMBAL_MANAGER_INFORMATION"), (283, "GIMBAL_DEVICE_INFORMATION"),
                                         (148, "AUTOPILOT_VERSION"), (158, "MOUNT_STATUS")])
def test_request_message_acks_then_sends(lockstep, msg_id, kind):
    msgs = _cmd(lockstep, mav2.MAV_CMD_REQUEST_MESSAGE, msg_id)
    kinds = [m.get_type() for m in msgs]
    assert kind in kinds and "COMMAND_ACK" in kinds
    assert kinds.index("COMMAND_ACK") < kinds.index(kind)
    ack = _acks(msgs)[0]
    assert (ack.result, ack.target_system, ack.target_component) == (mav2.MAV_RESULT_ACCEPTED, 245, 190)
    if msg_id == 280:
        info = _of(msgs, kind)[0]
        assert info.gimbal_device_id == 1
        assert info.pitch_min == pytest.approx(-1.6) and info.pitch_max == pytest.approx(1.0)
    if msg_id == 148:
        assert _of(msgs, kind)[0].capabilities & 262144  # implements a gimbal manager


def test_request_unknown_message_denied_and_unknown_command_unsupported(lockstep):
    assert _acks(_cmd(lockstep, mav2.MAV_CMD_REQUEST_MESSAGE, 9999))[0].result == mav2.MAV_RESULT_DENIED
    ack = _acks(_cmd(lockstep, 31000, 1, 2, 3))[0]
    assert (ack.command, ack.result) == (31000, mav2.MAV_RESULT_UNSUPPORTED)


def test_broadcast_target_is_accepted(lockstep):
    msgs = _cmd(lockstep, mav2.MAV_CMD_REQUEST_MESSAGE, 283, target=(0, 0))
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("target", [(1, 1), (2, 154), (7, 0)])
def test_commands_for_others_are_ignored(lockstep, target):
    before = lockstep.device.firmware.mode
    msgs = _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 20, NAN, NAN, 0, 0, 0, target=target)
    assert _acks(msgs) == []
    assert lockstep.device.firmware.mode == before


def test_configure_semantics(lockstep):
    a, b = lockstep.peer(245, 190), lockstep.peer(255, 190)
    srv = lockstep.server
    C = mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
    msgs = _cmd(lockstep, C, -2, -2, -1, -1, peer=a)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_ACCEPTED
    status = _of(msgs, "GIMBAL_MANAGER_STATUS")[-1]
    assert (status.primary_control_sysid, status.primary_control_compid) == (245, 190)
    _cmd(lockstep, C, -3, -3, -1, -1, peer=b)      # b is not in control: no effect
    assert srv.primary == (245, 190)
    _cmd(lockstep, C, -2, -2, -1, -1, peer=b)      # handover
    assert srv.primary == (255, 190)
    _cmd(lockstep, C, -1, -1, 245, 190, peer=b)    # explicit secondary
    assert (srv.primary, srv.secondary) == ((255, 190), (245, 190))
    _cmd(lockstep, C, -3, -3, -1, -1, peer=b)      # release
    assert srv.primary == (0, 0) and srv.secondary == (245, 190)
    _cmd(lockstep, C, 0, 0, 0, 0, peer=a)
    assert (srv.primary, srv.secondary) == ((0, 0), (0, 0))
    assert _acks(_cmd(lockstep, C, 300, 1, -1, -1, peer=a))[0].result == mav2.MAV_RESULT_DENIED


def _euler_deg_of_status(ls):
    msgs = _cmd(ls, mav2.MAV_CMD_REQUEST_MESSAGE, 285)
    st = _of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1]
    return [math.degrees(v) for v in codec.euler321_from_quat(st.q)], st


@pytest.mark.parametrize("as_int", [False, True])
def test_pitchyaw_command_long_and_int_reach_target(lockstep, as_int):
    mav = lockstep.peer()
    if as_int:
        # COMMAND_INT: flags in x, gimbal device id in z (pitfall 9)
        msg = mav.command_int_encode(1, 154, 0, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0, 0,
                                     -30, 20, NAN, NAN, codec.FLAG_YAW_IN_VEHICLE_FRAME, 0, 1.0)
        msgs = lockstep.send(msg)
    else:
        msgs = _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 20, NAN, NAN,
                    codec.FLAG_YAW_IN_VEHICLE_FRAME, 0, 1)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_ACCEPTED
    assert lockstep.device.firmware.mode == "ATT"
    lockstep.run(200)
    (roll, pitch, yaw), st = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-30, abs=1.5) and yaw == pytest.approx(20, abs=1.5) and abs(roll) < 1.5
    assert st.flags & codec.FLAG_YAW_IN_VEHICLE_FRAME


def test_pitchyaw_nan_keeps_the_other_angle(lockstep):
    P = mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
    _cmd(lockstep, P, -20, 10, NAN, NAN, 0)
    _cmd(lockstep, P, NAN, -15, NAN, NAN, 0)  # only yaw changes
    lockstep.run(200)
    (_roll, pitch, yaw), _ = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-20, abs=1.5) and yaw == pytest.approx(-15, abs=1.5)


def test_unreachable_attitude_is_denied_and_changes_nothing(lockstep):
    P = mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
    _cmd(lockstep, P, -10, 0, NAN, NAN, 0)
    msgs = _cmd(lockstep, P, 80, 0, NAN, NAN, 0)  # pitch joint max is 1.0 rad = 57 deg
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_DENIED
    assert any("RANGE" in codec.param_id_str(m.text) or "RANGE" in str(m.text) for m in _of(msgs, "STATUSTEXT"))
    lockstep.run(200)
    (_r, pitch, _y), _ = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-10, abs=1.5)


def test_set_attitude_quaternion_and_rates(lockstep):
    mav = lockstep.peer()
    q = codec.quat_from_euler321(0.0, math.radians(-25), math.radians(-10))
    flags = codec.FLAG_YAW_IN_EARTH_FRAME | codec.FLAG_YAW_LOCK
    msgs = lockstep.send(mav.gimbal_manager_set_attitude_encode(1, 154, flags, 0, list(q), NAN, NAN, NAN))
    assert _acks(msgs) == []  # streamed: no ACK
    lockstep.run(200)
    yaw, roll, pitch = lockstep.device.firmware.attitude_rad
    assert math.degrees(pitch) == pytest.approx(-25, abs=1.5) and math.degrees(yaw) == pytest.approx(-10, abs=1.5)
    (_r, _p, _y), st = _euler_deg_of_status(lockstep)
    assert st.flags & codec.FLAG_YAW_IN_EARTH_FRAME and st.flags & codec.FLAG_YAW_LOCK
    # rates only (q NaN): RATE mode, yaw turns right
    yaw0 = lockstep.device.firmware.attitude_rad[0]
    for _ in range(5):  # a stream, as a GCS sends it
        lockstep.send(mav.gimbal_manager_set_attitude_encode(1, 154, 0, 0, [NAN] * 4, NAN, NAN, 0.4), ticks=10)
    assert lockstep.device.firmware.mode == "RATE"
    assert lockstep.device.firmware.attitude_rad[0] - yaw0 > 0.08


def test_set_pitchyaw_stream(lockstep):
    mav = lockstep.peer()
    lockstep.send(mav.gimbal_manager_set_pitchyaw_encode(1, 154, 0, 1, math.radians(-15), math.radians(5), NAN, NAN))
    lockstep.run(200)
    (_r, pitch, yaw), _ = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-15, abs=1.5) and yaw == pytest.approx(5, abs=1.5)


def test_retract_stops_and_neutral_levels(lockstep):
    P = mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
    _cmd(lockstep, P, -20, 10, NAN, NAN, 0)
    _cmd(lockstep, P, NAN, NAN, NAN, NAN, codec.FLAG_RETRACT)
    assert lockstep.device.firmware.mode == "IDLE"
    _euler, st = _euler_deg_of_status(lockstep)
    assert st.flags & codec.FLAG_RETRACT
    _cmd(lockstep, P, NAN, NAN, NAN, NAN, codec.FLAG_NEUTRAL)
    assert lockstep.device.firmware.mode == "ATT"
    lockstep.run(200)
    (roll, pitch, yaw), _ = _euler_deg_of_status(lockstep)
    assert max(abs(roll), abs(pitch), abs(yaw)) < 1.5


def test_only_the_controller_steers(lockstep):
    a, b = lockstep.peer(245, 190), lockstep.peer(246, 190)
    _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, peer=a)
    _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -10, 0, NAN, NAN, 0, peer=a)
    msgs = _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -40, 0, NAN, NAN, 0, peer=b)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_DENIED
    texts = [str(m.text) for m in _of(msgs, "STATUSTEXT")]
    assert any("246/190" in t and "no control: 245/190 has" in t for t in texts)
    q = codec.quat_from_euler321(0, math.radians(-40), 0)
    lockstep.send(b.gimbal_manager_set_attitude_encode(1, 154, 0, 0, list(q), NAN, NAN, NAN), peer=b)
    lockstep.run(200)
    (_r, pitch, _y), _ = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-10, abs=1.5)


def test_legacy_mount_control_and_status(lockstep):
    msgs = _cmd(lockstep, mav2.MAV_CMD_DO_MOUNT_CONTROL, -20, 0, 15, 0, 0, 0,
                mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_ACCEPTED
    msgs = lockstep.run(200)
    st = _of(msgs, "MOUNT_STATUS")[-1]
    assert st.pointing_a == pytest.approx(-2000, abs=150) and st.pointing_c == pytest.approx(1500, abs=150)
    assert st.mount_mode == mav2.MAV_MOUNT_MODE_MAVLINK_TARGETING
    msgs = _cmd(lockstep, mav2.MAV_CMD_DO_MOUNT_CONTROL, 0, 0, 0, 0, 0, 0, mav2.MAV_MOUNT_MODE_GPS_POINT)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_DENIED


# -- parameters ------------------------------------------------------------------------------

def test_param_list_is_complete_and_paced(lockstep):
    mav = lockstep.peer()
    first = lockstep.send(mav.param_request_list_encode(1, 154))
    assert 0 < len(_of(first, "PARAM_VALUE")) <= 2
    rest = lockstep.run(30)
    values = _of(first + rest, "PARAM_VALUE")
    assert sorted(v.param_index for v in values) == list(range(params.PARAM_COUNT))
    assert all(v.param_count == params.PARAM_COUNT and v.param_type == 9 for v in values)
    fw = lockstep.device.firmware
    for v in values:
        spec = params.PARAMS[v.param_index]
        assert codec.param_id_str(v.param_id) == spec.name
        assert v.param_value == pytest.approx(params.term_value(fw.get_gain(spec.key), spec.term), rel=1e-6)


def test_param_read_by_name_and_index(lockstep):
    mav = lockstep.peer()
    by_name = _of(lockstep.send(mav.param_request_read_encode(1, 154, b"VEL_ROL_N_K", -1)), "PARAM_VALUE")
    assert [codec.param_id_str(m.param_id) for m in by_name] == ["VEL_ROL_N_K"]
    by_index = _of(lockstep.send(mav.param_request_read_encode(1, 154, b"", 5)), "PARAM_VALUE")
    assert [m.param_index for m in by_index] == [5]
    assert _of(lockstep.send(mav.param_request_read_encode(1, 154, b"NO_SUCH", -1)), "PARAM_VALUE") == []


def test_param_set_and_rejected_set(lockstep):
    mav = lockstep.peer()
    fw = lockstep.device.firmware
    key = GainKey("POS", "PITCH", "P")
    msgs = lockstep.send(mav.param_set_encode(1, 154, b"POS_PIT_P_K", 35.25, 9))
    assert [m.param_value for m in _of(msgs, "PARAM_VALUE")] == [35.25]
    assert fw.get_gain(key).K == 35.25
    # float32 on the wire must not leave 0.0799999982 in the firmware
    lockstep.send(mav.param_set_encode(1, 154, b"POS_PIT_P_TI", 0.08, 9))
    assert fw.get_gain(key).Ti_s == 0.08
    before = fw.get_gain(key)
    for bad in (2000.0, -1.0, float("nan"), float("inf")):
        msgs = lockstep.send(mav.param_set_encode(1, 154, b"POS_PIT_P_K", bad, 9))
        assert [m.param_value for m in _of(msgs, "PARAM_VALUE")] == [35.25]
        assert fw.get_gain(key) == before
    assert _of(lockstep.send(mav.param_set_encode(1, 154, b"NO_SUCH", 1.0, 9)), "PARAM_VALUE") == []
    # addressed to another component: ignored
    assert _of(lockstep.send(mav.param_set_encode(1, 1, b"POS_PIT_P_K", 1.0, 9)), "PARAM_VALUE") == []
    assert fw.get_gain(key) == before


def test_storage_save_load_defaults(lockstep):
    mav = lockstep.peer()
    fw = lockstep.device.firmware
    key = GainKey("VEL", "YAW", "P")
    factory = fw.get_gain(key)
    lockstep.send(mav.param_set_encode(1, 154, b"VEL_YAW_P_K", 2.5, 9))
    assert _acks(_cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_STORAGE, 1))[0].result == mav2.MAV_RESULT_ACCEPTED
    lockstep.send(mav.param_set_encode(1, 154, b"VEL_YAW_P_K", 3.5, 9))
    _cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_STORAGE, 0)
    assert fw.get_gain(key).K == 2.5
    msgs = _cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_STORAGE, 2, ticks=30)
    assert fw.get_gain(key) == factory
    # the new values are broadcast
    assert any(codec.param_id_str(m.param_id) == "VEL_YAW_P_K" and m.param_value == pytest.approx(factory.K)
               for m in _of(msgs, "PARAM_VALUE"))
    assert _acks(_cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_STORAGE, 7))[0].result == mav2.MAV_RESULT_DENIED


def test_message_interval(lockstep):
    I = mav2.MAV_CMD_SET_MESSAGE_INTERVAL

    def tlm_count(msgs):
        return len([m for m in _of(msgs, "DEBUG_FLOAT_ARRAY") if m.array_id == codec.TLM_ARRAY_ID])

    assert _acks(_cmd(lockstep, I, 350, 100_000))[0].result == mav2.MAV_RESULT_ACCEPTED
    assert tlm_count(lockstep.run(100)) == 10
    _cmd(lockstep, I, 350, -1)
    assert tlm_count(lockstep.run(100)) == 0
    _cmd(lockstep, I, 350, 0)
    assert tlm_count(lockstep.run(100)) == 50
    _cmd(lockstep, I, 285, 20_000)
    assert len(_of(lockstep.run(100), "GIMBAL_DEVICE_ATTITUDE_STATUS")) == 50
    assert _acks(_cmd(lockstep, I, 77, 1000))[0].result == mav2.MAV_RESULT_DENIED


def test_gyro_calibration_acks_twice(lockstep):
    _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, NAN, NAN, NAN, NAN, codec.FLAG_RETRACT)
    first = _acks(_cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_CALIBRATION, 1))
    assert [a.result for a in first] == [mav2.MAV_RESULT_IN_PROGRESS]
    later = _acks(lockstep.run(150), mav2.MAV_CMD_PREFLIGHT_CALIBRATION)
    assert [a.result for a in later] == [mav2.MAV_RESULT_ACCEPTED]
    assert _acks(_cmd(lockstep, mav2.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 1))[0].result == mav2.MAV_RESULT_DENIED


def test_yaw_follow_and_yaw_lock_with_a_turning_vehicle(lockstep):
    """Follow keeps the yaw joint still while the base turns; lock keeps the camera's heading."""
    P = mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
    dev = lockstep.device

    def turn_base():
        dev.set_base_motion("YAW", 0.4, 0.5)
        best = (0.0, 0.0, 0.0)
        for _ in range(40):  # sample one second; keep the moment the base is turned furthest
            lockstep.run(5)
            base_yaw = dev.sim.base_attitude_rad()[0]
            if abs(base_yaw) > abs(best[0]):
                best = (base_yaw, dev.firmware.joint_angles_rad[0], dev.firmware.attitude_rad[0])
        dev.set_base_motion("YAW", 0.0, 0.0)
        lockstep.run(300)
        return best

    _cmd(lockstep, P, -10, 0, NAN, NAN, codec.FLAG_YAW_IN_VEHICLE_FRAME, ticks=100)
    base, theta_yaw, _heading = turn_base()
    assert abs(base) > 0.15
    assert abs(theta_yaw) < 0.25 * abs(base)           # follow: the joint stays put
    _cmd(lockstep, P, -10, 0, NAN, NAN, codec.FLAG_YAW_IN_EARTH_FRAME, ticks=100)
    heading0 = dev.firmware.attitude_rad[0]
    base, theta_yaw, heading = turn_base()
    assert abs(base) > 0.15
    assert theta_yaw == pytest.approx(-base, abs=0.25 * abs(base))   # lock: the joint turns against it
    assert abs(codec.wrap_pi(heading - heading0)) < 0.25 * abs(base)


def test_garbage_and_foreign_traffic_change_nothing(lockstep):
    fw = lockstep.device.firmware
    _cmd(lockstep, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -10, 5, NAN, NAN, 0, ticks=150)
    gains = fw.all_gains()
    mode = fw.mode
    rng = random.Random(3)
    stranger = lockstep.peer(42, 1)
    bad_before = lockstep.server.bad_frames
    for _ in range(200):
        lockstep.server.feed(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 120))))
    frames = [
        stranger.command_long_encode(42, 154, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0, 40, 40, 0, 0, 0, 0, 0),
        stranger.command_long_encode(1, 1, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0, 40, 40, 0, 0, 0, 0, 0),
        stranger.param_set_encode(1, 155, b"POS_PIT_P_K", 1.0, 9),
        stranger.gimbal_manager_set_attitude_encode(1, 154, 0, 5, [1, 0, 0, 0], NAN, NAN, NAN),  # other device
        stranger.gimbal_manager_set_pitchyaw_encode(3, 154, 0, 0, 0.5, 0.5, NAN, NAN),
        stranger.heartbeat_encode(2, 3, 0, 0, 4),
    ]
    for f in frames:
        lockstep.server.feed(bytes(f.pack(stranger)))
    corrupt = bytearray(frames[0].pack(stranger))
    corrupt[-3] ^= 0x55
    lockstep.server.feed(bytes(corrupt))
    lockstep.server.feed(bytes(300))  # flush any half junk frame
    msgs = lockstep.run(150)
    assert _acks(msgs) == []
    assert fw.all_gains() == gains and fw.mode == mode
    (_r, pitch, yaw), _ = _euler_deg_of_status(lockstep)
    assert pitch == pytest.approx(-10, abs=1.5) and yaw == pytest.approx(5, abs=1.5)
    assert lockstep.server.bad_frames > bad_before
    # and it still answers
    assert _acks(_cmd(lockstep, mav2.MAV_CMD_REQUEST_MESSAGE, 283))[0].result == mav2.MAV_RESULT_ACCEPTED


def test_gain_units_round_trip_through_float32():
    # the helper the server relies on
    for v in (0.08, 0.05, 1.5, 0.007, 40.0, 123.4567):
        assert codec.decimal_f32(codec.f32(v)) == v
    assert Gain(0.08, 0.01).K == codec.decimal_f32(codec.f32(0.08))


def test_get_message_interval_and_mavlink1_input(lockstep):
    from pymavlink.dialects.v10 import ardupilotmega as v1

    msgs = _cmd(lockstep, mav2.MAV_CMD_GET_MESSAGE_INTERVAL, 285)
    assert _acks(msgs)[0].result == mav2.MAV_RESULT_ACCEPTED
    assert [(m.message_id, m.interval_us) for m in _of(msgs, "MESSAGE_INTERVAL")] == [(285, 100_000)]
    old = v1.MAVLink(None, 9, 190)  # a MAVLink 1 ground station still gets its parameters
    lockstep.transport.sent.clear()
    lockstep.server.feed(bytes(old.param_request_read_encode(1, 154, b"VEL_PIT_P_K", -1).pack(old)))
    lockstep.device.advance_ticks(1)
    assert [codec.param_id_str(m.param_id) for m in _of(lockstep.received(), "PARAM_VALUE")] == ["VEL_PIT_P_K"]


def test_manual_control_scales_to_the_joint_range_and_max_rate(lockstep):
    mav = lockstep.peer()
    # pitch -0.5 of the range down (-1.6 rad joint limit) -> -0.8 rad, yaw unchanged (NaN)
    lockstep.send(mav.gimbal_manager_set_manual_control_encode(1, 154, 0, 1, -0.5, NAN, NAN, NAN))
    lockstep.run(200)
    assert lockstep.device.firmware.attitude_rad[2] == pytest.approx(-0.8, abs=0.03)
    yaw0 = lockstep.device.firmware.attitude_rad[0]
    for _ in range(5):
        lockstep.send(mav.gimbal_manager_set_manual_control_encode(1, 154, 0, 1, NAN, NAN, NAN, 0.5), ticks=10)
    assert lockstep.device.firmware.mode == "RATE"
    assert lockstep.device.firmware.attitude_rad[0] - yaw0 > 0.1
    msgs = lockstep.send(mav.gimbal_manager_set_manual_control_encode(1, 154, 0, 1, 3.0, NAN, NAN, NAN))
    assert any("manual outside -1..1" in str(m.text) for m in _of(msgs, "STATUSTEXT"))


def test_param_set_of_a_tiny_gain_is_refused_and_the_device_keeps_running(lockstep):
    # issue 13 item 1: VEL_PIT_P_TI = 1e-20 once stopped the device at the next read-back
    mav = lockstep.peer()
    fw = lockstep.device.firmware
    key = GainKey("VEL", "PITCH", "P")
    before = fw.get_gain(key)
    tick0 = fw.tick_count
    msgs = lockstep.send(mav.param_set_encode(1, 154, b"VEL_PIT_P_TI", 1e-20, 9), ticks=5)
    assert [m.param_value for m in _of(msgs, "PARAM_VALUE")] == [pytest.approx(before.Ti_s)]
    assert fw.get_gain(key) == before
    # the control loop goes on and the value still reads back
    msgs = lockstep.send(mav.param_request_read_encode(1, 154, b"VEL_PIT_P_TI", -1), ticks=5)
    assert [m.param_value for m in _of(msgs, "PARAM_VALUE")] == [pytest.approx(before.Ti_s)]
    assert fw.tick_count >= tick0 + 10
