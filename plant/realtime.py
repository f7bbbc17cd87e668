"""Advance a ``SimulatedGimbal`` by wall clock x speed on a thread (GUI, ``kardan sim``).

The device itself has no clock; this runner converts elapsed monotonic time into control
ticks.  When the CPU cannot keep up (speed too high) it runs flat out and, once more than
``MAX_LAG_TICKS`` behind, forgets the missed time instead of spiralling; ``lagged_ticks``
counts what was skipped.

Wake-ups: at rest the thread wakes about every ``WAKE_S`` (20 ms: two ticks at 1x) and runs
the ticks that fell due since, one after the other; each wake-up of a Python thread costs
several times the work of a tick (cold caches on a busy machine), and the host sees its
telemetry in 20 ms bursts, as through a USB-serial adapter.  While the device holds an
unanswered command (``device.awaiting_reply()``, if it has one) it runs every tick on time,
and :meth:`RealtimeRunner.poke` (the device's ``input_hook``) wakes it at once when a
command arrives: replies are as prompt as with one wake-up per tick.  The ticks themselves,
and so every physics result, are the same either way.
"""

from __future__ import annotations

import math
import threading
import time

from protocol.types import TICK_S

#: how far behind the runner may fall before it gives the time up
MAX_LAG_TICKS = 25
#: ticks run in one go while catching up, so other threads get the device lock
BATCH_TICKS = 5
#: at rest, wake up about this often (and run the ticks due since)
WAKE_S = 0.02


def _check_speed(speed: float) -> None:
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be a finite number > 0, got {speed}")


class RealtimeRunner:
    """A daemon thread calling ``device.advance_ticks`` in step with the wall clock.

    Parameters
    ----------
    device
        Anything with ``advance_ticks(n)``.
    speed
        Device seconds per wall-clock second (1.0 = real time; 10 = ten times faster).
    on_error
        Called with the exception if a tick raises; the runner then stops.
    """

    def __init__(self, device, speed: float = 1.0, on_error=None) -> None:
        _check_speed(speed)
        self.device = device
        self._speed = float(speed)
        self.on_error = on_error
        self.lagged_ticks = 0
        self.ticks_run = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._rebase = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._awaiting_reply = getattr(device, "awaiting_reply", None)
        if hasattr(device, "input_hook"):
            device.input_hook = self.poke

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        _check_speed(value)
        self._speed = float(value)
        self._rebase.set()

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def pause(self) -> None:
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()
        self._rebase.set()
        self._wake.set()

    def poke(self) -> None:
        """Input arrived: look at once whether a tick is due (instead of at the next batch)."""
        self._wake.set()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> RealtimeRunner:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="kardan-sim-realtime", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def _wake_ticks(self) -> int:
        """Ticks to let fall due before waking up: ``WAKE_S`` worth, one while a reply is owed."""
        if self._awaiting_reply is not None and self._awaiting_reply():
            return 1
        return max(1, min(BATCH_TICKS, int(WAKE_S * self._speed / TICK_S + 1e-9)))

    def _sleep(self, wait_s: float) -> None:
        self._wake.wait(max(0.0, min(wait_s, 0.05)))
        self._wake.clear()

    def _run(self) -> None:
        t0 = time.monotonic()
        done = 0
        while not self._stop.is_set():
            if self._rebase.is_set() or self._paused.is_set():
                self._rebase.clear()
                if self._paused.is_set():
                    self._sleep(0.02)
                t0 = time.monotonic()
                done = 0
                continue
            elapsed_s = time.monotonic() - t0
            behind = int(elapsed_s * self._speed / TICK_S) - done
            need = self._wake_ticks()
            if behind < need:
                self._sleep((done + need) * TICK_S / self._speed - elapsed_s)
                continue
            if behind > MAX_LAG_TICKS:
                self.lagged_ticks += behind - BATCH_TICKS
                done += behind - BATCH_TICKS
                behind = BATCH_TICKS
            n = min(behind, BATCH_TICKS)
            try:
                self.device.advance_ticks(n)
            except BaseException as exc:  # report, then stop: a dead runner must be visible
                self.error = exc
                if self.on_error is not None:
                    self.on_error(exc)
                return
            done += n
            self.ticks_run += n
