"""Pure encode/decode helpers of the UART protocol v1 (``../shared/protocol/uart-v1.md``).

Nothing here touches a port or keeps state.  Frames look like::

    '$' TYPE { ',' FIELD } '*' HH '\\r\\n'

* ``HH`` is the XOR of every byte after ``$`` and before ``*``, sent as two upper-case hex
  digits (either case is accepted on receive).
* Kardan *sends* ``\\r\\n`` (NMEA style: readable in a serial terminal); receivers accept
  ``\\n`` alone as well.  The ``\\r`` counts toward the 128-byte frame limit.
* Host-to-device numbers are decimal text without exponent (:func:`format_number`);
  device-to-host telemetry values are integers in 1e-4 rad, 1e-4 rad/s, permille and mV
  (:data:`ANGLE_LSB_RAD`, :data:`RATE_LSB_RAD_S`, :data:`VOLTAGE_LSB_V`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from decimal import Decimal

from protocol.errors import FrameError
from protocol.types import DUTY_MAX_PERMILLE

#: the line ending Kardan sends (the decoder accepts it with or without ``\r``)
LINE_END = b"\r\n"
#: longest frame, ``$`` to ``\n`` inclusive
MAX_FRAME_BYTES = 128
#: longest TYPE and FIELD (characters)
MAX_TYPE_CHARS = 8
MAX_FIELD_CHARS = 24

#: telemetry integer scales: value_SI = integer * LSB
ANGLE_LSB_RAD = 1e-4
RATE_LSB_RAD_S = 1e-4
VOLTAGE_LSB_V = 1e-3
#: rates saturate here so a ``$T`` line stays within 128 bytes (clarification 13)
RATE_SAT_LSB = 999_999
DUTY_SAT_PERMILLE = DUTY_MAX_PERMILLE

TYPE_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789?")
# Printable ASCII minus the three delimiters: the allowed characters of a FIELD.
FIELD_CHARS = frozenset(chr(c) for c in range(0x20, 0x7F)) - set("$*,")

_NUMBER_RE = re.compile(r"-?[0-9]+(\.[0-9]+)?")
_INT_RE = re.compile(r"-?[0-9]+")


def checksum(body: bytes) -> int:
    """XOR of every byte of ``body`` (the bytes between ``$`` and ``*``).

    Folds the bytes as one big integer instead of a Python loop: about 2.5x faster for
    telemetry-sized frames.  Exact for up to 128 bytes; longer inputs are folded in
    128-byte blocks.
    """
    if len(body) > MAX_FRAME_BYTES:
        x = 0
        for i in range(0, len(body), MAX_FRAME_BYTES):
            x ^= checksum(body[i : i + MAX_FRAME_BYTES])
        return x
    x = int.from_bytes(body, "little")
    x ^= x >> 512
    x ^= x >> 256
    x ^= x >> 128
    x ^= x >> 64
    x ^= x >> 32
    x ^= x >> 16
    x ^= x >> 8
    return x & 0xFF


def check_type(type_: str) -> None:
    """Raise :class:`FrameError` unless ``type_`` is 1-8 characters of ``A-Z 0-9 ?``."""
    if not (1 <= len(type_) <= MAX_TYPE_CHARS) or not TYPE_CHARS.issuperset(type_):
        raise FrameError(f"bad TYPE {type_!r}: 1 to 8 characters of A-Z 0-9 ?")


def check_field(field: str) -> None:
    """Raise :class:`FrameError` unless ``field`` is 0-24 printable characters other than ``$*,``."""
    if len(field) > MAX_FIELD_CHARS:
        raise FrameError(f"field {field!r} longer than {MAX_FIELD_CHARS} characters")
    if not FIELD_CHARS.issuperset(field):
        raise FrameError(f"field {field!r} holds a character that is not allowed")


def encode_frame(type_: str, fields: Iterable[str] = ()) -> bytes:
    """Build one frame ``$TYPE,F1,...*HH\\r\\n``; checks the grammar and the 128-byte limit.

    Raises
    ------
    FrameError
        A bad TYPE, a bad or too long field, or a frame over 128 bytes.
    """
    check_type(type_)
    fields = tuple(fields)
    for field in fields:
        check_field(field)
    body = ",".join((type_, *fields)).encode("ascii")
    frame = b"$%s*%02X\r\n" % (body, checksum(body))
    if len(frame) > MAX_FRAME_BYTES:
        raise FrameError(f"{type_} frame of {len(frame)} bytes exceeds {MAX_FRAME_BYTES}")
    return frame


def encode_frame_unchecked(body: str) -> bytes:
    """Frame an already-joined ``TYPE,F1,...`` body without grammar checks (hot paths).

    The caller guarantees the grammar (e.g. integer-only telemetry).
    """
    raw = body.encode("ascii")
    return b"$%s*%02X\r\n" % (raw, checksum(raw))


# -- numbers ---------------------------------------------------------------------------------
def format_number(value: float, *, max_decimals: int | None = None) -> str:
    """Decimal text for a host-to-device value: no exponent, never loses precision.

    The shortest text that reads back as the same double (Python's ``repr``), rewritten
    without exponent: ``0.785``, ``-12``, ``1e-07`` -> ``0.0000001``, ``1e+22`` ->
    ``10000000000000000000000``.  That always carries at least as many significant
    digits as the value has (up to 17), so a value set with up to 6 decimals reads back
    identical.  Integral values are sent without a decimal point (``12``).

    Parameters
    ----------
    value
        A finite number.
    max_decimals
        Optional rounding to this many decimals first (e.g. for a device that stores
        values in fixed point); trailing zeros are still removed.

    Raises
    ------
    ValueError
        ``value`` is not finite, or needs more than 24 characters even when rounded.
    """
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{value} cannot be sent: not a finite number")
    if max_decimals is not None:
        value = round(value, max_decimals)
    if value == 0.0:
        return "0"  # also for -0.0: the spec's number grammar has no use for a signed zero
    text = _plain(Decimal(repr(value)))
    if len(text) > MAX_FIELD_CHARS:
        # Very small values: keep as many decimals as fit in a field.
        int_len = len(text.split(".")[0])
        decimals = MAX_FIELD_CHARS - int_len - 1
        if decimals < 0:
            raise ValueError(f"{value!r} needs more than {MAX_FIELD_CHARS} characters")
        # Only values below 1 in magnitude get here (repr has at most 17 significant digits,
        # so a longer text is all leading zeros); rounding them cannot lengthen the text.
        text = _plain(round(Decimal(repr(value)), decimals))
    return text


def format_reply_number(value: float) -> str:
    """Device reply text (``GAIN``, ``LIM``): no exponent, at least 6 decimals and 6 significant
    digits (clarification 2: ``0.0500000``, ``-1.600000``), never over 24 characters.

    Values below 1e-6 in magnitude (which the firmware does not accept as gains) lose
    significant digits rather than overflow the field.
    """
    if value == 0.0:
        return "0.000000"
    decimals = max(6, 5 - math.floor(math.log10(abs(value))))
    width = len(f"{value:.0f}") + 1  # sign, integer part and the point
    return f"{value:.{min(decimals, MAX_FIELD_CHARS - width)}f}"


def _plain(dec: Decimal) -> str:
    """``Decimal`` as fixed-point text without exponent or trailing zeros."""
    text = format(dec, "f")
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    if text in ("-0", ""):
        return "0"
    return text


def parse_number(text: str) -> float:
    """Parse a host-to-device number, strictly ``-?[0-9]+(\\.[0-9]+)?`` (clarification 7).

    Raises
    ------
    ValueError
        Anything else: exponents, ``+``, spaces, ``inf``, ``.5``, ``5.``.
    """
    if not _NUMBER_RE.fullmatch(text):
        raise ValueError(f"{text!r} is not a decimal number (-?[0-9]+(.[0-9]+)?)")
    return float(text)


def parse_int(text: str) -> int:
    """Parse a signed decimal integer field strictly (``-?[0-9]+``)."""
    if not _INT_RE.fullmatch(text):
        raise ValueError(f"{text!r} is not an integer")
    return int(text)


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to [-pi, pi) as telemetry requires (clarification 13)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def unwrap_u32(previous: int | None, raw: int) -> int:
    """Unwrap a 32-bit counter: the unwrapped value nearest ``previous`` that is ``raw`` mod 2**32.

    ``previous`` is the last unwrapped value (None for the first sample, which is then
    taken as is).  Steps of up to +/-2**31 are resolved to the nearest.
    """
    raw &= 0xFFFFFFFF
    if previous is None:
        return raw
    delta = (raw - previous) & 0xFFFFFFFF
    if delta >= 0x80000000:
        delta -= 0x100000000
    return previous + delta
