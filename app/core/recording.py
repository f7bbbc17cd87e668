"""Session recording: every raw frame in both directions, plus metadata, crash-safe.

:class:`SessionRecorder` appends ``.kdlog`` chunks (layout and reader in
:mod:`app.core.kdlog`); :func:`start_recording` attaches one to a client.

Why chunks: the recorder buffers records and writes one chunk when ``flush_interval_s``
(0.25 s; always within 0.5 s) has passed or ``max_chunk_records`` (128) are pending,
whichever comes first.  So a SIGKILL loses at most that much, a torn last chunk is
detected by its length or CRC and reported, never fatal, and a damaged chunk costs at
most 128 records (0.64 s of 100 Hz ``$T``/``$R`` telemetry) even when a lock-step
simulation runs many device seconds per wall second.

The reader and decoder names (:func:`open_session`, :class:`Session`,
:func:`decode_telemetry`, :data:`COLUMNS` ...) are importable from here too: this module
is the one import point for session files.
"""

from __future__ import annotations

import functools
import logging
import os
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.core.kdlog import (
    CHUNK_HEADER,
    CHUNK_MAGIC,
    FORMAT_VERSION,
    KIND_EVENT,
    KIND_META,
    KIND_NAMES,
    KIND_RX,
    KIND_TX,
    MAGIC,
    RECORD_DTYPE,
    SESSION_SUFFIX,
    TLOG_SUFFIX,
    Session,
    SessionFormatError,
    chunk_bytes,
    encode_json,
    json_record,
    open_session,
)
from app.core.session_telemetry import (
    COLUMNS,
    PROTOCOLS,
    R_COLUMNS,
    STATUS_COLUMNS,
    T_COLUMNS,
    Gap,
    Telemetry,
    decode_telemetry,
    session_protocol,
)
from protocol.uart.decode import unwrap_ticks

log = logging.getLogger(__name__)

#: events of the client (besides ``raw``) that go into the file as event records
RECORDED_EVENTS = ("gain", "bad_frame", "link_lost", "control")
#: records per chunk at most (besides the time limit)
MAX_CHUNK_RECORDS = 128

__all__ = [
    "CHUNK_HEADER", "CHUNK_MAGIC", "COLUMNS", "FORMAT_VERSION", "KIND_EVENT", "KIND_META", "KIND_NAMES", "KIND_RX",
    "KIND_TX", "MAGIC", "MAX_CHUNK_RECORDS", "PROTOCOLS", "RECORDED_EVENTS", "RECORD_DTYPE", "R_COLUMNS",
    "SESSION_SUFFIX", "STATUS_COLUMNS", "TLOG_SUFFIX", "T_COLUMNS",
    "Gap", "Session", "SessionFormatError", "SessionRecorder", "Telemetry",
    "chunk_bytes", "decode_telemetry", "default_log_dir", "encode_json", "json_record", "new_session_path",
    "open_session", "session_protocol", "start_recording", "unwrap_ticks",
]


def default_log_dir() -> Path:
    """``$KARDAN_DATA_DIR/sessions`` if set, else the platform's user data dir ``kardan/sessions``."""
    env = os.environ.get("KARDAN_DATA_DIR")
    if env:
        return Path(env) / "sessions"
    import platformdirs

    return Path(platformdirs.user_data_dir("kardan")) / "sessions"


def _slug(text: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "-" for c in text)
    return keep.strip("-")[:40] or "link"


def new_session_path(log_dir: str | os.PathLike | None, link: str) -> Path:
    """A fresh file name ``YYYYmmddTHHMMSS_ffffffZ-<link>.kdlog`` in ``log_dir`` (created)."""
    folder = Path(log_dir) if log_dir is not None else default_log_dir()
    folder.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S_%fZ")
    path = folder / f"{stamp}-{_slug(link)}{SESSION_SUFFIX}"
    n = 1
    while path.exists():  # two sessions in the same microsecond (tests)
        path = folder / f"{stamp}-{_slug(link)}-{n}{SESSION_SUFFIX}"
        n += 1
    return path


