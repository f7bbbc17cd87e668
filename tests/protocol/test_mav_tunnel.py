"""The UART protocol through SERIAL_CONTROL (protocol/mavlink/tunnel.py, plant/mavgimbal/tunnel.py),
in lock step on the MAVLink harness: the ordinary UartClient on the tunnel, device time only."""

from __future__ import annotations

import pytest

from protocol.errors import CommandRejected
from protocol.mavlink import codec
from protocol.mavlink import tunnel as wire
from protocol.mavlink.tunnel import NoTunnel, SerialTunnel, probe
from protocol.uart import messages as uart_msg
from protocol.uart.client import UartClient
from tests.support.mav_harness import GIMBAL, MavHarness, connected

CMD_CONFIGURE = 1001  # MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
PING = uart_msg.Ping().encode()
PING_DATA = list(PING) + [0] * (wire.CHUNK_BYTES - len(PING))


class LockstepTunnel(SerialTunnel):
    """A SerialTunnel on the harness that is a LockstepTransport: writes run the gimbal until
    they are answered, ``advance_ticks`` grants ticks (with the keep-alive a reader would send)."""

    def __init__(self, harness: MavHarness) -> None:
        super().__init__(harness.client, own_client=False)
        self.h = harness

    def keepalive(self) -> None:
        pass  # the UartClient's reader thread must not touch the harness

    def write(self, data: bytes) -> None:
        super().write(data)
        self.h.step()
        for _ in range(300):  # $CAL: about 100 ticks
            if not self.h.server.tunnel.awaiting_reply():
                break
            self.h.step()

    def advance_ticks(self, n: int) -> int:
        for i in range(n):
            if i % 50 == 0:
                SerialTunnel.keepalive(self)
            self.h.step()
        return self.h.device.firmware.tick_count

    def produced_bytes(self) -> int:
        return self.rx_bytes


def _uart(h: MavHarness, **kw) -> UartClient:
    return UartClient(LockstepTunnel(h), **kw)


@pytest.fixture
def h():
    harness = connected()
    yield harness
    harness.close()


def test_uart_commands_round_trip_through_serial_control(h):
    c = _uart(h)
    try:
        assert c.lockstep
        assert c.ping().firmware_id == h.device.firmware.firmware_id
        assert c.get_limits("PITCH") == pytest.approx((-1.6, 1.0))
        c.set_telemetry_rate(100)
        samples = []
        c.add_listener(lambda e, p: samples.append(p) if e == "telemetry" else None)
        c.set_mode("JVEL")
        c.set_setpoint("JVEL", (0.0, 0.0, 0.4))
        c.wait_ticks(40)  # (a JVEL setpoint not refreshed lapses after a while: firmware's rule)
        assert h.device.firmware.mode == "JVEL"
        assert len(samples) >= 38  # $T at 100 Hz, reassembled from 70-byte pieces
        moving = [x.omega_rad_s[2] for x in samples[15:]]
        assert sum(moving) / len(moving) == pytest.approx(0.4, abs=0.08)
        assert samples[-1].theta_rad[2] > 0.08
        c.wait_ticks(100)  # $S once a second
        assert c.stats()["rx_bad"] == 0 and c.last_status.mode == "JVEL"
        c.stop()
        assert not h.device.firmware.motors_on
    finally:
        c.close()
    # everything went as SERIAL_CONTROL on device 100 with RESPOND|EXCLUSIVE|MULTI, <= 70 bytes
    sent = h.sent_of("SERIAL_CONTROL")
    assert sent and all(m.device == wire.TUNNEL_DEVICE and m.count <= 70 for m in sent)
    assert all(m.flags == wire.REQUEST_FLAGS for m in sent[:-1])
    assert not sent[-1].flags & wire.FLAG_EXCLUSIVE  # closing hands the port back
    h.run(2)
    assert h.server.tunnel.sessions == {}


def test_joint_space_modes_refused_over_gimbal_protocol_but_carried_by_the_tunnel(h):
    with pytest.raises(CommandRejected):
        h.client.set_setpoint("JPOS", (0.0, 0.0, 0.2))
    c = _uart(h)
    try:
        c.set_mode("JPOS")
        c.set_setpoint("JPOS", (0.0, 0.0, 0.2))
        c.wait_ticks(150)
        assert h.device.firmware.joint_angles_rad[2] == pytest.approx(0.2, abs=0.02)
    finally:
        c.close()


def test_long_writes_are_split_and_replies_reassembled(h):
    tunnel = LockstepTunnel(h)  # read here, without a UartClient's reader
    try:
        h.clear_sent()
        batch = b"".join(uart_msg.LimQuery(a).encode() for a in ("YAW", "ROLL", "PITCH") * 4)
        assert len(batch) > 2 * wire.CHUNK_BYTES
        tunnel.write(batch)
        h.run(3)
        got = tunnel.read(65536, 0.0)
        frames = h.sent_of("SERIAL_CONTROL")
        assert [m.count for m in frames] == [len(p) for p in wire.split_chunks(batch)]
        assert b"".join(bytes(m.data[:m.count]) for m in frames) == batch
        assert got.count(b"$LIM,") == 12 and b"NAK" not in got
    finally:
        tunnel.close()


