"""MAVLink server hardening (issue 13, items 2 and 6-10): each test fails on the server as it
was before (tag ``baseline-pre-structure``).

The device is advanced by hand (lock-step); where a second socket matters the peers are real
UDP sockets on 127.0.0.1, and each wait polls for a condition with a generous deadline (no
timing is asserted).
"""

from __future__ import annotations

import math
import socket
import time

import pytest

from protocol.mavlink import codec, params
from protocol.mavlink.codec import mav2
from tests.support.mavlink import free_udp_port

pytestmark = pytest.mark.timeout(60)

GIMBAL = (1, 154)
KEY = bytes(range(32))


class UdpPeer:
    """One ground-station socket on 127.0.0.1 with its own MAVLink ids."""

    def __init__(self, port: int, system_id: int = 245, component_id: int = 190, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.mav = codec.new_mavlink(system_id, component_id)
        if key is not None:
            from protocol.mavlink.signing import setup_signing

            setup_signing(self.mav, key)
        self.parser = codec.MavParser()
        if key is not None:
            decoder = codec.new_mavlink(0, 0)
            setup_signing(decoder, key)  # this peer accepts only frames signed with its key
            self.parser = codec.MavParser(decoder)
        self.got: list = []

    def send(self, msg) -> None:
        self.sock.sendto(bytes(msg.pack(self.mav)), self.dest)

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def command(self, command: int, *p: float) -> None:
        pv = list(p) + [0.0] * (7 - len(p))
        self.send(self.mav.command_long_encode(*GIMBAL, command, 0, *pv))

    def drain(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                break
            out += self.parser.feed(data)
        self.got += out
        return out

    def of(self, kind: str) -> list:
        return [m for m in self.got if m.get_type() == kind]

    def close(self) -> None:
        self.sock.close()


class UdpLockStep:
    """A simulated gimbal advanced by hand behind a real ``udpin:127.0.0.1`` server."""

    def __init__(self, **server_kw) -> None:
        from plant.device import SimulatedGimbal
        from plant.mavlink_device import MavlinkGimbalServer

        self.port = free_udp_port()
        self.device = SimulatedGimbal(seed=1)
        self.server = MavlinkGimbalServer(self.device, f"udpin:127.0.0.1:{self.port}", **server_kw).start()
        self.peers: list[UdpPeer] = []

    def peer(self, *ids: int, key: bytes | None = None) -> UdpPeer:
        p = UdpPeer(self.port, *ids, key=key)
        self.peers.append(p)
        return p

    def until(self, predicate, max_ticks: int = 2000, wall_s: float = 30.0) -> bool:
        """Advance one tick at a time (giving the reader thread time) until ``predicate()``."""
        deadline = time.monotonic() + wall_s
        for _ in range(max_ticks):
            for p in self.peers:
                p.drain()
            if predicate():
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)  # the reader thread parses what arrived
            self.device.advance_ticks(1)
        return False

    def run(self, ticks: int) -> None:
        self.device.advance_ticks(ticks)
        for p in self.peers:
            p.drain()

    def close(self) -> None:
        self.server.close()
        for p in self.peers:
            p.close()


@pytest.fixture
def udp_ls():
    ls = UdpLockStep()
    yield ls
    ls.close()


def _acks(peer: UdpPeer, command: int) -> list:
    return [m for m in peer.of("COMMAND_ACK") if m.command == command]


# -- item 6: one peer's torn frame never holds back another peer ---------------------------------
def test_torn_frame_of_one_peer_does_not_hold_back_another(udp_ls):
    junk, good = udp_ls.peer(200, 191), udp_ls.peer()
    junk.raw(b"\xfd\xff\x01")  # a frame start claiming 255 bytes that never come
    good.send(good.mav.heartbeat_encode(6, 8, 0, 0, 0))
    good.command(mav2.MAV_CMD_REQUEST_MESSAGE, 283)
    assert udp_ls.until(lambda: _acks(good, mav2.MAV_CMD_REQUEST_MESSAGE))
    assert _acks(good, mav2.MAV_CMD_REQUEST_MESSAGE)[0].result == mav2.MAV_RESULT_ACCEPTED
    assert good.of("GIMBAL_DEVICE_INFORMATION")


# -- item 7: silent peers are forgotten; streams only to peers that asked -----------------------------
def test_heartbeat_only_peer_gets_no_streams_and_is_forgotten(udp_ls):
    lurker, gcs = udp_ls.peer(200, 191), udp_ls.peer()
    lurker.send(lurker.mav.heartbeat_encode(6, 8, 0, 0, 0))  # one 21-byte datagram, then silence
    gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0))
    gcs.command(mav2.MAV_CMD_REQUEST_MESSAGE, 280)              # a GCS that speaks to the gimbal
    assert udp_ls.until(lambda: lurker.of("HEARTBEAT") and _acks(gcs, mav2.MAV_CMD_REQUEST_MESSAGE))
    for _ in range(8):  # 8 s of device time; the GCS keeps its 1 Hz heartbeat, the lurker is silent
        gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0))
        udp_ls.run(100)
    # the lurker: a few heartbeats, never a stream; nothing at all once it was forgotten
    assert not lurker.of("GIMBAL_DEVICE_ATTITUDE_STATUS") and not lurker.of("DEBUG_FLOAT_ARRAY")
    assert len(lurker.got) <= 8
    lurker.got.clear()
    udp_ls.run(300)
    assert lurker.got == []
    # the GCS that asked streams all along
    assert len(gcs.of("GIMBAL_DEVICE_ATTITUDE_STATUS")) >= 80
    assert len(gcs.of("DEBUG_FLOAT_ARRAY")) >= 300


