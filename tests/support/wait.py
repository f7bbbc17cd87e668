"""Waiting on a condition instead of sleeping a fixed wall time (the machine may be loaded)."""

from __future__ import annotations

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
