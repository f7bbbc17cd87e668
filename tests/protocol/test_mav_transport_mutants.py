"""MavTransport on 127.0.0.1 UDP pairs and a pseudo-terminal, byte by byte, and
``open_mavlink_client`` on the lock-step harness (no simulated time needed for the
transport: every read waits on select with a bound far above what loopback needs).

Expected values written here: a ``udpin`` end writes to the peers heard within 5 s
(docs/mavlink.md, "Peers"); at most 256 datagrams are taken per read; "DEVICE,BAUD" is
MAVProxy's serial syntax.
"""

from __future__ import annotations

import os
import socket
import tty

import pytest

from protocol.errors import LinkError, LinkLost
from protocol.mavlink import client as client_mod
from protocol.mavlink import codec, transport
from protocol.mavlink.transport import MavTransport
from tests.support.mav_harness import MavHarness
from tests.support.mavlink import free_udp_port

WAIT_S = 2.0  # loopback datagrams arrive in microseconds; this only bounds a broken test


@pytest.fixture
def pair():
    port = free_udp_port()
    listener = MavTransport(f"udpin:127.0.0.1:{port}")
    sender = MavTransport(f"udpout:127.0.0.1:{port}")
    yield port, listener, sender
    listener.close()
    sender.close()


def _read_all(t, n):
    out = []
    for _ in range(50):
        out += t.read_datagrams(WAIT_S)
        if len(out) >= n:
            break
    return out


def test_udp_roles(pair):
    port, listener, sender = pair
    assert listener.datagrams and sender.datagrams
    assert listener.listening and not sender.listening
    assert listener.destination is None
    assert sender.destination == ("127.0.0.1", port)
    assert sender.conn_str == f"udpout:127.0.0.1:{port}"


def test_udpin_learns_and_answers_its_peers(pair):
    _port, listener, sender = pair
    listener.write(b"nobody")  # no peer heard yet: goes nowhere, no error
    assert listener.heard() == []
    sender.write(b"hello")
    got = _read_all(listener, 1)
    assert got[0][0] == b"hello"
    addr = got[0][1]
    assert addr[0] == "127.0.0.1" and isinstance(addr[1], int)
    assert listener.heard() == [addr]
    listener.write(b"back")
    assert sender.read(WAIT_S) == b"back"
    listener.send_to(b"direct", addr)
    assert sender.read(WAIT_S) == b"direct"


def test_read_joins_waiting_datagrams_and_times_out_empty(pair):
    _port, listener, sender = pair
    sender.write(b"a")
    sender.write(b"bc")
    data = b""
    for _ in range(20):
        data += listener.read(WAIT_S)
        if len(data) >= 3:
            break
    assert data == b"abc"
    assert listener.read(0.01) == b""
    assert listener.read_datagrams(0.01) == []


def test_a_read_takes_a_bounded_number_of_datagrams(pair, monkeypatch):
    _port, listener, sender = pair
    assert transport.MAX_DATAGRAMS_PER_READ == 256
    monkeypatch.setattr(transport, "MAX_DATAGRAMS_PER_READ", 5)  # a kernel buffer holds ~256 tiny ones
    for i in range(8):
        sender.write(bytes([i]))
    first = []
    for _ in range(50):
        first = listener.read_datagrams(WAIT_S)
        if first:
            break
    assert len(first) == 5  # loopback delivers at sendto: all 8 are waiting
    rest = _read_all(listener, 8 - len(first))
    assert [d for d, _a in first + rest] == [bytes([i]) for i in range(8)]


def test_peers_not_heard_for_5_s_are_forgotten(pair, monkeypatch):
    _port, listener, sender = pair
    now = [1000.0]

    class Clock:
        @staticmethod
        def monotonic():
            return now[0]

        sleep = staticmethod(lambda s: None)

    monkeypatch.setattr(transport, "time", Clock)
    sender.write(b"x")
    addr = _read_all(listener, 1)[0][1]
    now[0] += 5.0
    assert listener.heard() == [addr]  # exactly 5 s: still a peer
    now[0] += 0.01
    assert listener.heard() == []


def test_closed_transport_raises_and_closes_once(pair):
    _port, listener, sender = pair
    listener.close()
    listener.close()
    for call in (lambda: listener.read(0.01), lambda: listener.read_datagrams(0.01), lambda: listener.write(b"x"),
                 lambda: listener.send_to(b"x", ("127.0.0.1", 9))):
        with pytest.raises(LinkLost, match=r"^MAVLink connection closed$"):
            call()


def test_unreachable_peer_is_not_an_error(pair):
    _port, _listener, sender = pair
    dead = free_udp_port()
    sender.send_to(b"x", ("127.0.0.1", dead))
    sender.read(0.05)  # an ICMP "refused" may come back: soft, not a failure
    sender.write(b"y")


