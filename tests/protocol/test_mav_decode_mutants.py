"""Recorded MAVLink frames decoded offline (``protocol.mavlink.decode``), the parser's
counters, parameter ids, tlog records and signing keys: exact values written here.

decode_frames: KDN_TLM (id 1) rows = 21 values, tick = time_usec // 10000, KDN_STS (id 2)
rows = (t, tick, mode, motors on, vbat, rx_bad, tx_drop), KDN_TRU (id 3) = 12 values
joined to the telemetry row of its tick; tlog records = 8-byte big-endian microseconds then
the frame (pymavlink's format); a signing key is 32 bytes raw or 64 hex digits (MAVLink 2
signing).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from protocol.mavlink import codec, signing
from protocol.mavlink.decode import decode_frames

KEY = bytes(range(32))


def _enc():
    return codec.new_mavlink(1, 154)


def _frame(msg, mav=None):
    return bytes(msg.pack(mav or _enc()))


def _array(name, array_id, data, tick):
    return _enc().debug_float_array_encode(tick * 10000 + 9999, name.encode(), array_id,
                                           list(data) + [0.0] * (58 - len(data)))


def test_decode_frames_columns_status_truth_and_text():
    enc = _enc()
    records = [
        (0.5, "rx", _frame(_array("KDN_TLM", 1, [float(i) for i in range(21)], 7), enc)),
        (0.6, "rx", _frame(_array("KDN_TRU", 3, [100.0 + i for i in range(12)], 7), enc)),
        (0.7, "rx", _frame(_array("KDN_STS", 2, [4.0, 1.0, 11.25, 3.0, 2.0], 8), enc)),
        (0.75, "rx", _frame(_array("KDN_STS", 2, [6.0, 0.0, 11.0, 0.0, 0.0], 9), enc)),
        (0.8, "rx", _frame(_array("KDN_TLM", 1, [-float(i) for i in range(21)], 9), enc)),
        (0.9, "tx", _frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc)),
        (1.0, "xx", _frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc)),  # not a direction: skipped
    ]
    out = decode_frames(records)
    assert out.tick.dtype == np.int64 and out.tick.tolist() == [7, 9]
    assert out.t_rx_s.tolist() == [0.5, 0.8]
    assert out.values.dtype == np.float64 and out.values.shape == (2, 21)
    assert out.values[0].tolist() == [float(i) for i in range(21)]
    assert out.values[1, 20] == -20.0
    assert out.truth.shape == (2, 12)
    assert out.truth[0].tolist() == [100.0 + i for i in range(12)]
    assert np.isnan(out.truth[1]).all()
    assert out.status == [(0.7, 8, "RATE", True, 11.25, 3, 2), (0.75, 9, "?", False, 11.0, 0, 0)]
    assert isinstance(out.status[0][1], int) and isinstance(out.status[0][0], float)
    # KDN_TRU and the heartbeat are listed as text; KDN_TLM and KDN_STS are not
    assert [(t, d) for t, d, _text in out.messages] == [(0.6, "rx"), (0.9, "tx")]
    assert "KDN_TRU" in out.messages[0][2] and "HEARTBEAT" in out.messages[1][2]
    assert out.bad_frames == 0
    quiet = decode_frames(records, text_messages=False)
    assert quiet.messages == [] and quiet.tick.tolist() == [7, 9]


def test_decode_frames_of_tx_arrays_and_other_ids():
    enc = _enc()
    records = [(0.1, "tx", _frame(_array("KDN_TLM", 1, [1.0] * 21, 3), enc)),
               (0.2, "rx", _frame(_array("KDN_TLM", 4, [1.0] * 21, 3), enc)),
               (0.3, "rx", _frame(_array("KDN_XXX", 1, [1.0] * 21, 3), enc))]
    out = decode_frames(records)
    assert out.tick.tolist() == [] and out.values.shape == (0, 21) and out.truth.shape == (0, 12)
    assert out.tick.dtype == np.int64
    assert len(out.messages) == 3


def test_decode_frames_counts_bad_frames_and_reads_several_per_record():
    enc = _enc()
    a = _frame(_array("KDN_TLM", 1, [1.0] * 21, 1), enc)
    b = _frame(_array("KDN_TLM", 1, [2.0] * 21, 2), enc)
    broken = bytearray(_frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc))
    broken[-1] ^= 0xFF
    out = decode_frames([(0.0, "rx", a + b), (0.1, "rx", bytes(broken)), (0.2, "tx", bytes(broken))])
    assert out.tick.tolist() == [1, 2]
    assert out.bad_frames == 2


def test_parser_counts_every_bad_frame():
    enc = _enc()
    good = _frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc)
    bad = bytearray(good)
    bad[-2] ^= 0x55
    p = codec.MavParser()
    assert len(p.feed(bytes(bad) + good + bytes(bad) + bytes(bad))) == 1
    assert p.bad_frames == 3


def test_parser_tries_a_mavlink1_start_byte_first():
    enc = _enc()
    good = _frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc)
    p = codec.MavParser()
    # a MAVLink 1 candidate at the very start (8 bytes, bad CRC) before a MAVLink 2 frame
    msgs = p.feed(b"\xfe\x00\x00\x00\x00\x00\x00\x00" + good)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert p.bad_frames == 1
    p = codec.MavParser()
    assert [m.get_type() for m in p.feed(b"\x00\x01" + good)] == ["HEARTBEAT"]
    assert p.bad_frames == 0


def test_param_id_text():
    assert codec.param_id_str(b"VEL_PIT_P_K\x00\x00junk\x00x") == "VEL_PIT_P_K"
    assert codec.param_id_str("ABCDEFGHIJKLMNOPQR") == "ABCDEFGHIJKLMNOP"  # 16 characters at most
    assert codec.param_id_str(bytearray(b"A\xffB")) == "A\ufffdB"
    assert codec.param_id_str("X\x00Y\x00Z") == "X"


def test_tlog_records_are_microseconds_then_the_frame(tmp_path):
    path = tmp_path / "a.tlog"
    w = codec.TlogWriter(str(path))
    frame = _frame(_enc().heartbeat_encode(6, 8, 0, 0, 4))
    w.write_frame(frame, 1.5)
    w.write_frame(frame, 2.000001)
    assert w.frames == 2
    w.close()
    w.write_frame(frame, 3.0)  # closed: ignored
    data = path.read_bytes()
    n = len(frame)
    assert len(data) == 2 * (8 + n)
    assert struct.unpack(">Q", data[:8])[0] == 1_500_000
    assert struct.unpack(">Q", data[8 + n:16 + n])[0] == 2_000_001
    assert data[8:8 + n] == frame


def test_float32_helpers():
    assert codec.f32(0.1) == pytest.approx(0.10000000149011612, abs=0)
    assert codec.decimal_f32(codec.f32(0.08)) == 0.08
    assert codec.decimal_f32(codec.f32(123.456789)) == 123.4568
    assert codec.decimal_f32(float("inf")) == float("inf")


# -- signing keys ---------------------------------------------------------------------------------
def test_signing_key_file_forms(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert signing.load_signing_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text("  " + KEY.hex().upper() + "\n\n")
    assert signing.load_signing_key(hexed) == KEY
    # a key file is read up to 129 bytes: 64 hex digits after 65 blanks still count, what
    # follows is not read
    padded = tmp_path / "pad.key"
    padded.write_bytes(b" " * 65 + KEY.hex().encode() + b"x")
    assert signing.load_signing_key(padded) == KEY


def test_signing_key_errors(tmp_path):
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    with pytest.raises(ValueError) as exc:
        signing.load_signing_key(short)
    assert str(exc.value) == (f"{short}: a MAVLink signing key is 32 bytes, raw or as 64 hex digits "
                              f"(got 3 bytes)")
    notes = tmp_path / "nothex.key"
    notes.write_bytes(b"g" * 64)
    with pytest.raises(ValueError, match="got 64 bytes"):
        signing.load_signing_key(notes)
    with pytest.raises(ValueError) as exc:
        signing.load_signing_key(tmp_path / "missing.key")
    assert str(exc.value) == f"{tmp_path / 'missing.key'}: cannot read the signing key: No such file or directory"
    with pytest.raises(ValueError, match=r"^signing key: a MAVLink signing key is 32 bytes"):
        signing.parse_signing_key(b"x")


def test_default_signing_key(monkeypatch):
    monkeypatch.setattr(signing, "_default_key", None)
    assert signing.default_signing_key() is None
    signing.set_default_signing_key(KEY)
    assert signing.default_signing_key() == KEY
    signing.set_default_signing_key(None)
    assert signing.default_signing_key() is None
    with pytest.raises(ValueError, match=r"^a MAVLink signing key is 32 bytes, got 31$"):
        signing.set_default_signing_key(bytes(31))


def test_setup_signing_arms_a_codec():
    mav = codec.new_mavlink(1, 154)
    signing.setup_signing(mav, KEY, link_id=258)
    assert mav.signing.secret_key == KEY
    assert mav.signing.sign_outgoing is True
    assert mav.signing.link_id == 2
    assert mav.signing.allow_unsigned_callback(mav, 0) is False
    assert abs(mav.signing.timestamp - signing.signing_timestamp()) < 100_000 * 60
    with pytest.raises(ValueError, match=r"^a MAVLink signing key is 32 bytes, got 5$"):
        signing.setup_signing(mav, b"short")


def test_signing_timestamp_units(monkeypatch):
    monkeypatch.setattr(signing.time, "time", lambda: 1420070400 + 2.5)
    assert signing.signing_timestamp() == 250_000  # 10 us units since 2015-01-01
    monkeypatch.setattr(signing.time, "time", lambda: 100.0)
    assert signing.signing_timestamp() == 0


def test_parser_goes_on_after_a_badly_signed_frame():
    from protocol.mavlink import params

    key_mav = codec.new_mavlink(1, 154)
    signing.setup_signing(key_mav, KEY)
    wrong = codec.new_mavlink(1, 154)
    signing.setup_signing(wrong, bytes(32))
    good = _frame(key_mav.heartbeat_encode(26, 8, 0, 0, 4), key_mav)
    bad = _frame(wrong.heartbeat_encode(26, 8, 0, 0, 4), wrong)
    decoder = codec.new_mavlink(0, 0)
    signing.setup_signing(decoder, KEY)
    p = codec.MavParser(decoder)
    assert [m.get_type() for m in p.feed(bad + good)] == ["HEARTBEAT"]  # in the same call
    assert p.bad_signatures == 1 and p.bad_frames == 0
    assert params.PARAM_COUNT == 36


def test_parse_param_name_errors_name_the_parameter():
    from protocol.mavlink import params

    for bad in ("VEL_PIT_P_XX", "VEL_FOO_P_K", "VEL_PIT_Q_K", "VEL_PIT_P", "ABC_PIT_P_K"):
        with pytest.raises(KeyError) as exc:
            params.parse_param_name(bad)
        assert exc.value.args == (bad,)
    key, term = params.parse_param_name(" vel_rol_n_ti ")
    assert (key.loop, key.axis, key.direction, term) == ("VEL", "ROLL", "N", "Ti")


def test_decode_nothing():
    out = decode_frames([])
    assert out.tick.dtype == np.int64 and out.tick.shape == (0,)
    assert out.values.shape == (0, 21) and out.truth.shape == (0, 12)
    assert out.bad_frames == 0 and out.status == [] and out.messages == []


def test_decode_array_names_and_empty_times():
    from types import SimpleNamespace

    from protocol.mavlink import decode

    assert decode._name(SimpleNamespace(name=b"KDN_TLM\x00 x")) == "KDN_TLM"
    assert decode._name(SimpleNamespace(name="KDN STS\x00")) == "KDN STS"
    assert decode_frames([]).t_rx_s.shape == (0,)


def test_parameter_table_of_the_docs():
    from pathlib import Path

    from protocol.mavlink import params

    table = params.markdown_table().splitlines()
    assert table[0] == "| index | name | range | units | meaning |"
    assert table[1] == "|---|---|---|---|---|"
    assert len(table) == 2 + 36
    assert table[2] == "| 0 | `POS_YAW_P_K` | 0..1000 | 1 | position loop, yaw, positive direction: gain K |"
    docs = (Path(__file__).resolve().parents[2] / "docs" / "mavlink.md").read_text()
    assert params.markdown_table() in docs


# -- rotations (against scipy, an independent implementation) ----------------------------------------
def test_matrix_from_quat_against_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.normal(size=4)
        want = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy: [x, y, z, w]
        assert np.array(codec.matrix_from_quat(list(3.0 * q))) == pytest.approx(want, abs=1e-12)
    assert codec.matrix_from_quat([1e-6, 0, 0, 0]) == codec.matrix_from_quat([1, 0, 0, 0])  # at the limit
    for bad in ([0, 0, 0, 0], [5e-7, 0, 0, 0], [float("nan"), 1, 0, 0], [float("inf"), 0, 0, 0]):
        with pytest.raises(ValueError, match="not a rotation quaternion"):
            codec.matrix_from_quat(bad)


def _m(q):
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


@pytest.mark.parametrize("q", [
    (0.9659258262890683, -0.25881904510252074, 0.0, 0.0),       # -30 deg about x: w > 0, x < 0
    (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0),  # 180 deg: w = 0 keeps its axis sign
    # 130 deg about (1, 0, 1)/sqrt(2): trace < 0, r00 == r22 > r11, y = 0 (only the z pivot works)
    (math.cos(math.radians(65)), math.sin(math.radians(65)) / math.sqrt(2), 0.0,
     math.sin(math.radians(65)) / math.sqrt(2)),
    (0.2, -0.3, 0.8, -0.4),
])
def test_quat_from_matrix_branches_and_sign(q):
    n = math.sqrt(sum(v * v for v in q))
    q = tuple(v / n for v in q)
    got = codec.quat_from_matrix(_m(q))
    want = q if q[0] > 0 or (q[0] == 0 and got[0] == 0) else tuple(-v for v in q)
    assert got == pytest.approx(want, abs=1e-12)
    assert got[0] >= 0.0
    if q[0] == 0.0:
        assert got == pytest.approx(q, abs=1e-12)  # w = 0: returned as computed, not negated
