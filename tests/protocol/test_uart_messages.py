"""Typed messages: every command and reply round trip, every NAK code, telemetry to SI."""

import math

import pytest

from protocol.errors import CommandRejected, ProtocolError
from protocol.types import Gain, GainKey, NakCode, ReferenceSample, StatusSample, TelemetrySample, TruthSample
from protocol.uart import FrameDecoder, checksum, encode_frame
from protocol.uart import messages as m


def one_frame(data: bytes):
    frames = FrameDecoder().feed(data)
    assert len(frames) == 1, data
    return frames[0]


def cmd_frame(type_, *fields):
    return one_frame(encode_frame(type_, fields))


KEY = GainKey("VEL", "PITCH", "N")
COMMANDS = [
    m.Ping(),
    *[m.Mode(mode) for mode in ("IDLE", "JPOS", "JVEL", "ATT", "RATE", "DUTY")],
    m.Setpoint("JPOS", (0.785398, -0.5, 0.0)),
    m.Setpoint("JVEL", (1.5, 0.0, -2.25)),
    m.Setpoint("ATT", (0.1, 0.2, -0.3)),
    m.Setpoint("RATE", (0.0, 0.0, 0.001)),
    m.Setpoint("DUTY", (-1000.0, 250.0, 1000.0)),
    m.GainSet(KEY, Gain(1.234567, 0.05, 0.0)),
    m.GainSet(GainKey("POS", "YAW", "P"), Gain(1000.0, 100.0, 10.0)),
    m.GainQuery(KEY),
    m.LimQuery("ROLL"),
    m.TRate(0),
    m.TRate(100),
    m.Cal(),
    m.Save(),
    m.Load(),
    m.Defaults(),
    m.Stop(),
    m.SimBase("PITCH", 0.174533, 5.0),
    m.SimBase("YAW", 0.0, 1.0),
]


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: f"{c.TYPE}")
def test_every_command_round_trips(cmd):
    raw = cmd.encode()
    assert raw.endswith(b"\r\n") and len(raw) <= 128
    assert m.decode_command(one_frame(raw)) == cmd


def test_command_wire_text():
    assert m.Ping().encode() == b"$PING*10\r\n"
    assert m.Setpoint("JPOS", (0.785, 0.0, -1.0)).encode().startswith(b"$SP,JPOS,0.785,0,-1*")
    assert m.GainSet(KEY, Gain(2.0, 0.05, 0.0)).encode().startswith(b"$GAIN,VEL,PITCH,N,2,0.05,0*")
    assert m.SimBase("ROLL", 0.1, 5).encode().startswith(b"$SIM,BASE,ROLL,0.1,5*")
    assert m.GainQuery(KEY).encode().startswith(b"$GAIN?,VEL,PITCH,N*")


@pytest.mark.parametrize(
    ("type_", "fields", "code"),
    [
        ("PONG", (), "UNKNOWN"),
        ("FOO", ("1",), "UNKNOWN"),
        ("PING", ("x",), "FIELDS"),
        ("MODE", (), "FIELDS"),
        ("MODE", ("jpos",), "FIELDS"),
        ("MODE", ("FLY",), "FIELDS"),
        ("SP", ("IDLE", "0", "0", "0"), "FIELDS"),
        ("SP", ("JPOS", "0", "0"), "FIELDS"),
        ("SP", ("JPOS", "1e-3", "0", "0"), "FIELDS"),
        ("SP", ("JPOS", "+1", "0", "0"), "FIELDS"),
        ("SP", ("JPOS", ".5", "0", "0"), "FIELDS"),
        ("SP", ("DUTY", "1000.1", "0", "0"), "RANGE"),
        ("GAIN", ("VEL", "PITCH", "N", "1", "0"), "FIELDS"),
        ("GAIN", ("VEL", "TILT", "N", "1", "0", "0"), "FIELDS"),
        ("GAIN", ("ACC", "PITCH", "N", "1", "0", "0"), "FIELDS"),
        ("GAIN", ("VEL", "PITCH", "+", "1", "0", "0"), "FIELDS"),
        ("GAIN", ("VEL", "PITCH", "N", "1000.5", "0", "0"), "RANGE"),
        ("GAIN", ("VEL", "PITCH", "N", "-1", "0", "0"), "RANGE"),
        ("GAIN", ("VEL", "PITCH", "N", "1", "100.01", "0"), "RANGE"),
        ("GAIN", ("VEL", "PITCH", "N", "1", "0", "10.5"), "RANGE"),
        ("GAIN", ("VEL", "PITCH", "N", "1", "0", "0" * 25), "FIELDS"),
        ("GAIN?", ("VEL", "PITCH"), "FIELDS"),
        ("LIM?", ("X",), "FIELDS"),
        ("TRATE", ("1.5",), "FIELDS"),
        ("TRATE", ("101",), "RANGE"),
        ("TRATE", ("-1",), "RANGE"),
        ("CAL", ("1",), "FIELDS"),
        ("SIM", ("BASE", "PITCH", "0.1"), "FIELDS"),
        ("SIM", ("TOP", "PITCH", "0.1", "5"), "FIELDS"),
        ("SIM", ("BASE", "PITCH", "1.5", "5"), "RANGE"),
        ("SIM", ("BASE", "PITCH", "0.1", "0"), "RANGE"),
        ("SIM", ("BASE", "PITCH", "0.1", "10.5"), "RANGE"),
        ("SIM", ("BASE", "PITCH", "-0.1", "1"), "RANGE"),
    ],
)
def test_decode_command_rejections(type_, fields, code):
    frame = one_frame(b"$" + ",".join((type_, *fields)).encode() + b"*%02X\n" % checksum(
        ",".join((type_, *fields)).encode()))
    with pytest.raises(CommandRejected) as info:
        m.decode_command(frame)
    assert info.value.command == type_
    assert info.value.code == code
    nak = one_frame(m.encode_rejection(info.value))
    assert m.decode_reply(nak) == m.Nak(type_, code)


