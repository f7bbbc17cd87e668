"""The ``.kdlog`` layout and reader against docs/log-format.md, byte for byte.

Files are built here with ``struct`` and ``zlib`` from the documented layout (not with the
implementation's ``chunk_bytes``), then read by ``open_session``; and the implementation's
chunks are taken apart the same way.  Found untested by mutation testing
(``scripts/mutation.py recorder``): the chunk header fields, the record table, the CRC and
length checks, every kind of damage with its exact counts and warning, the JSON records.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from app.core import kdlog

# -- the documented layout, written out here -------------------------------------------------
FILE_MAGIC = b"KDLOG\x00\x01\n"  # "KDLOG" 0x00, format version 0x01, "\n"
RX, TX, META, EVENT = 0, 1, 2, 3
HEADER = struct.Struct("<4sIII")  # "KDCK" n_records body_bytes crc32
RECORD = struct.Struct("<dBBHI")  # t_s kind flags reserved length


def chunk(records, *, n=None, body_len=None, crc=None, magic=b"KDCK", flags=0, reserved=0):
    """One chunk of ``(t_s, kind, payload)`` records; keyword arguments forge its header."""
    table = b"".join(RECORD.pack(t, k, flags, reserved, len(p)) for t, k, p in records)
    body = table + b"".join(p for _, _, p in records)
    return HEADER.pack(magic, len(records) if n is None else n, len(body) if body_len is None else body_len,
                       zlib.crc32(body) if crc is None else crc) + body


def take_apart(data: bytes) -> list[list[tuple]]:
    """The chunks of a well-formed file: per chunk its ``(t_s, kind, flags, reserved, payload)``."""
    assert data[:8] == FILE_MAGIC
    pos, chunks = 8, []
    while pos < len(data):
        magic, n, body_len, crc = HEADER.unpack_from(data, pos)
        body = data[pos + 16 : pos + 16 + body_len]
        assert magic == b"KDCK" and len(body) == body_len and zlib.crc32(body) == crc
        entries = [RECORD.unpack_from(body, 16 * i) for i in range(n)]
        at, recs = 16 * n, []
        for t, k, fl, res, length in entries:
            recs.append((t, k, fl, res, body[at : at + length]))
            at += length
        assert at == body_len  # body = table + payloads, nothing else
        chunks.append(recs)
        pos += 16 + body_len
    return chunks


HEAD = (1.0, META, b'{"type":"session","protocol":"uart"}')


def write(path, *parts: bytes):
    path.write_bytes(FILE_MAGIC + b"".join(parts))
    return path


# -- writing ----------------------------------------------------------------------------------
def test_chunk_bytes_is_the_documented_layout():
    records = [(0.5, RX, b"$T,1*00\r\n"), (0.75, TX, b""), (1.25, EVENT, b'{"type":"x"}'), (2.0, META, b"{}")]
    assert kdlog.chunk_bytes(records) == chunk(records)
    assert kdlog.chunk_bytes([]) == b"KDCK" + bytes(12)  # no records: n 0, body 0, crc32(b"") 0
    assert kdlog.MAGIC == FILE_MAGIC and kdlog.CHUNK_MAGIC == b"KDCK" and kdlog.FORMAT_VERSION == 1
    assert (kdlog.KIND_RX, kdlog.KIND_TX, kdlog.KIND_META, kdlog.KIND_EVENT) == (0, 1, 2, 3)
    assert kdlog.KIND_NAMES == {0: "rx", 1: "tx", 2: "meta", 3: "event"}
    assert kdlog.RECORD_DTYPE.itemsize == 16 and kdlog.CHUNK_HEADER.size == 16
    assert (kdlog.SESSION_SUFFIX, kdlog.TLOG_SUFFIX) == (".kdlog", ".tlog")


def test_encode_json_is_compact_utf8_with_numpy_values_as_numbers():
    from pathlib import PurePosixPath

    got = kdlog.encode_json({"a": np.float32(0.5), "b": np.int64(3), "c": np.array([1, 2]), "d": PurePosixPath("/x"),
                             "e": "é"})
    assert got == b'{"a":0.5,"b":3,"c":[1,2],"d":"/x","e":"\\u00e9"}'
    assert kdlog.encode_json({"f": np.float64(-2.25), "g": np.array([[0.5]])}) == b'{"f":-2.25,"g":[[0.5]]}'


@pytest.mark.parametrize(("payload", "expected"), [
    (b'{"type":"x","n":1}', {"type": "x", "n": 1}),
    (b"[1, 2]", None), (b'"text"', None), (b"3", None), (b"null", None),
    (b"{", None), (b"\xff\xfe", None), (b"[" * 100_000, None), (b"", None),
])
def test_json_record_is_a_dict_or_none_never_an_exception(payload, expected):
    assert kdlog.json_record(payload) == expected


# -- reading ----------------------------------------------------------------------------------
def _three_chunks():
    c1 = [HEAD]
    c2 = [(2.0, RX, b"$A*41\r\n"), (2.5, TX, b"xy"), (3.0, RX, b""), (3.25, EVENT, b'{"type":"note","n":2}')]
    c3 = [(4.0, RX, b"0123456789"), (5.5, EVENT, b'{"type":"end"}')]
    return c1, c2, c3


def test_open_session_indexes_every_record_of_every_chunk(tmp_path):
    c1, c2, c3 = _three_chunks()
    path = write(tmp_path / "a.kdlog", chunk(c1), chunk(c2, flags=7, reserved=513), chunk(c3))
    s = kdlog.open_session(path)
    recs = c1 + c2 + c3
    assert len(s) == 7 and s.warnings == [] and (s.torn_tail_bytes, s.bad_chunks, s.bad_bytes) == (0, 0, 0)
    assert s.t_s.tolist() == [1.0, 2.0, 2.5, 3.0, 3.25, 4.0, 5.5]
    assert s.kind.tolist() == [META, RX, TX, RX, EVENT, RX, EVENT]
    assert s.length.tolist() == [len(p) for _, _, p in recs]
    data = path.read_bytes()
    # payload offsets into the file: after the magic, each chunk's 16-byte header and table
    start2 = 8 + len(chunk(c1)) + 16 + 16 * 4
    start3 = 8 + len(chunk(c1)) + len(chunk(c2)) + 16 + 16 * 2
    assert s.offset.tolist() == [8 + 16 + 16, start2, start2 + 7, start2 + 9, start2 + 9,
                                 start3, start3 + 10]
    assert [s.payload(i) for i in range(7)] == [p for _, _, p in recs]
    assert s.raw == data and s.buf.tolist() == list(data) and s.path == path
    assert s.meta == {"type": "session", "protocol": "uart"}
    assert list(s.frames()) == [(2.0, RX, b"$A*41\r\n"), (2.5, TX, b"xy"), (3.0, RX, b""), (4.0, RX, b"0123456789")]
    assert list(s.frames((TX, EVENT))) == [(2.5, TX, b"xy"), (3.25, EVENT, b'{"type":"note","n":2}'),
                                           (5.5, EVENT, b'{"type":"end"}')]
    assert s.events() == [{"type": "session", "protocol": "uart", "t_s": 1.0}, {"type": "note", "n": 2, "t_s": 3.25},
                          {"type": "end", "t_s": 5.5}]
    assert s.json_records == {0: {"type": "session", "protocol": "uart"}, 4: {"type": "note", "n": 2},
                              6: {"type": "end"}}
    assert s.duration_s == 4.5 and s.end_clean


def test_record_json_is_a_copy_and_says_unreadable_with_its_size(tmp_path):
    path = write(tmp_path / "a.kdlog", chunk([HEAD, (2.0, EVENT, b"[1,2,3]"), (3.0, EVENT, b'{"type":"x"}')]))
    s = kdlog.open_session(path)
    assert s.record_json(1) == {"type": "unreadable", "bytes": 7}
    first = s.record_json(2)
    first["type"] = "changed"
    assert s.record_json(2) == {"type": "x"} and s.json_records[2] == {"type": "x"}
    ev = s.events()
    ev[0]["protocol"] = "changed"
    assert s.meta["protocol"] == "uart"
    assert s.warnings == ["1 event record(s) not a JSON object, ignored (first: record 1)"]


def test_the_first_metadata_record_is_the_meta_even_after_an_event(tmp_path):
    path = write(tmp_path / "a.kdlog", chunk([(0.5, EVENT, b'{"type":"early"}'), (1.0, META, b'{"link":"one"}'),
                                              (2.0, META, b'{"link":"two"}'), (3.0, META, b"[0]"),
                                              (4.0, EVENT, b"nonsense"), (5.0, RX, b"$X*58\r\n")]))
    s = kdlog.open_session(path)
    assert s.meta == {"link": "one"}
    assert s.warnings == ["2 event record(s) not a JSON object, ignored (first: record 3)"]
    assert [e["t_s"] for e in s.events()] == [0.5, 1.0, 2.0, 3.0, 4.0]
    assert not s.end_clean  # the last record is a frame


def test_a_first_metadata_record_that_is_not_an_object_leaves_meta_empty(tmp_path):
    path = write(tmp_path / "a.kdlog", chunk([(1.0, META, b'"a string"'), (2.0, META, b'{"link":"late"}'),
                                              (3.0, EVENT, b'{"type":"end"}')]))
    s = kdlog.open_session(path)
    assert s.meta == {} and s.warnings == ["metadata record 0 is not a JSON object; ignored"] and s.end_clean


def test_no_metadata_record_is_a_warning(tmp_path):
    s = kdlog.open_session(write(tmp_path / "a.kdlog", chunk([(1.0, RX, b"$X*58\r\n")])))
    assert s.meta == {} and s.warnings == ["no metadata record"] and len(s) == 1
    empty = kdlog.open_session(write(tmp_path / "b.kdlog"))
    assert len(empty) == 0 and empty.warnings == ["no metadata record"] and empty.duration_s == 0.0
    assert not empty.end_clean and list(empty.frames()) == [] and empty.events() == []
    # the same arrays as for a file with records: no special case for a reader
    full = kdlog.open_session(write(tmp_path / "c.kdlog", chunk([HEAD, (2.0, RX, b"x")])))
    for name in ("t_s", "kind", "length", "offset"):
        a, b = getattr(empty, name), getattr(full, name)
        assert (a.shape, a.dtype) == ((0,), b.dtype) and b.shape == (2,), name
    assert [full.t_s.dtype, full.kind.dtype, full.length.dtype, full.offset.dtype] == [
        np.float64, np.uint8, np.int64, np.int64]


@pytest.mark.parametrize(("last", "clean"), [
    (b'{"type":"end"}', True), (b'{"type":"end","why":"x"}', True), (b'{"type":"ended"}', False),
    (b'{"type":"note"}', False), (b'{ "type": "end"}', False),
])
def test_end_clean_is_an_end_event_as_the_last_record(tmp_path, last, clean):
    s = kdlog.open_session(write(tmp_path / "a.kdlog", chunk([HEAD, (2.0, EVENT, last)])))
    assert s.end_clean is clean
    frame_last = kdlog.open_session(write(tmp_path / "b.kdlog", chunk([HEAD, (2.0, META, last)])))
    assert frame_last.end_clean is False  # an "end" that is not an event record


# -- damage -----------------------------------------------------------------------------------
def _recs(s):
    return [(float(t), int(k), s.payload(i)) for i, (t, k) in enumerate(zip(s.t_s, s.kind, strict=True))]


@pytest.mark.parametrize("cut", [1, 4, 15, 16, 17, 31, 32, 40, -1])
def test_a_torn_last_chunk_is_ignored_and_counted(tmp_path, cut):
    c1, c2, c3 = _three_chunks()
    last = chunk(c3)
    keep = cut if cut > 0 else len(last) + cut
    s = kdlog.open_session(write(tmp_path / "t.kdlog", chunk(c1), chunk(c2), last[:keep]))
    assert _recs(s) == c1 + c2
    assert s.torn_tail_bytes == keep and (s.bad_chunks, s.bad_bytes) == (0, 0)
    assert s.warnings == [f"torn tail: {keep} bytes after the last complete chunk were ignored"]
    assert not s.end_clean


def _damaged(tmp_path, middle: bytes):
    c1, c2, c3 = _three_chunks()
    s = kdlog.open_session(write(tmp_path / "d.kdlog", chunk(c1), middle, chunk(c3)))
    return s, c1 + c3


@pytest.mark.parametrize("how", ["crc", "data bit", "magic", "count", "body past the end", "body too short"])
def test_a_damaged_chunk_is_skipped_to_the_next_and_counted(tmp_path, how):
    _c1, c2, _c3 = _three_chunks()
    good = chunk(c2)
    middle = {
        "crc": chunk(c2, crc=zlib.crc32(good[16:]) ^ 1),
        "data bit": good[:-3] + bytes([good[-3] ^ 0x04]) + good[-2:],
        "magic": chunk(c2, magic=b"KDCX"),
        # more records than the body can hold, though the CRC is right
        "count": chunk(c2, n=len(good[16:]) // 16 + 1),
        "body past the end": chunk(c2, body_len=10_000),
        "body too short": chunk(c2, body_len=len(good) - 17),
    }[how]
    s, expected = _damaged(tmp_path, middle)
    assert _recs(s) == expected
    assert (s.bad_chunks, s.bad_bytes, s.torn_tail_bytes) == (1, len(middle), 0)
    assert s.warnings == [f"1 corrupt chunk(s) skipped ({len(middle)} bytes)"]
    assert s.end_clean


def test_a_table_of_only_empty_records_fills_its_body_exactly(tmp_path):
    recs = [HEAD, (2.0, RX, b""), (3.0, TX, b"")]
    s = kdlog.open_session(write(tmp_path / "e.kdlog", chunk(recs[:1]), chunk(recs[1:])))
    assert _recs(s) == recs and s.warnings == []  # n x 16 == body_bytes is a valid chunk


@pytest.mark.parametrize("junk", [b"j", b"KDC", b"\x00" * 16])
def test_a_few_stray_bytes_before_a_chunk_cost_only_themselves(tmp_path, junk):
    c1, c2, c3 = _three_chunks()
    s = kdlog.open_session(write(tmp_path / "j.kdlog", chunk(c1), junk, chunk(c2), chunk(c3)))
    assert _recs(s) == c1 + c2 + c3  # the chunk right after them is found again
    assert (s.bad_chunks, s.bad_bytes) == (1, len(junk))


def test_chunks_of_no_records_are_valid_anywhere(tmp_path):
    # n_records 0, body_bytes 0, crc32 of nothing 0: a whole chunk (16 bytes), also as the last one
    empty = HEADER.pack(b"KDCK", 0, 0, 0)
    c1, c2, _ = _three_chunks()
    s = kdlog.open_session(write(tmp_path / "z.kdlog", chunk(c1), empty, chunk(c2), empty, empty))
    assert _recs(s) == c1 + c2 and s.warnings == [] and (s.torn_tail_bytes, s.bad_chunks) == (0, 0)


def test_garbage_between_chunks_and_two_bad_chunks_in_a_row(tmp_path):
    c1, c2, c3 = _three_chunks()
    bad1 = chunk(c2, crc=1)
    bad2 = chunk(c2[:1], crc=2)
    junk = b"junk bytes"
    s = kdlog.open_session(write(tmp_path / "g.kdlog", chunk(c1), junk, bad1, bad2, chunk(c3)))
    assert _recs(s) == c1 + c3
    assert (s.bad_chunks, s.bad_bytes) == (3, len(junk) + len(bad1) + len(bad2))
    assert s.warnings == [f"3 corrupt chunk(s) skipped ({len(junk) + len(bad1) + len(bad2)} bytes)"]


def test_a_crc_valid_chunk_whose_table_disagrees_with_its_body_is_skipped(tmp_path):
    # a table whose lengths do not add up to the body (a count flipped before the CRC)
    c1, c2, c3 = _three_chunks()
    table = b"".join(RECORD.pack(t, k, 0, 0, len(p)) for t, k, p in c2)
    body = table + b"".join(p for _, _, p in c2) + b"!"  # one byte more than the lengths say
    forged = HEADER.pack(b"KDCK", len(c2), len(body), zlib.crc32(body)) + body
    s = kdlog.open_session(write(tmp_path / "f.kdlog", chunk(c1), forged, chunk(c3)))
    assert _recs(s) == c1 + c3  # the chunks after it at their right offsets
    assert (s.bad_chunks, s.bad_bytes) == (1, len(forged))
    assert s.warnings == [f"1 corrupt chunk(s) skipped ({len(forged)} bytes)"]


@pytest.mark.parametrize("how", ["crc", "count"])
def test_a_damaged_chunk_with_no_chunk_after_it_is_the_torn_tail(tmp_path, how):
    c1, c2, _ = _three_chunks()
    # a wrong CRC, or a CRC-valid header claiming more records than the body (and file) hold
    bad = chunk(c2, crc=5) if how == "crc" else chunk(c2, n=1000)
    s = kdlog.open_session(write(tmp_path / "l.kdlog", chunk(c1), bad))
    assert _recs(s) == c1 and (s.torn_tail_bytes, s.bad_chunks) == (len(bad), 0)
    assert s.warnings == [f"torn tail: {len(bad)} bytes after the last complete chunk were ignored"]


# -- not a session ----------------------------------------------------------------------------
def test_another_format_version_and_other_files_are_refused_with_one_line(tmp_path):
    v2 = tmp_path / "v2.kdlog"
    v2.write_bytes(b"KDLOG\x00\x02\n" + chunk([HEAD]))
    with pytest.raises(kdlog.SessionFormatError) as err:
        kdlog.open_session(v2)
    assert str(err.value) == f"{v2}: session format version 2 is not supported (1)"
    crlf = tmp_path / "crlf.kdlog"  # version 1 but the newline mangled: not a session, no version talk
    crlf.write_bytes(b"KDLOG\x00\x01\r\n" + chunk([HEAD]))
    with pytest.raises(kdlog.SessionFormatError) as err:
        kdlog.open_session(crlf)
    assert str(err.value) == f"{crlf}: not a Kardan session file"
    tlog = tmp_path / "x-mavlink.tlog"
    tlog.write_bytes(b"\x00" * 8 + b"\xfd\x09")
    with pytest.raises(kdlog.SessionFormatError) as err:
        kdlog.open_session(tlog)
    assert str(err.value) == f"{tlog}: not a Kardan session file (a MAVLink .tlog; its session is x-mavlink.kdlog)"
    short = tmp_path / "s.kdlog"
    for cut in (6, 7):  # a file cut inside the magic (6 bytes used to raise IndexError)
        short.write_bytes(FILE_MAGIC[:cut])
        with pytest.raises(kdlog.SessionFormatError) as err:
            kdlog.open_session(short)
        assert str(err.value) == f"{short}: not a Kardan session file"
    assert issubclass(kdlog.SessionFormatError, ValueError)
    with pytest.raises(FileNotFoundError):
        kdlog.open_session(tmp_path / "missing.kdlog")


def test_missing_and_foreign_files_are_one_line_cli_errors(tmp_path, capsys):
    from tests.support.cli import run

    missing = tmp_path / "missing.kdlog"
    v2 = tmp_path / "v2.kdlog"
    v2.write_bytes(b"KDLOG\x00\x02\n")
    for path, why in ((missing, "no such session file"), (v2, "session format version 2 is not supported (1)")):
        for argv in (("export", str(path), "--to", "csv", "-o", str(tmp_path / "o.csv")),
                     ("replay", str(path), "--headless")):
            code, out, err = run(capsys, *argv)
            assert (code, out, err) == (2, "", f"kardan: error: {path}: {why}\n")
    assert v2.read_bytes() == b"KDLOG\x00\x02\n" and not (tmp_path / "o.csv").exists()  # nothing lost, nothing made
