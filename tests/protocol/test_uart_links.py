"""Transports: pyserial URLs (loop, socket, pty) and the in-process pipe; vanished ports."""

import os
import select
import socket
import threading
import time
import tty

import pytest

from protocol.errors import LinkError, LinkLost
from protocol.links import Transport, open_serial_transport, pipe_pair
from protocol.uart import messages as m
from protocol.uart.client import UartClient


def read_until(t, n, timeout_s=30.0):  # ends as soon as n bytes are in
    out = b""
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += t.read(4096, 0.05)
    return out


def test_missing_device_is_one_line_link_error():
    with pytest.raises(LinkError) as info:
        open_serial_transport("/dev/does-not-exist-kardan", 921600)
    text = str(info.value)
    assert "/dev/does-not-exist-kardan" in text and "\n" not in text
    assert not isinstance(info.value, LinkLost)


@pytest.mark.parametrize("url", ["nope://x", "", "socket://127.0.0.1:1"])
def test_bad_urls_are_link_errors(url):
    with pytest.raises(LinkError):
        open_serial_transport(url, 115200)


def test_loop_url_echoes():
    t = open_serial_transport("loop://", 921600)
    assert isinstance(t, Transport)
    t.write(b"$PING*10\r\n")
    assert read_until(t, 10) == b"$PING*10\r\n"
    assert t.read(10, 0.01) == b""
    t.close()
    t.close()  # idempotent
    with pytest.raises(LinkLost):
        t.write(b"x")


def test_pty_closed_by_device_is_link_lost():
    master, slave = os.openpty()
    tty.setraw(slave)  # clarification 17: the device side sets raw mode
    tty.setraw(master)
    t = open_serial_transport(os.ttyname(slave), 921600)
    os.write(master, b"$PONG,1,x*00\r\n")
    assert read_until(t, 14).startswith(b"$PONG")
    os.close(master)
    with pytest.raises(LinkLost):
        for _ in range(50):
            t.read(100, 0.02)
    t.close()
    os.close(slave)


def test_socket_reset_is_link_lost_and_client_reports_once():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    conns = []
    threading.Thread(target=lambda: conns.append(server.accept()[0]), daemon=True).start()
    client = UartClient(open_serial_transport(f"socket://127.0.0.1:{port}", 921600))
    lost = []
    client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    deadline = time.monotonic() + 30  # bounds a broken test only
    while not conns and time.monotonic() < deadline:
        time.sleep(0.01)
    conns[0].sendall(m.encode_pong("tcp"))
    conns[0].close()
    server.close()
    deadline = time.monotonic() + 30
    while not lost and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(lost) == 1 and not client.connected
    client.close()


def test_pipe_pair_both_ways_and_close():
    a, b = pipe_pair()
    a.write(b"hello")
    assert b.read(3, 0.1) == b"hel" and b.read(10, 0.1) == b"lo"
    b.write(b"x")
    assert a.read(10, 0.1) == b"x"
    assert a.read(10, 0.01) == b""
    b.close()
    with pytest.raises(LinkLost):
        a.read(10, 0.01)
    with pytest.raises(LinkLost):
        a.write(b"y")


def test_client_over_a_real_pty():
    """The whole host path over a pseudo-terminal: a tiny device answers on the master side."""
    from protocol.uart import FrameDecoder

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    stop = threading.Event()

    def device():
        dec = FrameDecoder()
        tick = 0
        while not stop.is_set():
            if not select.select([master], [], [], 0.01)[0]:
                tick += 2
                os.write(master, m.encode_telemetry_t(tick, (0.5, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                                                      (0, 0, 0)))
                continue
            for f in dec.feed(os.read(master, 4096)):
                reply = m.encode_pong("pty-dev") if f.type == "PING" else m.encode_nak(f.type, "RANGE")
                os.write(master, reply)

    thread = threading.Thread(target=device, daemon=True)
    thread.start()
    client = UartClient(open_serial_transport(os.ttyname(slave), 115200))
    try:
        assert client.ping().firmware_id == "pty-dev"
        with pytest.raises(Exception, match="RANGE"):
            client.set_mode("JPOS")
        assert client.wait_ticks(4, timeout_s=30) >= 4
        assert client.stats()["rx_bad"] == 0
    finally:
        stop.set()
        thread.join()
        client.close()
        os.close(master)
        os.close(slave)


class CountingPort:
    """A pyserial-like port holding ``data``; counts ``read`` calls.  ``counts=False`` behaves as
    pyserial's ``socket://`` port: ``in_waiting`` is 1 whenever anything waits."""

    def __init__(self, data: bytes, *, counts: bool) -> None:
        self.data, self.counts, self.reads, self.timeout = bytearray(data), counts, 0, None

    @property
    def in_waiting(self) -> int:
        return len(self.data) if self.counts else int(bool(self.data))

    def read(self, n: int = 1) -> bytes:
        self.reads += 1
        out = bytes(self.data[:n])
        del self.data[:n]
        return out

    def close(self) -> None:
        pass


@pytest.mark.parametrize("counts", [True, False])
def test_serial_read_returns_whole_available_chunk_in_two_port_reads_at_most(counts):
    from protocol.links import SerialTransport

    payload = m.encode_telemetry_t(7, (0.1, 0.2, 0.3), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)) * 4
    port = CountingPort(payload, counts=counts)
    t = SerialTransport(port, "fake", in_waiting_counts=counts)
    assert t.read(4096, 0.05) == payload and port.reads <= 2  # not one byte per call
    port.data += payload
    assert t.read(100, 0.05) == payload[:100] and t.read(4096, 0.05) == payload[100:]
    assert t.read(4096, 0.05) == b""


def test_socket_url_reads_what_arrived_in_one_call():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    t = open_serial_transport(f"socket://127.0.0.1:{server.getsockname()[1]}", 921600)
    conn, _ = server.accept()
    try:
        payload = b"".join(m.encode_telemetry_r(k, (0.1, 0, 0), (0, 0, 0)) for k in range(10))
        conn.sendall(payload)  # one loopback segment: all of it is there once the first byte is
        assert t.read(4096, 2.0) == payload  # pyserial's in_waiting (0 or 1) gave one byte a call
        assert t.read(4096, 0.01) == b""
        conn.sendall(b"$PONG,1,x*00\r\n")
        assert t.read(4, 2.0) == b"$PON"  # max_bytes holds; the rest waits for the next call
        assert t.read(4096, 2.0) == b"G,1,x*00\r\n"
    finally:
        t.close()
        conn.close()
        server.close()
