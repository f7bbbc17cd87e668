"""The gimbal's UART protocol carried inside MAVLink: SERIAL_CONTROL passthrough.

MAVLink's SERIAL_CONTROL message is how an autopilot exposes a serial port of the vehicle
to a ground station (MAVProxy's ``nsh``, QGroundControl's console).  A Kardan gimbal that
offers it answers SERIAL_CONTROL on device :data:`TUNNEL_DEVICE` (``SERIAL_CONTROL_SERIAL0``
= 100, its own UART) by feeding the bytes to its UART command handler and returning that
UART session's output (replies, ``$T``/``$R``/``$S`` telemetry) in SERIAL_CONTROL frames.
That carries the modes the Gimbal Protocol v2 has not (JPOS, JVEL, DUTY, ``$SIM``).

:class:`SerialTunnel` is a ``protocol.links.Transport`` on a :class:`MavlinkClient`; the
ordinary :class:`protocol.uart.client.UartClient` runs on it unchanged::

    client = open_uart_tunnel_client("udpout:127.0.0.1:14577")   # a UartClient
    client.set_setpoint("JVEL", (0.0, 0.0, 0.5))

Wire rules (``docs/mavlink.md``, "UART passthrough"):

* requests: ``device`` 100, ``flags`` RESPOND | EXCLUSIVE | MULTI, ``count`` <= 70 bytes of
  ``data``; longer writes are split into 70-byte frames, in order;
* the gimbal answers with ``flags`` REPLY on the same device, ``count`` <= 70;
* a request without EXCLUSIVE hands the port back (ends the session);
* while open, a request (``count`` 0 is a keep-alive) at least every
  :data:`KEEPALIVE_S`; the gimbal ends a session silent for 5 s of device time.

A frame whose ``count`` exceeds 70 is malformed: it is dropped and counted, never
truncated into the byte stream.
"""

from __future__ import annotations

import threading

from protocol.errors import LinkError, LinkLost, ReplyTimeout
from protocol.mavlink.codec import mav2

#: the SERIAL_CONTROL device the gimbal's UART answers on (SERIAL_CONTROL_SERIAL0)
TUNNEL_DEVICE = mav2.SERIAL_CONTROL_SERIAL0
#: bytes in one SERIAL_CONTROL frame at most (the ``data[70]`` field)
CHUNK_BYTES = 70
FLAG_REPLY = mav2.SERIAL_CONTROL_FLAG_REPLY
FLAG_RESPOND = mav2.SERIAL_CONTROL_FLAG_RESPOND
FLAG_EXCLUSIVE = mav2.SERIAL_CONTROL_FLAG_EXCLUSIVE
FLAG_BLOCKING = mav2.SERIAL_CONTROL_FLAG_BLOCKING
FLAG_MULTI = mav2.SERIAL_CONTROL_FLAG_MULTI
#: the flags of every request while the session is open
REQUEST_FLAGS = FLAG_RESPOND | FLAG_EXCLUSIVE | FLAG_MULTI
#: a request at least this often keeps the session open (the gimbal drops it after 5 s)
KEEPALIVE_S = 1.0
#: received bytes kept for a reader that does not read (older ones are dropped and counted)
MAX_RX_BYTES = 1 << 20

NO_TUNNEL = ("the gimbal offers no UART passthrough over SERIAL_CONTROL (device {device}); the joint-space "
             "and open-loop modes the tuner needs (JPOS, JVEL, DUTY) are not in the MAVLink Gimbal Protocol v2")


class NoTunnel(LinkError):
    """The gimbal did not answer the UART protocol over SERIAL_CONTROL."""


def split_chunks(data: bytes) -> list[bytes]:
    """``data`` in SERIAL_CONTROL-sized pieces (70 bytes; none for empty data)."""
    return [bytes(data[i:i + CHUNK_BYTES]) for i in range(0, len(data), CHUNK_BYTES)]


def chunk_payload(msg) -> bytes | None:
    """The bytes one SERIAL_CONTROL carries, or None when its ``count`` is malformed (> 70)."""
    count = int(msg.count)
    data = bytes(msg.data)
    if count > CHUNK_BYTES or count > len(data):
        return None
    return data[:count]


def encode_chunk(encoder, chunk: bytes, flags: int, *, device: int = TUNNEL_DEVICE, timeout_ms: int = 0):
    """A SERIAL_CONTROL message carrying ``chunk`` (at most 70 bytes) built with ``encoder``."""
    if len(chunk) > CHUNK_BYTES:
        raise ValueError(f"SERIAL_CONTROL carries {CHUNK_BYTES} bytes at most, got {len(chunk)}")
    padded = list(chunk) + [0] * (CHUNK_BYTES - len(chunk))
    return encoder.serial_control_encode(device, flags, timeout_ms, 0, len(chunk), padded)


