"""Byte transports for MAVLink: a pymavlink connection string -> bytes in, bytes out.

:class:`MavTransport` opens what ``mavutil.mavlink_connection`` opens (udpin, udpout, tcp,
serial) but only uses it for its bytes; parsing and encoding are Kardan's own
(``codec.MavParser`` / ``codec.new_mavlink``), so raw frames can be recorded and bad bytes
counted.

UDP is handled on the socket directly, not through ``mavudp.recv`` / ``write``: pymavlink
keeps the peers of a ``udpin`` socket in a set that its reader grows while a writer
iterates it ("Set changed size during iteration"), and it answers every address it ever
heard.  Here the addresses heard are kept under a lock with the time they were last heard,
and datagrams can be read with their source address (:meth:`MavTransport.read_datagrams`)
and sent to one address (:meth:`MavTransport.send_to`), which the gimbal server uses to
keep one parser per peer and to stream only to peers that asked.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import threading
import time
from typing import Protocol

from protocol.errors import LinkError, LinkLost

#: a ``udpin`` client transport writes to the addresses heard within this many seconds
UDP_PEER_TIMEOUT_S = 5.0
#: datagrams taken in one :meth:`MavTransport.read_datagrams` call at most
MAX_DATAGRAMS_PER_READ = 256
_UDP_MAX = 65535
_SOFT_ERRORS = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED)

Address = tuple[str, int]


class ByteTransport(Protocol):
    """What a MAVLink end needs from a carrier of bytes (serial, TCP, a test double)."""

    #: False: a byte stream with one peer; True: a :class:`DatagramTransport`
    datagrams: bool

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes: ...

    def close(self) -> None: ...


class DatagramTransport(ByteTransport, Protocol):
    """A UDP carrier: whole datagrams with their source address (``datagrams`` is True)."""

    #: the configured peer (the ``udpout`` destination), or None for a listening end
    destination: Address | None

    def read_datagrams(self, timeout_s: float) -> list[tuple[bytes, Address]]: ...

    def send_to(self, data: bytes, addr: Address) -> None: ...


class MavTransport:
    """Byte transport over a pymavlink ``mavutil`` connection (udpin/udpout/tcp/serial).

    Attributes
    ----------
    datagrams
        True on UDP: :meth:`read_datagrams` and :meth:`send_to` are available.
    destination
        The configured peer of a ``udpout`` end (resolved once), else None.
    listening
        True for a ``udpin`` end (it binds the port and learns its peers).
    """

    def __init__(self, conn_str: str, *, baud: int = 115200) -> None:
        from pymavlink import mavutil

        if not conn_str or conn_str.lower().endswith((".tlog", ".bin", ".log", ".mavlink", ".raw")):
            raise LinkError(f"not a live MAVLink connection string: {conn_str!r}")
        device, sep, tail = conn_str.rpartition(",")
        if sep and tail.isdigit() and ":" not in device.split("/")[0]:
            conn_str, baud = device, int(tail)  # "/dev/ttyUSB0,57600", as MAVProxy writes it
        try:
            self._conn = mavutil.mavlink_connection(conn_str, baud=baud, dialect="ardupilotmega",
                                                    autoreconnect=False)
            self.baud = baud
        except Exception as exc:  # OSError, ValueError, OverflowError (port > 65535), SerialException
            raise LinkError(f"cannot open MAVLink connection {conn_str!r}: {exc}") from exc
        self.conn_str = conn_str
        self._write_lock = threading.Lock()
        self._closed = False
        #: bytes thrown away because a serial line had no room (nobody reading)
        self.dropped_bytes = 0
        self._sock: socket.socket | None = None
        self._heard: dict[Address, float] = {}  # udpin: address -> monotonic time last heard
        self._heard_lock = threading.Lock()
        self.destination: Address | None = None
        self.listening = False
        if type(self._conn).__name__ == "mavudp":
            self._sock = self._conn.port
            self.listening = bool(self._conn.udp_server)
            if not self.listening:
                host, port = self._conn.destination_addr
                try:
                    self.destination = (socket.gethostbyname(host), int(port))
                except OSError as exc:
                    self._conn.close()
                    raise LinkError(f"cannot resolve MAVLink destination {host!r}: {exc}") from exc
        self.datagrams = self._sock is not None
        # A serial port or pty is written by us, non-blocking: mavserial's blocking write
        # would freeze the simulated gimbal's control loop once nobody reads the line, and it
        # prints "Device ... is dead" on errors.  A frame cut short is resynced by the reader.
        self._raw_fd = None
        if type(self._conn).__name__ == "mavserial" and getattr(self._conn, "fd", None) is not None:
            os.set_blocking(self._conn.fd, False)
            self._raw_fd = self._conn.fd

    # -- UDP ---------------------------------------------------------------------------------
    def _recv_datagram(self) -> tuple[bytes, Address] | None:
        try:
            data, addr = self._sock.recvfrom(_UDP_MAX)
        except OSError as exc:
            if exc.errno in _SOFT_ERRORS or self._closed:
                return None
            raise LinkLost(f"MAVLink read failed: {exc}") from exc
        addr = (addr[0], addr[1])
        if self.listening:
            with self._heard_lock:
                self._heard[addr] = time.monotonic()
        return bytes(data), addr

    def read_datagrams(self, timeout_s: float) -> list[tuple[bytes, Address]]:
        """UDP only: the datagrams waiting (after up to ``timeout_s``), each with its source."""
        if self._closed:
            raise LinkLost("MAVLink connection closed")
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout_s)
        except (OSError, ValueError) as exc:
            if self._closed:
                return []
            raise LinkLost(f"MAVLink read failed: {exc}") from exc
        out: list[tuple[bytes, Address]] = []
        while ready and len(out) < MAX_DATAGRAMS_PER_READ:
            got = self._recv_datagram()
            if got is None:
                break
            out.append(got)
        return out

    def send_to(self, data: bytes, addr: Address) -> None:
        """UDP only: one datagram to ``addr`` (an unreachable peer is not an error)."""
        if self._closed:
            raise LinkLost("MAVLink connection closed")
        try:
            self._sock.sendto(data, addr)
        except OSError as exc:
            if exc.errno not in _SOFT_ERRORS + (errno.ENOBUFS, errno.EHOSTUNREACH, errno.ENETUNREACH):
                raise LinkLost(f"MAVLink write failed: {exc}") from exc

    def heard(self) -> list[Address]:
        """udpin: the addresses heard within :data:`UDP_PEER_TIMEOUT_S` (a snapshot)."""
        now = time.monotonic()
        with self._heard_lock:
            for addr in [a for a, t in self._heard.items() if now - t > UDP_PEER_TIMEOUT_S]:
                del self._heard[addr]
            return list(self._heard)

    # -- bytes ---------------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Send ``data``: on udpout to the destination, on udpin to every peer heard lately."""
        if self._closed:
            raise LinkLost("MAVLink connection closed")
        if self._sock is not None:
            for addr in ([self.destination] if self.destination else self.heard()):
                self.send_to(data, addr)
            return
        with self._write_lock:
            if self._raw_fd is not None:
                try:
                    n = os.write(self._raw_fd, data)
                except BlockingIOError:
                    n = 0
                except OSError as exc:
                    raise LinkLost(f"MAVLink write failed: {exc}") from exc
                self.dropped_bytes += len(data) - n
                return
            try:
                self._conn.write(data)
            except OSError as exc:
                raise LinkLost(f"MAVLink write failed: {exc}") from exc

    def read(self, timeout_s: float) -> bytes:
        """Bytes received, or b"" after ``timeout_s``."""
        if self._closed:
            raise LinkLost("MAVLink connection closed")
        if self._sock is not None:
            return b"".join(data for data, _addr in self.read_datagrams(timeout_s))
        fd = getattr(self._conn, "fd", None)
        try:
            if fd is not None:
                ready, _, _ = select.select([fd], [], [], timeout_s)
                if not ready:
                    return b""
            data = self._conn.recv(16384)
            if not data and fd is None:
                time.sleep(min(timeout_s, 0.005))
        except (OSError, ValueError) as exc:
            if self._closed:
                return b""
            raise LinkLost(f"MAVLink read failed: {exc}") from exc
        if isinstance(data, str):
            data = data.encode("latin-1")
        return bytes(data or b"")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.close()
        except OSError:
            pass
