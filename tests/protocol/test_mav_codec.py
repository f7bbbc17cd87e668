"""Frame conventions, parameter naming, parser robustness and the tlog writer."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from protocol.mavlink import codec, params
from protocol.types import GAIN_RANGES, Gain, GainKey, all_gain_keys

angles = st.floats(-3.0, 3.0)
small = st.floats(-1.4, 1.4)


def _seed_matrix(alpha):
    """Seed (2.24) element by element, written out independently of codec."""
    a1, a2, a3 = alpha
    s1, c1, s2, c2, s3, c3 = (math.sin(a1), math.cos(a1), math.sin(a2), math.cos(a2),
                              math.sin(a3), math.cos(a3))
    return np.array([
        [c1 * c3 - s1 * s2 * s3, -c2 * s1, c1 * s3 + c3 * s1 * s2],
        [c3 * s1 + c1 * s2 * s3, c1 * c2, s1 * s3 - c1 * c3 * s2],
        [-c2 * s3, s2, c2 * c3],
    ])


@given(angles, small, angles)
def test_alpha_matrix_is_seed_2_24(yaw, roll, pitch):
    got = np.array(codec.matrix_from_alpha((yaw, roll, pitch)))
    np.testing.assert_allclose(got, _seed_matrix((yaw, roll, pitch)), atol=1e-12)


@given(angles, small, angles)
def test_alpha_quat_round_trip(yaw, roll, pitch):
    q = codec.quat_from_alpha((yaw, roll, pitch))
    assert abs(sum(v * v for v in q) - 1.0) < 1e-12
    back = codec.alpha_from_quat(q)
    np.testing.assert_allclose(np.array(codec.matrix_from_alpha(back)),
                               np.array(codec.matrix_from_alpha((yaw, roll, pitch))), atol=1e-9)
    np.testing.assert_allclose([codec.wrap_pi(b - a) for a, b in zip((yaw, roll, pitch), back, strict=True)],
                               0.0, atol=1e-9)


@given(small, small, angles)
def test_euler321_round_trip(roll, pitch, yaw):
    back = codec.euler321_from_quat(codec.quat_from_euler321(roll, pitch, yaw))
    np.testing.assert_allclose([codec.wrap_pi(b - a) for a, b in zip((roll, pitch, yaw), back, strict=True)],
                               0.0, atol=1e-9)


def test_pitch_up_is_positive_in_both_conventions():
    # camera optical axis x after pitching +0.3: z-down frames, so "up" is negative z
    r = codec.matrix_from_alpha((0.0, 0.0, 0.3))
    assert r[2][0] < 0
    roll, pitch, yaw = codec.euler321_from_quat(codec.quat_from_alpha((0.0, 0.0, 0.3)))
    assert pitch == pytest.approx(0.3) and roll == pytest.approx(0.0) and yaw == pytest.approx(0.0)


def test_known_quaternion_of_pitch_minus_30_yaw_20():
    # what MAVSDK sends for set_angles(roll 0, pitch -30, yaw 20): q = qz(20) * qy(-30)
    p, y = math.radians(-30) / 2, math.radians(20) / 2
    expected = (math.cos(y) * math.cos(p), -math.sin(y) * math.sin(p),
                math.cos(y) * math.sin(p), math.sin(y) * math.cos(p))
    q = codec.quat_from_euler321(0.0, math.radians(-30), math.radians(20))
    np.testing.assert_allclose(q, expected, atol=1e-12)
    yaw, roll, pitch = codec.alpha_from_quat(expected)
    assert (math.degrees(yaw), math.degrees(roll), math.degrees(pitch)) == pytest.approx((20, 0, -30))


def test_orders_differ_when_rolled():
    # ZXY and ZYX give different triples once roll and pitch are both non-zero
    alpha = (0.2, 0.4, 0.5)
    roll, pitch, yaw = codec.euler321_from_quat(codec.quat_from_alpha(alpha))
    # independent: scipy's intrinsic Z-X-Y rotation, read back as intrinsic Z-Y-X
    expected_yaw, expected_pitch, expected_roll = Rotation.from_euler("ZXY", alpha).as_euler("ZYX")
    assert (roll, pitch, yaw) == pytest.approx((expected_roll, expected_pitch, expected_yaw), abs=1e-12)
    assert abs(pitch - 0.5) > 0.04 and abs(roll - 0.4) > 0.04  # both differ from the Z-X-Y triple


def test_quaternion_sign_and_scale_do_not_matter():
    q = codec.quat_from_alpha((0.5, -0.2, 0.3))
    a = codec.alpha_from_quat(q)
    b = codec.alpha_from_quat([-2 * v for v in q])
    np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [float("nan"), 0, 0, 0], [float("inf"), 1, 0, 0]])
def test_bad_quaternion_raises(bad):
    with pytest.raises(ValueError):
        codec.matrix_from_quat(bad)


def test_quat_from_matrix_near_180_deg():
    for alpha in [(math.pi - 1e-9, 0, 0), (0, 0, math.pi), (math.pi, 0.0, 1.0)]:
        q = codec.quat_from_matrix(codec.matrix_from_alpha(alpha))
        np.testing.assert_allclose(np.array(codec.matrix_from_quat(q)),
                                   np.array(codec.matrix_from_alpha(alpha)), atol=1e-9)


# -- parameters ---------------------------------------------------------------------------

def test_param_names_unique_short_and_parse_back():
    names = [p.name for p in params.PARAMS]
    assert len(names) == len(set(names)) == 12 * 3
    for p in params.PARAMS:
        assert len(p.name) <= 16 and p.name.isascii()
        assert params.parse_param_name(p.name) == (p.key, p.term)
        assert params.PARAMS[p.index] is p
    assert params.param_name(GainKey("VEL", "PITCH", "P"), "K") == "VEL_PIT_P_K"
    assert params.param_name(GainKey("POS", "ROLL", "N"), "Ti") == "POS_ROL_N_TI"
    assert {(p.key, p.term) for p in params.PARAMS} == {(k, t) for k in all_gain_keys() for t in ("K", "Ti", "Td")}


@pytest.mark.parametrize("name", ["VEL_PIT_X_K", "VEL_PITCH_P_K", "ACC_PIT_P_K", "VEL_PIT_P_KI", "", "KDN"])
def test_bad_param_names(name):
    with pytest.raises(KeyError):
        params.parse_param_name(name)
    assert params.lookup(name) is None


def test_param_ranges_follow_gain_ranges():
    spec = params.lookup("vel_yaw_n_td")
    assert spec is not None and (spec.min_value, spec.max_value) == (0.0, 10.0)  # uart-v1.md: 0 <= Td <= 10 s
    assert GAIN_RANGES == {"K": (0.0, 1000.0), "Ti": (0.0, 100.0), "Td": (0.0, 10.0)}
    assert [(p.min_value, p.max_value) for p in params.PARAMS[:3]] == [(0.0, 1000.0), (0.0, 100.0), (0.0, 10.0)]
    spec.check(0.0)
    spec.check(10.0)
    for bad in (-0.001, 10.001, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            spec.check(bad)


def test_with_term():
    g = Gain(1.5, 0.05, 0.0)
    assert params.with_term(g, "Ti", 0.2) == Gain(1.5, 0.2, 0.0)
    assert params.term_value(params.with_term(g, "Td", 0.01), "Td") == 0.01


def test_markdown_table_lists_every_param():
    table = params.markdown_table()
    for p in params.PARAMS:
        assert f"`{p.name}`" in table


# -- parser and log ------------------------------------------------------------------------

def _frames():
    tx = codec.new_mavlink(1, 154)
    return [
        tx.heartbeat_encode(26, 8, 0, 0, 4).pack(tx),
        tx.param_value_encode(b"VEL_PIT_P_K", 0.08, 9, 36, 0).pack(tx),
        tx.command_long_encode(1, 154, 1000, 0, -30, 20, codec.NAN, codec.NAN, 0, 0, 0).pack(tx),
    ]


def test_parser_survives_random_bytes_and_still_decodes():
    rng = random.Random(7)
    parser = codec.MavParser()
    good = _frames()
    got = []
    for _ in range(400):
        junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
        got += parser.feed(junk)
        got += parser.feed(b"".join(good))
    got += parser.feed(bytes(300))  # a stream can only reject a junk header once its length has arrived
    names = [m.get_type() for m in got]
    # every good burst decodes: a junk start marker costs one byte, not the next frame
    assert names.count("HEARTBEAT") == 400 and names.count("COMMAND_LONG") == 400
    assert parser.bad_frames > 0


def test_corrupted_crc_is_dropped():
    parser = codec.MavParser()
    frame = bytearray(_frames()[1])
    frame[-1] ^= 0xFF
    assert parser.feed(bytes(frame)) == []
    assert parser.bad_frames == 1
    assert [m.get_type() for m in parser.feed(_frames()[1])] == ["PARAM_VALUE"]


def test_param_id_str():
    assert codec.param_id_str(b"VEL_PIT_P_K\x00\x00junk") == "VEL_PIT_P_K"
    assert codec.param_id_str("ABCDEFGHIJKLMNOPQ") == "ABCDEFGHIJKLMNOP"


def test_tlog_written_is_read_by_pymavlink(tmp_path):
    from pymavlink import mavutil

    path = tmp_path / "session.tlog"
    frames = _frames()
    with codec.TlogWriter(path) as log:
        log("raw", ("rx", frames[0], 100.0))
        log("telemetry", object())  # ignored
        for f in frames[1:]:
            log.write_frame(f, 1_700_000_000.5)
    assert log.frames == 3
    data = path.read_bytes()
    assert len(data) == sum(8 + len(f) for f in frames)
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    got = []
    while (m := conn.recv_match(blocking=False)) is not None:
        got.append((m.get_type(), m._timestamp))
    conn.close()
    assert [g[0] for g in got] == ["HEARTBEAT", "PARAM_VALUE", "COMMAND_LONG"]
    assert got[1][1] == pytest.approx(1_700_000_000.5)


def test_tlog_stamps_of_raw_events_never_go_back(tmp_path):
    """A live client stamps raw events on two threads (requests on the caller's, replies on
    the reader's): one stamped before the raw event written last gets that one's stamp.
    ``write_frame`` with a time given keeps it."""
    import struct

    path = tmp_path / "order.tlog"
    frames = _frames()
    with codec.TlogWriter(path) as log:
        log._mono_to_unix_s = 1_700_000_000.0
        log("raw", ("rx", frames[0], 2.0))
        log("raw", ("tx", frames[1], 1.0))
        log.write_frame(frames[2], 1_600_000_000.25)
        log("raw", ("rx", frames[0], 3.0))
    data, stamps = path.read_bytes(), []
    for f in (*frames, frames[0]):
        stamps.append(struct.unpack(">Q", data[:8])[0])
        assert data[8:8 + len(f)] == f
        data = data[8 + len(f):]
    assert not data
    assert stamps == [1_700_000_002_000_000, 1_700_000_002_000_000, 1_600_000_000_250_000, 1_700_000_003_000_000]