@pytest.mark.parametrize("code", [c.value for c in NakCode])
def test_every_nak_code_round_trips(code):
    reply = m.decode_reply(one_frame(m.encode_nak("GAIN", code)))
    assert reply == m.Nak("GAIN", code)
    assert m.Nak("GAIN", code).encode() == m.encode_nak("GAIN", code)


def test_nak_rejects_unknown_code():
    with pytest.raises(ValueError):
        m.encode_nak("GAIN", "NOPE")


@pytest.mark.parametrize(
    "reply",
    [
        m.Pong(1, "kardan-sim-0.1"),
        m.Ack("MODE"),
        m.Ack("CAL"),
        m.Nak("SIM", "UNSUPPORTED"),
        m.GainReply(KEY, Gain(1.234567, 0.05, 0.0)),
        m.GainReply(GainKey("POS", "ROLL", "P"), Gain(40.0, 0.0, 0.000001)),
        m.LimReply("PITCH", -1.6, 1.0),
    ],
    ids=lambda r: r.TYPE,
)
def test_every_reply_round_trips(reply):
    assert m.decode_reply(one_frame(reply.encode())) == reply


def test_device_side_helpers_match_dataclasses():
    assert m.encode_ack("SP") == m.Ack("SP").encode()
    assert m.encode_pong("fw") == m.Pong(1, "fw").encode()
    assert m.encode_gain_reply(KEY, Gain(2, 3, 0)) == m.GainReply(KEY, Gain(2, 3, 0)).encode()
    # clarification 2: reply numbers carry at least 6 decimals / 6 significant digits
    body = b"LIM,YAW,-3.100000,3.100000"
    assert m.encode_lim_reply("YAW", -3.1, 3.1) == b"$%s*%02X\r\n" % (body, checksum(body))


def test_gain_read_back_identical_with_six_decimals():
    for k in (0.000001, 1.5, 999.999999, 123.456789):
        reply = m.decode_reply(one_frame(m.encode_gain_reply(KEY, Gain(k, 0.123456, 9.999999))))
        assert reply.gain == Gain(k, 0.123456, 9.999999)


def test_telemetry_t_golden_and_si():
    raw = m.encode_telemetry_t(
        4294967295, (0.1, -0.2, math.pi + 0.5), (1.0, -2.0, 150.0), (0.001, 0.0, -0.0001), (0.0, 0.5, -7.0),
        (999.6, -2000.0, 3.4))
    body = b"T,4294967295,1000,-2000,-26416,10000,-20000,999999,10,0,-1,0,5000,-7168,1000,-1000,3"
    assert raw == b"$" + body + b"*%02X\r\n" % checksum(body)
    s = m.decode_reply(one_frame(raw))
    assert isinstance(s, TelemetrySample)
    assert s.tick == 4294967295
    assert s.theta_rad == pytest.approx((0.1, -0.2, math.pi + 0.5 - 2 * math.pi), abs=1e-4)
    assert s.omega_rad_s == pytest.approx((1.0, -2.0, 99.9999))
    assert s.gyro_rad_s == pytest.approx((0.001, 0.0, -0.0001))
    assert s.motor_permille == (1000.0, -1000.0, 3.0)


def test_telemetry_t_worst_case_fits_128_bytes():
    raw = m.encode_telemetry_t(2**32 - 1, (-3.14159,) * 3, (-1e9,) * 3, (-1e9,) * 3, (-3.14159,) * 3, (-5000,) * 3)
    assert len(raw) <= 128
    assert len(FrameDecoder().feed(raw)) == 1


