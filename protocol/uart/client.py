"""``UartClient``: the :class:`protocol.client.GimbalClient` over the UART protocol v1.

Threads
    One reader thread reads the transport, decodes frames and calls the listeners (on
    that thread, never the caller's).  Commands block the calling thread; one command is
    in flight at a time (a lock), as the spec requires.  ``raw`` ``tx`` events are queued
    and emitted by the reader too, before the reply they caused.

Request/reply
    A command of TYPE X is answered by ``$ACK,X``, ``$NAK,X,<CODE>`` or its data reply
    (``PING`` -> ``PONG``; ``GAIN?`` -> ``GAIN`` with the same loop/axis/direction;
    ``LIM?`` -> ``LIM`` with the same axis).  Each attempt waits ``timeout_s`` (200 ms);
    an unanswered command is sent again up to ``retries`` (3) more times, then
    :class:`ReplyTimeout`.  ``$CAL`` waits up to 2 s and is never retried
    (clarification 1).  A NAK raises :class:`CommandRejected` (``Unsupported`` for
    ``UNSUPPORTED``).  Without sequence numbers a very late reply to a retried command can
    only be matched to a later command of the same TYPE; replies that match nothing are
    ignored (counted in ``stats()["rx_unmatched"]``).
    The one exception to one-in-flight is ``$STOP``: an emergency stop is sent at once
    even while another command (e.g. a 2 s ``$CAL``) waits; ``ACK,STOP`` has its own
    TYPE, so both replies still match.

Ticks
    Telemetry ticks are unsigned 32-bit and wrap; the client unwraps them
    (:func:`protocol.uart.codec.unwrap_u32`) and emits samples whose ``tick`` is the
    unwrapped value.  ``last_tick`` is the newest tick of any ``$T``/``$R``/``$S``.

Coalescing (transports paced by the wall clock)
    While no command waits for its reply, the reader pauses ``coalesce_s`` (20 ms) after
    each chunk it handled, so that one wake-up takes the sentences of about two telemetry
    ticks instead of one: the cost of a wake-up, not of the decoding, dominates at rest.
    Sending a command ends the pause at once, and no pause is taken while a reply is owed,
    so replies come as fast as before; telemetry reaches the listeners up to 20 ms later.
    A full chunk (``READ_CHUNK_BYTES``) is followed by the next read at once.

Lock-step handshake (``wait_ticks`` on an in-process simulator)
    If the transport is a :class:`protocol.links.LockstepTransport`, ``wait_ticks(n)`` calls
    its ``advance_ticks(n)`` (the device runs n ticks synchronously and queues its output for
    ``read``; the device's 32-bit tick it returns updates ``last_tick`` too), then waits until
    the reader has decoded and delivered every byte produced so far: it returns once its own
    count of bytes read *and processed* reaches the transport's ``produced_bytes()``.  Exact,
    no wall-clock waits.

    Any other transport: it waits for telemetry ticks with a wall-clock timeout.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from protocol.client import GimbalClient
from protocol.errors import CommandRejected, LinkError, LinkLost, ProtocolError, ReplyTimeout, Unsupported
from protocol.links import LockstepTransport
from protocol.types import (
    AXES,
    MODES,
    SETPOINT_MODES,
    DeviceInfo,
    Gain,
    GainKey,
    ReferenceSample,
    StatusSample,
    TelemetrySample,
    TruthSample,
    sim_base_in_range,
)
from protocol.uart import messages as msg
from protocol.uart.codec import unwrap_u32
from protocol.uart.framing import FrameDecoder

log = logging.getLogger(__name__)

CAL_TIMEOUT_S = 2.0
READ_CHUNK_BYTES = 4096
#: the reader's pause after a chunk while no reply is owed (module docstring, "Coalescing")
COALESCE_S = 0.02


class _Pending:
    """The command in flight: what answers it and where the answer goes."""

    __slots__ = ("type", "match", "done", "reply", "error", "on_ack")

    def __init__(self, type_: str, match: Callable[[Any], bool], on_ack: tuple[str, Any] | None) -> None:
        self.type = type_
        self.match = match
        self.done = threading.Event()
        self.reply: Any = None
        self.error: BaseException | None = None
        self.on_ack = on_ack


class UartClient(GimbalClient):
    """GimbalClient over a byte :class:`protocol.links.Transport` speaking uart-v1.

    Parameters
    ----------
    transport
        An open transport; the client owns it from now on (``close()`` closes it).
    timeout_s
        Reply timeout of one attempt (spec: 200 ms).
    retries
        Extra attempts of an unanswered command (spec: up to 3).
    read_timeout_s
        How long one ``read`` may block; bounds how fast ``close()`` returns.
    lockstep_read_timeout_s
        The same on a lock-step transport (:class:`protocol.links.LockstepTransport`), kept
        short so that the reader sees a ``close()`` at once there too.
    coalesce_s
        The reader's pause after a chunk while no reply is owed (see "Coalescing" above);
        0 reads again at once.  Never on a lock-step transport.
    name
        For messages and the reader thread's name (default: the transport's ``name``).
    """

    protocol_name = "uart"

    def __init__(
        self,
        transport,
        *,
        timeout_s: float = 0.2,
        retries: int = 3,
        read_timeout_s: float = 0.05,
        lockstep_read_timeout_s: float = 0.002,
        coalesce_s: float = COALESCE_S,
        name: str | None = None,
    ) -> None:
        super().__init__()
        self.transport = transport
        self.name = name or getattr(transport, "name", "uart")
        self.timeout_s = timeout_s
        self.retries = retries
        self._lockstep = isinstance(transport, LockstepTransport)
        self._read_timeout_s = lockstep_read_timeout_s if self._lockstep else read_timeout_s
        self._coalesce_s = 0.0 if self._lockstep else max(0.0, float(coalesce_s))
        self._rx_wake = threading.Event()  # ends the reader's coalescing pause (a command, close)
        self._decoder = FrameDecoder(on_drop=self._on_drop)
        # One command in flight, plus STOP, which never waits behind another command.
        self._slot_locks = {"cmd": threading.Lock(), "stop": threading.Lock()}
        self._state = threading.Condition()  # guards the fields below and wakes waiters
        self._pending: dict[str, _Pending | None] = {"cmd": None, "stop": None}
        self._tx_events: collections.deque[tuple[str, bytes, float]] = collections.deque()
        self._last_tick: int | None = None
        self._rx_done_bytes = 0
        self._connected = True
        self._closing = False
        self._lost_reason: str | None = None
        self.last_status: StatusSample | None = None
        self._counts = dict.fromkeys(
            ("rx_bytes", "rx_frames", "rx_bad", "rx_unmatched", "tx_frames", "tx_bytes", "retries", "timeouts",
             "naks"), 0)
        self._reader = threading.Thread(target=self._run, name=f"uart-reader:{self.name}", daemon=True)
        self._reader.start()

    # -- lifecycle ------------------------------------------------------------------------
    @property
    def lockstep(self) -> bool:
        """The transport is a :class:`protocol.links.LockstepTransport` (``wait_ticks`` grants ticks)."""
        return self._lockstep

    @property
    def connected(self) -> bool:
        return self._connected

    def close(self) -> None:
        """Stop the reader and close the transport; no ``link_lost`` event."""
        with self._state:
            if self._closing:
                return
            self._closing = True
            self._connected = False
            self._fail_pending(LinkLost(f"link {self.name} closed"))
        self._rx_wake.set()
        try:
            self.transport.close()
        finally:
            if threading.current_thread() is not self._reader:
                self._reader.join(timeout=2.0)

    def __enter__(self) -> UartClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- counters -------------------------------------------------------------------------
    def stats(self) -> dict[str, int]:
        """Counters for the GUI: rx_bytes, rx_frames, rx_bad (dropped + undecodable),
        rx_unmatched, tx_frames, tx_bytes, retries, timeouts, naks, and the decoder's
        drop reasons (``drop_checksum`` ...)."""
        with self._state:
            out = dict(self._counts)
        d = self._decoder
        out.update(drop_checksum=d.dropped_checksum, drop_too_long=d.dropped_too_long,
                   drop_truncated=d.dropped_truncated, drop_grammar=d.dropped_grammar)
        return out

    @property
    def last_tick(self) -> int | None:
        return self._last_tick

    # -- reader thread ----------------------------------------------------------------------
    def _on_drop(self, reason: str, raw: bytes) -> None:
        self._counts["rx_bad"] += 1
        self._emit("bad_frame", f"{reason}: {raw[:40]!r}")

    def _flush_tx_events(self) -> None:
        while self._tx_events:
            try:
                direction, data, t = self._tx_events.popleft()
            except IndexError:
                break
            self._emit("raw", (direction, data, t))

    def _run(self) -> None:
        transport = self.transport
        try:
            while not self._closing:
                data = transport.read(READ_CHUNK_BYTES, self._read_timeout_s)
                self._flush_tx_events()
                if data:
                    t = time.monotonic()
                    self._counts["rx_bytes"] += len(data)
                    for frame in self._decoder.feed(data):
                        try:
                            self._handle(frame, t)
                        except Exception:  # never let one frame kill the reader
                            log.exception("handling %r failed", frame.raw)
                with self._state:
                    self._rx_done_bytes += len(data)
                    self._state.notify_all()
                if self._coalesce_s and data and len(data) < READ_CHUNK_BYTES:
                    self._coalesce()
        except (LinkError, OSError) as exc:
            self._link_lost(str(exc) or type(exc).__name__)
        except Exception as exc:  # pragma: no cover - a bug; still tell the app the link is dead
            log.exception("UART reader crashed")
            self._link_lost(f"reader crashed: {exc}")

    def _coalesce(self) -> None:
        """Pause ``coalesce_s`` unless a reply is owed; a command sent meanwhile ends the pause."""
        self._rx_wake.clear()  # before looking: a command sent from now on sets it again
        pending = self._pending
        if pending["cmd"] is None and pending["stop"] is None and not self._tx_events and not self._closing:
            self._rx_wake.wait(self._coalesce_s)

    def _link_lost(self, reason: str) -> None:
        with self._state:
            if self._closing or self._lost_reason is not None:
                return
            self._lost_reason = reason
            self._connected = False
            self._fail_pending(LinkLost(reason))
            self._state.notify_all()
        self._flush_tx_events()
        self._emit("link_lost", reason)

    def _fail_pending(self, exc: BaseException) -> None:
        for pending in self._pending.values():
            if pending is not None and not pending.done.is_set():
                pending.error = exc
                pending.done.set()

    def _set_tick(self, raw_tick: int) -> int:
        tick = unwrap_u32(self._last_tick, raw_tick)
        if self._last_tick is None or tick > self._last_tick:
            self._last_tick = tick
        return tick

    def _handle(self, frame, t: float) -> None:
        self._counts["rx_frames"] += 1
        self._emit("raw", ("rx", frame.raw, t))
        try:
            message = msg.decode_reply(frame)
        except ProtocolError as exc:
            self._counts["rx_bad"] += 1
            self._emit("bad_frame", str(exc))
            return
        kind = type(message)
        if kind is TelemetrySample:
            tick = self._set_tick(message.tick)
            if tick != message.tick:
                message = TelemetrySample(tick, message.theta_rad, message.omega_rad_s, message.gyro_rad_s,
                                          message.attitude_rad, message.motor_permille)
            self._emit("telemetry", message)
        elif kind is ReferenceSample:
            tick = self._set_tick(message.tick)
            if tick != message.tick:
                message = ReferenceSample(tick, message.theta_ref_rad, message.omega_ref_rad_s)
            self._emit("reference", message)
        elif kind is StatusSample:
            tick = self._set_tick(message.tick)
            if tick != message.tick:
                message = StatusSample(tick, message.mode, message.motors_on, message.vbat_v, message.rx_bad,
                                       message.tx_drop)
            self.last_status = message
            self._emit("status", message)
        elif kind is TruthSample:  # simulator extension: the true state of a telemetry tick
            tick = self._set_tick(message.tick)
            if tick != message.tick:
                message = dataclasses.replace(message, tick=tick)
            self._emit("truth", message)
        else:
            if kind is msg.GainReply:
                self._emit("gain", (message.key, message.gain))
            self._match_reply(message)

    def _match_reply(self, message) -> None:
        with self._state:
            matched = None
            for pending in self._pending.values():
                if pending is None or pending.done.is_set():
                    continue
                if isinstance(message, msg.Nak) and message.command == pending.type:
                    matched = pending
                    pending.error = (Unsupported(message.command) if message.code == "UNSUPPORTED"
                                     else CommandRejected(message.command, message.code))
                    self._counts["naks"] += 1
                    break
                if pending.match(message):
                    matched = pending
                    pending.reply = message
                    break
            if matched is None:
                self._counts["rx_unmatched"] += 1
                return
        if matched.error is None and matched.on_ack is not None:
            self._emit(*matched.on_ack)
        matched.done.set()

    # -- request/reply ----------------------------------------------------------------------
    def _request(self, command: msg.Command, match: Callable[[Any], bool], *, timeout_s: float | None = None,
                 retries: int | None = None, on_ack: tuple[str, Any] | None = None, slot: str = "cmd"):
        raw = command.encode()
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        with self._slot_locks[slot]:
            if not self._connected:
                raise LinkLost(self._lost_reason or f"link {self.name} is closed")
            pending = _Pending(command.TYPE, match, on_ack)
            with self._state:
                self._pending[slot] = pending
            self._rx_wake.set()  # the reader reads again now: no coalescing while a reply is owed
            try:
                for attempt in range(retries + 1):
                    if attempt:
                        with self._state:
                            self._counts["retries"] += 1
                    self._tx_events.append(("tx", raw, time.monotonic()))
                    self.transport.write(raw)
                    with self._state:
                        self._counts["tx_frames"] += 1
                        self._counts["tx_bytes"] += len(raw)
                    if pending.done.wait(timeout_s):
                        break
                    with self._state:
                        self._counts["timeouts"] += 1
                else:
                    raise ReplyTimeout(
                        f"no reply to ${command.TYPE} from {self.name} within {timeout_s * 1000:.0f} ms"
                        + (f" after {retries} retries" if retries else ""))
            except LinkError as exc:
                if not isinstance(exc, LinkLost):
                    raise
                self._link_lost(str(exc))
                raise
            finally:
                with self._state:
                    self._pending[slot] = None
            if pending.error is not None:
                raise pending.error
            return pending.reply

    def _ack(self, command: msg.Command, **kw):
        t = command.TYPE
        return self._request(command, lambda m: isinstance(m, msg.Ack) and m.command == t, **kw)

    # -- commands ---------------------------------------------------------------------------
    def ping(self) -> DeviceInfo:
        pong = self._request(msg.Ping(), lambda m: isinstance(m, msg.Pong))
        return DeviceInfo(pong.protocol_version, pong.firmware_id)

    def set_mode(self, mode: str) -> None:
        mode = mode.upper()
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}: one of {', '.join(MODES)}")
        self._ack(msg.Mode(mode))

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        mode = mode.upper()
        if mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint mode {mode!r}: one of {', '.join(SETPOINT_MODES)}")
        vals = tuple(float(v) for v in values)
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"a setpoint needs 3 finite values (yaw, roll, pitch), got {values!r}")
        if mode == "DUTY" and any(abs(v) > 1000 for v in vals):
            raise ValueError("DUTY values are permille: -1000..1000")
        self._ack(msg.Setpoint(mode, vals))

    def stop(self) -> None:
        """Emergency stop.  Sent at once, even while another command waits for its reply."""
        self._ack(msg.Stop(), slot="stop")

    def get_gain(self, key: GainKey) -> Gain:
        reply = self._request(msg.GainQuery(key), lambda m: isinstance(m, msg.GainReply) and m.key == key)
        return reply.gain

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        try:
            gain.check()
        except ValueError as exc:
            raise ValueError(f"gain {key}: {exc}; not sent") from None
        self._ack(msg.GainSet(key, gain), on_ack=("gain", (key, gain)))

    def save_gains(self) -> None:
        self._ack(msg.Save())

    def load_gains(self) -> None:
        self._ack(msg.Load())

    def default_gains(self) -> None:
        self._ack(msg.Defaults())

    def set_telemetry_rate(self, hz: int) -> None:
        if int(hz) != hz or not 0 <= hz <= 100:
            raise ValueError(f"telemetry rate {hz!r}: an integer 0..100 Hz")
        self._ack(msg.TRate(int(hz)))

    def calibrate(self) -> None:
        """Gyro bias calibration: the gimbal must be still, in IDLE; waits up to 2 s, no retry."""
        self._ack(msg.Cal(), timeout_s=max(CAL_TIMEOUT_S, self.timeout_s), retries=0)

    def get_limits(self, axis: str) -> tuple[float, float]:
        axis = _axis(axis)
        reply = self._request(msg.LimQuery(axis), lambda m: isinstance(m, msg.LimReply) and m.axis == axis)
        return (reply.min_rad, reply.max_rad)

    def sim_truth(self, enabled: bool) -> None:
        """Simulator only: the ``$TRUTH`` sentence (``truth`` events) with each sample, or not."""
        self._ack(msg.SimTruth(bool(enabled)))

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        axis = _axis(axis)
        if not sim_base_in_range(amplitude_rad, freq_hz):
            raise ValueError("base motion: amplitude 0..1 rad and frequency 0 < hz <= 10")
        self._ack(msg.SimBase(axis, float(amplitude_rad), float(freq_hz)))

    # -- device time ---------------------------------------------------------------------------
    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        """Wait until the device is ``n`` ticks further (see the module docstring)."""
        if n < 0:
            raise ValueError("n must be >= 0")
        if not self._connected:
            raise LinkLost(self._lost_reason or f"link {self.name} is closed")
        if self._lockstep:
            device_tick = self.transport.advance_ticks(n)
            self._drain(timeout_s)
            # The device's own tick also moves time on when telemetry is off (TRATE,0).
            with self._state:
                self._set_tick(device_tick)  # sets _last_tick: it is never None after this
                return self._last_tick
        deadline = time.monotonic() + timeout_s
        with self._state:
            while self._last_tick is None:  # the first tick tells where "now" is
                self._wait_state(deadline, "first telemetry tick")
            target = self._last_tick + n
            while self._last_tick < target:
                self._wait_state(deadline, f"tick {target}")
            return self._last_tick

    def _wait_state(self, deadline: float, what: str) -> None:
        """One wait on the state condition (held by the caller) until ``deadline``."""
        if not self._connected:
            raise LinkLost(self._lost_reason or f"link {self.name} is closed")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise ReplyTimeout(f"no {what} from {self.name}")
        self._state.wait(remaining)

    def _drain(self, timeout_s: float) -> None:
        """Return once every byte the lock-step transport produced has been delivered."""
        deadline = time.monotonic() + timeout_s
        target = self.transport.produced_bytes()
        with self._state:
            while self._rx_done_bytes < target:
                self._wait_state(deadline, "telemetry of the granted ticks")

def _axis(axis: str) -> str:
    name = axis.upper()
    if name not in AXES:
        raise ValueError(f"unknown axis {axis!r}: one of {', '.join(AXES)}")
    return name
