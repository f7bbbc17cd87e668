"""MavlinkClient against the simulated gimbal in lock step (tests/support/mav_harness.py):
discovery, control, commands and their retries, setpoints.

Expected values come from mavlink-gimbal-v2.md and common.xml, written here: command ids
(REQUEST_MESSAGE 512, PITCHYAW 1000, CONFIGURE 1001, ARM_DISARM 400, STORAGE 245,
CALIBRATION 241, SET_MESSAGE_INTERVAL 511), GIMBAL_MANAGER_FLAGS bits (RETRACT 1,
ROLL_LOCK 4, PITCH_LOCK 8, YAW_LOCK 16, YAW_IN_VEHICLE_FRAME 32, YAW_IN_EARTH_FRAME 64),
MAV_RESULT codes (0 ACCEPTED, 1 TEMPORARILY_REJECTED, 2 DENIED, 3 UNSUPPORTED, 4 FAILED,
5 IN_PROGRESS), retries (3, 0.5 s each: spec pitfall 11).
"""

from __future__ import annotations

import math

import pytest

from protocol.errors import CommandRejected, LinkLost, ReplyTimeout, Unsupported
from protocol.mavlink.client import MavlinkClient
from protocol.types import DeviceInfo
from tests.support.mav_harness import GCS, GIMBAL, MavHarness, connected

NAN = float("nan")


def _params(msg):
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]


def _same(a, b):
    return all((math.isnan(x) and math.isnan(y)) or x == pytest.approx(y, abs=1e-6) for x, y in zip(a, b, strict=True))


def _ack(h, command, result, target=GCS):
    return h.encoder().command_ack_encode(command, result, 0, 0, *target)


def _commands(h, command):
    return [m for m in h.sent_of("COMMAND_LONG") if m.command == command]


# -- discovery ------------------------------------------------------------------------------
def test_discover_reads_device_and_manager_information(h):
    info = h.client.discover()
    assert info == DeviceInfo(2, "Kardan Kardan simulated gimbal 1.0.0 (kardan-sim-1.0)", 1, 154)
    assert h.client.device_info is info
    assert (h.client.target_system, h.client.target_component) == GIMBAL
    requested = [m.param1 for m in _commands(h, 512)]
    assert requested == [283, 280]
    # every request is addressed to the gimbal that was heard
    assert all((m.target_system, m.target_component) == GIMBAL for m in _commands(h, 512))
    assert h.client._manager_information.gimbal_device_id == 1
    assert h.client.connected


def test_discover_decodes_version_fields_and_names(h):
    # firmware_version = Dev<<24 | Patch<<16 | Minor<<8 | Major (GIMBAL_DEVICE_INFORMATION)
    enc = h.encoder()

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 512 and msg.param1 == 283:
            info = enc.gimbal_device_information_encode(
                0, b"Ac\xffme\x00junk", b"  G3  ", b"", (9 << 24) | (3 << 16) | (2 << 8) | 1, 0, 0, 0, 0,
                -0.5, 0.5, -1.5, 0.7, -3.0, 3.0, 1)
            return [_ack(h, 512, 0), info]
        if msg.get_type() == "COMMAND_LONG" and msg.command == 512 and msg.param1 == 280:
            return [_ack(h, 512, 2)]  # a plain gimbal device: no manager information
        return None

    h.responder = respond
    info = h.client.discover()
    assert info.firmware_id == "Ac\ufffdme G3 1.2.3"  # a bad byte in a name is replaced, not fatal
    assert h.client._manager_information is None
    assert h.client._device_id() == 0
    assert h.client.get_limits("yaw") == pytest.approx((-3.0, 3.0))
    assert h.client.get_limits("ROLL") == pytest.approx((-0.5, 0.5))
    assert h.client.get_limits("Pitch") == pytest.approx((-1.5, 0.7))
    # the limits came from the information read at discovery: no new request
    assert [m.param1 for m in _commands(h, 512)] == [283, 280]


