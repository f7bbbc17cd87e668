"""Replay: a recorded session played back as just another link (``replay:FILE``).

``open_replay_client(path, speed=1.0)`` returns a :class:`ReplayClient`, a
:class:`protocol.client.GimbalClient` whose events (``telemetry``, ``reference``,
``status``, ``raw``, ``bad_frame`` ...) come from the **same** ``UartClient`` and
``FrameDecoder`` as a live link: a :class:`ReplayTransport` hands the recorded device
bytes to them at the recorded pace.  So replay is also a regression test of the decoder.
Commands raise :class:`protocol.errors.Unsupported` (a recording cannot be steered).

Pacing is by **device time** (tick x 10 ms, mapped onto every record through the
telemetry's receive times), not by the host clock of the recording, so a session
recorded on the lock-step simulator (100x faster than real time) replays at the
gimbal's own speed.  ``speed`` 0.1 to 10 scales it; ``speed=None`` plays as fast as the
decoder can (analysis, tests).  ``play()``, ``pause()``, ``seek(t_s)`` and ``set_speed``
are thread-safe; a seek emits ``replay_seek`` (``t_s``) so views can clear their
buffers, the end emits ``replay_end`` once.

MAVLink sessions are not replayable here yet (the MAVLink engineer's decoder plugs in
the same way); opening one raises ``ValueError``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.core.recording import KIND_RX, Session, decode_telemetry, open_session
from protocol.client import CAPABILITIES, GimbalClient
from protocol.errors import LinkLost, Unsupported

SPEED_MIN, SPEED_MAX = 0.1, 10.0


def _check_speed(speed: float | None) -> float | None:
    if speed is None:
        return None
    speed = float(speed)
    if not SPEED_MIN <= speed <= SPEED_MAX:
        raise ValueError(f"replay speed {speed:g} outside {SPEED_MIN:g}x..{SPEED_MAX:g}x")
    return speed


class ReplayTransport:
    """A ``protocol.links.Transport`` that reads a session's received bytes back, paced.

    Parameters
    ----------
    session
        An opened :class:`app.core.recording.Session`.
    speed
        Playback factor 0.1..10, or None for as fast as possible.
    paused
        Start paused (the GUI presses play).
    """

    name = "replay"

    def __init__(self, session: Session, *, speed: float | None = 1.0, paused: bool = False) -> None:
        self.session = session
        rx = np.nonzero(session.kind == KIND_RX)[0]
        self._rx = rx
        telem = decode_telemetry(session)
        # Device time of every received record, from the telemetry's (receive time, tick) pairs.
        self.t_dev = telem.to_device_time(session.t_s[rx]) if rx.size else np.zeros(0)
        self.duration_s = float(self.t_dev[-1]) if rx.size else 0.0
        self._speed = _check_speed(speed)
        self._cond = threading.Condition()
        self._next = 0                      # index into rx of the next record to deliver
        self._pos0_s = 0.0                  # device time at the wall-clock anchor
        self._wall0 = time.monotonic()
        self._paused = paused
        self._closed = False
        self._end_reported = False
        self.on_event: Callable[[str, Any], None] | None = None
        self.bytes_delivered = 0
        self._reads_after_end = 0

    # -- controls --------------------------------------------------------------------------
    @property
    def speed(self) -> float | None:
        return self._speed

    def set_speed(self, speed: float | None) -> None:
        speed = _check_speed(speed)
        with self._cond:
            self._pos0_s = self._position_locked()
            self._wall0 = time.monotonic()
            self._speed = speed
            self._cond.notify_all()

    @property
    def paused(self) -> bool:
        return self._paused

    def play(self) -> None:
        with self._cond:
            if self._paused:
                self._wall0 = time.monotonic()
                self._paused = False
            self._cond.notify_all()

    def pause(self) -> None:
        with self._cond:
            if not self._paused:
                self._pos0_s = self._position_locked()
                self._paused = True
            self._cond.notify_all()

    def seek(self, t_s: float) -> None:
        """Jump to device time ``t_s`` (clamped to the session); playback state is kept."""
        t_s = float(min(max(t_s, 0.0), self.duration_s))
        with self._cond:
            self._next = int(np.searchsorted(self.t_dev, t_s, side="left"))
            self._pos0_s = t_s
            self._wall0 = time.monotonic()
            self._end_reported = False
            self._reads_after_end = 0
            self._cond.notify_all()
        if self.on_event:
            self.on_event("replay_seek", t_s)

    @property
    def position_s(self) -> float:
        """Device time played so far."""
        with self._cond:
            return self._position_locked()

    def _position_locked(self) -> float:
        if self._speed is None:
            return float(self.t_dev[self._next - 1]) if self._next else 0.0
        if self._paused:
            return self._pos0_s
        return min(self.duration_s, self._pos0_s + (time.monotonic() - self._wall0) * self._speed)

    @property
    def at_end(self) -> bool:
        return self._next >= self._rx.size

    def wait_drained(self, timeout_s: float = 60.0) -> bool:
        """Block until every byte was delivered and the reader came back for more (so it
        has processed them).  True on success."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not (self.at_end and self._reads_after_end >= 2):
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    # -- Transport -------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        raise Unsupported("replay", "a replayed session cannot take commands")

    def read(self, max_bytes: int = 4096, timeout_s: float = 0.1) -> bytes:
        deadline = time.monotonic() + timeout_s
        s = self.session
        with self._cond:
            while True:
                if self._closed:
                    raise LinkLost("replay closed")
                if self.at_end:
                    self._reads_after_end += 1
                    self._cond.notify_all()
                    report = not self._end_reported
                    self._end_reported = True
                    if report and self.on_event:
                        self._cond.release()
                        try:
                            self.on_event("replay_end", self.duration_s)
                        finally:
                            self._cond.acquire()
                    left = deadline - time.monotonic()
                    if left > 0:
                        self._cond.wait(left)
                    return b""
                if not self._paused:
                    limit = self._rx.size
                    if self._speed is not None:
                        limit = int(np.searchsorted(self.t_dev, self._position_locked(), side="right"))
                    if limit > self._next:
                        out = bytearray()
                        i = self._next
                        while i < limit and (not out or len(out) + int(s.length[self._rx[i]]) <= max_bytes):
                            k = self._rx[i]
                            o = int(s.offset[k])
                            out += s.buf[o : o + int(s.length[k])].tobytes()
                            i += 1
                        self._next = i
                        self.bytes_delivered += len(out)
                        return bytes(out)
                left = deadline - time.monotonic()
                if left <= 0:
                    return b""
                wait = left
                if not self._paused and self._speed is not None:
                    due = (self.t_dev[self._next] - self._position_locked()) / self._speed
                    wait = min(left, max(due, 0.0005))
                self._cond.wait(wait)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class ReplayClient(GimbalClient):
    """Read-only client over a recorded session (see the module docstring).

    Extra events: ``replay_seek`` (device time s) after a seek, ``replay_end`` (duration s)
    when the last frame was delivered.  ``transport`` gives play/pause/seek/speed, which
    are also methods here.
    """

    protocol_name = "replay"

    def __init__(self, transport: ReplayTransport) -> None:
        super().__init__()
        from protocol.uart.client import UartClient

        self.transport = transport
        self.session = transport.session
        transport.on_event = self._emit
        self._gains: list | None = None  # (device t_s, key, (K, Ti, Td)) from the recording
        self._inner = UartClient(transport, name="replay")
        self._inner.add_listener(self._emit)

    # -- playback ----------------------------------------------------------------------------
    def play(self) -> None:
        self.transport.play()

    def pause(self) -> None:
        self.transport.pause()

    def seek(self, t_s: float) -> None:
        self.transport.seek(t_s)

    def set_speed(self, speed: float | None) -> None:
        self.transport.set_speed(speed)

    @property
    def position_s(self) -> float:
        return self.transport.position_s

    @property
    def duration_s(self) -> float:
        return self.transport.duration_s

    def stats(self) -> dict[str, int]:
        return self._inner.stats()

    # -- GimbalClient ------------------------------------------------------------------------
    def capabilities(self) -> dict[str, str | None]:
        return dict.fromkeys(CAPABILITIES, "replay: a recording cannot take commands")

    def close(self) -> None:
        self._inner.close()

    @property
    def connected(self) -> bool:
        return self._inner.connected

    @property
    def last_tick(self) -> int | None:
        return self._inner.last_tick

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        return self._inner.wait_ticks(n, timeout_s)

    def _unsupported(self, command: str):
        raise Unsupported(command, "replay: a recording cannot take commands")

    def ping(self):
        """The device as recorded (its first ``$PONG``), so a window can show what it was.

        Not a command: nothing is sent.  Without a recorded ``PONG`` the firmware id is
        ``"replay"``.
        """
        from protocol.types import DeviceInfo

        for _t, _kind, payload in self.session.frames((KIND_RX,)):
            if payload.startswith(b"$PONG,"):
                fields = payload.rstrip(b"\r\n").rpartition(b"*")[0].split(b",")
                try:
                    return DeviceInfo(int(fields[1]), fields[2].decode("ascii", "replace"))
                except (IndexError, ValueError):
                    break
        return DeviceInfo(1, "replay")

    def set_mode(self, mode: str) -> None:
        self._unsupported("MODE")

    def set_setpoint(self, mode, values) -> None:
        self._unsupported("SP")

    def stop(self) -> None:
        self._unsupported("STOP")

    def get_gain(self, key):
        """The gain as recorded at the playback position (``gain_set`` at start, then every
        confirmed ``gain`` event); nothing is sent.  Unsupported if the session holds none."""
        from protocol.types import Gain

        if self._gains is None:
            self._gains = _gain_timeline(self.session, self.transport)
        pos = self.transport.position_s
        value = None
        for t_dev, k, g in self._gains:
            if k == str(key) and (t_dev <= pos or value is None):
                value = g
        if value is None:
            self._unsupported("GAIN?")
        return Gain(*value)

    def set_gain(self, key, gain) -> None:
        self._unsupported("GAIN")

    def save_gains(self) -> None:
        self._unsupported("SAVE")

    def load_gains(self) -> None:
        self._unsupported("LOAD")

    def default_gains(self) -> None:
        self._unsupported("DEFAULTS")

    def set_telemetry_rate(self, hz: int) -> None:
        self._unsupported("TRATE")