class SessionRecorder:
    """Append-only writer of one session file.  Thread-safe; never raises from the listener.

    Parameters
    ----------
    path
        File to create (must not exist).
    meta
        Metadata written as the first record (``link``, ``app_version`` ... are added by
        :func:`start_recording`).
    flush_interval_s
        Longest time a record stays in memory before it is written (<= 0.5 s).
    max_chunk_records
        Most records in one chunk: a chunk is written as soon as this many are pending, so
        a damaged chunk costs little data however fast the link runs.

    Attributes
    ----------
    path : pathlib.Path
    records_written : int
    tlog : protocol.mavlink.codec.TlogWriter or None
        With ``tlog_path``: every raw frame is also written there as a MAVLink ``.tlog``
        (what ``mavlogdump.py`` and MAVExplorer read), flushed with each chunk and closed
        with the recorder.
    """

    def __init__(self, path: str | os.PathLike, *, meta: dict | None = None, flush_interval_s: float = 0.25,
                 tlog_path: str | os.PathLike | None = None, max_chunk_records: int = MAX_CHUNK_RECORDS):
        if not 0 < flush_interval_s <= 0.5:
            raise ValueError("flush_interval_s must be in (0, 0.5]")
        if max_chunk_records < 1:
            raise ValueError("max_chunk_records must be at least 1")
        self.max_chunk_records = int(max_chunk_records)
        self.path = Path(path)
        self.tlog_path = Path(tlog_path) if tlog_path is not None else None
        self.flush_interval_s = float(flush_interval_s)
        self.records_written = 0
        self._lock = threading.Lock()
        self._pending: list[tuple[float, int, bytes]] = []
        self._file = open(self.path, "xb")  # noqa: SIM115 - kept open for the session
        self._file.write(MAGIC)
        try:
            self.tlog = _tlog_writer_class()(self.tlog_path) if self.tlog_path is not None else None
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()
        self._closed = False
        self._client = None
        self.error: str | None = None
        head = {"type": "session", "format_version": FORMAT_VERSION, "created_utc": _utc_now()}
        head.update(meta or {})
        self._append(time.monotonic(), KIND_META, encode_json(head))
        self.flush()
        # A timer so a quiet link still gets its last frames to disk within the interval.
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flush_loop, name="kardan-recorder", daemon=True)
        self._thread.start()

    # -- writing ---------------------------------------------------------------------------
    def _append(self, t_s: float, kind: int, payload: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            self._pending.append((t_s, kind, payload))
            due = (len(self._pending) >= self.max_chunk_records
                   or time.monotonic() - self._last_flush >= self.flush_interval_s)
        if due:
            self.flush()

    def write_frame(self, direction: str, data: bytes, t_mono_s: float | None = None) -> None:
        """One raw frame; ``direction`` ``"rx"`` (device to host) or ``"tx"``."""
        kind = KIND_RX if direction == "rx" else KIND_TX
        self._append(time.monotonic() if t_mono_s is None else float(t_mono_s), kind, bytes(data))

    def write_event(self, type_: str, t_mono_s: float | None = None, **fields: Any) -> None:
        """One JSON event ``{"type": type_, **fields}`` (gain change, test mark, note)."""
        payload = encode_json({"type": type_, **fields})
        self._append(time.monotonic() if t_mono_s is None else float(t_mono_s), KIND_EVENT, payload)

    def listener(self, event: str, payload: Any) -> None:
        """Client listener: raw frames and the low-rate events in :data:`RECORDED_EVENTS`."""
        try:
            if event == "raw":
                direction, data, t_mono_s = payload
                if self.tlog is not None:
                    # before the record: the flush that writes the record flushes this too
                    self.tlog(event, payload)
                self.write_frame(direction, data, t_mono_s)
            elif event == "gain":
                key, gain = payload
                self.write_event("gain", key=str(key), K=gain.K, Ti_s=gain.Ti_s, Td_s=gain.Td_s)
            elif event in RECORDED_EVENTS:
                self.write_event(event, detail=str(payload))
        except Exception as exc:  # the recorder must never break the reader thread
            self.error = f"{type(exc).__name__}: {exc}"
            log.exception("recording %s failed", event)

    def flush(self) -> None:
        """Write everything pending as one chunk now (and flush the ``.tlog``)."""
        with self._lock:
            records, self._pending = self._pending, []
            self._last_flush = time.monotonic()
            if not records or self._closed and self._file.closed:
                return
            # One write call per chunk: a kill between calls tears at most this chunk.
            self._file.write(chunk_bytes(records))
            self._file.flush()
            self.records_written += len(records)
        if self.tlog is not None:
            # each frame went to the tlog before its record was queued: all of these are in
            self.tlog.flush()

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s / 2):
            try:
                with self._lock:
                    due = bool(self._pending) and time.monotonic() - self._last_flush >= self.flush_interval_s
                if due:
                    self.flush()
            except Exception:  # disk full and the like: keep the app alive, say why
                log.exception("session flush failed")

    # -- lifecycle -------------------------------------------------------------------------
    def attach(self, client) -> None:
        """Subscribe to ``client``'s events."""
        self._client = client
        client.add_listener(self.listener)

    def close(self) -> None:
        """Write an ``end`` event, flush and close; idempotent."""
        if self._closed:
            return
        if self._client is not None:
            self._client.remove_listener(self.listener)
        self.write_event("end")
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.flush()
        with self._lock:
            self._closed = True
            self._file.close()
        if self.tlog is not None:
            self.tlog.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@functools.cache