def test_get_limits_requests_information_once_when_not_discovered(h):
    h.client.wait_for_gimbal()
    assert h.client.get_limits("PITCH") == pytest.approx((-1.6, 1.0))
    assert h.client.get_limits("ROLL") == pytest.approx(h.client.get_limits("ROLL"))
    assert [m.param1 for m in _commands(h, 512)] == [283]
    with pytest.raises(ValueError, match="unknown axis 'TILT'"):
        h.client.get_limits("tilt")


def test_no_gimbal_heard_times_out_after_the_given_time(h):
    h.mute_gimbal = True
    t0 = h.now()
    with pytest.raises(ReplyTimeout, match=r"^no MAVLink gimbal heartbeat within 1.5 s$"):
        h.client.discover(1.5)
    assert h.now() - t0 == pytest.approx(1.5, abs=0.011)


def test_ping_discovers_first_then_only_rereads_device_information(h):
    info = h.client.ping()
    assert info.system_id == 1 and info.component_id == 154
    h.clear_sent()
    assert h.client.ping() is info
    assert [m.param1 for m in _commands(h, 512)] == [283]


def test_capabilities_name_what_is_uart_only(h):
    caps = h.client.capabilities()
    for name in ("JPOS", "JVEL", "DUTY"):
        assert caps[name] == "not part of the MAVLink gimbal protocol (joint-space and open-loop modes are UART only)"
    assert caps["SIM"] == "simulator base motion is UART only"
    assert all(caps[n] is None for n in ("ATT", "RATE", "GAINS", "FLASH", "CAL", "LIMITS", "TRATE"))
    assert h.client.protocol_name == "mavlink"


# -- control --------------------------------------------------------------------------------
def test_take_and_release_control(h):
    assert h.client.in_control is None and h.client.control_text() == "unknown"
    h.client.discover()  # the status stream (5 Hz) says: nobody
    assert h.client.in_control is False and h.client.control_text() == "primary: nobody"
    h.client.take_control()
    cfg = _commands(h, 1001)
    assert len(cfg) == 1 and _same(_params(cfg[0]), [-2, -2, -1, -1, 0, 0, 1])
    assert h.server.primary == GCS
    assert h.client.in_control is True
    assert h.client.control_ids == (GCS, (0, 0))
    assert h.client.control_text() == "primary: 245/190 (this Kardan)"
    assert h.events_of("control")[-1] == "primary: 245/190 (this Kardan)"
    h.clear_sent()
    h.client.release_control()
    cfg = _commands(h, 1001)
    assert len(cfg) == 1 and _same(_params(cfg[0]), [-3, -3, -1, -1, 0, 0, 1])
    assert h.server.primary == (0, 0)
    assert h.client.in_control is False
    assert h.client.control_text() == "primary: nobody"
    assert h.events_of("control")[-1] == "primary: nobody"


def test_control_text_names_others_and_secondary(h):
    h.client.discover()
    enc = h.encoder()
    h.inject(enc.gimbal_manager_status_encode(0, 0, 1, 7, 8, 245, 190))
    h.run(1)
    assert h.client.control_text() == "primary: 7/8, secondary: 245/190 (this Kardan)"
    assert h.client.in_control is True  # secondary control counts
    n = len(h.events_of("control"))
    h.inject(enc.gimbal_manager_status_encode(0, 0, 1, 7, 8, 245, 190))
    h.run(1)
    assert len(h.events_of("control")) == n  # unchanged: no new event
    h.inject(enc.gimbal_manager_status_encode(0, 0, 1, 7, 8, 0, 0))
    h.run(1)
    assert h.client.in_control is False
    assert h.events_of("control")[-1] == "primary: 7/8"


