"""Session recording: every raw frame in both directions, plus metadata, crash-safe.

File format (``docs/log-format.md`` has the full description)::

    file   := MAGIC chunk*
    MAGIC  := b"KDLOG\\x00\\x01\\n"                    8 bytes, format version 1
    chunk  := header table data
    header := b"KDCK" n_records:u32 body_bytes:u32 crc32:u32      16 bytes, little endian
    table  := n_records x (t_s:f8 kind:u1 flags:u1 reserved:u2 length:u4)   16 bytes each
    data   := the records' payloads back to back (sum of lengths)

``body_bytes`` counts table + data and ``crc32`` covers them.  ``kind`` is 0 rx frame,
1 tx frame, 2 metadata JSON, 3 event JSON.  ``t_s`` is the ``time.monotonic()`` second the
frame was seen (the client's ``raw`` event), metadata and events are UTF-8 JSON objects.

Why chunks: the recorder buffers records and writes one chunk at least every
``flush_interval_s`` (0.25 s; always within 0.5 s), so a SIGKILL loses at most that
much, and a torn last chunk is detected by its length or CRC and reported, never fatal.
A reader walks a few thousand chunk headers per hour and turns each table into numpy
arrays in one call, so a 1 h session at 100 Hz (720 k frames) opens and indexes in tens
of milliseconds; telemetry is decoded for all frames at once (:func:`decode_telemetry`).
"""

from __future__ import annotations

import functools
import io
import json
import logging
import os
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MAGIC = b"KDLOG\x00\x01\n"
CHUNK_MAGIC = b"KDCK"
CHUNK_HEADER = struct.Struct("<4sIII")
RECORD_DTYPE = np.dtype([("t_s", "<f8"), ("kind", "u1"), ("flags", "u1"), ("reserved", "<u2"), ("length", "<u4")])
KIND_RX, KIND_TX, KIND_META, KIND_EVENT = 0, 1, 2, 3
KIND_NAMES = {KIND_RX: "rx", KIND_TX: "tx", KIND_META: "meta", KIND_EVENT: "event"}
SESSION_SUFFIX = ".kdlog"
TLOG_SUFFIX = ".tlog"
FORMAT_VERSION = 1

#: events of the client (besides ``raw``) that go into the file as event records
RECORDED_EVENTS = ("gain", "bad_frame", "link_lost", "control")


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


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _encode_json(obj: dict) -> bytes:
    return json.dumps(obj, default=_json_default, separators=(",", ":")).encode("utf-8")


def chunk_bytes(records: list[tuple[float, int, bytes]]) -> bytes:
    """One chunk (header, table, data) holding ``(t_s, kind, payload)`` records."""
    table = np.zeros(len(records), RECORD_DTYPE)
    table["t_s"] = [r[0] for r in records]
    table["kind"] = [r[1] for r in records]
    table["length"] = [len(r[2]) for r in records]
    body = table.tobytes() + b"".join(r[2] for r in records)
    return CHUNK_HEADER.pack(CHUNK_MAGIC, len(records), len(body), zlib.crc32(body)) + body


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
                 tlog_path: str | os.PathLike | None = None):
        if not 0 < flush_interval_s <= 0.5:
            raise ValueError("flush_interval_s must be in (0, 0.5]")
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
        self._append(time.monotonic(), KIND_META, _encode_json(head))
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
            due = time.monotonic() - self._last_flush >= self.flush_interval_s
        if due:
            self.flush()

    def write_frame(self, direction: str, data: bytes, t_mono_s: float | None = None) -> None:
        """One raw frame; ``direction`` ``"rx"`` (device to host) or ``"tx"``."""
        kind = KIND_RX if direction == "rx" else KIND_TX
        self._append(time.monotonic() if t_mono_s is None else float(t_mono_s), kind, bytes(data))

    def write_event(self, type_: str, t_mono_s: float | None = None, **fields: Any) -> None:
        """One JSON event ``{"type": type_, **fields}`` (gain change, test mark, note)."""
        payload = _encode_json({"type": type_, **fields})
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


# -- reading -------------------------------------------------------------------------------
class SessionFormatError(ValueError):
    """The file is not a Kardan session (bad magic, unknown version)."""