def test_one_off_peers_do_not_pile_up(udp_ls):
    one_offs = [udp_ls.peer(200, 100 + i) for i in range(40)]
    for p in one_offs:
        p.send(p.mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert udp_ls.until(lambda: all(p.of("HEARTBEAT") for p in one_offs))
    udp_ls.run(700)
    for p in one_offs:
        p.got.clear()
    udp_ls.run(200)
    assert all(p.got == [] for p in one_offs)
    assert udp_ls.server.peers == []


# -- item 8: control guards parameter writes, storage, and the controller's ids ----------------------------
def _take_control(ls, peer):
    peer.send(peer.mav.heartbeat_encode(6, 8, 0, 0, 0))
    peer.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, 0, 0, 0)
    assert ls.until(lambda: _acks(peer, mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE))
    assert ls.server.primary == (peer.mav.srcSystem, peer.mav.srcComponent)


def test_param_set_and_storage_refused_without_control(udp_ls):
    owner, other = udp_ls.peer(), udp_ls.peer(200, 191)
    _take_control(udp_ls, owner)
    fw = udp_ls.device.firmware
    key = params.lookup("VEL_PIT_P_K").key
    before = fw.get_gain(key)
    other.send(other.mav.param_set_encode(*GIMBAL, b"VEL_PIT_P_K", 0.5, params.MAV_PARAM_TYPE_REAL32))
    assert udp_ls.until(lambda: other.of("PARAM_VALUE"))
    assert other.of("PARAM_VALUE")[0].param_value == pytest.approx(before.K)  # the old value echoed
    assert fw.get_gain(key) == before
    for action in (1, 2, 0):  # save, factory defaults, load
        other.command(mav2.MAV_CMD_PREFLIGHT_STORAGE, action)
        assert udp_ls.until(lambda a=action: len(_acks(other, mav2.MAV_CMD_PREFLIGHT_STORAGE)) > [1, 2, 0].index(a))
    assert [a.result for a in _acks(other, mav2.MAV_CMD_PREFLIGHT_STORAGE)] == [mav2.MAV_RESULT_DENIED] * 3
    # the controller may
    owner.send(owner.mav.param_set_encode(*GIMBAL, b"VEL_PIT_P_K", 0.5, params.MAV_PARAM_TYPE_REAL32))
    assert udp_ls.until(lambda: fw.get_gain(key).K == 0.5)


