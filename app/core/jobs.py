"""The job lane: long jobs (a test file, an identification, a tune) beside the command worker.

A job is ``fn(client, job)`` run on its own thread.  It gets a guarded view of the client
(:class:`GuardedClient`): once the job's :class:`CancelToken` is cancelled, every call that
would move the gimbal or change the device raises :class:`JobCancelled`, and device time
is granted tick by tick so that a cancel ends the job within one control tick.  STOP
(``Session.stop``) cancels the token *before* it sends ``$STOP`` on the client's own stop
path, so nothing the job does afterwards can switch the motors on again.

A job reports progress with ``job.progress(fraction, label)``; the lane adds the time
left (from the wall time so far).  Every job is recorded: ``job_start`` and ``job_end``
(``status`` done / failed / cancelled, ``reason``, ``tick``) events in the client's
recorder and in any recorder the job adds to ``job.recorders``.  A job cancelled by
Cancel (not STOP) ends with the gimbal held where it is (``JPOS`` at the last joint
angles); a job ended by STOP leaves the motors off.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

#: reason of a cancel caused by an emergency stop (no hold setpoint is sent after it)
STOP_REASON = "STOP"
#: client calls a cancelled job may no longer make (they move the gimbal or change the device)
GUARDED_CALLS = frozenset({"set_setpoint", "set_mode", "set_gain", "save_gains", "load_gains", "default_gains",
                           "calibrate", "set_telemetry_rate"})


class JobCancelled(Exception):
    """Raised inside a job once its token is cancelled; ``reason`` says why (``STOP``, ``cancelled``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"job cancelled: {reason}")
        self.reason = reason


class CancelToken:
    """Thread-safe cancel flag; the first reason given wins."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._lock = threading.Lock()
        self.reason: str | None = None

    def cancel(self, reason: str = "cancelled") -> bool:
        """Cancel; True if this call did it (False: it was cancelled already)."""
        with self._lock:
            if self._event.is_set():
                return False
            self.reason = reason
            self._event.set()
            return True

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`JobCancelled` if cancelled."""
        if self._event.is_set():
            raise JobCancelled(self.reason or "cancelled")

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._event.wait(timeout_s)


class GuardedClient:
    """A client as a job sees it: every call passes through, except that after a cancel
    the calls in :data:`GUARDED_CALLS` and ``sim_base`` with a non-zero amplitude raise
    :class:`JobCancelled`, and :meth:`wait_ticks` grants (lock-step) or waits for one tick
    at a time, checking the token between ticks."""

    def __init__(self, client, token: CancelToken) -> None:
        self._client = client
        self.token = token

    @property
    def raw(self):
        """The client itself (for the lane's own clean-up)."""
        return self._client

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._client, name)
        if name in GUARDED_CALLS and callable(attr):
            def guarded(*args, **kwargs):
                self.token.check()
                return attr(*args, **kwargs)
            return guarded
        return attr

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        if amplitude_rad != 0.0:  # stopping the base is always allowed (clean-up after a cancel)
            self.token.check()
        self._client.sim_base(axis, amplitude_rad, freq_hz)

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        client = self._client
        advance = _lockstep_advance(client)
        if n <= 0:
            return client.wait_ticks(n, timeout_s)
        if advance is not None:
            # Grant the device its ticks one at a time so a cancel from another thread ends
            # the grant at once; one drain at the end delivers the telemetry (exact).
            for _ in range(int(n)):
                self.token.check()
                advance(1)
            return client.wait_ticks(0, timeout_s)
        tick = client.last_tick
        target = None if tick is None else tick + int(n)
        while True:
            self.token.check()
            tick = client.wait_ticks(1, timeout_s)
            if target is None:
                target = tick + int(n) - 1
            if tick >= target:
                return tick


def _lockstep_advance(client) -> Callable[[int], Any] | None:
    """The lock-step transport's ``advance_ticks`` (in-process simulator), else None."""
    from protocol.links import LockstepTransport

    transport = getattr(client, "transport", None)
    return transport.advance_ticks if isinstance(transport, LockstepTransport) else None