@dataclass
class Session:
    """An opened session file: record index as numpy arrays over one in-memory buffer.

    Attributes
    ----------
    path : pathlib.Path
    buf : numpy.ndarray
        The whole file as uint8.
    t_s, kind, length, offset : numpy.ndarray
        One entry per record: monotonic time, kind (0 rx, 1 tx, 2 meta, 3 event), payload
        length, payload offset into ``buf``.
    meta : dict
        The first metadata record.
    torn_tail_bytes : int
        Bytes at the end that do not form a complete chunk (a crash mid-write); 0 if clean.
    bad_chunks : int
        Complete-looking chunks skipped for a bad CRC (resynchronised on the next magic).
    """

    path: Path
    buf: np.ndarray
    t_s: np.ndarray
    kind: np.ndarray
    length: np.ndarray
    offset: np.ndarray
    meta: dict
    torn_tail_bytes: int = 0
    bad_chunks: int = 0
    warnings: list[str] = field(default_factory=list)
    _xor_prefix: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def raw(self) -> bytes:
        """The file's bytes (``buf`` is a zero-copy view of them)."""
        return self.buf.base if isinstance(self.buf.base, bytes) else self.buf.tobytes()

    def xor_prefix(self) -> np.ndarray:
        """Running XOR of every byte of the file (cached): ``xor(b[i+1..j]) = p[j] ^ p[i]``."""
        if self._xor_prefix is None:
            self._xor_prefix = np.bitwise_xor.accumulate(self.buf)
        return self._xor_prefix

    def payload(self, i: int) -> bytes:
        o = int(self.offset[i])
        return self.buf[o : o + int(self.length[i])].tobytes()

    def frames(self, kinds: tuple[int, ...] = (KIND_RX, KIND_TX)) -> Iterator[tuple[float, int, bytes]]:
        """``(t_s, kind, payload)`` of the chosen kinds, in file order."""
        sel = np.nonzero(np.isin(self.kind, kinds))[0]
        raw = self.buf
        for i, o, n, t in zip(sel, self.offset[sel], self.length[sel], self.t_s[sel], strict=True):
            yield float(t), int(self.kind[i]), raw[o : o + n].tobytes()

    def events(self) -> list[dict]:
        """All metadata and event records as dicts, each with ``t_s`` added."""
        out = []
        for t, _kind, payload in self.frames((KIND_META, KIND_EVENT)):
            try:
                obj = json.loads(payload)
            except ValueError:
                obj = {"type": "unreadable", "bytes": len(payload)}
            obj["t_s"] = t
            out.append(obj)
        return out

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self) else 0.0

    @property
    def end_clean(self) -> bool:
        """True when the recorder closed the file (the last record is the ``end`` event)."""
        if not len(self) or self.kind[-1] != KIND_EVENT:
            return False
        return self.payload(len(self) - 1).startswith(b'{"type":"end"')