def _gain_timeline(session: Session, transport: ReplayTransport) -> list[tuple[float, str, tuple]]:
    """Recorded gains in time order: the ``gain_set`` read at start, then each ``gain`` event."""
    out = []
    events = session.events()
    rx_t = session.t_s[transport._rx] if transport._rx.size else np.zeros(1)
    for ev in events:
        # device time of an event: that of the nearest received frame before it
        i = max(0, int(np.searchsorted(rx_t, ev["t_s"], side="right")) - 1)
        t_dev = float(transport.t_dev[i]) if transport.t_dev.size else 0.0
        if ev.get("type") == "gain_set":
            for k, g in (ev.get("gains") or {}).items():
                out.append((t_dev, k, (g["K"], g["Ti_s"], g["Td_s"])))
        elif ev.get("type") == "gain" and "key" in ev:
            out.append((t_dev, ev["key"], (ev["K"], ev["Ti_s"], ev["Td_s"])))
    return out


def open_replay_client(path: str | os.PathLike, speed: float | None = 1.0, *, paused: bool = False,
                       **_ignored) -> ReplayClient:
    """Open a recorded session as a client (``replay:FILE``).

    Raises
    ------
    ValueError
        Not a session file, a MAVLink session, or a speed outside 0.1..10.
    OSError
        The file cannot be read.
    """
    session = open_session(path)
    protocol = session.meta.get("protocol", "uart")
    if protocol not in ("uart", "?"):
        raise ValueError(f"{path}: replay of {protocol} sessions is not supported yet (UART only)")
    return ReplayClient(ReplayTransport(session, speed=speed, paused=paused))


