"""The ``.kdlog`` session file: layout, chunk encoding and the reader.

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

The writer is :class:`app.core.recording.SessionRecorder`.  :func:`open_session` walks a
few thousand chunk headers per hour and turns the tables into numpy arrays in one call, so
a 1 h session at 100 Hz (720 k frames) opens and indexes in tens of milliseconds.  Damage
never makes a file unreadable: a chunk that fails its CRC (or whose header is garbage) is
skipped and the walk resynchronises on the next ``KDCK``; a torn tail is ignored; a
metadata or event record that is not a JSON object is left out; each is one warning.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"KDLOG\x00\x01\n"
CHUNK_MAGIC = b"KDCK"
CHUNK_HEADER = struct.Struct("<4sIII")
RECORD_DTYPE = np.dtype([("t_s", "<f8"), ("kind", "u1"), ("flags", "u1"), ("reserved", "<u2"), ("length", "<u4")])
KIND_RX, KIND_TX, KIND_META, KIND_EVENT = 0, 1, 2, 3
KIND_NAMES = {KIND_RX: "rx", KIND_TX: "tx", KIND_META: "meta", KIND_EVENT: "event"}
SESSION_SUFFIX = ".kdlog"
TLOG_SUFFIX = ".tlog"
FORMAT_VERSION = 1


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def encode_json(obj: dict) -> bytes:
    """A metadata or event payload: compact UTF-8 JSON (numpy values as plain numbers)."""
    return json.dumps(obj, default=_json_default, separators=(",", ":")).encode("utf-8")


def chunk_bytes(records: list[tuple[float, int, bytes]]) -> bytes:
    """One chunk (header, table, data) holding ``(t_s, kind, payload)`` records."""
    table = np.zeros(len(records), RECORD_DTYPE)
    table["t_s"] = [r[0] for r in records]
    table["kind"] = [r[1] for r in records]
    table["length"] = [len(r[2]) for r in records]
    body = table.tobytes() + b"".join(r[2] for r in records)
    return CHUNK_HEADER.pack(CHUNK_MAGIC, len(records), len(body), zlib.crc32(body)) + body


def json_record(payload: bytes) -> dict | None:
    """A metadata/event payload as a dict, or None when it is not a JSON object."""
    try:
        obj = json.loads(payload)
    except (ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) else None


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
        The first metadata record (empty if there is none or it is not a JSON object).
    torn_tail_bytes : int
        Bytes at the end that do not form a complete chunk (a crash mid-write); 0 if clean.
    bad_chunks : int
        Chunks skipped for a bad CRC, a garbage header or an inconsistent table
        (resynchronised on the next chunk magic).
    bad_bytes : int
        Bytes of the file in those skipped chunks.
    json_records : dict
        Record index -> dict of every metadata and event record that is a JSON object.
    warnings : list of str
        One line per problem found (torn tail, skipped chunks, unreadable records).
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
    bad_bytes: int = 0
    json_records: dict[int, dict] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def raw(self) -> bytes:
        """The file's bytes (``buf`` is a zero-copy view of them)."""
        return self.buf.base if isinstance(self.buf.base, bytes) else self.buf.tobytes()

    def payload(self, i: int) -> bytes:
        o = int(self.offset[i])
        return self.buf[o : o + int(self.length[i])].tobytes()

    def frames(self, kinds: tuple[int, ...] = (KIND_RX, KIND_TX)) -> Iterator[tuple[float, int, bytes]]:
        """``(t_s, kind, payload)`` of the chosen kinds, in file order."""
        sel = np.nonzero(np.isin(self.kind, kinds))[0]
        raw = self.buf
        for i, o, n, t in zip(sel, self.offset[sel], self.length[sel], self.t_s[sel], strict=True):
            yield float(t), int(self.kind[i]), raw[o : o + n].tobytes()

    def record_json(self, i: int) -> dict:
        """Metadata/event record ``i`` as a new dict (``{"type": "unreadable", "bytes": n}`` when
        it is not a JSON object)."""
        obj = self.json_records.get(i)
        return dict(obj) if obj is not None else {"type": "unreadable", "bytes": int(self.length[i])}

    def events(self) -> list[dict]:
        """All metadata and event records as dicts, each with ``t_s`` added."""
        out = []
        for i in np.nonzero((self.kind == KIND_META) | (self.kind == KIND_EVENT))[0].tolist():
            obj = self.record_json(i)
            obj["t_s"] = float(self.t_s[i])
            out.append(obj)
        return out

    @property
    def duration_s(self) -> float:
        """Host time from the first record to the last."""
        return float(self.t_s[-1] - self.t_s[0]) if len(self) else 0.0

    @property
    def end_clean(self) -> bool:
        """True when the recorder closed the file (the last record is the ``end`` event)."""
        if not len(self) or self.kind[-1] != KIND_EVENT:
            return False
        return self.payload(len(self) - 1).startswith(b'{"type":"end"')


