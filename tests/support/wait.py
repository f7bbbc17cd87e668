"""Waiting on a condition instead of sleeping a fixed wall time (the machine may be loaded)."""

from __future__ import annotations

import threading
import time


def wait_until(cond, timeout_s: float = 10.0, poll_s: float = 0.005) -> bool:
    """Poll ``cond()`` until it is true (returns True) or ``timeout_s`` has passed (False).

    The timeout is a generous upper bound for a failing test, never a timing assertion.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def parked_at(job, fraction: float):
    """Hold the job's thread at its first progress report past ``fraction`` until released:
    on lock-step sim a 20 s test takes a fraction of a second, so a click "during the run"
    must not race the run to its end.  Returns (reached, release) events."""
    reached, release = threading.Event(), threading.Event()

    def park(j) -> None:
        if j.fraction > fraction and not release.is_set():
            reached.set()
            release.wait(30)
    job.add_progress_listener(park)
    return reached, release
