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

A MAVLink session replays the same way through the live MAVLink client instead:
:class:`protocol.mavlink.client.MavlinkClient` reads the recorded frames from the same
paced transport (through :class:`MavlinkReplayPort`) and decodes them with the same
``MavParser`` and message handlers as on a live link, locked onto the recorded gimbal's
ids, with its heartbeat watchdog off (a paused replay is not a lost link).  What it
sends (its own heartbeat) goes nowhere and is not passed on as ``raw``.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.core.recording import KIND_RX, Session, decode_telemetry, open_session, session_protocol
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
        self.protocol = session_protocol(session)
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


class MavlinkReplayPort:
    """A :class:`ReplayTransport` as the byte transport a ``MavlinkClient`` reads
    (``read(timeout_s)``).  Writes are dropped: a recording takes no commands, and the
    only thing the client sends by itself is its heartbeat."""

    def __init__(self, transport: ReplayTransport) -> None:
        self.transport = transport

    def read(self, timeout_s: float = 0.1) -> bytes:
        return self.transport.read(4096, timeout_s)

    def write(self, data: bytes) -> None:
        pass

    def close(self) -> None:
        self.transport.close()


def recorded_mavlink_ids(session: Session) -> tuple[int | None, int | None]:
    """(system id, component id) of the gimbal in a MAVLink session: the source of its first
    received frame (the client records only its gimbal's frames); (None, None) if none."""
    from protocol.mavlink.codec import MavParser

    parser = MavParser()
    for _t, _kind, payload in session.frames((KIND_RX,)):
        for msg in parser.feed(payload):
            return msg.get_srcSystem(), msg.get_srcComponent()
    return None, None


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
        self._closed = False
        if transport.protocol == "mavlink":
            from protocol.mavlink.client import MavlinkClient

            system_id, component_id = recorded_mavlink_ids(self.session)
            self._inner = MavlinkClient(MavlinkReplayPort(transport), target_system=system_id,
                                        target_component=component_id, heartbeat_timeout_s=math.inf)
            self._inner.add_listener(self._from_mavlink)
        else:
            self._inner = UartClient(transport, name="replay")
            self._inner.add_listener(self._emit)

    def _from_mavlink(self, event: str, payload: Any) -> None:
        if event == "raw" and payload[0] == "tx":
            return  # the replaying client's own heartbeat, not part of the recording
        self._emit(event, payload)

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
        if self.transport.protocol == "mavlink":
            return {"rx_bytes": self.transport.bytes_delivered}
        return self._inner.stats()

    # -- GimbalClient ------------------------------------------------------------------------
    def capabilities(self) -> dict[str, str | None]:
        return dict.fromkeys(CAPABILITIES, "replay: a recording cannot take commands")

    def close(self) -> None:
        self._closed = True
        self._inner.close()

    @property
    def connected(self) -> bool:
        if self.transport.protocol == "mavlink":  # no heartbeat before the first one replayed
            return not self._closed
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
        ``"replay"``.  A MAVLink session answers from its recorded ``device`` event
        (what discovery found) and the gimbal's ids.
        """
        from protocol.types import DeviceInfo

        if self.transport.protocol == "mavlink":
            ids = recorded_mavlink_ids(self.session)
            for ev in self.session.events():
                if ev.get("type") == "device":
                    return DeviceInfo(int(ev.get("protocol_version", 2)), str(ev.get("firmware_id")), *ids)
            return DeviceInfo(2, "replay", *ids)
        from protocol.errors import ProtocolError
        from protocol.uart.framing import FrameDecoder
        from protocol.uart.messages import Pong, decode_reply

        decoder = FrameDecoder()  # the live grammar, not a parser of its own
        for _t, _kind, payload in self.session.frames((KIND_RX,)):
            if payload.startswith(b"$PONG,"):
                for frame in decoder.feed(payload):
                    try:
                        reply = decode_reply(frame)
                    except ProtocolError:
                        continue
                    if isinstance(reply, Pong):
                        return DeviceInfo(reply.protocol_version, reply.firmware_id)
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
        out += [(t_dev, k, g) for k, g in recorded_gains(ev)]
    return out


def _gain_value(g: Any) -> tuple[float, float, float] | None:
    try:
        value = (float(g["K"]), float(g["Ti_s"]), float(g["Td_s"]))
    except (TypeError, KeyError, ValueError):
        return None
    return value


def recorded_gains(ev: dict) -> list[tuple[str, tuple[float, float, float]]]:
    """``(key, (K, Ti_s, Td_s))`` of a ``gain_set`` or ``gain`` event; malformed entries are
    left out (a damaged file)."""
    if ev.get("type") == "gain_set" and isinstance(ev.get("gains"), dict):
        pairs = list(ev["gains"].items())
    elif ev.get("type") == "gain" and isinstance(ev.get("key"), str):
        pairs = [(ev["key"], ev)]
    else:
        return []
    out = []
    for k, g in pairs:
        value = _gain_value(g)
        if value is not None:
            out.append((str(k), value))
    return out


def open_replay_client(path: str | os.PathLike, speed: float | None = 1.0, *, paused: bool = False,
                       **_ignored) -> ReplayClient:
    """Open a recorded session as a client (``replay:FILE``).

    Raises
    ------
    ValueError
        Not a session file, a session of neither UART nor MAVLink, or a speed outside 0.1..10.
    OSError
        The file cannot be read.
    """
    return ReplayClient(ReplayTransport(open_session(path), speed=speed, paused=paused))


# -- headless summary and re-analysis ---------------------------------------------------------
def summarise(path: str | os.PathLike) -> dict[str, Any]:
    """Counts of a session through the live frame decoder: a JSON-ready dict.

    Keys: ``path``, ``link``, ``protocol``, ``duration_s`` (device time from the first
    sample to the last), ``wall_duration_s``, ``samples`` (telemetry samples recovered),
    ``samples_lost`` and ``gaps`` (where samples are missing: ``t_s``, ``duration_s``,
    ``samples_lost`` each; see :meth:`app.core.recording.Telemetry.gaps`), ``recovered_s``
    (``duration_s`` less the gaps), ``frames`` (count per direction and TYPE, e.g. ``rx.T``),
    ``bad_frames`` (dropped by the decoder, by reason), ``gain_changes`` (gain events whose
    value differs from the one known before), ``tests`` (names of recorded tests),
    ``torn_tail_bytes``, ``corrupt_chunks``, ``corrupt_bytes``, ``clean_end``, ``warnings``.
    A MAVLink session counts its frames by message type (``rx.HEARTBEAT``, ``tx.COMMAND_LONG``;
    Kardan's arrays as ``rx.KDN_TLM`` and ``rx.KDN_STS``), decoded by the MAVLink codec.
    """
    session = open_session(path)
    session_protocol(session)  # refuses other protocols by name
    telem = decode_telemetry(session)
    counts, drops = (_mavlink_counts if telem.protocol == "mavlink" else _uart_counts)(session, telem)
    gains: dict[str, tuple] = {}
    changes = 0
    tests = []
    for ev in session.events():
        for k, value in recorded_gains(ev):
            if ev["type"] == "gain" and k in gains and gains[k] != value:
                changes += 1
            gains[k] = value
        if ev.get("type") == "test_end":
            tests.append(ev.get("name"))
    duration = float(telem.columns["t_s"][-1]) if len(telem) else 0.0
    gaps = telem.gaps()
    return {
        "path": str(path),
        "link": session.meta.get("link"),
        "protocol": session.meta.get("protocol"),
        "app_version": session.meta.get("app_version"),
        "duration_s": duration,
        "wall_duration_s": session.duration_s,
        "samples": len(telem),
        "samples_lost": sum(g.samples_lost for g in gaps),
        "recovered_s": duration - sum(g.duration_s for g in gaps),
        "gaps": [g.as_json() for g in gaps],
        "frames": dict(sorted(counts.items())),
        "bad_frames": sum(drops.values()),
        "bad_frame_reasons": drops,
        "gain_changes": changes,
        "tests": tests,
        "torn_tail_bytes": session.torn_tail_bytes,
        "corrupt_chunks": session.bad_chunks,
        "corrupt_bytes": session.bad_bytes,
        "clean_end": session.end_clean,
        "warnings": session.warnings,
    }


def _uart_counts(session: Session, _telem) -> tuple[dict[str, int], dict[str, int]]:
    """Frames per direction and type, and drops by reason, through the live ``FrameDecoder``."""
    from protocol.uart.framing import FrameDecoder

    drops: dict[str, int] = {}

    def on_drop(reason: str, _raw: bytes) -> None:
        drops[reason] = drops.get(reason, 0) + 1

    counts: dict[str, int] = {}
    decoders = {0: FrameDecoder(on_drop=on_drop), 1: FrameDecoder()}
    for _t, kind, payload in session.frames():
        for frame in decoders[kind].feed(payload):
            key = f"{'rx' if kind == 0 else 'tx'}.{frame.type}"
            counts[key] = counts.get(key, 0) + 1
    return counts, drops


def _mavlink_counts(_session: Session, telem) -> tuple[dict[str, int], dict[str, int]]:
    """Frames per direction and message type from the MAVLink decode (``telem.events`` holds
    pymavlink's ``TYPE {...}`` text of every frame that is not ``KDN_TLM``/``KDN_STS``)."""
    counts = {"rx.KDN_TLM": len(telem), "rx.KDN_STS": int(telem.status["tick"].size)}
    for ev in telem.events:
        if ev.get("type") in ("rx", "tx"):
            key = f"{ev['type']}.{ev['frame'].split(' ', 1)[0]}"
            counts[key] = counts.get(key, 0) + 1
    drops = {"bad CRC, unknown id or bad length": telem.bad_frames} if telem.bad_frames else {}
    return {k: v for k, v in counts.items() if v}, drops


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