class SerialTunnel:
    """A ``protocol.links.Transport`` through the gimbal's SERIAL_CONTROL passthrough.

    Parameters
    ----------
    mav
        An open, discovered :class:`protocol.mavlink.client.MavlinkClient` (its target ids
        are the gimbal's); closed with the tunnel when ``own_client``.
    device
        The SERIAL_CONTROL device id (:data:`TUNNEL_DEVICE`).

    Attributes
    ----------
    bad_messages
        SERIAL_CONTROL replies dropped because their ``count`` was malformed.
    dropped_bytes
        Received bytes thrown away because nobody read them (over :data:`MAX_RX_BYTES`).
    """

    def __init__(self, mav, *, device: int = TUNNEL_DEVICE, own_client: bool = True) -> None:
        self.mav = mav
        self.device = device
        self.own_client = own_client
        self.name = f"SERIAL_CONTROL {device} of {mav.target_system}/{mav.target_component}"
        self._rx = bytearray()
        self._cond = threading.Condition()
        self._closed = False
        self._lost: str | None = None
        self._write_lock = threading.Lock()
        self._last_tx = None
        self.bad_messages = 0
        self.dropped_bytes = 0
        self.rx_bytes = 0
        self.tx_bytes = 0
        mav.add_message_hook("SERIAL_CONTROL", self._on_serial)
        mav.add_listener(self._on_event)

    # -- receiving (the MAVLink client's reader thread) ----------------------------------------
    def _on_serial(self, msg) -> None:
        if msg.device != self.device or not msg.flags & FLAG_REPLY:
            return  # another port, or a request (ours echoed, another station's)
        payload = chunk_payload(msg)
        with self._cond:
            if payload is None:
                self.bad_messages += 1
                return
            if not payload:
                return
            self._rx += payload
            self.rx_bytes += len(payload)
            over = len(self._rx) - MAX_RX_BYTES
            if over > 0:
                del self._rx[:over]
                self.dropped_bytes += over
            self._cond.notify_all()

    def _on_event(self, event: str, payload) -> None:
        if event == "link_lost":
            with self._cond:
                self._lost = str(payload)
                self._cond.notify_all()

    # -- Transport --------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise LinkLost(f"{self.name} closed")
        if self._lost is not None:
            raise LinkLost(self._lost)

    def _send(self, chunk: bytes, flags: int) -> None:
        with self._write_lock:
            self.mav.send_message(encode_chunk(self.mav.encoder, chunk, flags, device=self.device))
            self._last_tx = self.mav._clock()
            self.tx_bytes += len(chunk)

    def write(self, data: bytes) -> None:
        """Send ``data`` to the gimbal's UART, in 70-byte SERIAL_CONTROL frames."""
        self._check_open()
        for chunk in split_chunks(bytes(data)) or [b""]:
            self._send(chunk, REQUEST_FLAGS)

    def keepalive(self) -> None:
        """A ``count`` 0 request when nothing was sent for :data:`KEEPALIVE_S` (holds the session)."""
        last = self._last_tx
        if last is None or self.mav._clock() - last >= KEEPALIVE_S:
            self._send(b"", REQUEST_FLAGS)

    def read(self, max_bytes: int = 4096, timeout_s: float = 0.1) -> bytes:
        """Bytes from the gimbal's UART, waiting up to ``timeout_s`` (b"" on timeout)."""
        self._check_open()
        self.keepalive()
        with self._cond:
            if not self._rx and not self._closed and self._lost is None:
                self._cond.wait(timeout_s)
            self._check_open()
            data = bytes(self._rx[:max_bytes])
            del self._rx[:max_bytes]
            return data

    def close(self) -> None:
        """Hand the port back (a request without EXCLUSIVE), then close the MAVLink client."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        try:
            if self._lost is None:
                self._send(b"", FLAG_RESPOND)
        except LinkError:
            pass
        finally:
            if self.own_client:
                self.mav.close()


def open_uart_tunnel_client(conn_str: str, *, take_control: bool = True, reply_timeout_s: float = 0.5,
                            **mav_kw):
    """A :class:`~protocol.uart.client.UartClient` on the gimbal at ``conn_str`` through SERIAL_CONTROL.

    Opens the MAVLink client (discovery, gimbal-manager control unless ``take_control`` is
    False; ``mav_kw`` go to :func:`open_mavlink_client`), then proves the passthrough
    with a ``$PING``.  ``reply_timeout_s`` is the UART client's per-attempt reply timeout
    (longer than the 200 ms of a wire: the replies cross the network and the gimbal's tick).

    Raises
    ------
    NoTunnel
        The gimbal speaks MAVLink but does not answer the UART protocol over SERIAL_CONTROL.
    LinkError, ReplyTimeout
        As :func:`protocol.mavlink.client.open_mavlink_client`.
    """
    from protocol.mavlink.client import open_mavlink_client
    from protocol.uart.client import UartClient

    mav = open_mavlink_client(conn_str, take_control=take_control, **mav_kw)
    tunnel = SerialTunnel(mav)
    return probe(UartClient(tunnel, name=f"mavlink:{conn_str} (SERIAL_CONTROL {tunnel.device})",
                            timeout_s=reply_timeout_s))


def probe(client):
    """``client`` after a ``$PING`` answered through its tunnel (closed and :class:`NoTunnel` if not)."""
    try:
        client.ping()
    except ReplyTimeout:
        device = getattr(client.transport, "device", TUNNEL_DEVICE)
        client.close()
        raise NoTunnel(NO_TUNNEL.format(device=device)) from None
    except BaseException:
        client.close()
        raise
    return client