def test_telemetry_r_and_status():
    raw = m.encode_telemetry_r(12, (0.5, -0.25, 0.0), (0.01, -3.0, 0.0))
    r = m.decode_reply(one_frame(raw))
    assert isinstance(r, ReferenceSample) and r.tick == 12
    assert r.theta_ref_rad == pytest.approx((0.5, -0.25, 0.0))
    assert r.omega_ref_rad_s == pytest.approx((0.01, -3.0, 0.0))
    raw = m.encode_status(2**32 + 100, "JPOS", True, 12.345, 2**32 + 3, 7)
    assert raw.startswith(b"$S,100,JPOS,1,12345,3,7*")
    st = m.decode_reply(one_frame(raw))
    assert st == StatusSample(100, "JPOS", True, pytest.approx(12.345), 3, 7)
    with pytest.raises(ValueError):
        m.encode_status(0, "FLY", False, 12, 0, 0)


def test_encode_samples_dispatch():
    t = TelemetrySample(5, (0.1, 0.2, 0.3), (0, 0, 0), (0, 0, 0), (0, 0, 0), (1, 2, 3))
    assert m.encode(t) == m.encode_telemetry_t(5, *[getattr(t, n) for n in (
        "theta_rad", "omega_rad_s", "gyro_rad_s", "attitude_rad", "motor_permille")])
    assert m.encode(m.Ping()) == b"$PING*10\r\n"


@pytest.mark.parametrize(
    "raw_body",
    [b"T,1,2,3", b"T,1,2,3,4,5,6,7,8,9,10,11,12,13,14,x,16", b"R,1", b"S,1,FLY,1,0,0,0", b"S,1,IDLE,2,0,0,0",
     b"ACK", b"NAK,X", b"PONG,x,y", b"GAIN,VEL,PITCH,N,1,2", b"GAIN,VEL,TILT,N,1,2,3", b"LIM,X,1,2",
     b"GAIN,VEL,PITCH,N,nan,0,0", b"WHAT,1"],
)
def test_decode_reply_rejects_malformed(raw_body):
    frame = one_frame(b"$" + raw_body + b"*%02X\n" % checksum(raw_body))
    with pytest.raises(ProtocolError):
        m.decode_reply(frame)


def test_round_trate():
    assert [m.round_trate_hz(h) for h in (0, 1, 3, 7, 15, 30, 50, 75, 99, 100)] == [
        0, 1, 2, 5, 10, 25, 50, 50, 100, 100]


def test_truth_sentence_round_trip_worst_case_and_sim_truth_command():
    t = TruthSample(2**32 - 1, (0.5, -0.25, math.pi + 0.1), (1e9, -1e9, 0.0012), (-3.14159, 0.0, 1.0),
                    (0.1, -0.2, 0.3))
    raw = m.encode(t)
    assert raw.startswith(b"$TRUTH,4294967295,5000,-2500,-30416,999999,-999999,12,-31416,0,10000,1000,")
    back = m.decode_reply(one_frame(raw))
    assert isinstance(back, TruthSample) and back.tick == 2**32 - 1
    assert back.theta_rad == pytest.approx((0.5, -0.25, math.pi + 0.1 - 2 * math.pi), abs=1e-4)
    assert back.omega_rad_s == pytest.approx((99.9999, -99.9999, 0.0012))
    assert back.base_attitude_rad == pytest.approx((0.1, -0.2, 0.3))
    worst = m.encode_truth(2**32 - 1, (-3.14159,) * 3, (-1e9,) * 3, (-3.14159,) * 3, (-3.14159,) * 3)
    assert len(worst) <= 110
    for on in (True, False):
        assert m.decode_command(one_frame(m.SimTruth(on).encode())) == m.SimTruth(on)
    for fields in (("TRUTH",), ("TRUTH", "2"), ("TRUTH", "1", "0"), ("TRUTH", "on")):
        with pytest.raises(CommandRejected) as exc:
            m.decode_command(cmd_frame("SIM", *fields))
        assert exc.value.code == "FIELDS"
    with pytest.raises(ProtocolError):
        m.decode_reply(cmd_frame("TRUTH", "1", "2"))


def test_telemetry_pair_equals_the_two_sentence_encoders():
    import random

    rng = random.Random(4)
    for _ in range(200):
        vec = [tuple(rng.choice((rng.uniform(-8, 8), rng.uniform(-1e9, 1e9))) for _ in range(3)) for _ in range(7)]
        motor = tuple(rng.uniform(-3000, 3000) for _ in range(3))
        tick = rng.randrange(2**33)
        pair = m.encode_telemetry_pair(tick, vec[0], vec[1], vec[2], vec[3], motor, vec[4], vec[5])
        assert pair == (m.encode_telemetry_t(tick, vec[0], vec[1], vec[2], vec[3], motor),
                        m.encode_telemetry_r(tick, vec[4], vec[5]))
