"""Typed messages of the UART protocol v1, both directions, with encode and decode.

Grammar (``../shared/protocol/uart-v1.md``; readings chosen in ``docs/protocol-uart.md``)::

    frame   = '$' TYPE { ',' FIELD } '*' HH [ '\\r' ] '\\n'     (<= 128 bytes '$'..'\\n')
    TYPE    = 1*8( 'A'-'Z' | '0'-'9' | '?' )
    FIELD   = 0*24( printable ASCII except '$' '*' ',' )
    HH      = XOR of the bytes between '$' and '*', 2 hex digits (sent upper case)
    number  = '-'? DIGIT+ ( '.' DIGIT+ )?        host -> device, SI units, no exponent

    host -> device                               device -> host reply
    $PING                                        $PONG,1,<firmware-id>
    $MODE,<IDLE|JPOS|JVEL|ATT|RATE|DUTY>         $ACK,MODE
    $SP,<JPOS|JVEL|ATT|RATE|DUTY>,<v1>,<v2>,<v3> $ACK,SP        rad | rad/s | permille
    $GAIN,<POS|VEL>,<axis>,<P|N>,<K>,<Ti>,<Td>   $ACK,GAIN      Ti = 0: no integral
    $GAIN?,<loop>,<axis>,<dir>                   $GAIN,<loop>,<axis>,<dir>,<K>,<Ti>,<Td>
    $LIM?,<axis>                                 $LIM,<axis>,<min_rad>,<max_rad>
    $TRATE,<hz>                                  $ACK,TRATE     integer 0..100
    $CAL                                         $ACK,CAL       after ~1 s; host waits 2 s
    $SAVE | $LOAD | $DEFAULTS | $STOP            $ACK,<TYPE>
    $SIM,BASE,<axis>,<amp_rad>,<freq_hz>         $ACK,SIM       simulator only
    $SIM,TRUTH,<0|1>                             $ACK,SIM       simulator only: $TRUTH off/on
    any command                                  $NAK,<TYPE>,<UNKNOWN|FIELDS|RANGE|MODE|BUSY|UNSUPPORTED>
    axis = YAW | ROLL | PITCH; vectors are (yaw, roll, pitch)

    device -> host telemetry (integers; angles 1e-4 rad, rates 1e-4 rad/s, permille, mV)
    $T,<tick>,th1,th2,th3,om1,om2,om3,gy_yaw,gy_roll,gy_pitch,at_yaw,at_roll,at_pitch,u1,u2,u3
    $R,<tick>,thr1,thr2,thr3,omr1,omr2,omr3
    $S,<tick>,<mode>,<motors 0|1>,<vbat_mV>,<rx_bad>,<tx_drop>
    $TRUTH,<tick>,th1,th2,th3,om1,om2,om3,cam_yaw,cam_roll,cam_pitch,base_yaw,base_roll,base_pitch
                                                 simulator only: the true state, with each $T

Example: ``$PING*10\\r\\n`` ; ``$ACK,MODE*..``; ``$NAK,GAIN,RANGE*..``.

The device side uses :func:`decode_command` (raises :class:`CommandRejected` with the
spec's ``UNKNOWN``/``FIELDS``/``RANGE`` codes; ``MODE``/``BUSY``/limits are the firmware's
business) and the ``encode_*`` reply/telemetry functions.  The host side uses
:func:`encode` for commands and :func:`decode_reply` for what comes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from protocol.errors import CommandRejected, ProtocolError
from protocol.types import (
    AXES,
    DIRECTIONS,
    DUTY_MAX_PERMILLE,
    LOOPS,
    MODES,
    SETPOINT_MODES,
    SIM_BASE_MAX_AMP_RAD,
    SIM_BASE_MAX_FREQ_HZ,
    TRATE_DIVISORS_HZ,
    TRATE_MAX_HZ,
    Gain,
    GainKey,
    NakCode,
    ReferenceSample,
    StatusSample,
    TelemetrySample,
    TruthSample,
    Vec3,
    sim_base_in_range,
)
from protocol.uart.codec import (
    MAX_FIELD_CHARS,
    encode_frame,
    format_number,
    format_reply_number,
    parse_int,
    parse_number,
)
from protocol.uart.framing import Frame
from protocol.uart.telemetry import (
    decode_status,
    decode_telemetry_r,
    decode_telemetry_t,
    decode_truth,
    encode_status,
    encode_telemetry_pair,
    encode_telemetry_r,
    encode_telemetry_t,
    encode_truth,
)

PROTOCOL_VERSION = 1


# -- host -> device commands -----------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """Base of host-to-device commands; ``TYPE`` is the frame type."""

    TYPE: ClassVar[str] = ""

    def fields(self) -> tuple[str, ...]:
        return ()

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, self.fields())


@dataclass(frozen=True)
class Ping(Command):
    TYPE: ClassVar[str] = "PING"


@dataclass(frozen=True)
class Mode(Command):
    """Switch mode (``IDLE`` turns the motors off)."""

    TYPE: ClassVar[str] = "MODE"
    mode: str

    def fields(self) -> tuple[str, ...]:
        return (self.mode,)


@dataclass(frozen=True)
class Setpoint(Command):
    """Setpoint and switch to ``mode``; ``values`` (yaw, roll, pitch) in the mode's unit.

    JPOS/ATT rad, JVEL/RATE rad/s, DUTY permille of full voltage (-1000..1000).
    """

    TYPE: ClassVar[str] = "SP"
    mode: str
    values: Vec3

    def fields(self) -> tuple[str, ...]:
        return (self.mode, *(format_number(v) for v in self.values))


@dataclass(frozen=True)
class GainSet(Command):
    TYPE: ClassVar[str] = "GAIN"
    key: GainKey
    gain: Gain

    def fields(self) -> tuple[str, ...]:
        return _gain_fields(self.key, self.gain)


@dataclass(frozen=True)
class GainQuery(Command):
    TYPE: ClassVar[str] = "GAIN?"
    key: GainKey

    def fields(self) -> tuple[str, ...]:
        return (self.key.loop, self.key.axis, self.key.direction)


@dataclass(frozen=True)
class LimQuery(Command):
    TYPE: ClassVar[str] = "LIM?"
    axis: str

    def fields(self) -> tuple[str, ...]:
        return (self.axis,)


@dataclass(frozen=True)
class TRate(Command):
    """Telemetry rate in Hz: 0 (off) or 1..100."""

    TYPE: ClassVar[str] = "TRATE"
    hz: int

    def fields(self) -> tuple[str, ...]:
        return (str(int(self.hz)),)


@dataclass(frozen=True)
class Cal(Command):
    TYPE: ClassVar[str] = "CAL"


@dataclass(frozen=True)
class Save(Command):
    TYPE: ClassVar[str] = "SAVE"


@dataclass(frozen=True)
class Load(Command):
    TYPE: ClassVar[str] = "LOAD"


@dataclass(frozen=True)
class Defaults(Command):
    TYPE: ClassVar[str] = "DEFAULTS"


@dataclass(frozen=True)
class Stop(Command):
    TYPE: ClassVar[str] = "STOP"


@dataclass(frozen=True)
class SimBase(Command):
    """Simulator only: base (body 0) sine about ``axis``; amplitude 0 stops that axis."""

    TYPE: ClassVar[str] = "SIM"
    axis: str
    amplitude_rad: float
    freq_hz: float

    def fields(self) -> tuple[str, ...]:
        return ("BASE", self.axis, format_number(self.amplitude_rad), format_number(self.freq_hz))


@dataclass(frozen=True)
class SimTruth(Command):
    """Simulator only: send the ``$TRUTH`` sentence with each telemetry sample (or stop)."""

    TYPE: ClassVar[str] = "SIM"
    enabled: bool

    def fields(self) -> tuple[str, ...]:
        return ("TRUTH", "1" if self.enabled else "0")


#: the command class of each TYPE (``SIM`` also stands for :class:`SimTruth`, by its sub-command)
COMMAND_TYPES: dict[str, type[Command]] = {
    c.TYPE: c for c in (Ping, Mode, Setpoint, GainSet, GainQuery, LimQuery, TRate, Cal, Save, Load, Defaults,
                        Stop, SimBase)
}



# -- device -> host replies ------------------------------------------------------------------
@dataclass(frozen=True)
class Pong:
    TYPE: ClassVar[str] = "PONG"
    protocol_version: int
    firmware_id: str

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, (str(self.protocol_version), self.firmware_id))


@dataclass(frozen=True)
class Ack:
    """``$ACK,<TYPE>``: ``command`` is the TYPE of the acknowledged command."""

    TYPE: ClassVar[str] = "ACK"
    command: str

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, (self.command,))


@dataclass(frozen=True)
class Nak:
    """``$NAK,<TYPE>,<CODE>``; ``code`` is a :class:`NakCode` value."""

    TYPE: ClassVar[str] = "NAK"
    command: str
    code: str

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, (self.command, str(NakCode(self.code).value)))


@dataclass(frozen=True)
class GainReply:
    TYPE: ClassVar[str] = "GAIN"
    key: GainKey
    gain: Gain

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, _gain_fields(self.key, self.gain, format_reply_number))


@dataclass(frozen=True)
class LimReply:
    TYPE: ClassVar[str] = "LIM"
    axis: str
    min_rad: float
    max_rad: float

    def encode(self) -> bytes:
        return encode_frame(self.TYPE, (self.axis, format_reply_number(self.min_rad),
                                        format_reply_number(self.max_rad)))


Reply = Pong | Ack | Nak | GainReply | LimReply
DeviceMessage = Reply | TelemetrySample | ReferenceSample | StatusSample | TruthSample


def _gain_fields(key: GainKey, gain: Gain, number=format_number) -> tuple[str, ...]:
    """``GAIN`` fields; commands use :func:`format_number`, device replies :func:`format_reply_number`."""
    return (key.loop, key.axis, key.direction, number(gain.K), number(gain.Ti_s), number(gain.Td_s))


def encode(message: Command | Reply | TelemetrySample | ReferenceSample | StatusSample | TruthSample) -> bytes:
    """Frame any message of this module, or a telemetry sample, as bytes."""
    if isinstance(message, TelemetrySample):
        return encode_telemetry_t(message.tick, message.theta_rad, message.omega_rad_s, message.gyro_rad_s,
                                  message.attitude_rad, message.motor_permille)
    if isinstance(message, ReferenceSample):
        return encode_telemetry_r(message.tick, message.theta_ref_rad, message.omega_ref_rad_s)
    if isinstance(message, StatusSample):
        return encode_status(message.tick, message.mode, message.motors_on, message.vbat_v, message.rx_bad,
                             message.tx_drop)
    if isinstance(message, TruthSample):
        return encode_truth(message.tick, message.theta_rad, message.omega_rad_s, message.camera_attitude_rad,
                            message.base_attitude_rad)
    return message.encode()


# -- device side: replies (telemetry sentences: protocol.uart.telemetry) ----------------------
def encode_ack(command: str) -> bytes:
    """``$ACK,<TYPE>``."""
    return encode_frame("ACK", (command,))


def encode_nak(command: str, code: str | NakCode) -> bytes:
    """``$NAK,<TYPE>,<CODE>``; a TYPE that cannot be echoed (bad grammar) is sent as ``?``."""
    code = NakCode(code).value
    if not command or len(command) > MAX_FIELD_CHARS:
        command = "?"
    return encode_frame("NAK", (command, code))


def encode_rejection(exc: CommandRejected) -> bytes:
    """The NAK frame for a :class:`CommandRejected` raised by :func:`decode_command`."""
    return encode_nak(exc.command, exc.code)


def encode_pong(firmware_id: str, protocol_version: int = PROTOCOL_VERSION) -> bytes:
    return Pong(protocol_version, firmware_id).encode()


def encode_gain_reply(key: GainKey, gain: Gain) -> bytes:
    return GainReply(key, gain).encode()


def encode_lim_reply(axis: str, min_rad: float, max_rad: float) -> bytes:
    return LimReply(axis, min_rad, max_rad).encode()


def round_trate_hz(hz: int) -> int:
    """The telemetry rate actually used: 0, or the nearest divisor of 100 (ties to the lower)."""
    if hz <= 0:
        return 0
    return min(TRATE_DIVISORS_HZ, key=lambda d: (abs(d - hz), d))


# -- device side: decoding commands ---------------------------------------------------------
def _num(type_: str, text: str) -> float:
    try:
        return parse_number(text)
    except ValueError:
        raise CommandRejected(type_, NakCode.FIELDS.value, f"bad number {text!r}") from None


def _name(type_: str, text: str, allowed: tuple[str, ...]) -> str:
    if text not in allowed:
        raise CommandRejected(type_, NakCode.FIELDS.value, f"unknown name {text!r}")
    return text


def _gain_key(type_: str, f: tuple[str, ...]) -> GainKey:
    return GainKey(_name(type_, f[0], LOOPS), _name(type_, f[1], AXES), _name(type_, f[2], DIRECTIONS))


# Number of fields of each command; SIM's depends on its sub-command.
_FIELD_COUNTS = {"PING": 0, "MODE": 1, "SP": 4, "GAIN": 6, "GAIN?": 3, "LIM?": 1, "TRATE": 1, "CAL": 0,
                 "SAVE": 0, "LOAD": 0, "DEFAULTS": 0, "STOP": 0, "SIM": None}
_SIM_FIELD_COUNTS = {"BASE": 4, "TRUTH": 2}


def decode_command(frame: Frame) -> Command:
    """Parse a host-to-device frame into a :class:`Command` (device side).

    Checks, in this order: the TYPE is known (``UNKNOWN``); every field is at most 24
    characters, the field count, names and number forms are right (``FIELDS``); the
    spec's fixed ranges hold (``RANGE``): gains (``GAIN_RANGES``), ``TRATE`` 0..100,
    ``DUTY`` -1000..1000 permille, ``SIM,BASE`` 0 <= amp <= 1 rad and 0 < hz <= 10.
    Joint limits, modes and calibration state are left to the firmware.  Names are
    upper case, as on the wire.

    Raises
    ------
    CommandRejected
        ``command`` = the frame's TYPE, ``code`` = the NAK code to answer with.
    """
    t, f = frame.type, frame.fields
    if t not in _FIELD_COUNTS:
        raise CommandRejected(t, NakCode.UNKNOWN.value, "unknown command")
    for field in f:
        if len(field) > MAX_FIELD_CHARS:
            raise CommandRejected(t, NakCode.FIELDS.value, f"field longer than {MAX_FIELD_CHARS} characters")
    count = _FIELD_COUNTS[t]
    if t == "SIM":
        count = _SIM_FIELD_COUNTS.get(f[0] if f else "")
        if count is None:
            raise CommandRejected(t, NakCode.FIELDS.value, f"unknown SIM sub-command {f[0] if f else ''!r}")
    if len(f) != count:
        raise CommandRejected(t, NakCode.FIELDS.value, f"expected {count} fields, got {len(f)}")
    if t == "PING":
        return Ping()
    if t == "MODE":
        return Mode(_name(t, f[0], MODES))
    if t == "SP":
        mode = _name(t, f[0], SETPOINT_MODES)
        values = (_num(t, f[1]), _num(t, f[2]), _num(t, f[3]))
        if mode == "DUTY" and any(abs(v) > DUTY_MAX_PERMILLE for v in values):
            raise CommandRejected(t, NakCode.RANGE.value, "duty outside -1000..1000 permille")
        return Setpoint(mode, values)
    if t == "GAIN":
        key = _gain_key(t, f)
        gain = Gain(_num(t, f[3]), _num(t, f[4]), _num(t, f[5]))
        try:
            gain.check()
        except ValueError as exc:
            raise CommandRejected(t, NakCode.RANGE.value, str(exc)) from None
        return GainSet(key, gain)
    if t == "GAIN?":
        return GainQuery(_gain_key(t, f))
    if t == "LIM?":
        return LimQuery(_name(t, f[0], AXES))
    if t == "TRATE":
        try:
            hz = parse_int(f[0])
        except ValueError:
            raise CommandRejected(t, NakCode.FIELDS.value, f"rate {f[0]!r} is not an integer") from None
        if not 0 <= hz <= TRATE_MAX_HZ or f[0].startswith("-"):  # "-0" too: a minus sign is RANGE
            raise CommandRejected(t, NakCode.RANGE.value, f"rate outside 0..{TRATE_MAX_HZ} Hz")
        return TRate(hz)
    if t == "SIM" and f[0] == "TRUTH":
        return SimTruth(_name(t, f[1], ("0", "1")) == "1")
    if t == "SIM":
        axis = _name(t, f[1], AXES)
        amp, hz = _num(t, f[2]), _num(t, f[3])
        if not sim_base_in_range(amp, hz):
            raise CommandRejected(t, NakCode.RANGE.value, "amplitude 0..1 rad, frequency 0 < hz <= 10")
        return SimBase(axis, amp, hz)
    return COMMAND_TYPES[t]()  # CAL SAVE LOAD DEFAULTS STOP: no fields


# -- host side: decoding replies and telemetry -----------------------------------------------
def _float(text: str) -> float:
    # Hosts are lenient about the device's number form (a device may send more digits),
    # but not about non-finite values.
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not finite")
    return value


def decode_reply(frame: Frame) -> DeviceMessage:
    """Parse a device-to-host frame (host side).

    Raises
    ------
    ProtocolError
        An unknown TYPE or malformed fields (the host counts it as a bad frame).
    """
    t, f = frame.type, frame.fields
    if t == "T":
        return decode_telemetry_t(f)
    if t == "R":
        return decode_telemetry_r(f)
    if t == "S":
        return decode_status(f)
    if t == "TRUTH":
        return decode_truth(f)
    try:
        if t == "ACK" and len(f) == 1:
            return Ack(f[0])
        if t == "NAK" and len(f) == 2:
            return Nak(f[0], f[1])
        if t == "PONG" and len(f) == 2:
            return Pong(int(f[0]), f[1])
        if t == "GAIN" and len(f) == 6:
            return GainReply(GainKey(f[0], f[1], f[2]), Gain(_float(f[3]), _float(f[4]), _float(f[5])))
        if t == "LIM" and len(f) == 3 and f[0] in AXES:
            return LimReply(f[0], _float(f[1]), _float(f[2]))
    except ValueError as exc:
        raise ProtocolError(f"bad ${t} reply: {exc}") from None
    raise ProtocolError(f"unexpected ${t} frame with {len(f)} fields")


__all__ = [
    "COMMAND_TYPES", "PROTOCOL_VERSION", "SIM_BASE_MAX_AMP_RAD", "SIM_BASE_MAX_FREQ_HZ", "TRATE_DIVISORS_HZ",
    "Ack", "Cal", "Command", "Defaults", "DeviceMessage", "GainQuery", "GainReply", "GainSet", "LimQuery",
    "LimReply", "Load", "Mode", "Nak", "Ping", "Pong", "Reply", "Save", "Setpoint", "SimBase",
    "SimTruth", "Stop", "TRate",
    "decode_command", "decode_reply", "decode_status", "decode_telemetry_r", "decode_telemetry_t", "decode_truth",
    "encode", "encode_ack", "encode_gain_reply", "encode_lim_reply", "encode_nak", "encode_pong",
    "encode_rejection", "encode_status", "encode_telemetry_pair", "encode_telemetry_r", "encode_telemetry_t",
    "encode_truth", "round_trate_hz",
]
