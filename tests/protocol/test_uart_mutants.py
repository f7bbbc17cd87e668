"""UART protocol behaviour that mutation testing (scripts/mutation.py, target
``protocol-uart``) found untested: every telemetry field in its place, the batch decoder's
odd-frame paths, the frame decoder's drop counters, and the client's link-loss and
unmatched-reply bookkeeping.  Expected values come from uart-v1.md (units 1e-4 rad,
1e-4 rad/s, permille) and docs/protocol-uart.md (``$TRUTH``), written here."""

import threading

import numpy as np
import pytest

from protocol.errors import LinkLost
from protocol.links import pipe_pair
from protocol.types import StatusSample, TelemetrySample
from protocol.uart import messages as m
from protocol.uart.client import UartClient
from protocol.uart.codec import encode_frame, encode_frame_unchecked
from protocol.uart.decode import FrameIndex, decode_frames, decode_status_frames
from protocol.uart.framing import FrameDecoder
from tests.support.wait import wait_until


def index_of(frames: list[bytes]) -> FrameIndex:
    data = b"".join(frames)
    lengths = np.array([len(f) for f in frames], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return FrameIndex(data, offsets, lengths, np.arange(len(frames)) * 0.01)


def t_frame(tick: int, base: int = 0) -> bytes:
    """A ``$T`` whose 15 values are base+1 .. base+15 (each field distinct)."""
    return encode_frame("T", (str(tick), *(str(base + k) for k in range(1, 16))))


def frames_of(raw: bytes):
    (frame,) = FrameDecoder().feed(raw)
    return frame


# -- every field in its place -----------------------------------------------------------------------
def test_t_fields_decode_in_table_order_and_units():
    s = m.decode_reply(frames_of(t_frame(7, 100)))
    assert s.tick == 7
    assert s.theta_rad == pytest.approx((0.0101, 0.0102, 0.0103))      # 1e-4 rad
    assert s.omega_rad_s == pytest.approx((0.0104, 0.0105, 0.0106))    # 1e-4 rad/s
    assert s.gyro_rad_s == pytest.approx((0.0107, 0.0108, 0.0109))
    assert s.attitude_rad == pytest.approx((0.0110, 0.0111, 0.0112))
    assert s.motor_permille == (113.0, 114.0, 115.0)


def test_truth_fields_decode_in_the_documented_order():
    raw = encode_frame("TRUTH", ("9", *(str(k) for k in range(1, 13))))
    s = m.decode_reply(frames_of(raw))
    assert s.tick == 9
    assert s.theta_rad == pytest.approx((1e-4, 2e-4, 3e-4))
    assert s.omega_rad_s == pytest.approx((4e-4, 5e-4, 6e-4))
    assert s.camera_attitude_rad == pytest.approx((7e-4, 8e-4, 9e-4))
    assert s.base_attitude_rad == pytest.approx((10e-4, 11e-4, 12e-4))


def test_status_sample_encodes_every_field():
    sample = StatusSample(300, "ATT", True, 16.8, 7, 4294967295)
    assert m.encode(sample) == encode_frame("S", ("300", "ATT", "1", "16800", "7", "4294967295"))
    assert m.decode_reply(frames_of(m.encode(sample))) == sample


def test_batch_decoder_puts_every_field_in_its_column():
    t = t_frame(5, 200)
    r = encode_frame("R", ("5", *(str(300 + k) for k in range(1, 7))))
    truth = encode_frame("TRUTH", ("5", *(str(400 + k) for k in range(1, 13))))
    out = decode_frames(index_of([t, r, truth]))
    assert out.tick.tolist() == [5] and out.bad_frames == 0
    expected = [(200 + k) / 1e4 for k in range(1, 13)] + [213.0, 214.0, 215.0] + [(300 + k) / 1e4 for k in range(1, 7)]
    assert out.values[0].tolist() == pytest.approx(expected)
    assert out.truth[0].tolist() == pytest.approx([(400 + k) / 1e4 for k in range(1, 13)])


# -- the batch decoder's odd frames ------------------------------------------------------------------
def test_batch_decoder_with_no_valid_t_frame_gives_no_rows():
    bad = [encode_frame("T", (str(k), *(["1x"] * 15))) for k in range(3)]  # checksum right, fields not ints
    out = decode_frames(index_of(bad))
    assert out.tick.size == 0 and out.values.shape == (0, 21)
    assert out.bad_frames == 3


def test_batch_decoder_drops_a_frame_without_its_star():
    """``$T,...<d>HH\\n``: the two bytes before the newline are the body's checksum, but the
    byte before them is not ``*``; the live decoder drops it, so must the batch decoder."""
    good = t_frame(1)
    body = b"T," + b",".join(str(v).encode() for v in (2, *range(1, 16)))
    x = 0
    for ch in body:
        x ^= ch
    starless = b"$" + body + b"5" + f"{x:02X}".encode() + b"\n"
    assert FrameDecoder().feed(starless) == []
    out = decode_frames(index_of([good, starless]))
    assert out.tick.tolist() == [1] and out.bad_frames == 1


def test_status_frames_are_found_without_a_given_index():
    frames = [t_frame(1), m.encode(StatusSample(100, "JPOS", True, 17.0, 2, 3)), t_frame(2)]
    rows, bad = decode_status_frames(index_of(frames))
    assert bad == 0
    assert rows == [(0.01, 100, "JPOS", True, 17.0, 2, 3)]


# -- frame decoder: each drop counted, every time ------------------------------------------------------
def test_each_drop_reason_counts_every_frame():
    dec = FrameDecoder()
    long_frame = encode_frame_unchecked(",".join(("X", *("A" * 20,) * 6)))  # 6 x 21 + 6 bytes > 128
    assert len(long_frame) > 128
    stream = (long_frame * 2 + b"$PING$PING" + encode_frame("PING") + b"$PING*11\r\n" * 2
              + encode_frame_unchecked("lower") * 2)
    assert [f.type for f in dec.feed(stream)] == ["PING"]
    assert (dec.dropped_too_long, dec.dropped_truncated, dec.dropped_checksum, dec.dropped_grammar) == (2, 2, 2, 2)
    assert dec.dropped_total == 8


# -- the client: unmatched replies, truth ticks, link loss -------------------------------------------
def test_an_unsolicited_reply_is_counted_and_the_client_goes_on():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        dev.write(encode_frame("ACK", ("MODE",)))
        assert wait_until(lambda: client.stats()["rx_frames"] == 1)
        assert wait_until(lambda: client.stats()["rx_unmatched"] == 1)
        assert client.connected
    finally:
        client.close()


def test_truth_tick_is_unwrapped_like_the_telemetry_tick():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    got = []
    client.add_listener(lambda e, p: got.append(p) if e in ("telemetry", "truth") else None)
    try:
        truth = ("0", *(str(k) for k in range(1, 13)))
        dev.write(t_frame(2**32 - 1) + t_frame(0) + encode_frame("TRUTH", truth))
        assert wait_until(lambda: len(got) == 3)
        assert [type(p).__name__ for p in got] == ["TelemetrySample", "TelemetrySample", "TruthSample"]
        assert [p.tick for p in got] == [2**32 - 1, 2**32, 2**32]
        assert got[2].base_attitude_rad == pytest.approx((10e-4, 11e-4, 12e-4))
    finally:
        client.close()


class _DeadPort:
    """A transport whose write fails with LinkLost; its read fails too once ``read_fails`` is set."""

    name = "dead"

    def __init__(self) -> None:
        self.read_fails = threading.Event()

    def read(self, n: int, timeout: float) -> bytes:
        if self.read_fails.wait(timeout):
            raise LinkLost("read: port gone")
        return b""

    def write(self, data: bytes) -> None:
        raise LinkLost("write: port gone")

    def close(self) -> None:
        self.read_fails.set()


def test_link_lost_is_reported_once_with_the_first_reason():
    port = _DeadPort()
    client = UartClient(port, timeout_s=1.0)
    lost = []
    client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    with pytest.raises(LinkLost):
        client.ping()
    port.read_fails.set()  # now the reader finds the link dead as well
    client._reader.join(timeout=5.0)
    assert not client._reader.is_alive()
    assert lost == ["write: port gone"] and not client.connected
    with pytest.raises(LinkLost, match="write: port gone"):
        client.ping()
    client.close()
    assert lost == ["write: port gone"]


def test_an_unknown_mode_names_the_modes():
    host, _dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        with pytest.raises(ValueError, match="IDLE, JPOS, JVEL, ATT, RATE, DUTY"):
            client.set_mode("fly")
    finally:
        client.close()


def test_telemetry_sample_type_is_the_decoded_t():
    assert isinstance(m.decode_reply(frames_of(t_frame(1))), TelemetrySample)


# -- the client's argument checks: one clear line, nothing sent ------------------------------------
@pytest.mark.parametrize("call,message", [
    (lambda c: c.set_setpoint("FLY", (0, 0, 0)), "setpoint mode 'FLY': one of JPOS, JVEL, ATT, RATE, DUTY"),
    (lambda c: c.set_setpoint("JPOS", (0, 0)), "a setpoint needs 3 finite values (yaw, roll, pitch), got (0, 0)"),
    (lambda c: c.set_setpoint("JPOS", (0, float("inf"), 0)),
     "a setpoint needs 3 finite values (yaw, roll, pitch), got (0, inf, 0)"),
    (lambda c: c.set_setpoint("DUTY", (0, 1000.5, 0)), "DUTY values are permille: -1000..1000"),
    (lambda c: c.set_telemetry_rate(101), "telemetry rate 101: an integer 0..100 Hz"),
    (lambda c: c.set_telemetry_rate(2.5), "telemetry rate 2.5: an integer 0..100 Hz"),
    (lambda c: c.get_limits("tilt"), "unknown axis 'tilt': one of YAW, ROLL, PITCH"),
    (lambda c: c.sim_base("PITCH", 1.5, 1.0), "base motion: amplitude 0..1 rad and frequency 0 < hz <= 10"),
])
def test_bad_arguments_are_refused_before_sending(call, message):
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        with pytest.raises(ValueError) as exc:
            call(client)
        assert str(exc.value) == message
        assert client.stats()["tx_frames"] == 0
    finally:
        client.close()


def test_edge_values_are_sent():
    from tests.protocol.test_uart_client import make

    client, device = make()
    try:
        client.set_setpoint("DUTY", (1000, -1000, 0))
        client.set_telemetry_rate(0)
        client.sim_truth(False)
        client.sim_truth(1)
        assert device.received == ["SP", "TRATE", "SIM", "SIM"]
        assert client.get_limits("roll") == (-0.9, 0.9)
    finally:
        device.stop_flag = True
        client.close()


def test_every_dropped_frame_counts_and_says_why():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    bad = []
    client.add_listener(lambda e, p: bad.append(p) if e == "bad_frame" else None)
    try:
        long_bad = b"$" + b"A" * 50 + b"*00\r\n"
        dev.write(b"$PING*11\r\n" + long_bad)
        assert wait_until(lambda: client.stats()["rx_bad"] == 2)
        assert bad == ["checksum: b'$PING*11\\r'", f"grammar: {long_bad[:40]!r}"]  # TYPE too long; 40 bytes shown
    finally:
        client.close()


def test_a_closed_client_says_so_and_a_lost_one_says_why():
    host, _dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    client.close()
    with pytest.raises(LinkLost, match=f"^link {client.name} is closed$"):
        client.ping()
    with pytest.raises(LinkLost, match=f"^link {client.name} is closed$"):
        client.wait_ticks(1, timeout_s=0.5)


def test_wait_ticks_times_out_naming_what_it_waited_for():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        dev.write(t_frame(10))
        assert wait_until(lambda: client.last_tick == 10)
        feeder = threading.Timer(0.05, lambda: dev.write(t_frame(11) + t_frame(12)))
        feeder.start()
        assert client.wait_ticks(2, timeout_s=1.0) == 12  # a wait of at most a second still waits
        with pytest.raises(Exception, match=f"^no tick 13 from {client.name}$"):
            client.wait_ticks(1, timeout_s=0.2)
    finally:
        client.close()


# -- host-to-device numbers (clarification 7): no exponent, at most 24 characters -------------------
def test_format_number_at_the_field_limit():
    from protocol.uart.codec import format_number, parse_int, parse_number

    assert format_number(1e23) == "1" + "0" * 23                      # exactly 24 characters: as it is
    assert format_number(1.234e-22) == "0." + "0" * 21 + "1"          # 27 -> rounded to 24 characters
    assert format_number(-1e-30) == "0"                               # rounds to a zero: no "-0"
    with pytest.raises(ValueError, match="^1e\\+30 needs more than 24 characters$"):
        format_number(1e30)
    with pytest.raises(ValueError, match="^inf cannot be sent: not a finite number$"):
        format_number(float("inf"))
    with pytest.raises(ValueError, match="^'1e-3' is not a decimal number"):
        parse_number("1e-3")
    with pytest.raises(ValueError, match="^'1.5' is not an integer$"):
        parse_int("1.5")


def test_unwrapped_samples_keep_every_field():
    from protocol.types import ReferenceSample

    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    got = {}
    client.add_listener(lambda e, p: got.setdefault(e, []).append(p))
    try:
        status = StatusSample(0, "ATT", True, 16.8, 3, 4)
        ref = ReferenceSample(0, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6))
        dev.write(t_frame(2**32 - 1) + t_frame(0, 100) + m.encode(ref) + m.encode(status))
        assert wait_until(lambda: "status" in got)
        t = got["telemetry"][1]
        assert t.tick == 2**32 and t.motor_permille == (113.0, 114.0, 115.0)
        assert (t.theta_rad, t.omega_rad_s, t.gyro_rad_s, t.attitude_rad) == (
            pytest.approx((0.0101, 0.0102, 0.0103)), pytest.approx((0.0104, 0.0105, 0.0106)),
            pytest.approx((0.0107, 0.0108, 0.0109)), pytest.approx((0.0110, 0.0111, 0.0112)))
        assert got["reference"] == [ReferenceSample(2**32, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6))]
        assert got["status"] == [StatusSample(2**32, "ATT", True, 16.8, 3, 4)]
    finally:
        client.close()