def test_setpoint_refused_locally_when_another_controller_holds_control(h):
    h.client.discover()
    h.inject(h.encoder().gimbal_manager_status_encode(0, 0, 1, 7, 8, 0, 0))
    h.run(1)
    h.clear_sent()
    with pytest.raises(CommandRejected) as exc:
        h.client.set_setpoint("ATT", (0.0, 0.0, 0.1))
    assert exc.value.code == "DENIED"
    assert "not in control (primary: 7/8)" in str(exc.value)
    assert h.sent_of("GIMBAL_MANAGER_SET_ATTITUDE") == []


def test_close_gives_control_back_without_waiting(hc):
    hc.client.release_on_close = True
    hc.clear_sent()
    hc.client.close()
    cfg = _commands(hc, 1001)
    assert len(cfg) == 1 and _same(_params(cfg[0]), [-3, -3, -1, -1, 0, 0, 1])
    assert cfg[0].confirmation == 0
    assert (cfg[0].target_system, cfg[0].target_component) == GIMBAL
    assert hc.pipe.closed
    hc.run(2)
    assert hc.server.primary == (0, 0)
    hc.client.close()  # twice: nothing more is sent
    assert len(_commands(hc, 1001)) == 1


def test_close_keeps_control_unless_asked_and_not_after_link_loss(hc):
    hc.clear_sent()
    hc.client.close()  # release_on_close is False by default
    assert _commands(hc, 1001) == []
    h2 = connected()
    h2.client.release_on_close = True
    h2.mute_gimbal = True
    h2.run(320)
    assert h2.events_of("link_lost")
    h2.clear_sent()
    h2.client.close()
    assert _commands(h2, 1001) == []
    h2.server.close()


def test_close_release_survives_a_dead_link(hc):
    hc.client.release_on_close = True
    hc.fail_writes = True
    hc.client.close()  # the LinkLost of the write is swallowed
    assert hc.pipe.closed


def test_close_closes_owned_writers(hc):
    closed = []

    class Writer:
        def close(self):
            closed.append(1)

    hc.client._owned.append(Writer())
    hc.client.close()
    assert closed == [1]


def test_wait_after_close_raises_link_lost(hc):
    hc.client.close()
    with pytest.raises(LinkLost, match=r"^client closed$"):
        hc.client._wait(lambda: False, 1.0)


# -- commands ---------------------------------------------------------------------------------
def test_command_retries_three_times_then_times_out(hc):
    hc.mute_client = True
    hc.clear_sent()
    t0 = hc.now()
    with pytest.raises(ReplyTimeout, match=r"^SAVE: no COMMAND_ACK from 1/154 after 4 tries$"):
        hc.client.save_gains()
    sent = _commands(hc, 245)
    assert [m.confirmation for m in sent] == [0, 1, 2, 3]
    assert all(_same(_params(m), [1, 0, 0, 0, 0, 0, 0]) for m in sent)
    assert hc.now() - t0 == pytest.approx(4 * 0.5, abs=0.05)


def test_command_timeout_and_retries_can_be_chosen(hc):
    hc.mute_client = True
    hc.clear_sent()
    t0 = hc.now()
    with pytest.raises(ReplyTimeout, match=r"^1234: no COMMAND_ACK from 1/154 after 2 tries$"):
        hc.client.command(1234, 5, timeout_s=0.2, retries=1)
    assert len(_commands(hc, 1234)) == 2
    assert _same(_params(_commands(hc, 1234)[0]), [5, 0, 0, 0, 0, 0, 0])
    assert hc.now() - t0 == pytest.approx(0.4, abs=0.03)


def test_command_answered_after_a_lost_first_try(hc):
    hc.clear_sent()
    drops = []

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245 and not drops:
            drops.append(msg)
            return []  # the first try is lost
        return None

    hc.responder = respond
    assert hc.client.command(245, 1, name="SAVE") == 0
    assert [m.confirmation for m in _commands(hc, 245)] == [0, 1]


def test_ack_of_another_command_or_another_gcs_is_not_ours(hc):
    hc.mute_client = True

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [_ack(hc, 246, 0), _ack(hc, 245, 0, target=(9, 9))]
        return None

    hc.responder = respond
    with pytest.raises(ReplyTimeout):
        hc.client.save_gains()


