"""The gimbal's UART over MAVLink: SERIAL_CONTROL passthrough on device 100 (server side).

Each (peer, sender ids) that sends SERIAL_CONTROL with EXCLUSIVE on
:data:`protocol.mavlink.tunnel.TUNNEL_DEVICE` gets its own UART *session*: a frame decoder
and a :class:`plant.fw_uart.FirmwareUart` on the same firmware that ``kardan sim --uart``
serves, so the commands, replies, NAK codes and telemetry are the UART protocol's own
(uart-v1.md).  The session's output (replies, ``$T``/``$R`` at the ``$TRATE`` rate, ``$S``
once a second) goes back to that peer only, in SERIAL_CONTROL frames with REPLY set.

Control (``docs/mavlink.md``, "UART passthrough"): the queries ``$PING``, ``$GAIN?`` and
``$LIM?`` are answered for anyone; every command that drives the gimbal or changes its
gains, flash or telemetry needs gimbal-manager control, like setpoints and PARAM_SET
(:meth:`GimbalManager.in_control`: the primary controller, or anyone while nobody holds
it).  A peer not in control gets ``NAK,<TYPE>,BUSY``.

A session ends on a request without EXCLUSIVE, when its peer is forgotten, or after
:data:`SESSION_TIMEOUT_TICKS` without a request.  A request whose ``count`` exceeds 70 is
dropped and counted (:attr:`UartTunnel.bad_messages`).  ``$TRUTH`` is not sent through
the tunnel (the simulator's truth is not the UART a real gimbal has).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from plant.fw_uart import FirmwareUart
from protocol.errors import CommandRejected
from protocol.mavlink import tunnel as wire
from protocol.types import TICK_HZ, NakCode
from protocol.uart import messages as uart_msg
from protocol.uart.framing import FrameDecoder

from .constants import PEER_TIMEOUT_TICKS

#: a session with no request for this long (device ticks) is closed
SESSION_TIMEOUT_TICKS = PEER_TIMEOUT_TICKS
#: output bytes a session may hold for its peer; a frame that does not fit is dropped
MAX_SESSION_OUT_BYTES = 8192
#: SERIAL_CONTROL frames one session sends per tick at most (1680 B/tick, above 921600 baud)
MAX_CHUNKS_PER_TICK = 24
#: sessions open at once at most
MAX_SESSIONS = 4
#: commands anyone may send: they only read
_READ_ONLY = (uart_msg.Ping, uart_msg.GainQuery, uart_msg.LimQuery)


@dataclass(eq=False)
class Session:
    """One peer's UART over SERIAL_CONTROL."""

    peer: object
    sender: tuple[int, int]
    uart: FirmwareUart
    heard_tick: int
    decoder: FrameDecoder = field(default_factory=FrameDecoder)
    out: bytearray = field(default_factory=bytearray)
    rx_bytes: int = 0
    tx_bytes: int = 0
    #: output frames dropped because the peer's buffer was full
    tx_drop: int = 0

    def queue(self, frame: bytes) -> None:
        if len(self.out) + len(frame) > MAX_SESSION_OUT_BYTES:
            self.tx_drop += 1
            return
        self.out += frame


class UartTunnel:
    """SERIAL_CONTROL passthrough of one :class:`MavlinkGimbalServer` (device thread only)."""

    def __init__(self, server) -> None:
        self.server = server
        self.fw = getattr(server.dev, "fw", None)  # a device double without a firmware has no UART
        self.sessions: dict[tuple, Session] = {}
        self.bad_messages = 0
        self.denied = 0

    # -- requests -------------------------------------------------------------------------
    def on_serial_control(self, msg, sender: tuple[int, int], peer) -> None:
        """A SERIAL_CONTROL from ``sender`` at ``peer`` (a handler of the server's dispatch)."""
        if self.fw is None or msg.device != wire.TUNNEL_DEVICE or msg.flags & wire.FLAG_REPLY:
            self.server.link.ignored_messages += 1
            return
        payload = wire.chunk_payload(msg)
        if payload is None:
            self.bad_messages += 1
            self.server.note(f"KDN SERIAL_CONTROL count {int(msg.count)} > {wire.CHUNK_BYTES}", peer)
            return
        key = (getattr(peer, "addr", None), sender)
        session = self.sessions.get(key)
        if not msg.flags & wire.FLAG_EXCLUSIVE:
            self.sessions.pop(key, None)  # the port is handed back
            return
        if session is None:
            if len(self.sessions) >= MAX_SESSIONS:
                self.server.note("KDN SERIAL_CONTROL: too many sessions", peer)
                return
            session = self.sessions[key] = Session(peer, sender, FirmwareUart(self.fw), self.server.tick)
        session.heard_tick = self.server.tick
        session.rx_bytes += len(payload)
        for frame in session.decoder.feed(payload):
            session.queue(self._answer(session, frame))

    def _answer(self, session: Session, frame) -> bytes:
        try:
            command = uart_msg.decode_command(frame) if frame.type in uart_msg.COMMAND_TYPES else None
        except CommandRejected:
            command = None  # the handler gives the grammar's NAK
        if (command is not None and not isinstance(command, _READ_ONLY)
                and not self.server.manager.in_control(session.sender)):
            self.denied += 1
            return uart_msg.encode_nak(frame.type, NakCode.BUSY)
        reply = session.uart.handle(frame)
        return b"" if reply is None else reply

    def awaiting_reply(self) -> bool:
        """A command is being answered later (``$CAL``)."""
        return self.fw is not None and bool(self.sessions) and bool(self.fw.calibrating)

    # -- output (every tick) --------------------------------------------------------------------
    def on_tick(self, tick: int) -> None:
        """Expire sessions, queue this tick's telemetry and send what each session holds."""
        if not self.sessions:
            return
        if tick % 10 == 0:
            self._expire(tick)
        fw = self.fw
        for session in list(self.sessions.values()):
            uart = session.uart
            if uart.outbox:
                for reply in uart.outbox:
                    session.queue(reply)
                uart.outbox.clear()
            pair = uart.telemetry_pair()
            if pair is not None:
                session.queue(pair[0] + pair[1])
            if fw.tick_count % TICK_HZ == 0:
                session.queue(uart.encode_s())
            self._send(session)

    def _send(self, session: Session) -> None:
        link = self.server.link
        out = session.out
        n = 0
        while out and n < MAX_CHUNKS_PER_TICK:
            chunk = bytes(out[:wire.CHUNK_BYTES])
            del out[:wire.CHUNK_BYTES]
            link.reply(wire.encode_chunk(link.tx, chunk, wire.FLAG_REPLY), session.peer)
            session.tx_bytes += len(chunk)
            n += 1

    def _expire(self, tick: int) -> None:
        peers = self.server.link.peers
        for key, session in list(self.sessions.items()):
            addr = getattr(session.peer, "addr", None)
            gone = addr is not None and peers.get(addr) is not session.peer
            if gone or tick - session.heard_tick > SESSION_TIMEOUT_TICKS:
                del self.sessions[key]
