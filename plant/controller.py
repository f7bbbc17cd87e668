"""The seed's PID block (Algorithm 3.1 with the errata fix), in floating point and in IQ24.

Algorithm 3.1 is the ideal (ISA) positional PID ``u = K [e + (1/Ti) int e + Td de/dt]``
coded in the "pre-computed a" form (ERRATA section 2)::

    v = a + b e                      b = K (1 + Ts/Ti + Td/Ts)
    u = sat(v, -1, 1)                (velocity loop only)
    if |u| != 1:  I += K Ts/Ti e     conditional integration = anti-windup
    a = I - K Td/Ts e                pre-computed for the next sample

``Ti = 0`` means no integral action (uart-v1.md).  Each block holds two gain sets, ``P`` and
``N``; the caller picks one per sample (velocity loop: sign of the desired velocity;
position loop: sign of the position error).  ``a`` is kept from the previous sample, so a
direction switch uses the new ``b`` with the old ``a``, exactly as the seed's code does.
"""

from __future__ import annotations

from plant import iq24
from protocol.types import Gain


def coefficients(gain: Gain, ts_s: float) -> tuple[float, float, float]:
    """``(b, ki, kd)`` of Algorithm 3.1 for one gain set at sample time ``ts_s``."""
    ki = gain.K * ts_s / gain.Ti_s if gain.Ti_s > 0.0 else 0.0
    kd = gain.K * gain.Td_s / ts_s
    return gain.K + ki + kd, ki, kd


class _PidState:
    """Gain sets and state common to the float and the IQ24 block."""

    __slots__ = ("ts_s", "limited", "coef_p", "coef_n", "I", "a")
    _zero: float | int = 0.0

    def __init__(self, ts_s: float, limited: bool, gain_p: Gain, gain_n: Gain) -> None:
        self.ts_s = ts_s
        self.limited = limited
        self.coef_p = self._coefficients(gain_p)
        self.coef_n = self._coefficients(gain_n)
        self.I = self._zero
        self.a = self._zero

    def _coefficients(self, gain: Gain):
        return coefficients(gain, self.ts_s)

    def set_gain(self, positive: bool, gain: Gain) -> None:
        """Replace one direction's gains; the integral state is kept (live tuning)."""
        if positive:
            self.coef_p = self._coefficients(gain)
        else:
            self.coef_n = self._coefficients(gain)

    def reset(self) -> None:
        """Forget the integral and the pre-computed term (mode switch)."""
        self.I = self._zero
        self.a = self._zero


class Pid(_PidState):
    """Algorithm 3.1 in floating point; ``limited`` saturates the output to +/-1.

    Parameters
    ----------
    ts_s
        Sample time (0.01 s at 100 Hz).
    limited
        True for the velocity loop (output is a duty in [-1, 1], with anti-windup);
        False for the position loop (unlimited output, always integrates).
    gain_p, gain_n
        The ``P`` and ``N`` gain sets.
    """

    __slots__ = ()

    def step(self, e: float, positive: bool) -> float:
        """One sample with error ``e`` and gain set ``P`` if ``positive`` else ``N``."""
        b, ki, kd = self.coef_p if positive else self.coef_n
        v = self.a + b * e
        if self.limited:
            if v >= 1.0:
                u = 1.0
            elif v <= -1.0:
                u = -1.0
            else:
                u = v
                self.I += ki * e
        else:
            u = v
            self.I += ki * e
        self.a = self.I - kd * e
        return u


def coefficients_iq(gain: Gain, ts_s: float) -> tuple[int, int, int]:
    """Algorithm 3.1 coefficients quantised to IQ24, as the target stores them."""
    b, ki, kd = coefficients(gain, ts_s)
    return iq24.to_iq(b), iq24.to_iq(ki), iq24.to_iq(kd)


class PidIQ24(_PidState):
    """Algorithm 3.1 in IQ24 fixed point: inputs, state and output are int32 IQ24 values.

    Every product and sum saturates (``plant.iq24``), so large errors clip at +/-128
    instead of wrapping; the coefficient quantisation (e.g. ``K Ts/Ti`` of pitch =
    0.08 * 0.01 / 0.01) is what the hardware sees.
    """

    __slots__ = ()
    _zero = 0

    def _coefficients(self, gain: Gain):
        return coefficients_iq(gain, self.ts_s)

    def step(self, e: int, positive: bool) -> int:
        """One sample with IQ24 error ``e``; returns the IQ24 output."""
        b, ki, kd = self.coef_p if positive else self.coef_n
        sat = iq24.sat
        v = sat(self.a + sat((b * e) >> 24))
        if self.limited:
            one = iq24.ONE
            if v >= one:
                u = one
            elif v <= -one:
                u = -one
            else:
                u = v
                self.I = sat(self.I + sat((ki * e) >> 24))
        else:
            u = v
            self.I = sat(self.I + sat((ki * e) >> 24))
        self.a = sat(self.I - sat((kd * e) >> 24))
        return u
