"""Decoding a session into typed columns (``app.core.session_telemetry``), against
docs/log-format.md, uart-v1.md (``$T``/``$R``/``$S``: 1e-4 rad, 1e-4 rad/s, permille, mV),
docs/protocol-uart.md (``$TRUTH``) and docs/mavlink.md (``KDN_TLM``/``KDN_STS``).

The UART frames are built here byte by byte (``$`` body ``*`` XOR in upper-case hex
``\\r\\n``), the sessions with the documented chunk layout (``test_kdlog_mutants.chunk``).
Found untested by mutation testing (``scripts/mutation.py recorder``): column names, the
scaling of every field, the ``$R``/``$TRUTH``/``$S`` joins, device time of status rows and
events, the MAVLink twin, how the protocol is told, and the gap rule at its edges.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core import session_telemetry as st
from app.core.kdlog import open_session
from tests.app.core.test_kdlog_mutants import EVENT, META, RX, TX, chunk, write

AX = ("yaw", "roll", "pitch")


def frame(body: str) -> bytes:
    x = 0
    for c in body.encode():
        x ^= c
    return b"$" + body.encode() + b"*%02X\r\n" % x


def test_column_names_are_the_documented_ones():
    t = [f"{q}_{a}_{u}" for q, u in (("theta", "rad"), ("omega", "rad_s"), ("gyro", "rad_s"), ("att", "rad"),
                                     ("motor", "permille")) for a in AX]
    r = [f"{q}_{a}_{u}" for q, u in (("theta_ref", "rad"), ("omega_ref", "rad_s")) for a in AX]
    assert t[0] == "theta_yaw_rad" and t[-1] == "motor_pitch_permille" and r[-1] == "omega_ref_pitch_rad_s"
    assert st.T_COLUMNS == tuple(t) and st.R_COLUMNS == tuple(r)
    assert st.COLUMNS == ("t_s", "tick", "t_rx_s", *t, *r)
    assert st.STATUS_COLUMNS == ("t_s", "tick", "mode", "motors", "vbat_v", "rx_bad", "tx_drop")
    assert st.PROTOCOLS == ("uart", "mavlink")


T_FIELDS = {  # tick -> the 15 $T integers
    1000: [10000, -20000, 31416, 1, -2, 3, 40, 50, -60, 700, 800, -900, 1000, -1000, 0],
    1001: [10001, -20001, 31415, 4, 5, -6, 41, 51, -61, 701, 801, -901, 999, -999, 5],
    1003: [9999, 0, -31416, 7, 8, 9, 42, 52, 62, 702, 802, 902, -1, 1, 2],
}
R_FIELDS = {1000: [1, 2, 3, -4, -5, -6], 1003: [15708, -15708, 0, 100, 200, 300]}
TRUTH_FIELDS = [11, 12, 13, -14, -15, -16, 17, 18, 19, 20, 21, -22]


def _uart_session(tmp_path, *, truth=True):
    t0 = 50.0
    head = (t0, META, b'{"type":"session","protocol":"uart","link":"crafted"}')
    c1 = [head,
          (50.005, TX, b"$PING*10\r\n"),
          (50.006, RX, frame("PONG,1,kardan-fw")),
          (50.010, RX, frame("T,1000," + ",".join(map(str, T_FIELDS[1000])))),
          (50.011, RX, frame("R,1000," + ",".join(map(str, R_FIELDS[1000])))),
          (50.015, RX, frame("S,1000,JPOS,1,16800,3,4")),
          (50.016, RX, b""),
          (50.020, RX, frame("T,1001," + ",".join(map(str, T_FIELDS[1001]))))]
    if truth:
        c1.append((50.021, RX, frame("TRUTH,1001," + ",".join(map(str, TRUTH_FIELDS)))))
    bad = bytearray(frame("T,1002," + ",".join(["1"] * 15)))
    bad[-4] = ord("0") if bad[-4] != ord("0") else ord("1")  # a wrong checksum digit
    c2 = [(50.025, RX, bytes(bad)),
          (50.027, EVENT, b'{"type":"gain","key":"VEL.PITCH.P","K":0.5,"Ti_s":0.0,"Td_s":0.0}'),
          (50.030, RX, frame("T,1003," + ",".join(map(str, T_FIELDS[1003])))),
          (50.031, RX, frame("R,1003," + ",".join(map(str, R_FIELDS[1003])))),
          (50.040, RX, frame("ACK,GAIN")),
          (50.045, RX, b"?"),  # a one-byte frame is still a received frame
          (50.046, RX, b"caf\xe9\r\n"),  # not ASCII: shown with U+FFFD, not an exception
          (50.050, EVENT, b'{"type":"end"}')]
    return open_session(write(tmp_path / "u.kdlog", chunk(c1), chunk(c2)))


def test_a_uart_session_decodes_into_scaled_columns_joined_by_tick(tmp_path):
    tel = st.decode_telemetry(_uart_session(tmp_path))
    c = tel.columns
    assert tel.protocol == "uart" and len(tel) == 3 and tel.bad_frames == 1
    assert c["tick"].tolist() == [1000, 1001, 1003] and c["tick"].dtype == np.int64
    np.testing.assert_allclose(c["t_s"], [0.0, 0.01, 0.03], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c["t_rx_s"], [0.010, 0.020, 0.030], rtol=0, atol=1e-9)  # from the first record
    for row, tick in enumerate((1000, 1001, 1003)):
        f = T_FIELDS[tick]
        for j, name in enumerate(st.T_COLUMNS):
            expected = f[j] if name.startswith("motor_") else f[j] / 1e4  # permille as sent, the rest 1e-4
            assert c[name][row] == pytest.approx(expected, abs=1e-12), (name, tick)
        for j, name in enumerate(st.R_COLUMNS):
            if tick in R_FIELDS:
                assert c[name][row] == pytest.approx(R_FIELDS[tick][j] / 1e4, abs=1e-12)
            else:
                assert math.isnan(c[name][row])  # no $R of that tick
    truth_names = [f"true_{q}_{a}_{u}" for q, u in (("theta", "rad"), ("omega", "rad_s"), ("att", "rad"),
                                                      ("base_att", "rad")) for a in AX]
    assert list(c) == ["t_s", "tick", "t_rx_s", *st.T_COLUMNS, *st.R_COLUMNS, *truth_names]
    for j, name in enumerate(truth_names):
        assert math.isnan(c[name][0]) and math.isnan(c[name][2])
        assert c[name][1] == pytest.approx(TRUTH_FIELDS[j] / 1e4, abs=1e-12)


def test_status_rows_are_typed_and_placed_on_the_device_timeline(tmp_path):
    tel = st.decode_telemetry(_uart_session(tmp_path))
    s = tel.status
    assert list(s) == list(st.STATUS_COLUMNS)
    assert s["tick"].tolist() == [1000] and s["mode"].tolist() == ["JPOS"]
    assert s["motors"].tolist() == [1] and s["motors"].dtype.kind == "i"
    assert s["vbat_v"].tolist() == [pytest.approx(16.8)]  # 16800 mV
    assert (s["rx_bad"].tolist(), s["tx_drop"].tolist()) == ([3], [4])
    # received at 50.015, between the samples seen at 50.010 (t_s 0) and 50.020 (0.01)
    assert s["t_s"].tolist() == [pytest.approx(0.005, abs=1e-9)]


def test_events_are_the_json_records_commands_and_replies_in_file_order(tmp_path):
    tel = st.decode_telemetry(_uart_session(tmp_path))
    got = [(e["type"], e.get("frame", e.get("key"))) for e in tel.events]
    assert got == [("session", None), ("tx", "$PING*10"), ("rx", frame("PONG,1,kardan-fw").decode().strip()),
                   ("gain", "VEL.PITCH.P"), ("rx", frame("ACK,GAIN").decode().strip()), ("rx", "?"),
                   ("rx", "caf\ufffd"), ("end", None)]
    t_mono = [e["t_mono_s"] for e in tel.events]
    np.testing.assert_allclose(t_mono, [0.0, 0.005, 0.006, 0.027, 0.040, 0.045, 0.046, 0.050], atol=1e-9)
    # device time: before the first sample is the first sample's 0; between samples interpolated
    np.testing.assert_allclose([e["t_s"] for e in tel.events], [0.0, 0.0, 0.0, 0.024, 0.03, 0.03, 0.03, 0.03],
                               atol=1e-9)
    assert tel.events[0]["link"] == "crafted"


def test_a_session_without_truth_has_no_truth_columns(tmp_path):
    tel = st.decode_telemetry(_uart_session(tmp_path, truth=False))
    assert list(tel.columns) == list(st.COLUMNS) and len(tel) == 3


def test_an_empty_session_decodes_to_empty_columns(tmp_path):
    s = open_session(write(tmp_path / "e.kdlog", chunk([(7.0, META, b'{"protocol":"uart"}')])))
    tel = st.decode_telemetry(s)
    assert len(tel) == 0 and list(tel.columns) == list(st.COLUMNS) and tel.gaps() == []
    assert {k: v.size for k, v in tel.status.items()} == dict.fromkeys(st.STATUS_COLUMNS, 0)
    np.testing.assert_array_equal(tel.to_device_time(np.array([7.0, 8.0])), [0.0, 0.0])
    assert tel.events == [{"protocol": "uart", "t_s": 0.0, "t_mono_s": 0.0}]


def test_a_session_of_telemetry_only_has_no_events(tmp_path):
    recs = [(1.0 + 0.01 * k, RX, frame(f"T,{k}," + ",".join(["0"] * 15))) for k in range(3)]
    tel = st.decode_telemetry(open_session(write(tmp_path / "t.kdlog", chunk(recs))))
    assert tel.events == [] and len(tel) == 3
    np.testing.assert_allclose(tel.columns["t_rx_s"], [0.0, 0.01, 0.02], atol=1e-9)


# -- the protocol of a session ----------------------------------------------------------------
def _proto_session(tmp_path, meta: bytes, *rx: bytes, tx: bytes | None = None):
    recs = [(1.0, META, meta)]
    if tx is not None:
        recs.append((1.5, TX, tx))
    recs += [(2.0 + i, RX, p) for i, p in enumerate(rx)]
    return open_session(write(tmp_path / "p.kdlog", chunk(recs)))


@pytest.mark.parametrize(("meta", "rx", "tx", "expected"), [
    (b'{"protocol":"uart"}', (b"\xfd\x09",), None, "uart"),          # the metadata decides
    (b'{"protocol":"mavlink"}', (b"$T*00\r\n",), None, "mavlink"),
    (b'{"protocol":"?"}', (b"\xfd\x09",), None, "mavlink"),          # "?": told by the frames
    (b'{}', (b"\xfe\x09",), None, "mavlink"),                        # MAVLink 1 start marker
    (b'{}', (b"", b"\xfd\x09"), None, "mavlink"),                   # the first non-empty frame
    (b'{}', (b"$PONG*00\r\n", b"\xfd"), None, "uart"),
    (b'{}', (), b"\xfd\x09", "uart"),                                # sent frames do not count
    (b'[1]', (b"\xfd\x09",), None, "mavlink"),                       # metadata lost
])
def test_the_protocol_is_the_metadata_or_the_first_received_byte(tmp_path, meta, rx, tx, expected):
    assert st.session_protocol(_proto_session(tmp_path, meta, *rx, tx=tx)) == expected


def test_another_protocol_in_the_metadata_is_refused_naming_the_file(tmp_path):
    s = _proto_session(tmp_path, b'{"protocol":"can"}', b"\xfd\x09")
    with pytest.raises(ValueError) as err:
        st.session_protocol(s)
    assert str(err.value) == f"{s.path}: can sessions are not supported (only uart, mavlink)"
    assert st.session_protocol(s, strict=False) == "mavlink"
    # decoding itself goes by the frames (refusing is for export, replay and the summary)
    t = _proto_session(tmp_path, b'{"protocol":"can"}', frame("T,7," + ",".join(["0"] * 15)))
    assert st.decode_telemetry(t).columns["tick"].tolist() == [7]


# -- gaps -------------------------------------------------------------------------------------
def _gaps(ticks) -> list[tuple]:
    """The gaps of a telemetry of these ticks, as (t_s, duration_s, samples_lost) rounded to us."""
    tick = np.array(ticks, np.int64)
    tel = st.Telemetry({"tick": tick, "t_s": (tick - tick[0]) / 100.0}, {}, [], 0)
    return [(round(g.t_s, 6), round(g.duration_s, 6), g.samples_lost) for g in tel.gaps()]


def test_gap_rule_at_its_edges():
    assert _gaps([0, 50]) == []  # fewer than three samples: no rule
    assert _gaps(list(range(30))) == []
    # a step of exactly twice the rate is one lost sample
    assert _gaps([*range(10), *range(11, 20)]) == [(0.09, 0.02, 1)]
    # at the very first and the very last step
    assert _gaps([0, *range(5, 20)]) == [(0.0, 0.05, 4)]
    assert _gaps([*range(20), 26]) == [(0.19, 0.07, 6)]
    # a change of rate (1 tick, then 2) is not a gap, a 1.5x step is none either
    assert _gaps([*range(20), *range(21, 60, 2)]) == []
    assert _gaps([*range(0, 40, 2), 41, *range(43, 80, 2)]) == []
    # the rate around is the median of the non-zero steps (a repeated tick is no rate)
    rep = [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 8, 8, 9, 9, 10, 10, 11, 11]
    assert _gaps(rep) == [(0.04, 0.04, 3)]
    assert _gaps([5] * 10) == []  # no step at all
    assert _gaps([0, 1, 3]) == [(0.01, 0.02, 1)]  # three samples are enough
    # three lost stretches in a row: each step is twice the median of the ten around it
    ticks = [*range(11), 15, 20, 25, *range(26, 36)]
    assert _gaps(ticks) == [(0.1, 0.05, 4), (0.15, 0.05, 4), (0.2, 0.05, 4)]


def test_gap_json_keys():
    assert st.Gap(1.5, 0.25, 25).as_json() == {"t_s": 1.5, "duration_s": 0.25, "samples_lost": 25}


# -- MAVLink ----------------------------------------------------------------------------------
def _mav_session(tmp_path, *, telemetry=True):
    from protocol.mavlink import codec

    dev = codec.new_mavlink(1, 154)
    gcs = codec.new_mavlink(255, 190)

    def arr(name, array_id, tick, data):
        data = [float(v) for v in data] + [0.0] * (58 - len(data))
        return bytes(dev.debug_float_array_encode(tick * 10_000, name, array_id, data).pack(dev))

    hb = bytes(dev.heartbeat_encode(26, 8, 0, 0, 4).pack(dev))
    cmd = bytes(gcs.command_long_encode(1, 154, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
    recs = [(9.99, META, b'{"type":"session","protocol":"mavlink"}'), (10.0, RX, hb),
            (10.001, RX, arr(b"KDN_STS", 2, 500, [3, 1, 16.5, 2, 7]))]
    if telemetry:
        recs += [(10.02, RX, arr(b"KDN_TLM", 1, 502, [0.25 * k for k in range(21)])),
                 (10.03, TX, cmd),
                 (10.035, EVENT, b'{"type":"gain","key":"POS.YAW.P","K":2.0,"Ti_s":0.0,"Td_s":0.0}'),
                 (10.04, RX, arr(b"KDN_TLM", 1, 504, [-0.5 * k for k in range(21)]))]
    recs += [(11.001, RX, arr(b"KDN_STS", 2, 600, [0, 0, 15.25, 0, 1])), (11.05, EVENT, b'{"type":"end"}')]
    return open_session(write(tmp_path / "m.kdlog", chunk(recs)))


def test_a_mavlink_session_fills_the_same_columns_status_and_events(tmp_path):
    tel = st.decode_telemetry(_mav_session(tmp_path))
    c = tel.columns
    assert tel.protocol == "mavlink" and tel.bad_frames == 0 and list(c) == list(st.COLUMNS)
    assert c["tick"].tolist() == [502, 504] and c["t_s"].tolist() == [0.0, 0.02]
    np.testing.assert_allclose(c["t_rx_s"], [0.03, 0.05], atol=1e-9)
    for j, name in enumerate((*st.T_COLUMNS, *st.R_COLUMNS)):  # data[0:15] $T, data[15:21] $R
        assert (c[name][0], c[name][1]) == (0.25 * j, -0.5 * j), name
    s = tel.status
    assert s["tick"].tolist() == [500, 600] and s["t_s"].tolist() == [-0.02, 0.98]  # from their own ticks
    assert s["mode"].tolist() == ["ATT", "IDLE"] and s["motors"].tolist() == [1, 0]
    assert s["vbat_v"].tolist() == [16.5, 15.25] and s["rx_bad"].tolist() == [2, 0] and s["tx_drop"].tolist() == [7, 1]
    ev = tel.events
    assert [e["type"] for e in ev] == ["session", "rx", "tx", "gain", "end"]  # merged in time order
    assert ev[1]["frame"].startswith("HEARTBEAT {") and ev[2]["frame"].startswith("COMMAND_LONG {")
    np.testing.assert_allclose([e["t_mono_s"] for e in ev], [0.0, 0.01, 0.04, 0.045, 1.06], atol=1e-9)
    np.testing.assert_allclose([e["t_s"] for e in ev], [0.0, 0.0, 0.01, 0.015, 0.02], atol=1e-9)


def test_a_mavlink_session_of_status_only_counts_device_time_from_the_first_status(tmp_path):
    tel = st.decode_telemetry(_mav_session(tmp_path, telemetry=False))
    assert len(tel) == 0 and tel.status["tick"].tolist() == [500, 600]
    assert tel.status["t_s"].tolist() == [0.0, 1.0]