def test_second_socket_with_the_controllers_ids_is_refused(udp_ls):
    owner = udp_ls.peer()
    _take_control(udp_ls, owner)
    spoofer = udp_ls.peer()  # same 245/190, another socket
    fw = udp_ls.device.firmware
    udp_ls.run(5)
    before = tuple(fw.references[0])
    spoofer.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -40, 30, math.nan, math.nan, 0, 0, 0)
    spoofer.command(mav2.MAV_CMD_PREFLIGHT_STORAGE, 2)
    udp_ls.until(lambda: getattr(udp_ls.server, "spoofed_messages", 0) >= 2 or spoofer.of("COMMAND_ACK"),
                 max_ticks=200)
    udp_ls.run(20)
    assert not spoofer.of("COMMAND_ACK") and not _acks(owner, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)
    assert udp_ls.server.spoofed_messages == 2
    assert fw.mode != "ATT" or tuple(fw.references[0]) == before
    owner.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -10, 0, math.nan, math.nan, 0, 0, 0)
    assert udp_ls.until(lambda: _acks(owner, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW))
    assert _acks(owner, mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)[0].result == mav2.MAV_RESULT_ACCEPTED


# -- item 2 (MAVLink side): a failed flash save is answered FAILED -------------------------------------------
def test_failed_flash_save_answers_failed(lockstep):
    def broken(_gains):
        raise OSError(2, "No such file or directory")

    lockstep.device.firmware.nv.write = broken
    mav = lockstep.peer()
    msgs = lockstep.send(mav.command_long_encode(*GIMBAL, mav2.MAV_CMD_PREFLIGHT_STORAGE, 0, 1, 0, 0, 0, 0, 0, 0))
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == mav2.MAV_CMD_PREFLIGHT_STORAGE]
    assert [a.result for a in acks] == [mav2.MAV_RESULT_FAILED]
    assert lockstep.run(100)  # the gimbal runs on and streams


# -- item 10: absurd message intervals -------------------------------------------------------------------------
def test_huge_message_interval_then_get_interval(lockstep):
    mav = lockstep.peer()

    def cmd(command, *p):
        pv = list(p) + [0.0] * (7 - len(p))
        return lockstep.send(mav.command_long_encode(*GIMBAL, command, 0, *pv))

    msgs = cmd(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 285, 1e30)
    assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [mav2.MAV_RESULT_DENIED]
    msgs = cmd(mav2.MAV_CMD_GET_MESSAGE_INTERVAL, 285)
    assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [mav2.MAV_RESULT_ACCEPTED]
    assert [m.interval_us for m in msgs if m.get_type() == "MESSAGE_INTERVAL"] == [100_000]  # unchanged
    msgs = cmd(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 285, 2e9)  # 2000 s: the longest MESSAGE_INTERVAL reports
    msgs = cmd(mav2.MAV_CMD_GET_MESSAGE_INTERVAL, 285)
    assert [m.interval_us for m in msgs if m.get_type() == "MESSAGE_INTERVAL"] == [2_000_000_000]


class _SendHook:
    """A socket stand-in whose first ``sendto`` lets another peer's datagram be read meanwhile."""

    def __init__(self, sock, during) -> None:
        self._sock, self._during = sock, during

    def sendto(self, data, addr):
        during, self._during = self._during, None
        if during is not None:
            during()
        return self._sock.sendto(data, addr)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_peer_joining_while_sending_does_not_break_the_send():
    port = free_udp_port()
    transport = codec.MavTransport(f"udpin:127.0.0.1:{port}")
    peers = [UdpPeer(port, 200, 100 + i) for i in range(3)]
    try:
        for p in peers[:2]:
            p.raw(b"hello")
        deadline = time.monotonic() + 30  # bounds a broken test only
        while len(getattr(transport, "heard", lambda: transport._conn.clients)()) < 2 and time.monotonic() < deadline:
            transport.read(0.05)
        peers[2].raw(b"late")
        hook = _SendHook(transport._conn.port, lambda: transport.read(1.0))
        transport._conn.port = hook
        transport._sock = hook
        transport.write(b"to everyone")  # pymavlink: "Set changed size during iteration"
        time.sleep(0.05)
        assert [p.sock.recv(100) for p in peers[:2]] == [b"to everyone"] * 2
    finally:
        transport.close()
        for p in peers:
            p.close()


