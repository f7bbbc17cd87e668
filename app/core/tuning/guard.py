"""Excitation safety for identification and loop experiments.

A :class:`Guard` looks at the telemetry of the excited axis after every slice of device time
and aborts the experiment at once (motors off with STOP, then :class:`ExperimentAborted` with
a one-line reason) when the response diverges:

* the motor duty is saturated (|duty| >= :data:`DUTY_SAT_PERMILLE`) for more than 0.2 s,
* the joint rate is beyond the experiment's rate bound for more than 0.2 s,
* the joint is within :data:`LIMIT_MARGIN_RAD` of a joint limit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.core.testkinds.base import DEG

#: duty at or beyond this counts as saturated
DUTY_SAT_PERMILLE = 995
#: saturation (duty or rate) longer than this aborts (s)
SAT_HOLD_S = 0.2
#: closer than this to a joint limit aborts (rad; 3 deg)
LIMIT_MARGIN_RAD = 0.05
#: ticks of device time between two checks (50 ms)
CHECK_TICKS = 5


class ExperimentAborted(RuntimeError):
    """The excitation was stopped because the response diverged (motors switched off)."""


class Guard:
    """Divergence watch on axis ``i`` of an engine's telemetry (see the module docstring)."""

    def __init__(self, engine, i: int, limits_rad: tuple[float, float], rate_max_rad_s: float, *,
                 what: str = "experiment") -> None:
        self.engine = engine
        self.i = i
        self.lo, self.hi = limits_rad
        self.rate_max = rate_max_rad_s
        self.what = what
        self._from = engine.now()
        self._duty_run = 0
        self._rate_run = 0

    def rearm(self) -> None:
        """Start watching from now (after a deliberate hold or move)."""
        self._from = self.engine.now()
        self._duty_run = self._rate_run = 0

    def check(self) -> None:
        s = self.engine.series(self._from + 1)
        if not len(s):
            return
        self._from = int(s.tick[-1])
        th, om = s.theta[:, self.i], s.omega[:, self.i]
        duty = s.motor[:, self.i] if s.motor is not None else np.zeros(len(s))
        sat_ticks = int(round(SAT_HOLD_S * 100))
        for k in range(len(s)):
            self._duty_run = self._duty_run + 1 if abs(duty[k]) >= DUTY_SAT_PERMILLE else 0
            self._rate_run = self._rate_run + 1 if abs(om[k]) > self.rate_max else 0
            if self._duty_run > sat_ticks:
                self.abort(f"motor duty saturated at {duty[k]:+.0f} permille for more than {SAT_HOLD_S} s")
            if self._rate_run > sat_ticks:
                self.abort(f"joint rate {om[k] * DEG:+.0f} deg/s beyond the bound {self.rate_max * DEG:.0f} deg/s "
                           f"for more than {SAT_HOLD_S} s")
            if th[k] < self.lo + LIMIT_MARGIN_RAD or th[k] > self.hi - LIMIT_MARGIN_RAD:
                self.abort(f"joint at {th[k] * DEG:+.1f} deg, within {LIMIT_MARGIN_RAD * DEG:.0f} deg of its limit "
                           f"{self.lo * DEG:.0f}..{self.hi * DEG:.0f} deg")

    def abort(self, reason: str) -> None:
        try:
            self.engine.client.stop()
        finally:
            raise ExperimentAborted(f"{self.what} aborted, motors off: {reason}")


def drive(engine, guard: Guard, send: Callable[[int], None], n_max: int,
          until: Callable[[], bool] | None = None, *, resend_ticks: int = 20) -> int:
    """Call ``send(k)`` (k = ticks since the start) now and every ``resend_ticks``; advance in
    slices of :data:`CHECK_TICKS` with the guard's check after each, until ``until()`` or
    ``n_max`` ticks.  Returns the ticks driven."""
    k = 0
    send(0)
    while k < n_max:
        step = min(CHECK_TICKS, n_max - k)
        engine.wait(step)
        k += step
        guard.check()
        if until is not None and until():
            break
        if k % resend_ticks < CHECK_TICKS and k < n_max:
            send(k)
    return k