def _walk_chunks(data: bytes) -> tuple[list[tuple[int, int, int]], int, int, int]:
    """Good chunks ``(body start, records, body bytes)``, then torn tail bytes, bad chunks and
    their bytes.  A chunk that does not check out (magic, table size, length, CRC) is
    skipped up to the next chunk magic; with none after it, it is the torn tail."""
    tables: list[tuple[int, int, int]] = []
    pos, end = len(MAGIC), len(data)
    torn = bad = bad_bytes = 0
    hsize = CHUNK_HEADER.size
    mv = memoryview(data)
    while pos < end:
        if end - pos < hsize:
            torn = end - pos
            break
        magic, n, body_len, crc = CHUNK_HEADER.unpack_from(data, pos)
        body_start = pos + hsize
        if (magic == CHUNK_MAGIC and n * RECORD_DTYPE.itemsize <= body_len and body_start + body_len <= end
                and zlib.crc32(mv[body_start : body_start + body_len]) == crc):
            tables.append((body_start, n, body_len))
            pos = body_start + body_len
            continue
        nxt = data.find(CHUNK_MAGIC, pos + 1)
        if nxt < 0:  # nothing valid after it: the crash hit this chunk's write
            torn = end - pos
            break
        bad += 1
        bad_bytes += nxt - pos
        pos = nxt
    return tables, torn, bad, bad_bytes


def _index(data: bytes, tables: list[tuple[int, int, int]]) -> tuple[np.ndarray, ...]:
    """``(t_s, kind, length, offset, chunks dropped as inconsistent, their bytes)`` of the good chunks."""
    if not tables:
        return np.zeros(0), np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64), 0, 0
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
    dropped = dropped_bytes = 0
    if not consistent.all():  # a CRC-valid chunk whose table disagrees (a flipped count): skip it
        dropped = int((~consistent).sum())
        dropped_bytes = int((body_lens[~consistent] + CHUNK_HEADER.size).sum())
        keep = np.repeat(consistent, counts)
        tables = [t for t, ok in zip(tables, consistent.tolist(), strict=True) if ok]
        allt, length, counts = allt[keep], length[keep], counts[consistent]
    data_starts = [a + k * isz for a, k, _ in tables]
    # offset = chunk data start + running sum of the lengths before it in that chunk
    csum = np.cumsum(length) - length
    chunk_first = np.repeat(np.cumsum(counts) - counts, counts)
    chunk_base = np.repeat(np.array(data_starts, np.int64), counts)
    offset = chunk_base + csum - csum[chunk_first]
    return allt["t_s"].copy(), allt["kind"].copy(), length, offset, dropped, dropped_bytes


def open_session(path: str | os.PathLike) -> Session:
    """Open and index a session file.  Damage is reported in the result, never fatal.

    Raises
    ------
    SessionFormatError
        Not a Kardan session file (text, UTF-16, binary, empty, another format version).
    OSError
        The file cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    if data[: len(MAGIC)] != MAGIC:
        if data[:6] == MAGIC[:6] and len(data) > 6 and data[6] != FORMAT_VERSION:
            raise SessionFormatError(f"{path}: session format version {data[6]} is not supported (1)")
        hint = ""
        if path.suffix == TLOG_SUFFIX:
            hint = f" (a MAVLink .tlog; its session is {path.with_suffix(SESSION_SUFFIX).name})"
        raise SessionFormatError(f"{path}: not a Kardan session file{hint}")
    tables, torn, bad, bad_bytes = _walk_chunks(data)
    t_s, kind, length, offset, inconsistent, inconsistent_bytes = _index(data, tables)
    bad += inconsistent
    bad_bytes += inconsistent_bytes
    warnings: list[str] = []
    if torn:
        warnings.append(f"torn tail: {torn} bytes after the last complete chunk were ignored")
    if bad:
        warnings.append(f"{bad} corrupt chunk(s) skipped ({bad_bytes} bytes)")
    session = Session(path, np.frombuffer(data, np.uint8), t_s, kind, length, offset, {}, torn, bad, warnings,
                      bad_bytes)
    _read_json_records(session)
    return session


def _read_json_records(session: Session) -> None:
    """Parse every metadata/event record once; the first metadata record is ``meta``."""
    unreadable: list[int] = []
    first_meta = None
    for i in np.nonzero((session.kind == KIND_META) | (session.kind == KIND_EVENT))[0].tolist():
        obj = json_record(session.payload(i))
        if obj is None:
            unreadable.append(i)
        else:
            session.json_records[i] = obj
        if first_meta is None and session.kind[i] == KIND_META:
            first_meta = i
    if first_meta is None:
        session.warnings.append("no metadata record")
    elif first_meta in session.json_records:
        session.meta = session.json_records[first_meta]
    else:
        session.warnings.append(f"metadata record {first_meta} is not a JSON object; ignored")
    events = [i for i in unreadable if i != first_meta]
    if events:
        session.warnings.append(f"{len(events)} event record(s) not a JSON object, ignored (first: record "
                                f"{events[0]})")
