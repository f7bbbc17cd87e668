"""End to end over UDP loopback with real sockets: Kardan's MavlinkClient and an
independent plain-pymavlink peer against the simulated gimbal served in real time.

The gimbal runs in this process (``live_gimbal`` fixture) so the tests can also look at
the firmware directly; ``test_mav_sim_cmd.py`` repeats the core checks against
``kardan sim --mavlink`` in a subprocess.
"""

from __future__ import annotations

import math
import os
import random
import socket
import time

import pytest

from protocol.errors import CommandRejected, LinkLost, ReplyTimeout, Unsupported
from protocol.mavlink import codec
from protocol.mavlink.client import open_mavlink_client
from protocol.types import Gain, GainKey

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def client(live_gimbal):
    port, _device, _server = live_gimbal
    c = open_mavlink_client(f"udpout:127.0.0.1:{port}")
    yield c
    c.close()


def _wait(predicate, timeout_s=30.0, step_s=0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step_s)
    return predicate()


def test_discovery_and_capabilities(client):
    info = client.device_info
    assert (info.system_id, info.component_id) == (1, 154)
    assert "Kardan" in info.firmware_id and info.protocol_version == 2
    caps = client.capabilities()
    assert caps["ATT"] is None and caps["RATE"] is None and caps["GAINS"] is None
    for mode in ("JPOS", "JVEL", "DUTY"):
        assert caps[mode] and "MAVLink" in caps[mode]
        with pytest.raises(Unsupported):
            client.set_setpoint(mode, (0.0, 0.0, 0.0))
    assert client.in_control is True
    assert "this Kardan" in client.control_text()
    assert client.get_limits("PITCH") == pytest.approx((-1.6, 1.0))


def test_attitude_setpoint_reached(client):
    seen = []
    client.add_listener(lambda e, p: seen.append(p) if e == "telemetry" else None)
    target = (math.radians(15), 0.0, math.radians(-20))
    client.set_setpoint("ATT", target)
    tick0 = client.last_tick
    tick = client.wait_ticks(150)
    assert tick >= tick0 + 150
    last = seen[-1]
    assert last.attitude_rad[0] == pytest.approx(target[0], abs=0.03)
    assert last.attitude_rad[2] == pytest.approx(target[2], abs=0.03)
    # the standard message says the same, in MAVLink's conventions
    roll, pitch, yaw = codec.euler321_from_quat(client.attitude_status.q)
    assert math.degrees(pitch) == pytest.approx(-20, abs=2) and math.degrees(yaw) == pytest.approx(15, abs=2)


def test_unreachable_attitude_is_rejected(client):
    with pytest.raises(CommandRejected) as info:
        client.set_setpoint("ATT", (0.0, 0.0, 1.4))  # pitch joint limit is 1.0 rad
    assert info.value.code == "RANGE"


def test_rate_setpoint_moves(client):
    client.set_setpoint("ATT", (0.0, 0.0, 0.0))
    client.wait_ticks(100)
    samples = []
    client.add_listener(lambda e, p: samples.append(p) if e == "telemetry" else None)
    client.set_setpoint("RATE", (0.5, 0.0, 0.0))
    client.wait_ticks(40)
    client.set_setpoint("RATE", (0.5, 0.0, 0.0))  # refresh before the 0.5 s expiry
    client.wait_ticks(40)
    yaw = [s.attitude_rad[0] for s in samples]
    assert yaw[-1] - yaw[0] > 0.2
    client.set_setpoint("ATT", (0.0, 0.0, 0.0))


def test_param_set_read_back_and_rejected(client, live_gimbal):
    _port, device, _server = live_gimbal
    key = GainKey("VEL", "ROLL", "N")
    gains = []
    client.add_listener(lambda e, p: gains.append(p) if e == "gain" else None)
    original = client.get_gain(key)
    client.set_gain(key, Gain(0.45, 0.04, 0.0))
    assert client.get_gain(key) == Gain(0.45, 0.04, 0.0)
    assert device.firmware.get_gain(key) == Gain(0.45, 0.04, 0.0)  # the firmware really has it
    assert (key, Gain(0.45, 0.04, 0.0)) in gains
    with pytest.raises(CommandRejected) as info:
        client.set_param("VEL_ROL_N_K", 5000.0)
    assert info.value.code == "RANGE"
    assert client.get_param("VEL_ROL_N_K") == 0.45
    assert device.firmware.get_gain(key).K == 0.45
    client.set_gain(key, original)
    everything = client.request_all_params()
    assert len(everything) == 36 and everything["VEL_ROL_N_K"] == original.K


def test_stop_and_mode(client, live_gimbal):
    _port, device, _server = live_gimbal
    client.set_setpoint("ATT", (0.0, 0.0, -0.2))
    client.stop()
    assert device.firmware.mode == "IDLE"
    client.set_mode("ATT")
    assert device.firmware.mode == "ATT"
    with pytest.raises(Unsupported):
        client.set_mode("JPOS")