# -- item 9: MAVLink 2 signing ---------------------------------------------------------------------------------
def test_signed_server_drops_unsigned_and_wrongly_signed_frames():
    ls = UdpLockStep(signing_key=KEY)
    try:
        plain, wrong, right = ls.peer(200, 191), ls.peer(201, 191, key=bytes(32)), ls.peer(202, 191, key=KEY)
        for p in (plain, wrong, right):
            p.command(mav2.MAV_CMD_REQUEST_MESSAGE, 283)
        assert ls.until(lambda: ls.server.bad_signatures >= 2 and _acks(right, mav2.MAV_CMD_REQUEST_MESSAGE))
        ls.run(20)
        assert not plain.of("COMMAND_ACK") and not wrong.of("COMMAND_ACK")
        assert ls.server.bad_signatures == 2 and ls.server.signed
        # what the gimbal sends is signed with the key: the peer's parser holds it and accepts all
        assert right.of("GIMBAL_DEVICE_INFORMATION") and right.parser.bad_signatures == 0
        assert all(bytes(m.get_msgbuf())[2] & 0x01 for m in right.got)  # incompat flag: signed
        assert right.parser.bad_frames == 0
    finally:
        ls.close()


def test_kardan_client_and_server_signed(live_signed_gimbal):
    from protocol.errors import ReplyTimeout
    from protocol.mavlink.client import open_mavlink_client

    port, server = live_signed_gimbal
    client = open_mavlink_client(f"udpout:127.0.0.1:{port}", signing_key=KEY)
    try:
        assert client.signed and client.device_info.system_id == 1
        assert server.primary == (245, 190)
        client.set_param("VEL_PIT_P_K", 0.09)
        assert client.get_param("VEL_PIT_P_K") == 0.09
        client.wait_ticks(20)
    finally:
        client.close()
    with pytest.raises(ReplyTimeout):
        open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=191, discovery_timeout_s=1.5)
    assert server.bad_signatures > 0


@pytest.fixture
def live_signed_gimbal():
    from plant.device import SimulatedGimbal
    from plant.mavlink_device import MavlinkGimbalServer
    from plant.realtime import RealtimeRunner

    port = free_udp_port()
    device = SimulatedGimbal(seed=3)
    server = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port}", signing_key=KEY).start()
    runner = RealtimeRunner(device).start()
    yield port, server
    runner.stop()
    server.close()


def test_signing_key_files(tmp_path):
    from protocol.mavlink.signing import load_signing_key

    (tmp_path / "hex.key").write_text(KEY.hex() + "\n")
    (tmp_path / "raw.key").write_bytes(KEY)
    (tmp_path / "short.key").write_text("abcd")
    assert load_signing_key(tmp_path / "hex.key") == KEY == load_signing_key(tmp_path / "raw.key")
    with pytest.raises(ValueError, match="short.key"):
        load_signing_key(tmp_path / "short.key")
    with pytest.raises(ValueError, match="missing.key"):
        load_signing_key(tmp_path / "missing.key")


def test_open_to_network_warning():
    from plant.mavlink_device import open_to_network_warning

    assert "signing-key" in open_to_network_warning("udpin:0.0.0.0:14560", None)
    assert open_to_network_warning("udpin:0.0.0.0:14560", KEY) is None
    assert open_to_network_warning("udpin:127.0.0.1:14560", None) is None
    assert open_to_network_warning("udpout:10.0.0.5:14550", None) is None


def test_peer_table_is_bounded(udp_ls, monkeypatch):
    import plant.mavgimbal.link

    monkeypatch.setattr(plant.mavgimbal.link, "MAX_PEERS", 4)
    first = [udp_ls.peer(200, 100 + i) for i in range(4)]
    for p in first:
        p.send(p.mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert udp_ls.until(lambda: all(p.of("HEARTBEAT") for p in first))
    late = udp_ls.peer(200, 120)
    late.send(late.mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert udp_ls.until(lambda: udp_ls.server.link.dropped_peers == 1, max_ticks=50)
    udp_ls.run(50)
    assert late.got == [] and len(udp_ls.server.peers) == 4
    udp_ls.run(600)  # the four are forgotten: room again
    late.send(late.mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert udp_ls.until(lambda: late.of("HEARTBEAT"))
