"""Codec: checksum, frame encoding, number formatting and parsing, tick unwrapping."""

import functools
import math
import operator
from decimal import Decimal

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from protocol.errors import FrameError
from protocol.uart import codec
from protocol.uart.codec import (
    checksum,
    encode_frame,
    format_number,
    parse_int,
    parse_number,
    unwrap_u32,
    wrap_angle_rad,
)


def test_golden_ping():
    assert checksum(b"PING") == 0x10
    assert encode_frame("PING") == b"$PING*10\r\n"


@given(st.binary(max_size=400))
def test_checksum_is_xor_of_bytes(body):
    assert checksum(body) == functools.reduce(operator.xor, body, 0)


def test_encode_frame_upper_case_hex_and_fields():
    frame = encode_frame("ACK", ["MODE"])
    body = b"ACK,MODE"
    assert frame == b"$ACK,MODE*%02X\r\n" % checksum(body)
    assert frame[-4:-2].upper() == frame[-4:-2]


@pytest.mark.parametrize("type_", ["", "TOOLONGTY", "ping", "A B", "A*"])
def test_encode_frame_rejects_bad_type(type_):
    with pytest.raises(FrameError):
        encode_frame(type_)


@pytest.mark.parametrize("field", ["x" * 25, "a,b", "a*b", "$", "\x01", "é"])
def test_encode_frame_rejects_bad_field(field):
    with pytest.raises(FrameError):
        encode_frame("GAIN", [field])


def test_encode_frame_rejects_over_128_bytes():
    fields = ["x" * 24] * 5  # 1 + 4 + 5 * 25 + 5 = 135 bytes
    with pytest.raises(FrameError, match="128"):
        encode_frame("GAIN", fields)
    ok = encode_frame("GAIN", ["x" * 24] * 4 + ["x" * 17])
    assert len(ok) == 128


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (0.0, "0"),
        (-0.0, "0"),
        (12, "12"),
        (12.0, "12"),
        (-0.785, "-0.785"),
        (1e-3, "0.001"),
        (1e-7, "0.0000001"),
        (1e22, "10000000000000000000000"),
        (123.456789, "123.456789"),
        (0.1 + 0.2, "0.30000000000000004"),
        (1000.000001, "1000.000001"),
    ],
)
def test_format_number(value, text):
    assert format_number(value) == text


def test_format_number_rounds_tiny_values_to_fit_a_field():
    text = format_number(1.234567891234567e-10)
    assert len(text) <= 24 and "e" not in text
    assert abs(float(text) - 1.234567891234567e-10) < 1e-21
    assert format_number(1e-30) == "0"


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e30])
def test_format_number_rejects(value):
    with pytest.raises(ValueError):
        format_number(value)


def test_format_number_max_decimals():
    assert format_number(0.1234567, max_decimals=6) == "0.123457"
    assert format_number(2.5, max_decimals=6) == "2.5"


@given(st.integers(min_value=-10**9, max_value=10**9), st.integers(min_value=0, max_value=6))
def test_six_decimals_read_back_identical(mantissa, decimals):
    """A value typed with up to 6 decimals (within gain ranges) reads back as the same number."""
    value = mantissa / 10**decimals
    text = format_number(value)
    assert "e" not in text.lower() and len(text) <= 24
    assert codec._NUMBER_RE.fullmatch(text)
    assert parse_number(text) == value


@given(st.floats(min_value=-1e20, max_value=1e20, allow_nan=False))
@example(-2.4453001052307144e-06)  # 25 characters written out: must be rounded to fit a field
def test_format_number_round_trips_any_moderate_float(value):
    text = format_number(value)
    assert codec._NUMBER_RE.fullmatch(text) and len(text) <= 24
    if abs(value) >= 1e-6 or value == 0:
        exact = codec._plain(Decimal(repr(value)))
        if len(exact) <= 24:
            assert float(text) == value
        else:  # rounded to the field's 24 characters: still 15+ significant digits
            assert math.isclose(float(text), value, rel_tol=1e-14)


@pytest.mark.parametrize("text", ["1e-3", "+1", " 1", "1.", ".5", "inf", "nan", "1_0", "", "-", "0x1", "1,5"])
def test_parse_number_strict(text):
    with pytest.raises(ValueError):
        parse_number(text)


def test_parse_number_and_int():
    assert parse_number("-0.785") == -0.785
    assert parse_number("12") == 12.0
    assert parse_int("-5") == -5
    with pytest.raises(ValueError):
        parse_int("5.0")


def test_unwrap_u32():
    assert unwrap_u32(None, 7) == 7
    assert unwrap_u32(0xFFFFFFFE, 1) == 0x100000001
    assert unwrap_u32(0x100000001, 0xFFFFFFFF) == 0xFFFFFFFF  # a step back across the wrap
    assert unwrap_u32(10, 5) == 5
    t = None
    for raw in list(range(0xFFFFFFF0, 0x100000000)) + list(range(0, 20)):
        t = unwrap_u32(t, raw)
    assert t == 0x100000000 + 19


def test_wrap_angle():
    assert wrap_angle_rad(3.5) == pytest.approx(3.5 - 2 * 3.141592653589793)
    assert wrap_angle_rad(-0.5) == pytest.approx(-0.5)