def open_session(path: str | os.PathLike) -> Session:
    """Open and index a session file.  A torn or corrupt tail is reported in the result.

    Raises
    ------
    SessionFormatError
        Not a Kardan session file.
    OSError
        The file cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    if data[: len(MAGIC)] != MAGIC:
        if data[:6] == MAGIC[:6]:
            raise SessionFormatError(f"{path}: session format version {data[6]} is not supported (1)")
        hint = ""
        if path.suffix == TLOG_SUFFIX:
            hint = f" (a MAVLink .tlog; its session is {path.with_suffix(SESSION_SUFFIX).name})"
        raise SessionFormatError(f"{path}: not a Kardan session file{hint}")
    buf = np.frombuffer(data, np.uint8)
    tables: list[tuple[int, int, int]] = []  # (body start, records, body bytes) of good chunks
    pos = len(MAGIC)
    end = len(data)
    torn = 0
    bad = 0
    warnings: list[str] = []
    hsize = CHUNK_HEADER.size
    while pos < end:
        if end - pos < hsize:
            torn = end - pos
            break
        magic, n, body_len, crc = CHUNK_HEADER.unpack_from(data, pos)
        if magic != CHUNK_MAGIC or n * RECORD_DTYPE.itemsize > body_len:
            nxt = data.find(CHUNK_MAGIC, pos + 1)
            if nxt < 0:
                torn = end - pos
                break
            bad += 1
            pos = nxt
            continue
        body_start = pos + hsize
        if body_start + body_len > end:
            torn = end - pos  # the crash hit this chunk's write
            break
        if zlib.crc32(memoryview(data)[body_start : body_start + body_len]) != crc:
            nxt = data.find(CHUNK_MAGIC, pos + 1)
            bad += 1
            if nxt < 0:
                torn = end - pos
                break
            pos = nxt
            continue
        tables.append((body_start, n, body_len))
        pos = body_start + body_len
    if torn:
        warnings.append(f"torn tail: {torn} bytes after the last complete chunk were ignored")
    if tables:
        # One join of the tables' bytes and one frombuffer: per-chunk structured arrays
        # and np.concatenate cost ~10 us a chunk in dtype promotion.
        isz = RECORD_DTYPE.itemsize
        mv = memoryview(data)
        allt = np.frombuffer(b"".join(mv[a : a + k * isz] for a, k, _ in tables), RECORD_DTYPE)
        counts = np.array([k for _, k, _ in tables], np.int64)
        body_lens = np.array([b for _, _, b in tables], np.int64)
        length = allt["length"].astype(np.int64)
        chunk_id = np.repeat(np.arange(counts.size), counts)
        sums = np.bincount(chunk_id, weights=length, minlength=counts.size).astype(np.int64)
        consistent = sums + counts * isz == body_lens
        if not consistent.all():  # a CRC-valid chunk whose table disagrees: a writer bug, skip it
            bad += int((~consistent).sum())
            keep = np.repeat(consistent, counts)
            tables = [t for t, ok in zip(tables, consistent.tolist(), strict=True) if ok]
            allt, length, counts = allt[keep], length[keep], counts[consistent]
        data_starts = [a + k * isz for a, k, _ in tables]
        # offset = chunk data start + running sum of the lengths before it in that chunk
        csum = np.cumsum(length) - length
        chunk_first = np.repeat(np.cumsum(counts) - counts, counts)
        chunk_base = np.repeat(np.array(data_starts, np.int64), counts)
        offset = chunk_base + csum - csum[chunk_first]
        t_s, kind = allt["t_s"].copy(), allt["kind"].copy()
    else:
        t_s = np.zeros(0)
        kind = np.zeros(0, np.uint8)
        length = offset = np.zeros(0, np.int64)
    if bad:
        warnings.append(f"{bad} corrupt chunk(s) skipped")
    session = Session(path, buf, t_s, kind, length, offset, {}, torn, bad, warnings)
    metas = np.nonzero(kind == KIND_META)[0]
    if metas.size:
        try:
            session.meta = json.loads(session.payload(int(metas[0])))
        except ValueError:
            warnings.append("unreadable metadata record")
    else:
        warnings.append("no metadata record")
    return session


# -- vectorised telemetry decoding ---------------------------------------------------------
_HEXVAL = np.full(256, -1, np.int16)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i
_FIELD_OK = np.zeros(256, bool)
_FIELD_OK[np.frombuffer(b"0123456789-,", np.uint8)] = True


def _frames_of_type(session: Session, type_: bytes) -> np.ndarray:
    """Indices of rx records whose payload starts ``$<type_>,``."""
    b = session.buf
    sel = session.kind == KIND_RX
    sel &= session.length >= len(type_) + 6
    idx = np.nonzero(sel)[0]
    off = session.offset[idx]
    ok = b[off] == ord("$")
    for k, ch in enumerate(type_ + b","):
        ok &= b[off + 1 + k] == ch
    return idx[ok]


def _int_frames(session: Session, idx: np.ndarray, type_: bytes, n_fields: int) -> tuple[np.ndarray, np.ndarray]:
    """Checksum-verify and parse integer-only frames; return (kept record indices, values[n, n_fields]).

    Frames with a bad checksum, bad characters or the wrong number of fields are
    dropped, as the live decoder would drop them.
    """
    b = session.buf
    off = session.offset[idx]
    ln = session.length[idx]
    last = off + ln - 1
    has_cr = b[last - 1] == ord("\r")
    star = last - 3 - has_cr.astype(np.int64)
    ok = (b[last] == ord("\n")) & (b[star] == ord("*"))
    hi, lo = _HEXVAL[b[star + 1]], _HEXVAL[b[star + 2]]
    ok &= (hi >= 0) & (lo >= 0) & (star > off + 2 + len(type_))
    idx, off, star, hi, lo = idx[ok], off[ok], star[ok], hi[ok], lo[ok]
    if idx.size == 0:
        return idx, np.zeros((0, n_fields), np.int64)
    # XOR of the body (after '$', before '*') from one running XOR over the whole file.
    prefix = session.xor_prefix()
    ok = (prefix[star - 1] ^ prefix[off]) == (hi * 16 + lo)
    idx, off, star = idx[ok], off[ok], star[ok]
    if idx.size == 0:
        return idx, np.zeros((0, n_fields), np.int64)
    data = session.raw
    skip = 2 + len(type_)  # '$', TYPE, ','
    lines = [data[o + skip : e] for o, e in zip(off.tolist(), star.tolist(), strict=True)]
    text = b"\n".join(lines) + b"\n"
    # Fast path: only digits, '-' and the right number of commas anywhere -> numpy's C reader.
    if not text.translate(None, b"0123456789-,\n") and text.count(b",") == (n_fields - 1) * len(lines):
        try:
            values = np.loadtxt(io.BytesIO(text), delimiter=",", dtype=np.int64, ndmin=2)
            if values.shape == (len(lines), n_fields):
                return idx, values
        except ValueError:
            pass
    # Slow path for a session with odd frames: line by line under the strict integer grammar.
    rows, keep = [], []
    for i, line in enumerate(lines):
        fields = line.split(b",")
        if len(fields) != n_fields:
            continue
        try:
            rows.append([_strict_int(f) for f in fields])
        except ValueError:
            continue
        keep.append(i)
    return idx[np.array(keep, np.int64)], np.array(rows, np.int64).reshape(-1, n_fields)


def _strict_int(text: bytes) -> int:
    if not text or not text.lstrip(b"-").isdigit() or text.count(b"-") > 1 or text[1:].count(b"-"):
        raise ValueError(text)
    return int(text)


TICK_S = 0.01  # one control-loop tick (100 Hz)
_AX = ("yaw", "roll", "pitch")
#: decoded telemetry columns, in ``$T`` then ``$R`` field order, units in the names
T_COLUMNS: tuple[str, ...] = tuple(
    f"{q}_{a}_{u}"
    for q, u in (("theta", "rad"), ("omega", "rad_s"), ("gyro", "rad_s"), ("att", "rad"), ("motor", "permille"))
    for a in _AX
)
R_COLUMNS: tuple[str, ...] = tuple(
    f"{q}_{a}_{u}" for q, u in (("theta_ref", "rad"), ("omega_ref", "rad_s")) for a in _AX
)
COLUMNS: tuple[str, ...] = ("t_s", "tick", "t_rx_s", *T_COLUMNS, *R_COLUMNS)
# Divisors, not LSB factors: n / 1e4 is the double nearest the decimal value, n * 1e-4 is not.
_T_DIV = np.array([1e4] * 12 + [1.0] * 3)
_R_DIV = np.full(6, 1e4)


def unwrap_ticks(raw: np.ndarray) -> np.ndarray:
    """Unwrap a u32 tick counter (each step taken as the nearest, +/-2**31), vectorised."""
    raw = np.asarray(raw, np.int64) & 0xFFFFFFFF
    if raw.size == 0:
        return raw
    d = np.diff(raw) & 0xFFFFFFFF
    d = np.where(d >= 0x80000000, d - 0x100000000, d)
    return np.concatenate([raw[:1], raw[0] + np.cumsum(d)])


@dataclass
class Telemetry:
    """Decoded telemetry of a session: one row per ``$T`` sample, ``$R`` joined by tick.

    ``columns`` maps each name of :data:`COLUMNS` to a float64 array (``tick`` int64).
    ``t_s`` is device time (tick x 10 ms) from the first sample; ``t_rx_s`` the host's
    monotonic receive time from the session start.  Missing ``$R`` rows are NaN.
    ``status`` holds the ``$S`` sentences, ``events`` the JSON records plus commands
    and replies (``{"type": "tx"|"rx", "frame": ...}``), each with ``t_s`` on the
    device timeline, and ``bad_frames`` counts telemetry frames dropped while decoding.
    A MAVLink session fills the same columns from ``KDN_TLM``, ``status`` from
    ``KDN_STS`` and the frames of ``events`` are pymavlink's text of every other message.
    """

    columns: dict[str, np.ndarray]
    status: dict[str, np.ndarray]
    events: list[dict]
    bad_frames: int
    #: "uart" (values exact multiples of the ``$T`` resolution) or "mavlink" (float32 on the wire)
    protocol: str = "uart"

    def __len__(self) -> int:
        return int(self.columns["t_s"].size)

    def to_device_time(self, t_mono_s: np.ndarray | float) -> np.ndarray:
        """Map host monotonic seconds to ``t_s`` by the telemetry's (receive time, tick) pairs."""
        rx = self.columns["t_rx_s"] + self._t0_mono
        if rx.size == 0:
            return np.asarray(t_mono_s, float) * 0.0
        return np.interp(t_mono_s, rx, self.columns["t_s"])

    _t0_mono: float = 0.0