def test_stats_count_bytes_sent_and_each_drop_reason():
    from tests.protocol.test_uart_client import make

    client, device = make()
    try:
        client.ping()
        device.send(b"$PING*11\r\n" + b"$" + b"A" * 50 + b"*00\r\n" + b"$X$Y*00\r\n" + b"$" + b"B" * 130 + b"\r\n")
        assert wait_until(lambda: client.stats()["rx_bad"] == 5)
        s = client.stats()
        assert s["tx_bytes"] == len(b"$PING*10\r\n") and s["tx_frames"] == 1
        # $PING*11 and $Y*00 checksum; 50 A's a TYPE too long; $X cut short by $Y; 130 B's too long
        assert (s["drop_checksum"], s["drop_grammar"], s["drop_truncated"], s["drop_too_long"]) == (2, 1, 1, 1)
    finally:
        device.stop_flag = True
        client.close()


def test_a_timeout_after_retries_says_how_many():
    from protocol.errors import ReplyTimeout
    from tests.protocol.test_uart_client import make

    client, device = make(timeout_s=0.05, silent=True)
    try:
        with pytest.raises(ReplyTimeout, match=r"^no reply to \$PING from .* within 50 ms after 3 retries$"):
            client.ping()
    finally:
        device.stop_flag = True
        client.close()


def test_reference_sample_encodes_and_a_24_character_field_is_accepted():
    from protocol.types import ReferenceSample

    ref = ReferenceSample(5, (0.1, -0.2, 0.3), (1.0, -2.0, 3.0))
    assert m.decode_reply(frames_of(m.encode(ref))) == ref
    field = "0." + "0" * 21 + "1"            # 24 characters: the longest field (uart-v1.md)
    cmd = m.decode_command(frames_of(encode_frame("SP", ("JPOS", field, "0", "0"))))
    assert cmd.values[0] == pytest.approx(1e-22)


def test_decode_int_sentence_finds_its_frames_itself():
    from protocol.uart.decode import T_SENTENCE, decode_int_sentence

    idx, values = decode_int_sentence(index_of([t_frame(3), encode_frame("PING"), t_frame(4)]), T_SENTENCE)
    assert idx.tolist() == [0, 2] and values[:, 0].tolist() == [3, 4]