@pytest.mark.parametrize("bad,words", [("", "not a live MAVLink connection string: ''"),
                                       ("flight.tlog", "not a live MAVLink connection string: 'flight.tlog'"),
                                       ("x.BIN", "not a live"), ("a.log", "not a live"), ("b.mavlink", "not a live"),
                                       ("c.raw", "not a live"),
                                       ("udpin:127.0.0.1:99999", "cannot open MAVLink connection "
                                                                 "'udpin:127.0.0.1:99999'")])
def test_bad_connection_strings(bad, words):
    with pytest.raises(LinkError) as exc:
        MavTransport(bad)
    assert words in str(exc.value)


def test_serial_device_with_baud_is_split():
    with pytest.raises(LinkError) as exc:
        MavTransport("/dev/kardan-no-such-serial,57600")
    assert "cannot open MAVLink connection '/dev/kardan-no-such-serial':" in str(exc.value)


def test_pty_transport_writes_raw_and_reads_with_select():
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    try:
        import termios

        t = MavTransport(f"{os.ttyname(slave)},57600")
        assert termios.tcgetattr(slave)[4] == termios.B57600  # the line really runs at that speed
        assert t.baud == 57600 and not t.datagrams and t.destination is None and not t.listening
        assert MavTransport(os.ttyname(slave)).baud == 115200
        assert MavTransport(os.ttyname(slave), baud=9600).baud == 9600
        t.write(b"\xfd\x01\x02")
        assert os.read(master, 16) == b"\xfd\x01\x02"
        assert t.dropped_bytes == 0
        assert t.read(0.01) == b""
        os.write(master, b"abc")
        assert t.read(WAIT_S) == b"abc"
        t.close()
        with pytest.raises(LinkLost):
            t.read(0.01)
    finally:
        os.close(master)
        os.close(slave)


def test_full_pty_drops_and_counts_instead_of_blocking():
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    try:
        t = MavTransport(os.ttyname(slave))
        import select

        chunk = b"\x55" * 4096
        for _ in range(200):  # ~800 kB: far beyond what a pty buffers
            t.write(chunk)
        assert 0 < t.dropped_bytes < 200 * len(chunk)
        got = 0
        while select.select([master], [], [], 0.2)[0]:
            got += len(os.read(master, 65536))
        assert got + t.dropped_bytes == 200 * len(chunk)  # every byte either sent or counted
        t.close()
    finally:
        os.close(master)
        os.close(slave)


# -- open_mavlink_client on the lock-step harness --------------------------------------------------
@pytest.fixture
def opened(monkeypatch):
    made = {}

    def fake_transport(conn_str, baud=115200):
        made["conn"] = (conn_str, baud)
        return "transport"

    def fake_client(transport_, **kwargs):
        made["kwargs"] = dict(kwargs)
        made["h"] = MavHarness(client_key=kwargs.pop("signing_key"), **kwargs)
        return made["h"].client

    monkeypatch.setattr(codec, "MavTransport", fake_transport)
    monkeypatch.setattr(client_mod, "MavlinkClient", fake_client)
    yield made
    if "h" in made:
        made["h"].close()


def _mute_opened_gimbal(opened, monkeypatch) -> None:
    """open_mavlink_client gets a harness whose gimbal says nothing."""
    def muted(transport_, **kwargs):
        h = MavHarness(client_key=kwargs.pop("signing_key"), **kwargs)
        h.mute_gimbal = True
        opened["h"] = h
        return h.client

    monkeypatch.setattr(client_mod, "MavlinkClient", muted)


def test_open_discovers_and_takes_control(opened):
    c = client_mod.open_mavlink_client("udpin:127.0.0.1:1", baud=57600, heartbeat_timeout_s=2.0)
    h = opened["h"]
    assert opened["conn"] == ("udpin:127.0.0.1:1", 57600)
    assert opened["kwargs"] == {"system_id": 245, "component_id": 190, "target_system": None,
                                "target_component": None, "heartbeat_timeout_s": 2.0, "signing_key": None,
                                "listeners": []}
    assert c.device_info.system_id == 1
    assert h.server.primary == (245, 190)
    assert c.release_on_close is True
    c.close()
    h.run(2)
    assert h.server.primary == (0, 0)


def test_open_default_baud(opened):
    client_mod.open_mavlink_client("udpin:127.0.0.1:1")
    assert opened["conn"] == ("udpin:127.0.0.1:1", 115200)


def test_open_without_control_reads_the_status(opened):
    c = client_mod.open_mavlink_client("udpin:127.0.0.1:1", take_control=False, system_id=7, component_id=8,
                                       target_system=1, target_component=154)
    h = opened["h"]
    assert opened["kwargs"]["system_id"] == 7 and opened["kwargs"]["target_component"] == 154
    assert h.server.primary == (0, 0)
    assert c.release_on_close is False
    assert c.in_control is False
    assert [m.param1 for m in h.sent_of("COMMAND_LONG") if m.command == 512][-1] == 281