PROTOCOLS = ("uart", "mavlink")


def session_protocol(session: Session, *, strict: bool = True) -> str:
    """``"uart"`` or ``"mavlink"``: the metadata's ``protocol``, or (metadata lost, written by
    a test double, ``strict=False``) told by the first received frame's first byte: a
    MAVLink start marker, else UART.

    Raises
    ------
    ValueError
        ``strict`` and the metadata names another protocol.
    """
    proto = session.meta.get("protocol")
    if proto in PROTOCOLS:
        return proto
    if strict and proto not in (None, "?"):
        raise ValueError(f"{session.path}: {proto} sessions are not supported (only {', '.join(PROTOCOLS)})")
    rx = np.nonzero((session.kind == KIND_RX) & (session.length > 0))[0]
    if rx.size and int(session.buf[session.offset[rx[0]]]) in (0xFD, 0xFE):
        return "mavlink"
    return "uart"


def decode_telemetry(session: Session) -> Telemetry:
    """Decode every ``$T``/``$R``/``$S`` frame of a UART session, vectorised; a MAVLink
    session goes through :func:`protocol.mavlink.decode.decode_frames` instead.

    Checksums and field counts are verified; frames that fail are counted in
    ``bad_frames`` and left out, as the live decoder drops them.

    A session whose metadata names neither is decoded as what its frames look like.
    """
    if session_protocol(session, strict=False) == "mavlink":
        return _decode_mavlink(session)
    t_idx = _frames_of_type(session, b"T")
    r_idx = _frames_of_type(session, b"R")
    t_keep, t_vals = _int_frames(session, t_idx, b"T", 16)
    r_keep, r_vals = _int_frames(session, r_idx, b"R", 7)
    bad = (t_idx.size - t_keep.size) + (r_idx.size - r_keep.size)
    t0_mono = float(session.t_s[0]) if len(session) else 0.0
    tick = unwrap_ticks(t_vals[:, 0])
    cols: dict[str, np.ndarray] = {}
    tick0 = int(tick[0]) if tick.size else 0
    cols["t_s"] = (tick - tick0) / 100.0
    cols["tick"] = tick
    cols["t_rx_s"] = session.t_s[t_keep] - t0_mono
    tv = t_vals[:, 1:] / _T_DIV
    for j, name in enumerate(T_COLUMNS):
        cols[name] = tv[:, j]
    # $R rows join $T rows of the same tick (unwrapped next to the $T ticks).
    rv = np.full((tick.size, 6), np.nan)
    if r_keep.size and tick.size:
        r_tick_raw = r_vals[:, 0] & 0xFFFFFFFF
        # Unwrap each $R tick to the nearest $T tick before it in the file.
        pos = np.searchsorted(t_keep, r_keep, side="right") - 1
        near = tick[np.clip(pos, 0, tick.size - 1)]
        delta = (r_tick_raw - near) & 0xFFFFFFFF
        r_tick = near + np.where(delta >= 0x80000000, delta - 0x100000000, delta)
        order = np.argsort(tick, kind="stable")
        at = np.searchsorted(tick[order], r_tick)
        at_c = np.clip(at, 0, tick.size - 1)
        hit = tick[order][at_c] == r_tick
        rv[order[at_c[hit]]] = r_vals[hit, 1:] / _R_DIV
    for j, name in enumerate(R_COLUMNS):
        cols[name] = rv[:, j]
    telem = Telemetry(cols, {}, [], bad)
    telem._t0_mono = t0_mono
    telem.status = _decode_status(session, telem)
    telem.events = _collect_events(session, telem)
    return telem