# -- headless summary and re-analysis ---------------------------------------------------------
def summarise(path: str | os.PathLike) -> dict[str, Any]:
    """Counts of a session through the live frame decoder: a JSON-ready dict.

    Keys: ``path``, ``link``, ``protocol``, ``duration_s`` (device time), ``wall_duration_s``,
    ``frames`` (count per direction and TYPE, e.g. ``rx.T``), ``bad_frames`` (dropped by the
    decoder, by reason), ``gain_changes`` (gain events whose value differs from the one
    known before), ``tests`` (names of recorded tests), ``torn_tail_bytes``, ``clean_end``.
    """
    from protocol.uart.framing import FrameDecoder

    session = open_session(path)
    drops: dict[str, int] = {}

    def on_drop(reason: str, _raw: bytes) -> None:
        drops[reason] = drops.get(reason, 0) + 1

    counts: dict[str, int] = {}
    decoders = {0: FrameDecoder(on_drop=on_drop), 1: FrameDecoder()}
    for _t, kind, payload in session.frames():
        for frame in decoders[kind].feed(payload):
            key = f"{'rx' if kind == 0 else 'tx'}.{frame.type}"
            counts[key] = counts.get(key, 0) + 1
    gains: dict[str, tuple] = {}
    changes = 0
    tests = []
    for ev in session.events():
        if ev.get("type") == "gain_set":
            for k, g in (ev.get("gains") or {}).items():
                gains[k] = (g["K"], g["Ti_s"], g["Td_s"])
        elif ev.get("type") == "gain":
            value = (ev.get("K"), ev.get("Ti_s"), ev.get("Td_s"))
            if ev.get("key") in gains and gains[ev["key"]] != value:
                changes += 1
            gains[ev.get("key")] = value
        elif ev.get("type") == "test_end":
            tests.append(ev.get("name"))
    telem = decode_telemetry(session)
    duration = float(telem.columns["t_s"][-1]) if len(telem) else 0.0
    return {
        "path": str(path),
        "link": session.meta.get("link"),
        "protocol": session.meta.get("protocol"),
        "app_version": session.meta.get("app_version"),
        "duration_s": duration,
        "wall_duration_s": session.duration_s,
        "frames": dict(sorted(counts.items())),
        "bad_frames": sum(drops.values()),
        "bad_frame_reasons": drops,
        "gain_changes": changes,
        "tests": tests,
        "torn_tail_bytes": session.torn_tail_bytes,
        "corrupt_chunks": session.bad_chunks,
        "clean_end": session.end_clean,
        "warnings": session.warnings,
    }


def analyse_session(path: str | os.PathLike, *, timeout_s: float = 120.0):
    """Replay a session through the live decoder and re-measure every recorded test.

    Returns
    -------
    list of (dict, TestResult)
        The live metrics stored in the session (``test_end`` mark, JSON form) and the
        result measured again from the replay; equal when the replay is faithful.
    """
    from app.core.experiments import _Collector, analyse_series_with_marks

    client = open_replay_client(path, speed=None, paused=True)
    collector = _Collector()
    try:
        client.add_listener(collector)  # before any byte is decoded
        client.play()
        if not client.transport.wait_drained(timeout_s):
            raise TimeoutError(f"{path}: replay did not finish within {timeout_s:g} s")
    finally:
        client.close()
    return analyse_series_with_marks(collector.series(), client.session.events())