def test_telemetry_rate_and_status(client):
    ticks = []
    statuses = []
    client.add_listener(lambda e, p: ticks.append(p.tick) if e == "telemetry" else None)
    client.add_listener(lambda e, p: statuses.append(p) if e == "status" else None)
    client.set_telemetry_rate(10)
    client.wait_ticks(20)
    ticks.clear()
    client.wait_ticks(60)
    gaps = {b - a for a, b in zip(ticks, ticks[1:], strict=False)}
    assert gaps == {10}
    client.set_telemetry_rate(50)
    client.wait_ticks(110)
    assert statuses and statuses[-1].vbat_v == pytest.approx(17.0, abs=0.5)


def test_control_handover_between_two_clients(live_gimbal):
    port, _device, server = live_gimbal
    a = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=190)
    events = []
    a.add_listener(lambda e, p: events.append(p) if e == "control" else None)
    try:
        a.set_setpoint("ATT", (0.0, 0.0, -0.1))
        b = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=191)
        try:
            assert server.primary == (245, 191) and b.in_control
            assert _wait(lambda: a.in_control is False)
            assert any("245/191" in text for text in events)
            with pytest.raises(CommandRejected) as info:
                a.set_setpoint("ATT", (0.0, 0.0, -0.3))
            assert info.value.code == "DENIED"
            b.set_setpoint("ATT", (0.0, 0.0, -0.25))
            b.release_control()
            assert server.primary == (0, 0)
            assert _wait(lambda: a.control_ids is not None and a.control_ids[0] == (0, 0))
        finally:
            b.close()
        a.take_control()
        assert a.in_control and server.primary == (245, 190)
    finally:
        a.close()


def test_independent_pymavlink_peer_moves_gimbal(live_gimbal):
    """Plain mavutil, none of Kardan's client code: take control, pitch -30 deg, yaw 20 deg."""
    port, _device, _server = live_gimbal
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=200, source_component=191,
                                      dialect="common")
    try:
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert hb is not None and hb.type == mavutil.mavlink.MAV_TYPE_GIMBAL
        sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()

        def command(cmd, *p):
            pv = list(p) + [0.0] * (7 - len(p))
            for _ in range(3):
                conn.mav.command_long_send(sysid, compid, cmd, 0, *pv)
                ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10.0)
                while ack is not None and ack.command != cmd:
                    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10.0)
                if ack is not None:
                    return ack
            raise AssertionError(f"no ACK for {cmd}")

        ack = command(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 280)
        assert ack.result == 0 and ack.target_system == 200 and ack.target_component == 191
        info = conn.recv_match(type="GIMBAL_MANAGER_INFORMATION", blocking=True, timeout=30)
        assert info is not None
        assert command(mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, 0, 0,
                       info.gimbal_device_id).result == 0
        flags = mavutil.mavlink.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | mavutil.mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        assert command(mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 20, float("nan"), float("nan"),
                       flags, 0, info.gimbal_device_id).result == 0
        deadline = time.monotonic() + 40  # wall clock; the gimbal needs about 1 s of device time
        euler = None
        while time.monotonic() < deadline:
            st = conn.recv_match(type="GIMBAL_DEVICE_ATTITUDE_STATUS", blocking=True, timeout=1)
            if st is None:
                continue
            w, x, y, z = st.q  # independent quaternion -> ZYX Euler, as MAVSDK does it
            pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
            yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
            euler = (pitch, yaw)
            if abs(pitch + 30) < 1.0 and abs(yaw - 20) < 1.0:
                break
        assert euler is not None and euler[0] == pytest.approx(-30, abs=1.0) and euler[1] == pytest.approx(20, abs=1.0)
        assert command(mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, -1, -1).result == 0
    finally:
        conn.close()


def test_malformed_and_foreign_traffic_over_udp(client, live_gimbal):
    port, device, server = live_gimbal
    client.set_setpoint("ATT", (0.1, 0.0, -0.15))
    client.wait_ticks(100)
    gains = device.firmware.all_gains()
    rng = random.Random(11)
    stranger = codec.new_mavlink(77, 1)
    bad_before = server.bad_frames
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(100):
            s.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))), ("127.0.0.1", port))
        for msg in (
            stranger.command_long_encode(77, 154, 1000, 0, 50, 50, 0, 0, 0, 0, 0),     # other system
            stranger.command_long_encode(1, 1, 1000, 0, 50, 50, 0, 0, 0, 0, 0),        # other component
            stranger.param_set_encode(1, 100, b"VEL_YAW_P_K", 9.0, 9),
            stranger.command_long_encode(1, 154, 31999, 0, 0, 0, 0, 0, 0, 0, 0),       # unknown command
            stranger.command_long_encode(1, 154, 1000, 0, 50, 50, 0, 0, 0, 0, 0),      # not in control
        ):
            s.sendto(bytes(msg.pack(stranger)), ("127.0.0.1", port))
        s.sendto(bytes(300), ("127.0.0.1", port))
    client.wait_ticks(100)
    assert server.bad_frames > bad_before
    assert device.firmware.all_gains() == gains
    assert device.firmware.mode == "ATT"
    yaw, _roll, pitch = device.firmware.attitude_rad
    assert yaw == pytest.approx(0.1, abs=0.03) and pitch == pytest.approx(-0.15, abs=0.03)
    assert client.connected
    assert client.ping().component_id == 154