STATUS_COLUMNS = ("t_s", "tick", "mode", "motors", "vbat_v", "rx_bad", "tx_drop")


def _decode_mavlink(session: Session) -> Telemetry:
    """The MAVLink twin of the UART path: ``KDN_TLM`` -> columns, ``KDN_STS`` -> status."""
    from protocol.mavlink.decode import decode_frames

    dec = decode_frames((t, KIND_NAMES[kind], payload) for t, kind, payload in session.frames())
    t0_mono = float(session.t_s[0]) if len(session) else 0.0
    tick = dec.tick
    status_tick = np.array([r[1] for r in dec.status], np.int64)
    tick0 = int(tick[0]) if tick.size else int(status_tick[0]) if status_tick.size else 0
    cols: dict[str, np.ndarray] = {"t_s": (tick - tick0) / 100.0, "tick": tick, "t_rx_s": dec.t_rx_s - t0_mono}
    for j, name in enumerate((*T_COLUMNS, *R_COLUMNS)):
        cols[name] = dec.values[:, j]
    telem = Telemetry(cols, {}, [], dec.bad_frames, protocol="mavlink")
    telem._t0_mono = t0_mono
    if dec.status:
        # device time straight from each status frame's own tick (time_usec)
        telem.status = {"t_s": (status_tick - tick0) / 100.0, "tick": status_tick}
        for k, name in enumerate(STATUS_COLUMNS[2:], start=2):
            telem.status[name] = np.array([int(r[k]) if name == "motors" else r[k] for r in dec.status])
    else:
        telem.status = {n: np.zeros(0) for n in STATUS_COLUMNS}
    # JSON records and every other frame, merged in time order (both lists are in file order)
    timed = [(t, 0, {"type": KIND_NAMES[kind], "payload": payload})
             for t, kind, payload in session.frames((KIND_META, KIND_EVENT))]
    timed += [(t, 1, {"type": direction, "frame": text}) for t, direction, text in dec.messages]
    timed.sort(key=lambda item: item[0])
    times = telem.to_device_time(np.array([t for t, _, _ in timed])) if timed else np.zeros(0)
    for (t, is_frame, obj), t_dev in zip(timed, times.tolist(), strict=True):
        if not is_frame:
            obj = _json_record(obj["payload"])
        obj["t_s"] = float(t_dev)
        obj["t_mono_s"] = float(t - t0_mono)
        telem.events.append(obj)
    return telem