def test_split_and_payload_helpers():
    data = bytes(range(200))
    pieces = wire.split_chunks(data)
    assert [len(p) for p in pieces] == [70, 70, 60] and b"".join(pieces) == data
    assert wire.split_chunks(b"") == []
    with pytest.raises(ValueError):
        wire.encode_chunk(codec.new_mavlink(*GIMBAL), bytes(71), wire.FLAG_REPLY)


def test_a_peer_not_in_control_may_only_query():
    h = MavHarness()
    try:
        h.client.discover()
        other = h.encoder((99, 1))
        h.server.feed(bytes(other.command_long_encode(*GIMBAL, CMD_CONFIGURE, 0, -2, -2, -1, -1, 0, 0, 1).pack(other)))
        h.run(2)
        assert h.server.primary == (99, 1)
        c = _uart(h, retries=0)
        try:
            assert c.ping().firmware_id  # queries: anyone
            assert c.get_limits("YAW")
            mode = h.device.firmware.mode
            for call in (lambda: c.set_mode("JVEL"), lambda: c.set_setpoint("DUTY", (0, 0, 300)),
                         lambda: c.set_telemetry_rate(50), c.stop):
                with pytest.raises(CommandRejected) as info:
                    call()
                assert info.value.code == "BUSY"
            assert h.device.firmware.mode == mode and h.server.tunnel.denied == 4
            h.client.take_control()  # now this GCS is primary: the same UART session may drive
            c.set_mode("JVEL")
            assert h.device.firmware.mode == "JVEL"
        finally:
            c.close()
    finally:
        h.close()


def test_malformed_count_is_rejected_both_ways(h):
    c = _uart(h)
    try:
        c.ping()
        sessions = dict(h.server.tunnel.sessions)
        enc = h.encoder((h.client.system_id, h.client.component_id))
        bad = enc.serial_control_encode(wire.TUNNEL_DEVICE, wire.REQUEST_FLAGS, 0, 0, 71, PING_DATA)
        h.server.feed(bytes(bad.pack(enc)))
        h.run(2)
        assert h.server.tunnel.bad_messages == 1
        assert h.server.tunnel.sessions.keys() == sessions.keys()
        rx_before = c.transport.rx_bytes
        gimbal = h.encoder()
        h.inject(gimbal.serial_control_encode(wire.TUNNEL_DEVICE, wire.FLAG_REPLY, 0, 0, 200, [36] * 70))
        h.client._read_step(0.0)
        assert c.transport.bad_messages == 1 and c.transport.rx_bytes == rx_before
        assert c.ping().firmware_id  # the session still works
    finally:
        c.close()


def test_other_devices_and_replies_are_ignored_by_the_gimbal(h):
    enc = h.encoder((h.client.system_id, h.client.component_id))
    for device, flags in ((wire.TUNNEL_DEVICE + 1, wire.REQUEST_FLAGS), (wire.TUNNEL_DEVICE, wire.FLAG_REPLY)):
        msg = enc.serial_control_encode(device, flags, 0, 0, len(PING), PING_DATA)
        h.server.feed(bytes(msg.pack(enc)))
    h.run(3)
    assert h.server.tunnel.sessions == {}


def test_a_silent_session_expires():
    h = connected()
    try:
        tunnel = LockstepTunnel(h)
        tunnel.write(b"$TRATE,100\n")
        assert len(h.server.tunnel.sessions) == 1
        h.run(300)
        assert len(h.server.tunnel.sessions) == 1
        h.run(300)  # 6 s of device time without a request
        assert h.server.tunnel.sessions == {}
    finally:
        h.close()


def test_a_gimbal_without_the_passthrough_gives_no_tunnel():
    h = connected()
    try:
        h.server._handlers.pop("SERIAL_CONTROL")
        with pytest.raises(NoTunnel) as info:
            probe(UartClient(LockstepTunnel(h), timeout_s=0.02, retries=1))
        text = str(info.value)
        assert "SERIAL_CONTROL" in text and "Gimbal Protocol v2" in text and "JVEL" in text
        assert "\n" not in text
    finally:
        h.close()


def test_passthrough_input_wakes_the_pacing_thread_and_holds_it_to_every_tick(h):
    pokes = []
    h.device.input_hook = lambda: pokes.append(1)
    enc = h.encoder((h.client.system_id, h.client.component_id))
    frame = bytes(wire.encode_chunk(enc, PING, wire.REQUEST_FLAGS).pack(enc))
    h.server.feed(bytes(enc.heartbeat_encode(6, 8, 0, 0, 4).pack(enc)))
    assert pokes == []  # other messages: the gimbal protocol's pacing, unchanged
    h.server.feed(frame)
    assert pokes == [1]
    h.run(1)  # the session opens; its next request waits until a tick takes it
    assert not h.device.awaiting_reply()
    h.server.feed(frame)
    assert h.device.awaiting_reply()
    h.run(1)
    assert not h.device.awaiting_reply()
    h.server.close()
    assert h.device.pending_input == []
