"""A GUI-free session with one gimbal: connection state, a command worker, telemetry feed.

Nothing here blocks its caller on the link: every client call runs on the session's
worker thread, one at a time (the protocol allows one command in flight), and results
come back as events.  The window, the CLI or a test drive a Session the same way.

Connection states::

    disconnected --connect()--> connecting --ok--> connected --link_lost--> lost
         ^                          |fail                                     |
         +--------------------------+                 reconnecting <----------+
                                                  (backoff 0.5, 1, 2, 4, 5 s ... until
                                                   it succeeds or disconnect())

Events to listeners, ``(event, payload)``, on the worker or client reader thread:

================  ====================================================================
``state``         ``(state, detail)`` after every transition
``device_info``   :class:`protocol.types.DeviceInfo` from the ping after connecting
``capabilities``  ``dict`` name -> None or the reason it is missing
``status``        :class:`protocol.types.StatusSample` (once a second)
``gains``         ``list[GainKey]`` whose entries in :attr:`Session.gains` changed
``error``         one-line message for the user (NAK, timeout, lost link, bad input)
``done``          name of a command that finished without error
``control``       who has control (MAVLink), free text: once after connecting (what the client
                  learnt while it connected), then each time it changes hands
``job_started``   :class:`app.core.jobs.Job` started on the job lane (:meth:`Session.start_job`)
``job_progress``  the same job, its ``fraction``, ``label`` and ``time_left_s`` updated
``job_ended``     the same job, ``state`` done / failed / cancelled
================  ====================================================================

Job lane: long jobs (a test file, an identification, a tune) run on their own thread
(:class:`app.core.jobs.JobLane`), not on the command worker, with a cancel token and
progress; the worker stays free for the editors' commands.  :meth:`Session.stop` cancels
the running job first (reason ``STOP``) and then sends STOP on the client's own stop path
at once, on its own thread, whatever the worker is doing.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from app.core.gains import GainTable
from app.core.jobs import STOP_REASON, Job, JobLane
from app.core.telemetry_store import TelemetryStore
from protocol.errors import CommandRejected, LinkError, LinkLost, ProtocolError, ReplyTimeout
from protocol.types import DeviceInfo, Gain, GainKey, StatusSample, all_gain_keys

log = logging.getLogger(__name__)

STATES = ("disconnected", "connecting", "connected", "lost", "reconnecting")
BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 5.0)

# Bytes of one $T + $R pair as sent (uart-v1.md "Link budget" says about 170); the
# session replaces it by the measured mean once frames arrive.
TELEMETRY_PAIR_BYTES = 170
STATUS_BYTES_S = 45  # one $S a second


@dataclass(frozen=True)
class LinkBudget:
    """Telemetry bytes/s at a rate versus what the baud rate carries (8N1: baud/10 B/s)."""

    need_bytes_s: float
    capacity_bytes_s: float

    @property
    def fits(self) -> bool:
        return self.need_bytes_s <= self.capacity_bytes_s

    @property
    def load(self) -> float:
        return self.need_bytes_s / self.capacity_bytes_s if self.capacity_bytes_s else float("inf")


def link_budget(telemetry_hz: float, baud: int, pair_bytes: float = TELEMETRY_PAIR_BYTES) -> LinkBudget:
    """Budget of ``$T``/``$R`` pairs at ``telemetry_hz`` plus ``$S`` on a ``baud`` UART."""
    return LinkBudget(telemetry_hz * pair_bytes + STATUS_BYTES_S, baud / 10.0)


@dataclass
class SessionStats:
    """Counters since the session started (cumulative; rates are computed by the viewer)."""

    rx_frames: int = 0          # decoded frames (telemetry, reference, status, replies)
    rx_bytes: int = 0           # bytes of received frames (from the client's raw events)
    rx_telemetry_bytes: int = 0  # bytes of $T/$R frames, for the measured pair size
    rx_telemetry_frames: int = 0
    bad_frames: int = 0         # frames the client dropped (checksum, grammar)
    device_rx_bad: int = 0      # from $S
    device_tx_drop: int = 0     # from $S: telemetry the device dropped for lack of bandwidth

    def measured_pair_bytes(self) -> float | None:
        if self.rx_telemetry_frames < 20:
            return None
        return 2.0 * self.rx_telemetry_bytes / self.rx_telemetry_frames


class _Task:
    __slots__ = ("name", "fn", "coalesce", "on_fail")

    def __init__(self, name: str, fn: Callable, coalesce: str | None, on_fail: Callable | None) -> None:
        self.name, self.fn, self.coalesce, self.on_fail = name, fn, coalesce, on_fail

    def fail(self, reason: str) -> None:
        if self.on_fail is not None:
            self.on_fail(reason)


class Session:
    """One gimbal session.

    Parameters
    ----------
    link : str
        Link string (``sim``, ``uart:/dev/ttyUSB0``, ...), shown to the user.
    opener : callable, optional
        ``opener() -> GimbalClient``; default ``app.core.links.open_client(link, **open_kwargs)``.
    store, gains : optional
        Models to feed; new ones by default.
    telemetry_hz : int or None
        ``$TRATE`` sent after each connect; None leaves the device's rate.
    backoff_s : sequence of float
        Waits between reconnect attempts (the last one repeats).
    silence_s : float
        With nothing received for this long (a device sends ``$S`` every second even at
        ``TRATE,0``) the worker pings; no answer counts as a lost link.
    """

    def __init__(self, link: str, *, opener: Callable | None = None, store: TelemetryStore | None = None,
                 gains: GainTable | None = None, telemetry_hz: int | None = None, baud: int = 921600,
                 backoff_s: Sequence[float] = BACKOFF_S, silence_s: float = 3.0, **open_kwargs) -> None:
        self.link = link
        self.baud = baud
        self.open_kwargs = open_kwargs  # passed to open_client (e.g. speed=... on sim)
        self._opener = opener or self._default_opener
        self.store = store or TelemetryStore()
        self.gains = gains or GainTable()
        self.gains.add_listener(lambda keys: self._emit("gains", keys))
        self.telemetry_hz = telemetry_hz
        self.backoff_s = tuple(backoff_s) or BACKOFF_S
        self.silence_s = float(silence_s)
        self._last_rx_s = time.monotonic()
        self.stats = SessionStats()
        self.state = "disconnected"
        self.device_info: DeviceInfo | None = None
        self.capabilities: dict[str, str | None] = {}
        self.last_status: StatusSample | None = None
        self.control: str | None = None  # who has control (MAVLink clients only), newest text
        self.in_control: bool | None = None  # this client holds it; None = unknown / no such thing
        self.client = None
        self._listeners: list[Callable] = []
        self._queue: collections.deque[_Task] = collections.deque()
        self._cv = threading.Condition()
        self._closing = False
        self._wanted = False            # the user wants to be connected
        self._wake = threading.Event()  # interrupts a reconnect backoff
        self._flash_known = False
        self._lane: JobLane | None = None
        self._worker = threading.Thread(target=self._run, name="kardan-session", daemon=True)
        self._worker.start()

    def _default_opener(self):
        from app.core.links import Link, open_client

        kwargs = dict(self.open_kwargs)
        if Link.parse(self.link).traits.baud:
            kwargs.setdefault("baud", self.baud)
        return open_client(self.link, **kwargs)

    # -- events -----------------------------------------------------------------------
    def add_listener(self, listener: Callable) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: Callable) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _emit(self, event: str, payload=None) -> None:
        for listener in list(self._listeners):
            try:
                listener(event, payload)
            except Exception:  # a broken viewer must not stop the worker
                log.exception("session listener failed on %s", event)

    def _set_state(self, state: str, detail: str = "") -> None:
        self.state = state
        self._emit("state", (state, detail))

    # -- worker -----------------------------------------------------------------------
    def submit(self, name: str, fn: Callable, *, coalesce: str | None = None, front: bool = False,
               on_fail: Callable[[str], None] | None = None) -> None:
        """Queue ``fn(client)`` for the worker; never blocks.

        ``coalesce``: a queued task with the same key is replaced (a new setpoint makes an
        older unsent one pointless).  ``front``: run before everything queued.
        ``on_fail(reason)``: called if the task fails or is dropped unsent.
        """
        task = _Task(name, fn, coalesce, on_fail)
        with self._cv:
            if coalesce is not None:
                for i, queued in enumerate(self._queue):
                    if queued.coalesce == coalesce:
                        self._queue[i] = task
                        self._cv.notify()
                        queued.fail("superseded")
                        return
            if front:
                self._queue.appendleft(task)
            else:
                self._queue.append(task)
            self._cv.notify()

    def pending_commands(self) -> int:
        with self._cv:
            return len(self._queue)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    if not self._cv.wait(timeout=min(1.0, self.silence_s / 2)):
                        break  # idle: time to look at the link
                if self._closing and not self._queue:
                    return
                task = self._queue.popleft() if self._queue else None
            if task is None:
                self._check_silence()
            else:
                self._execute(task)

    def _check_silence(self) -> None:
        """A link that went quiet without an error (device hung, cable cut on a pty)."""
        client = self.client
        if client is None or self.state != "connected":
            return
        if time.monotonic() - self._last_rx_s < self.silence_s:
            return
        try:
            client.ping()
            self._last_rx_s = time.monotonic()
        except (ReplyTimeout, LinkError, OSError) as exc:
            reason = f"device silent for {self.silence_s:g} s and no reply to PING ({type(exc).__name__})"
            self._emit("error", f"link lost: {reason}")
            self._on_link_lost(reason)
        except Exception as exc:  # e.g. a NAK: something answered, so the link is up
            log.debug("silence ping: %s", exc)
            self._last_rx_s = time.monotonic()

    def _execute(self, task: _Task) -> None:
        reason = None
        try:
            if task.name.startswith("_"):   # internal tasks manage the client themselves
                task.fn()
                return
            client = self.client
            if client is None or self.state != "connected":
                raise LinkError("not connected")
            task.fn(client)
            self._emit("done", task.name)
        except CommandRejected as exc:
            reason = f"NAK {exc.code}" + (f" ({exc.detail})" if exc.detail else "")
            self._emit("error", f"{task.name}: rejected by the device: {reason}")
        except ReplyTimeout:
            reason = "no reply (timeout)"
            self._emit("error", f"{task.name}: no reply from the device (timeout)")
        except LinkLost as exc:
            reason = f"link lost: {exc}"
            self._emit("error", f"{task.name}: {reason}")
            self._on_link_lost(str(exc))
        except (LinkError, ProtocolError, OSError, ValueError, TypeError) as exc:
            reason = str(exc) or type(exc).__name__
            self._emit("error", f"{task.name}: {reason}")
        except Exception as exc:  # last resort: the worker must survive anything
            log.exception("command %s failed", task.name)
            reason = f"{type(exc).__name__}: {exc}"
            self._emit("error", f"{task.name}: {reason}")
        if reason is not None:
            task.fail(reason)

    def _drop_queued(self, keep=lambda task: False, reason: str = "dropped") -> None:
        with self._cv:
            dropped = [t for t in self._queue if not keep(t)]
            self._queue = collections.deque(t for t in self._queue if keep(t))
        for task in dropped:
            task.fail(reason)

    # -- connection ---------------------------------------------------------------------
    def connect(self) -> None:
        """Open the link on the worker; the state goes connecting -> connected (or back)."""
        self._wanted = True
        self._wake.clear()
        self.submit("_connect", lambda: self._connect(reconnect=False), front=True)

    def disconnect(self) -> None:
        """Close the link; queued commands are dropped and a running job is cancelled."""
        self.cancel_job("disconnected")
        self._wanted = False
        self._wake.set()
        self._drop_queued(reason="not sent: disconnected")
        self.submit("_disconnect", self._close_client)

    def close(self, timeout_s: float = 3.0) -> None:
        """Disconnect and stop the worker thread."""
        self.disconnect()
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._worker.join(timeout_s)

    def _close_client(self, announce: bool = True) -> None:
        client, self.client = self.client, None
        self.control = self.in_control = None
        if client is not None:
            client.remove_listener(self._on_client_event)
            try:
                client.close()
            except Exception as exc:  # closing a dead port may itself fail; nothing to lose
                log.debug("close failed: %s", exc)
        if announce and self.state != "disconnected":
            self._set_state("disconnected")

    def _open_once(self) -> None:
        client = self._opener()
        client.add_listener(self._on_client_event)
        self.client = client
        try:
            self.device_info = client.ping()
            self.capabilities = dict(client.capabilities())
            # a MAVLink client took control while it opened, before this session listened
            text = client.control_text()  # None on a link without gimbal-manager control
            self.control = None if text is None else str(text)
            self.in_control = client.in_control
            if self.telemetry_hz is not None and self.capabilities.get("TRATE", None) is None:
                client.set_telemetry_rate(int(self.telemetry_hz))
        except BaseException:
            self.client = None
            client.remove_listener(self._on_client_event)
            try:
                client.close()
            except Exception:
                pass
            raise

    def _connect(self, reconnect: bool) -> None:
        if self.client is not None and self.state == "connected":
            return
        self._close_client(announce=False)
        attempt = 0
        while self._wanted:
            self._set_state("reconnecting" if reconnect else "connecting",
                            f"attempt {attempt + 1}" if reconnect else self.link)
            try:
                self._open_once()
            except Exception as exc:
                message = f"{self.link}: {exc}" if str(exc) else f"{self.link}: {type(exc).__name__}"
                self._emit("error", f"connect {message}")
                if not reconnect:
                    self._wanted = False
                    self._set_state("disconnected", message)
                    return
                wait_s = self.backoff_s[min(attempt, len(self.backoff_s) - 1)]
                attempt += 1
                if self._wake.wait(wait_s):
                    break
                continue
            self._last_rx_s = time.monotonic()
            self._set_state("connected", self.device_info.firmware_id if self.device_info else "")
            self._emit("device_info", self.device_info)
            self._emit("capabilities", self.capabilities)
            if self.control is not None:
                self._emit("control", self.control)
            self._read_all_gains(self.client, first=not self._flash_known)
            return
        if self.state != "disconnected":
            self._set_state("disconnected")

    def _on_link_lost(self, reason: str) -> None:
        if self.state in ("lost", "reconnecting") or not self._wanted:
            return
        self._set_state("lost", reason)
        self.submit("_reconnect", lambda: self._connect(reconnect=True), front=True)

    # -- client events (reader thread: keep quick) -----------------------------------------
    def _on_client_event(self, event: str, payload) -> None:
        self._last_rx_s = time.monotonic()
        stats = self.stats
        if event == "telemetry" or event == "reference" or event == "truth":  # truth: simulator only
            stats.rx_frames += 1
            self.store.on_client_event(event, payload)
        elif event == "raw":
            direction, data = payload[0], payload[1]
            if direction == "rx":
                stats.rx_bytes += len(data)
                if data[:3] in (b"$T,", b"$R,"):
                    stats.rx_telemetry_bytes += len(data)
                    stats.rx_telemetry_frames += 1
        elif event == "status":
            stats.rx_frames += 1
            stats.device_rx_bad = payload.rx_bad
            stats.device_tx_drop = payload.tx_drop
            self.last_status = payload
            self._emit("status", payload)
        elif event == "bad_frame":
            stats.bad_frames += 1
        elif event == "gain":
            key, gain = payload
            self.gains.confirm(key, gain)
        elif event == "link_lost":
            self._emit("error", f"link lost: {payload}")
            self._on_link_lost(str(payload))
        elif event == "control":
            self.in_control = getattr(self.client, "in_control", None)
            self.control = str(payload)
            self._emit("control", self.control)

    # -- commands ------------------------------------------------------------------------
    def set_mode(self, mode: str) -> None:
        self.submit(f"MODE {mode}", lambda c: c.set_mode(mode), coalesce="setpoint")

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        """SI values (rad, rad/s, permille); a newer setpoint replaces an unsent one."""
        vals = tuple(float(v) for v in values)
        self.submit(f"SP {mode}", lambda c: c.set_setpoint(mode, vals), coalesce="setpoint")

    def stop(self) -> threading.Event:
        """Emergency stop: cancels the running job (reason ``STOP``), drops unsent setpoints and
        sends STOP on the client's stop path at once (its own thread; the worker may be busy).

        Returns an event set once the STOP was answered (or failed: an ``error`` event says why).
        """
        if self._lane is not None:
            self._lane.cancel(STOP_REASON)
        self._drop_queued(keep=lambda t: t.coalesce != "setpoint", reason="not sent: STOP")
        done = threading.Event()
        client = self.client
        if client is None:
            done.set()
            return done

        def run() -> None:
            try:
                client.stop()
                self._emit("done", "STOP")
            except Exception as exc:  # the link may be gone; say so, never raise on a thread
                self._emit("error", f"STOP: {exc or type(exc).__name__}")
            finally:
                done.set()

        threading.Thread(target=run, name="kardan-stop", daemon=True).start()
        return done

    # -- job lane ----------------------------------------------------------------------------
    def start_job(self, name: str, fn: Callable, *, on_done: Callable[[Job], None] | None = None,
                  on_progress: Callable[[Job], None] | None = None) -> Job:
        """Run ``fn(client, job)`` on the job lane (see the module docstring); never blocks.

        ``client`` is the guarded view of the session's client (:class:`app.core.jobs.GuardedClient`);
        ``job.progress(fraction, label)`` reports progress; ``job.token`` is the cancel token.

        Raises
        ------
        RuntimeError
            Not connected, or a job is still running.
        """
        client = self.client
        if client is None or self.state != "connected":
            raise RuntimeError("not connected")
        if self._lane is None or self._lane.client is not client:
            self._lane = JobLane(client, on_event=self._emit)
        return self._lane.start(name, fn, on_done=on_done, on_progress=on_progress)

    @property
    def job(self) -> Job | None:
        """The running job, or None."""
        job = self._lane.current if self._lane is not None else None
        return job if job is not None and not job.finished else None

    def cancel_job(self, reason: str = "cancelled") -> Job | None:
        """Cancel the running job (it ends within one control tick, the gimbal held where it is)."""
        return self._lane.cancel(reason) if self._lane is not None else None

    def set_telemetry_rate(self, hz: int) -> None:
        self.telemetry_hz = int(hz)
        self.submit(f"TRATE {hz}", lambda c: c.set_telemetry_rate(int(hz)), coalesce="trate")

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        self.submit(f"SIM BASE {axis}", lambda c: c.sim_base(axis, amplitude_rad, freq_hz),
                    coalesce=f"simbase-{axis}")

    def call(self, name: str, fn: Callable, coalesce: str | None = None) -> None:
        """Run any ``fn(client)`` on the worker (e.g. the simulator panel's device calls)."""
        self.submit(name, fn, coalesce=coalesce)

    # -- gains ------------------------------------------------------------------------------
    def set_gain(self, key: GainKey, gain: Gain) -> None:
        """Send one gain set (and its mirror under the both-directions lock), then read it back."""
        self.apply_gain_set({target: gain for target in self.gains.edit_targets(key)})

    def apply_gain_set(self, gains: dict[GainKey, Gain]) -> None:
        """Send a whole set (loaded from a file), key by key."""
        for key, gain in sorted(gains.items()):
            self.gains.mark_pending(key, gain)
            self.submit(f"GAIN {key}", lambda c, k=key, g=gain: self._send_gain(c, k, g),
                        on_fail=lambda reason, k=key, g=gain: self.gains.reject(k, g, reason))

    def _send_gain(self, client, key: GainKey, gain: Gain) -> None:
        client.set_gain(key, gain)
        # "confirmed" means read back, not merely ACKed
        self.gains.confirm(key, client.get_gain(key))

    def read_all_gains(self) -> None:
        self.submit("read gains", lambda c: self._read_all_gains(c, first=False), coalesce="readgains")

    def _read_all_gains(self, client, first: bool) -> None:
        for key in all_gain_keys():
            self.gains.confirm(key, client.get_gain(key))
        if first:
            # right after power-up the device runs what flash holds (uart-v1 clarification
            # 12); connecting to a device edited earlier makes this an assumption, said in
            # docs/gui.md
            self.gains.flash_from_confirmed()
            self._flash_known = True

    def save_gains(self) -> None:
        def run(c):
            c.save_gains()
            self.gains.flash_from_confirmed()
        self.submit("SAVE", run)

    def load_gains(self) -> None:
        def run(c):
            c.load_gains()
            self._read_all_gains(c, first=False)
            self.gains.flash_from_confirmed()  # RAM now equals flash
        self.submit("LOAD", run)

    def default_gains(self) -> None:
        def run(c):
            c.default_gains()
            self._read_all_gains(c, first=False)
        self.submit("DEFAULTS", run)

    # -- helpers for viewers -------------------------------------------------------------------
    def budget(self) -> LinkBudget:
        """Link budget at the chosen telemetry rate, with the measured pair size once known."""
        pair = self.stats.measured_pair_bytes() or TELEMETRY_PAIR_BYTES
        hz = self.telemetry_hz if self.telemetry_hz is not None else 50
        return link_budget(hz, self.baud, pair)

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until the queue is empty and the worker idle (tests and scripts only)."""
        done = threading.Event()
        self.submit("_idle", done.set)
        return done.wait(timeout_s)


def now_s() -> float:
    """Monotonic wall time, for viewers computing rates from :class:`SessionStats`."""
    return time.monotonic()