def _json_record(payload: bytes) -> dict:
    try:
        return json.loads(payload)
    except ValueError:
        return {"type": "unreadable"}


def _decode_status(session: Session, telem: Telemetry) -> dict[str, np.ndarray]:
    from protocol.uart.codec import checksum

    rows = []
    for i in _frames_of_type(session, b"S").tolist():
        raw = session.payload(i).rstrip(b"\r\n")
        body, _, hh = raw[1:].rpartition(b"*")
        try:
            if checksum(body) != int(hh, 16):
                continue
            f = body.split(b",")
            if len(f) != 7:
                continue
            rows.append((float(session.t_s[i]), int(f[1]), f[2].decode(), int(f[3]), int(f[4]) * 1e-3,
                         int(f[5]), int(f[6])))
        except ValueError:
            continue
    names = ("t_mono_s", *STATUS_COLUMNS[1:])
    out = {n: np.array([r[k] for r in rows]) for k, n in enumerate(names)}
    if rows:
        out["t_s"] = telem.to_device_time(out.pop("t_mono_s"))
    else:
        out = {n: np.zeros(0) for n in STATUS_COLUMNS}
    return out


def _collect_events(session: Session, telem: Telemetry) -> list[dict]:
    """JSON records, commands sent and non-telemetry replies, in file order."""
    sel = np.nonzero(
        (session.kind == KIND_META) | (session.kind == KIND_EVENT) | (session.kind == KIND_TX)
    )[0]
    rx = np.nonzero(session.kind == KIND_RX)[0]
    if rx.size:
        off = session.offset[rx]
        b = session.buf
        # replies: rx frames other than $T, / $R, / $S, (two-letter check is enough)
        telem_like = (b[off + 2] == ord(",")) & np.isin(b[off + 1], np.frombuffer(b"TRS", np.uint8))
        sel = np.union1d(sel, rx[~telem_like])
    out: list[dict] = []
    times = telem.to_device_time(session.t_s[sel]) if sel.size else np.zeros(0)
    for i, t_dev in zip(sel.tolist(), times.tolist(), strict=True):
        kind = int(session.kind[i])
        payload = session.payload(i)
        if kind in (KIND_META, KIND_EVENT):
            obj = _json_record(payload)
        else:
            obj = {"type": KIND_NAMES[kind], "frame": payload.decode("ascii", "replace").rstrip("\r\n")}
        obj["t_s"] = float(t_dev)
        obj["t_mono_s"] = float(session.t_s[i] - telem._t0_mono)
        out.append(obj)
    return out