def test_ack_addressed_to_everyone_is_accepted(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [_ack(hc, 245, 0, target=(0, 0))]
        return None

    hc.responder = respond
    assert hc.client.command(245, 0, name="LOAD") == 0


@pytest.mark.parametrize("result,code", [(1, "BUSY"), (2, "DENIED"), (4, "FAILED"), (77, "77")])
def test_refusal_codes(hc, result, code):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [_ack(hc, 245, result)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected) as exc:
        hc.client.default_gains()
    assert exc.value.code == code
    assert str(exc.value).startswith("DEFAULTS")
    assert len(_commands(hc, 245)) == 1  # a refusal is final: not retried


def test_unsupported_names_the_gimbal(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [_ack(hc, 245, 3)]
        return None

    hc.responder = respond
    with pytest.raises(Unsupported, match="the gimbal does not support it"):
        hc.client.save_gains()


def test_unknown_command_is_unsupported_by_the_simulated_gimbal(hc):
    with pytest.raises(Unsupported):
        hc.client.command(31999, name="ODD")


def test_refusal_reason_is_the_statustext_tail(hc):
    # the simulated gimbal refuses a bad storage action with "KDN REJECT 245/190 245 storage action"
    with pytest.raises(CommandRejected) as exc:
        hc.client.command(245, 7, name="STORE7")
    assert exc.value.code == "DENIED"
    assert "245 storage action" in str(exc.value)
    assert "KDN REJECT" not in str(exc.value)


def test_refusal_reason_only_from_after_the_command(hc):
    enc = hc.encoder()
    hc.inject(enc.statustext_encode(4, b"KDN REJECT 245/190 245 old news"))
    hc.run(2)

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [_ack(hc, 245, 2)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected) as exc:
        hc.client.save_gains()
    assert "old news" not in str(exc.value)


def test_reject_texts_for_other_gcs_are_ignored(hc):
    enc = hc.encoder()

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 245:
            return [enc.statustext_encode(4, b"KDN REJECT 245/19 245 not you"),
                    enc.statustext_encode(4, b"KDN REJECT 245/190 245 it is you"), _ack(hc, 245, 2)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected) as exc:
        hc.client.save_gains()
    assert "245 it is you" in str(exc.value)
    assert "not you" not in str(exc.value)


def test_in_progress_then_final_ack_is_not_resent(hc):
    hc.client.stop()
    hc.clear_sent()
    t0 = hc.now()
    hc.client.calibrate()
    cal = _commands(hc, 241)
    assert len(cal) == 1 and _same(_params(cal[0]), [1, 0, 0, 0, 0, 0, 0])
    assert hc.now() - t0 >= 1.0  # the gyro calibration runs 100 ticks before the final ACK


def test_in_progress_without_final_ack_times_out(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 241:
            return [_ack(hc, 241, 5)]
        return None

    hc.responder = respond
    t0 = hc.now()
    with pytest.raises(ReplyTimeout, match=r"^CAL: started but no final COMMAND_ACK within 3 s$"):
        hc.client.calibrate()
    assert hc.now() - t0 == pytest.approx(3.0, abs=0.05)
    assert len(_commands(hc, 241)) == 1


def test_in_progress_then_refusal(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 241:
            return [_ack(hc, 241, 5), _ack(hc, 241, 4)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected) as exc:
        hc.client.calibrate()
    assert exc.value.code == "FAILED"


def test_command_int_carries_ints_in_x_y_and_a_float_in_z(hc):
    # COMMAND_INT: params 5/6 go as the ints x/y, param 7 as the float z (spec pitfall 9)
    hc.clear_sent()
    hc.client.command(1000, NAN, NAN, NAN, NAN, 1, 0, 1, use_int=True, name="STOP INT")
    sent = hc.sent_of("COMMAND_INT")
    assert len(sent) == 1
    m = sent[0]
    assert (m.target_system, m.target_component, m.frame, m.command, m.current, m.autocontinue) == (1, 154, 0, 1000,
                                                                                                  0, 0)
    assert (m.x, m.y, m.z) == (1, 0, 1.0)
    assert all(math.isnan(v) for v in (m.param1, m.param2, m.param3, m.param4))
    assert hc.device.firmware.mode == "IDLE"


def test_stop_retracts(hc):
    hc.client.set_setpoint("ATT", (0.0, 0.0, 0.2))
    hc.clear_sent()
    hc.client.stop()
    m = _commands(hc, 1000)
    assert len(m) == 1
    p = _params(m[0])
    assert all(math.isnan(v) for v in p[:4])
    assert p[4:] == [1, 0, 1]  # GIMBAL_MANAGER_FLAGS_RETRACT, device id 1
    assert hc.device.firmware.mode == "IDLE"


def test_storage_actions(hc):
    hc.clear_sent()
    hc.client.save_gains()
    hc.client.load_gains()
    hc.client.default_gains()
    assert [m.param1 for m in _commands(hc, 245)] == [1, 0, 2]


def test_telemetry_rate(hc):
    hc.clear_sent()
    hc.client.set_telemetry_rate(25)
    hc.client.set_telemetry_rate(0)
    hc.client.set_telemetry_rate(3)
    sent = _commands(hc, 511)
    assert [(m.param1, m.param2) for m in sent] == [(350, 40000), (350, -1), (350, 333333)]
    for bad in (-1, 101, 2.5, "10"):
        with pytest.raises(ValueError, match="telemetry rate must be an integer 0..100 Hz"):
            hc.client.set_telemetry_rate(bad)
    hc.client.set_telemetry_rate(100)
    assert _commands(hc, 511)[-1].param2 == 10000

    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 511:
            return [_ack(hc, 511, 2)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected, match=r"^TRATE rejected: DENIED"):
        hc.client.set_telemetry_rate(10)


def test_telemetry_rate_changes_the_stream(hc):
    hc.client.set_telemetry_rate(10)
    first = hc.client.last_tick
    ticks = []
    hc.client.add_listener(lambda e, p: ticks.append(p.tick) if e == "telemetry" else None)
    hc.run(100)
    assert len(ticks) == 10
    assert first is not None


# -- modes and setpoints ------------------------------------------------------------------------
def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _q_alpha(yaw, roll, pitch):
    """Z-X-Y camera attitude (yaw about z, then roll about x, then pitch about y) as [w, x, y, z]."""
    qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    qx = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    qy = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    return _qmul(_qmul(qz, qx), qy)


def test_att_setpoint_is_an_earth_frame_quaternion(hc):
    hc.clear_sent()
    hc.client.set_setpoint("att", (0.3, -0.1, 0.2))
    sp = hc.sent_of("GIMBAL_MANAGER_SET_ATTITUDE")
    assert len(sp) == 1
    m = sp[0]
    assert (m.target_system, m.target_component, m.gimbal_device_id) == (1, 154, 1)
    assert m.flags == 4 | 8 | 16 | 64
    want = _q_alpha(0.3, -0.1, 0.2)
    sign = 1 if m.q[0] * want[0] >= 0 else -1
    assert [sign * v for v in m.q] == pytest.approx(want, abs=1e-6)
    assert all(math.isnan(v) for v in (m.angular_velocity_x, m.angular_velocity_y, m.angular_velocity_z))
    # confirmed by a status request right behind it
    assert [c.param1 for c in _commands(hc, 512)] == [281]
    hc.run(300)
    assert hc.device.firmware.mode == "ATT"
    assert hc.device.firmware.attitude_rad == pytest.approx((0.3, -0.1, 0.2), abs=0.01)


def test_rate_setpoint_is_camera_rates_in_vehicle_frame(hc):
    hc.clear_sent()
    hc.client.set_setpoint("RATE", (0.1, -0.2, 0.3))
    m = hc.sent_of("GIMBAL_MANAGER_SET_ATTITUDE")[0]
    assert m.flags == 4 | 8 | 32
    assert m.gimbal_device_id == 1
    assert all(math.isnan(v) for v in m.q)
    # x = roll rate, y = pitch rate, z = yaw rate
    assert (m.angular_velocity_x, m.angular_velocity_y, m.angular_velocity_z) == pytest.approx((-0.2, 0.3, 0.1))
    assert hc.device.firmware.mode == "RATE"


@pytest.mark.parametrize("mode", ["JPOS", "JVEL", "DUTY"])
def test_joint_space_setpoints_are_unsupported(hc, mode):
    with pytest.raises(Unsupported) as exc:
        hc.client.set_setpoint(mode.lower(), (0, 0, 0))
    assert str(exc.value).startswith(f"SP {mode}")
    assert "UART only" in str(exc.value)
    with pytest.raises(Unsupported) as exc:
        hc.client.set_mode(mode)
    assert str(exc.value).startswith(f"MODE {mode}")
    assert "UART only" in str(exc.value)


def test_bad_setpoints(hc):
    with pytest.raises(ValueError, match="unknown setpoint mode 'FOO'"):
        hc.client.set_setpoint("foo", (0, 0, 0))
    with pytest.raises(ValueError, match=r"^ATT setpoint needs 3 finite values \(yaw, roll, pitch\), got \[0, 0\]$"):
        hc.client.set_setpoint("ATT", (0, 0))
    with pytest.raises(ValueError, match="RATE setpoint needs 3 finite values"):
        hc.client.set_setpoint("RATE", (0, NAN, 0))
    with pytest.raises(ValueError, match="ATT setpoint needs 3 finite values"):
        hc.client.set_setpoint("ATT", (0, 0, 0, 0))
    with pytest.raises(ValueError, match="unknown mode 'WOBBLE'"):
        hc.client.set_mode("wobble")
    with pytest.raises(Unsupported, match="simulator base motion is UART only"):
        hc.client.set_mode("sim")


def test_out_of_range_setpoint_is_refused_with_range(hc):
    with pytest.raises(CommandRejected) as exc:
        hc.client.set_setpoint("ATT", (0.0, 0.0, 1.5))  # pitch beyond +1.0 rad
    assert exc.value.code == "RANGE"
    assert str(exc.value).startswith("SP ATT")


def test_modes(hc):
    hc.clear_sent()
    hc.client.set_mode("att")
    arm = _commands(hc, 400)
    assert len(arm) == 1 and arm[0].param1 == 1
    assert hc.device.firmware.mode == "ATT"
    hc.client.set_mode("RATE")
    m = hc.sent_of("GIMBAL_MANAGER_SET_ATTITUDE")[-1]
    assert (m.angular_velocity_x, m.angular_velocity_y, m.angular_velocity_z) == (0.0, 0.0, 0.0)
    assert hc.device.firmware.mode == "RATE"
    hc.client.set_mode("idle")
    assert _commands(hc, 1000)
    assert hc.device.firmware.mode == "IDLE"


def test_setpoint_without_a_gimbal_heard_waits_for_one(h):
    h.mute_gimbal = True
    with pytest.raises(ReplyTimeout, match="no MAVLink gimbal heartbeat within 5 s"):
        h.client.set_setpoint("ATT", (0, 0, 0))
    assert h.sent_of("GIMBAL_MANAGER_SET_ATTITUDE") == []


def test_request_message_times_out_when_the_message_never_comes(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 512:
            return [_ack(hc, 512, 0)]  # ACK, but no message
        return None

    hc.responder = respond
    t0 = hc.now()
    with pytest.raises(ReplyTimeout, match=r"^GIMBAL_DEVICE_INFORMATION did not arrive after it was requested$"):
        hc.client.request_message("GIMBAL_DEVICE_INFORMATION", 283, timeout_s=0.3)
    assert hc.now() - t0 == pytest.approx(0.3, abs=0.03)
    t0 = hc.now()
    with pytest.raises(ReplyTimeout):
        hc.client.request_message("GIMBAL_DEVICE_INFORMATION", 283)
    assert hc.now() - t0 == pytest.approx(1.0, abs=0.03)


def test_request_message_wants_a_fresh_one(hc):
    first = hc.client.request_message("GIMBAL_DEVICE_INFORMATION", 283)
    second = hc.client.request_message("GIMBAL_DEVICE_INFORMATION", 283)
    assert first is not second
    assert second.time_boot_ms > first.time_boot_ms


def test_fixed_target_is_used_without_discovery():
    h = MavHarness(target_system=1, target_component=154)
    try:
        h.mute_gimbal = True
        h.clear_sent()
        with pytest.raises(ReplyTimeout):
            h.client.command(245, 1, timeout_s=0.05, retries=0)
        sent = _commands(h, 245)
        assert len(sent) == 1 and (sent[0].target_system, sent[0].target_component) == (1, 154)
    finally:
        h.close()


def test_device_ids_of_the_client():
    h = MavHarness(system_id=200, component_id=191)
    try:
        h.client.discover()
        h.client.take_control()
        assert h.server.primary == (200, 191)
        assert h.client.control_text() == "primary: 200/191 (this Kardan)"
        assert all((m.get_srcSystem(), m.get_srcComponent()) == (200, 191) for m in h.sent())
    finally:
        h.close()


def test_control_commands_are_named_in_their_errors(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 1001:
            return [_ack(hc, 1001, 2)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected, match=r"^CONFIGURE rejected: DENIED"):
        hc.client.take_control()
    with pytest.raises(CommandRejected, match=r"^CONFIGURE rejected: DENIED"):
        hc.client.release_control()


def test_setpoint_refusal_other_than_range_is_denied(hc):
    enc = hc.encoder()

    def respond(msg):
        if msg.get_type() == "GIMBAL_MANAGER_SET_ATTITUDE":
            return [enc.statustext_encode(4, b"KDN REJECT 245/190 stream no control: 7/8 has")]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected) as exc:
        hc.client.set_setpoint("RATE", (0.0, 0.0, 0.1))
    assert exc.value.code == "DENIED"
    assert "stream no control: 7/8 has" in str(exc.value)


def test_wait_ticks_first_waits_for_telemetry(h):
    assert h.client.last_tick is None
    end = h.client.wait_ticks(5)
    assert end >= 5 and h.client.last_tick == end


def test_real_client_reads_on_a_daemon_thread_of_its_own():
    import threading

    class Quiet:
        datagrams = False

        def __init__(self):
            self.closed = threading.Event()
            self.writes = []

        def write(self, data):
            self.writes.append(data)

        def read(self, timeout_s):
            self.closed.wait(min(timeout_s, 0.01))
            return b""

        def close(self):
            self.closed.set()

    t = Quiet()
    c = MavlinkClient(t)
    try:
        assert c._reader.name == "mavlink-client-rx" and c._reader.daemon
        assert c._reader.is_alive()
    finally:
        c.close()
    assert not c._reader.is_alive()
    assert t.closed.is_set()


def test_anyone_may_steer_while_nobody_has_control(h):
    h.client.discover()
    assert h.client.control_ids == ((0, 0), (0, 0)) and h.client.in_control is False
    h.client.set_setpoint("ATT", (0.0, 0.0, 0.1))
    assert len(h.sent_of("GIMBAL_MANAGER_SET_ATTITUDE")) == 1
    assert h.device.firmware.mode == "ATT"


def test_mode_att_is_named_in_its_refusal(hc):
    def respond(msg):
        if msg.get_type() == "COMMAND_LONG" and msg.command == 400:
            return [_ack(hc, 400, 2)]
        return None

    hc.responder = respond
    with pytest.raises(CommandRejected, match=r"^MODE ATT rejected: DENIED"):
        hc.client.set_mode("ATT")
