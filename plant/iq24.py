"""IQ24 fixed-point arithmetic as on the seed's TI controller card (seed 3.2.1, (3.5)).

A value ``x`` is held as the int32 ``round(x * 2**24)``: range [-128, 128), resolution
2**-24 = 5.96e-8.  Every operation saturates to int32 instead of wrapping, as TI's IQmath
``_IQsat`` guarded code does; multiplication truncates toward minus infinity like
``(int64(a) * b) >> 24`` on the target.

Python ints never overflow, so saturation is explicit.  These are plain functions on ints
(no class wrapper) because the firmware's fixed-point path calls them a few dozen times a
tick and attribute look-ups would dominate.
"""

from __future__ import annotations

Q = 24
ONE = 1 << Q                     #: 1.0 in IQ24
INT32_MAX = 0x7FFFFFFF
INT32_MIN = -0x80000000
LSB = 1.0 / ONE                  #: 5.96e-8, the resolution
MAX_VALUE = INT32_MAX / ONE      #: largest representable value, just under 128


def sat(n: int) -> int:
    """Saturate an integer to int32."""
    return INT32_MAX if n > INT32_MAX else INT32_MIN if n < INT32_MIN else n


def to_iq(x: float) -> int:
    """Nearest IQ24 value of ``x``, saturated (``_IQ(x)``)."""
    n = round(x * ONE)
    return INT32_MAX if n > INT32_MAX else INT32_MIN if n < INT32_MIN else n


def from_iq(n: int) -> float:
    """The real value of an IQ24 integer."""
    return n * LSB


def add(a: int, b: int) -> int:
    """Saturating a + b."""
    return sat(a + b)


def sub(a: int, b: int) -> int:
    """Saturating a - b."""
    return sat(a - b)


def mul(a: int, b: int) -> int:
    """Saturating a * b (``_IQmpy``): 64-bit product shifted right by 24 (floor)."""
    return sat((a * b) >> Q)


def mul_int(a: int, k: int) -> int:
    """Saturating a * k for a plain integer k (e.g. the sample rate 100)."""
    return sat(a * k)


def div(a: int, b: int) -> int:
    """Saturating a / b (``_IQdiv``), truncated toward zero; b = 0 saturates by the sign of a."""
    if b == 0:
        return INT32_MAX if a >= 0 else INT32_MIN
    q = abs(a << Q) // abs(b)
    return sat(q if (a >= 0) == (b > 0) else -q)


def quantise(x: float) -> float:
    """``x`` rounded to the IQ24 grid and range (what a float looks like after ``_IQ``)."""
    return to_iq(x) * LSB