def synthetic_frames(n_samples: int, *, seed: int = 0, tick0: int = 0, t0_s: float = 0.0):
    """``(t_s, kind, frame)`` records of ``n_samples`` 100 Hz ``$T``/``$R`` pairs (+ ``$S`` each second).

    Deterministic pseudo-telemetry (sines plus seeded noise) for tests and benchmarks;
    the frames are built by the UART codec, byte for byte what a device sends.
    """
    from protocol.uart.codec import encode_frame_unchecked

    rng = np.random.default_rng(seed)
    k = np.arange(n_samples)
    t = k * TICK_S
    base = np.stack([np.sin(2 * np.pi * f * t + p) for f, p in ((0.2, 0.0), (1.0, 1.0), (2.0, 2.0))], 1)
    theta = np.rint(base * 5000 + rng.normal(0, 3, (n_samples, 3))).astype(np.int64)
    rest = np.rint(rng.normal(0, 2000, (n_samples, 12))).astype(np.int64)
    rest[:, 9:] = np.clip(rest[:, 9:] // 4, -1000, 1000)
    t_vals = np.concatenate([theta, rest], 1).tolist()
    ref = np.rint(base * 5000).astype(np.int64)
    r_vals = np.concatenate([ref, ref // 3], 1).tolist()
    out = []
    for i in range(n_samples):
        tick = (tick0 + i) & 0xFFFFFFFF
        ts = t0_s + i * TICK_S
        out.append((ts, KIND_RX, encode_frame_unchecked(f"T,{tick}," + ",".join(map(str, t_vals[i])))))
        out.append((ts + 1e-5, KIND_RX, encode_frame_unchecked(f"R,{tick}," + ",".join(map(str, r_vals[i])))))
        if tick % 100 == 0:
            out.append((ts + 2e-5, KIND_RX, encode_frame_unchecked(f"S,{tick},JPOS,1,16800,0,0")))
    return out


def write_synthetic_session(path: str | os.PathLike, n_samples: int, *, seed: int = 0, tick0: int = 0,
                            chunk_s: float = 0.25) -> Path:
    """Write a session file of synthetic telemetry (see :func:`synthetic_frames`) in ``chunk_s`` chunks."""
    path = Path(path)
    records = synthetic_frames(n_samples, seed=seed, tick0=tick0)
    head = (0.0, KIND_META, _encode_json({"type": "session", "format_version": FORMAT_VERSION,
                                          "link": "synthetic", "protocol": "uart"}))
    per_chunk = max(1, int(round(chunk_s / TICK_S)) * 2)
    with open(path, "wb") as f:
        f.write(MAGIC)
        f.write(chunk_bytes([head]))
        for i in range(0, len(records), per_chunk):
            f.write(chunk_bytes(records[i : i + per_chunk]))
        f.write(chunk_bytes([(records[-1][0] if records else 0.0, KIND_EVENT, b'{"type":"end"}')]))
    return path