class Job:
    """One job on the lane: its token, progress and outcome.

    ``state``: ``running``, then ``done``, ``failed`` (``error`` says why) or ``cancelled``
    (``reason``).  ``result`` is what the job function returned (also when it returned
    after a cancel).  ``fraction``, ``label`` and ``time_left_s`` are the latest progress.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.token = CancelToken()
        self.state = "running"
        self.result: Any = None
        self.error: str | None = None
        self.fraction = 0.0
        self.label = ""
        self.time_left_s: float | None = None
        self.start_tick: int | None = None
        self.end_tick: int | None = None
        self.recorders: list = []
        self._t0 = time.monotonic()
        self._done = threading.Event()
        self._progress_listeners: list[Callable[[Job], None]] = []
        self._hold: Callable[[], None] | None = None  # the lane's safe hold, sent once
        self._cancelled_in_motion: bool | None = None  # set by end_motion()

    @property
    def reason(self) -> str | None:
        return self.token.reason

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def cancel(self, reason: str = "cancelled") -> bool:
        """Ask the job to end (within one control tick); True if this call cancelled it."""
        return self.token.cancel(reason)

    def hold_if_cancelled(self) -> None:
        """After a Cancel (not STOP): hold the joints where they are, once.  The lane does it
        when the job function returns; a job with more to do after its motion (a test run
        writing its files) calls it as soon as the motion has ended."""
        hold, self._hold = self._hold, None
        if hold is not None and self.token.cancelled and self.reason != STOP_REASON:
            hold()

    def end_motion(self) -> None:
        """The job's motion is over; what is left (writing its files) cannot move the gimbal.

        Holds at once after a Cancel (:meth:`hold_if_cancelled`).  A cancel that comes later
        (a STOP still switches the motors off) no longer makes the job ``cancelled``: it ends
        ``done`` with its outcome, and its ``job_end`` says ``late_cancel``."""
        self.hold_if_cancelled()
        if self._cancelled_in_motion is None:
            self._cancelled_in_motion = self.token.cancelled

    @property
    def cancelled_in_motion(self) -> bool:
        """True if the job was cancelled before its motion ended (or before it ended at all)."""
        if self._cancelled_in_motion is None:
            return self.token.cancelled
        return self._cancelled_in_motion

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the job has ended; False on timeout."""
        return self._done.wait(timeout_s)

    def progress(self, fraction: float, label: str = "") -> None:
        """Report progress (called by the job function on its thread)."""
        self.fraction = max(0.0, min(1.0, float(fraction)))
        if label:
            self.label = label
        elapsed = time.monotonic() - self._t0
        self.time_left_s = elapsed * (1.0 - self.fraction) / self.fraction if self.fraction > 0 else None
        for listener in list(self._progress_listeners):
            try:
                listener(self)
            except Exception:
                log.exception("job progress listener failed")

    def add_progress_listener(self, listener: Callable[[Job], None]) -> None:
        self._progress_listeners.append(listener)

    def mark_end(self, recorders, status: str, *, reason: str | None, error: str | None, tick) -> None:
        """``job_end`` in ``recorders``; a cancel that did not make it ``cancelled`` (it came
        after :meth:`end_motion`) is named in ``late_cancel``."""
        late = {"late_cancel": self.reason} if status != "cancelled" and self.token.cancelled else {}
        self._mark("job_end", recorders, status=status, reason=reason, error=error, tick=tick, **late)

    def _mark(self, type_: str, recorders, **fields) -> None:
        for rec in recorders:
            try:
                rec.write_event(type_, job=self.name, **fields)
            except Exception as exc:  # a closed recorder must not break the job's end
                log.debug("job mark %s: %s", type_, exc)


class JobLane:
    """Runs one job at a time on its own thread, on one client.

    ``on_event(kind, job)`` is called with ``"job_started"``, ``"job_progress"`` and
    ``"job_ended"`` (on the job's thread).
    """

    def __init__(self, client, *, on_event: Callable[[str, Job], None] | None = None) -> None:
        self.client = client
        self.on_event = on_event
        self.current: Job | None = None
        self._lock = threading.Lock()
        self._last_theta: tuple | None = None

    def _emit(self, kind: str, job: Job) -> None:
        if self.on_event is not None:
            try:
                self.on_event(kind, job)
            except Exception:
                log.exception("job event listener failed")

    def _listen(self, event: str, payload) -> None:
        if event == "telemetry":
            self._last_theta = payload.theta_rad

    def start(self, name: str, fn: Callable[[GuardedClient, Job], Any], *,
              on_done: Callable[[Job], None] | None = None,
              on_progress: Callable[[Job], None] | None = None) -> Job:
        """Start ``fn(guarded_client, job)`` on the lane's thread and return its :class:`Job`.

        ``on_progress(job)`` and ``on_done(job)`` are called on the job's thread.

        Raises RuntimeError if a job is still running (one at a time).
        """
        with self._lock:
            if self.current is not None and not self.current.finished:
                raise RuntimeError(f"job {self.current.name!r} is still running")
            job = Job(name)
            self.current = job
        job.add_progress_listener(lambda j: self._emit("job_progress", j))
        if on_progress is not None:
            job.add_progress_listener(on_progress)
        threading.Thread(target=self._run, args=(job, fn, on_done), name=f"kardan-job-{name}"[:40],
                         daemon=True).start()
        return job

    def cancel(self, reason: str = "cancelled") -> Job | None:
        """Cancel the running job, if any; returns it."""
        job = self.current
        if job is not None and not job.finished:
            job.cancel(reason)
            return job
        return None

    def _recorders(self, job: Job) -> list:
        own = getattr(self.client, "recorder", None)
        return [r for r in (own, *job.recorders) if r is not None]

    def _run(self, job: Job, fn, on_done) -> None:
        client = self.client
        client.add_listener(self._listen)
        guarded = GuardedClient(client, job.token)
        job._hold = lambda: self._hold(client)
        job.start_tick = client.last_tick
        job._mark("job_start", self._recorders(job), tick=job.start_tick)
        self._emit("job_started", job)
        try:
            job.result = fn(guarded, job)
            job.state = "cancelled" if job.cancelled_in_motion else "done"
        except JobCancelled:
            job.state = "cancelled"
        except Exception as exc:  # the lane reports, never dies
            if job.token.cancelled:
                job.state = "cancelled"
            else:
                log.debug("job %s failed", job.name, exc_info=True)
                job.state = "failed"
                job.error = str(exc) or type(exc).__name__
        finally:
            client.remove_listener(self._listen)
        if job.state == "cancelled":
            job.hold_if_cancelled()
        job._hold = None
        job.end_tick = client.last_tick
        job.mark_end(self._recorders(job), job.state, reason=job.reason if job.state == "cancelled" else None,
                     error=job.error, tick=job.end_tick)
        job._done.set()
        self._emit("job_ended", job)
        if on_done is not None:
            try:
                on_done(job)
            except Exception:
                log.exception("job on_done failed")

    def _hold(self, client) -> None:
        """After Cancel: hold the joints where they are (a safe hold, motors on)."""
        theta = self._last_theta
        if theta is None:
            return
        try:
            client.set_setpoint("JPOS", tuple(float(v) for v in theta))
        except Exception as exc:  # the link may be gone; the device's own timeouts then apply
            log.debug("hold after cancel failed: %s", exc)