def test_tlog_is_readable_by_pymavlink(live_gimbal, tmp_path):
    from pymavlink import mavutil

    port, _device, _server = live_gimbal
    path = tmp_path / "session.tlog"
    c = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=192, take_control=False,
                            tlog_path=str(path))
    try:
        c.wait_ticks(50)
    finally:
        c.close()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    kinds = set()
    stamps = []
    while (m := conn.recv_match(blocking=False)) is not None:
        kinds.add(m.get_type())
        stamps.append(m._timestamp)
    conn.close()
    assert {"HEARTBEAT", "GIMBAL_DEVICE_ATTITUDE_STATUS", "DEBUG_FLOAT_ARRAY", "COMMAND_LONG",
            "COMMAND_ACK", "GIMBAL_DEVICE_INFORMATION"} <= kinds
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 60


def test_link_lost_on_heartbeat_timeout(live_gimbal, udp_port):
    """A second server on its own port; closing it must fire link_lost once."""
    from plant.mavlink_device import MavlinkGimbalServer

    _port, device, _server = live_gimbal
    port2 = udp_port
    srv2 = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port2}").start()
    c = open_mavlink_client(f"udpout:127.0.0.1:{port2}", component_id=193, take_control=False,
                            heartbeat_timeout_s=2.0)  # twice the 1 Hz heartbeat: its jitter is no loss
    lost = []
    c.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    try:
        assert c.connected
        srv2.close()
        assert _wait(lambda: lost)
        time.sleep(0.3)
        assert len(lost) == 1 and not c.connected
        with pytest.raises((LinkLost, ReplyTimeout)):
            c.wait_ticks(10, timeout_s=1.0)
    finally:
        c.close()


def test_no_gimbal_times_out_cleanly(udp_port):
    t0 = time.monotonic()
    with pytest.raises(ReplyTimeout):
        open_mavlink_client(f"udpout:127.0.0.1:{udp_port}", discovery_timeout_s=0.5)
    assert time.monotonic() - t0 < 8  # honoured: the default discovery wait is 10 s


def test_recorded_session_decodes_like_the_live_stream(live_gimbal, tmp_path):
    """The session recorder keeps whole MAVLink frames; decode_frames gets the telemetry back."""
    from app.core.recording import KIND_RX, KIND_TX, open_session, start_recording
    from protocol.mavlink.decode import decode_frames

    port, _device, _server = live_gimbal
    c = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=194, take_control=False)
    live = []
    try:
        rec = start_recording(c, link=f"mavlink:udpout:127.0.0.1:{port}", log_dir=tmp_path, read_gains=False)
        c.add_listener(lambda e, p: live.append(p) if e == "telemetry" else None)
        c.wait_ticks(120)
        c.remove_listener(rec.listener)
        rec.close()
    finally:
        c.close()
    session = open_session(rec.path)
    names = {KIND_RX: "rx", KIND_TX: "tx"}
    out = decode_frames((t, names[k], p) for t, k, p in session.frames((KIND_RX, KIND_TX)))
    assert out.bad_frames == 0 and len(out.tick) >= 50 and out.status
    by_tick = {s.tick: s for s in live}
    common = [i for i, t in enumerate(out.tick.tolist()) if t in by_tick]
    assert len(common) >= 40
    for i in common:
        s = by_tick[int(out.tick[i])]
        assert out.values[i, 0:3] == pytest.approx(s.theta_rad, abs=1e-6)
        assert out.values[i, 9:12] == pytest.approx(s.attitude_rad, abs=1e-6)
    assert any("HEARTBEAT" in text for _t, d, text in out.messages if d == "tx")  # our GCS heartbeat


def test_all_gains_watching_client_and_device_time_without_extra_telemetry(live_gimbal):
    port, device, server = live_gimbal
    c = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=196, take_control=False)
    try:
        assert c.get_all_gains() == device.firmware.all_gains()
        # nobody in control: a watching client may still steer (as MAVProxy does)
        owner = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=197)
        owner.release_control()
        owner.close()
        assert server.primary == (0, 0)
        c._refresh_control()
        c.set_setpoint("ATT", (0.0, 0.0, -0.05))
        # device time still advances with KDN_TLM off (from GIMBAL_DEVICE_ATTITUDE_STATUS)
        c.set_telemetry_rate(0)
        try:
            time.sleep(1.2)
            t0 = c.last_tick
            assert c.wait_ticks(50, timeout_s=30.0) >= t0 + 50
        finally:
            c.set_telemetry_rate(50)
    finally:
        c.close()