def test_open_uses_the_default_signing_key(opened, monkeypatch):
    from protocol.mavlink import signing

    monkeypatch.setattr(signing, "_default_key", bytes(range(32)))
    with pytest.raises(Exception):  # noqa: B017 - the unsigned harness gimbal is not heard
        client_mod.open_mavlink_client("udpin:127.0.0.1:1", discovery_timeout_s=0.3)
    assert opened["kwargs"]["signing_key"] == bytes(range(32))
    assert opened["h"].pipe.closed  # a failed open closes the client


def test_open_writes_a_tlog(opened, tmp_path):
    path = tmp_path / "link.tlog"
    c = client_mod.open_mavlink_client("udpin:127.0.0.1:1", tlog_path=str(path))
    c.close()
    data = path.read_bytes()
    assert len(data) > 100
    frames = codec.MavParser().feed(data[8:])  # after the first record's 8-byte time stamp
    assert frames and frames[0].get_type() in ("HEARTBEAT", "COMMAND_LONG")
    assert opened["kwargs"]["listeners"] and opened["h"].pipe.writes  # the writer was there before any read


def test_constructor_listeners_hear_the_readers_first_heartbeat():
    """A tlog writer added after the reader thread started could miss our first HEARTBEAT
    and the gimbal's answer to it (seen under load); ``listeners`` are in place before."""
    import threading

    class Line:
        datagrams = False

        def __init__(self):
            self.first = threading.Event()
            self.sent = []

        def write(self, data):
            self.sent.append(bytes(data))
            self.first.set()

        def read(self, timeout_s):
            self.first.wait(timeout_s)
            return b""

        def close(self):
            pass

    line, raw = Line(), []
    c = client_mod.MavlinkClient(line, listeners=[lambda e, p: raw.append(p) if e == "raw" else None])
    try:
        assert line.first.wait(WAIT_S)
        assert raw and raw[0][:2] == ("tx", line.sent[0])
        assert codec.MavParser().feed(raw[0][1])[0].get_type() == "HEARTBEAT"
    finally:
        c.close()


def test_open_failure_closes_and_raises(opened, monkeypatch):
    from protocol.errors import ReplyTimeout

    _mute_opened_gimbal(opened, monkeypatch)
    with pytest.raises(ReplyTimeout):
        client_mod.open_mavlink_client("udpin:127.0.0.1:1", discovery_timeout_s=0.4)
    assert opened["h"].pipe.closed


def test_loopback_socket_sanity():
    # the fixtures above rely on 127.0.0.1 UDP being there
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        assert s.getsockname()[1] > 0


def test_a_socket_that_breaks_under_a_read_is_link_lost(pair):
    _port, listener, _sender = pair
    listener._sock.close()  # not through close(): the transport still thinks it is open
    with pytest.raises(LinkLost, match=r"^MAVLink read failed: "):
        listener.read_datagrams(0.01)


def test_open_waits_10_s_for_a_gimbal_by_default(opened, monkeypatch):
    from protocol.errors import ReplyTimeout

    _mute_opened_gimbal(opened, monkeypatch)
    with pytest.raises(ReplyTimeout, match=r"^no MAVLink gimbal heartbeat within 10 s$"):
        client_mod.open_mavlink_client("udpin:127.0.0.1:1")
    assert opened["h"].now() == pytest.approx(10.0, abs=0.02)


def test_send_errors_soft_and_hard(pair):
    import errno

    _port, listener, _sender = pair

    class Sock:
        def __init__(self, code):
            self.code = code

        def sendto(self, data, addr):
            raise OSError(self.code, os.strerror(self.code))

    real = listener._sock
    try:
        for code in (errno.EAGAIN, errno.ECONNREFUSED, errno.ENOBUFS, errno.EHOSTUNREACH, errno.ENETUNREACH):
            listener._sock = Sock(code)
            listener.send_to(b"x", ("127.0.0.1", 9))  # a peer that cannot be reached now: not an error
        listener._sock = Sock(errno.EPERM)
        with pytest.raises(LinkLost, match=r"^MAVLink write failed: "):
            listener.send_to(b"x", ("127.0.0.1", 9))
    finally:
        listener._sock = real


def test_serial_write_failure_is_link_lost():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        t = MavTransport(os.ttyname(slave))
        # the line goes away under the transport: its other end hangs up.  (Closing the
        # transport's own fd instead left pyserial to close that number again when collected,
        # by then another test's file: "Bad file descriptor" in a later test.)
        os.close(master)
        with pytest.raises(LinkLost, match=r"^MAVLink write failed: "):
            t.write(b"x")
        with pytest.raises(LinkLost, match=r"^MAVLink read failed: "):
            t.read(0.01)
        t.close()
        assert not t._conn.port.is_open
    finally:
        os.close(slave)