def _tlog_writer_class() -> type:
    """:class:`protocol.mavlink.codec.TlogWriter` plus ``flush()`` (pymavlink imported on first use)."""
    from protocol.mavlink.codec import TlogWriter

    class FlushedTlogWriter(TlogWriter):
        def flush(self) -> None:
            """Hand the buffered frames to the OS (the recorder calls it with every chunk)."""
            with self._lock:
                if not self._f.closed:
                    self._f.flush()

    return FlushedTlogWriter


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def start_recording(
    client,
    *,
    link: str,
    log_dir: str | os.PathLike | None = None,
    meta: dict | None = None,
    read_gains: bool = True,
) -> SessionRecorder:
    """Start recording ``client`` into a new file in ``log_dir`` (default :func:`default_log_dir`).

    Parameters
    ----------
    client
        A :class:`protocol.client.GimbalClient`; the recorder subscribes to its events.
    link
        The link string (``sim``, ``uart:/dev/ttyUSB0`` ...), stored and used in the name.
    meta
        Extra metadata, e.g. ``{"param_file": "..."}``.
    read_gains
        Ping the device (``device`` event) and read the 12 gain sets into the ``gain_set``
        event (the gains at start).  A failure is recorded, not raised.

    Returns
    -------
    SessionRecorder
        ``.path`` is the file; call ``.close()`` at the end of the session.  A MAVLink
        client (``protocol_name == "mavlink"``) is also written to ``.tlog_path``, the
        same name with ``.tlog``.
    """
    from app import __version__

    protocol = getattr(client, "protocol_name", "?")
    head = {"link": link, "app_version": __version__, "protocol": protocol}
    path = new_session_path(log_dir, link)
    tlog_path = None
    if protocol == "mavlink":  # also a classic .tlog beside it, for pymavlink's own tools
        tlog_path = path.with_suffix(TLOG_SUFFIX)
        head["tlog"] = tlog_path.name
    head.update(meta or {})
    rec = SessionRecorder(path, meta=head, tlog_path=tlog_path)
    rec.attach(client)
    if read_gains:
        try:
            info = client.ping()  # the recorded PONG tells a replay what device this was
            rec.write_event("device", protocol_version=info.protocol_version, firmware_id=info.firmware_id)
            gains = client.get_all_gains()
            rec.write_event(
                "gain_set",
                gains={str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in gains.items()},
            )
        except Exception as exc:  # e.g. a MAVLink device without gain parameters
            rec.write_event("gain_set", error=f"{type(exc).__name__}: {exc}")
    rec.flush()
    return rec
