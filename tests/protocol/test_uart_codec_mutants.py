"""UART codec, framing, message and batch-decoder behaviour that mutation testing
(scripts/mutation.py, target ``protocol-uart``, sample of 500, seed 17) found untested.
Expected values come from uart-v1.md and docs/protocol-uart.md, written here."""

import numpy as np
import pytest

from protocol.errors import CommandRejected, FrameError, ProtocolError
from protocol.types import StatusSample
from protocol.uart import messages as m
from protocol.uart.codec import checksum, encode_frame, encode_frame_unchecked, unwrap_u32
from protocol.uart.decode import FrameIndex, decode_frames, decode_status_frames, unwrap_ticks
from protocol.uart.framing import Frame, FrameDecoder


def xor(body: bytes) -> int:
    x = 0
    for ch in body:
        x ^= ch
    return x


def index_of(frames: list[bytes], t_s=None) -> FrameIndex:
    lengths = np.array([len(f) for f in frames], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return FrameIndex(b"".join(frames), offsets, lengths,
                      np.arange(len(frames)) * 0.01 if t_s is None else t_s)


def t_frame(tick: int, first: str = "0") -> bytes:
    return encode_frame("T", (str(tick), first, *("0",) * 14))


def r_frame(tick: int) -> bytes:
    return encode_frame("R", (str(tick), "1", "2", "3", "4", "5", "6"))


# -- codec -------------------------------------------------------------------------------------------
def test_checksum_of_a_long_body_is_the_xor_of_every_byte():
    import random

    body = random.Random(3).randbytes(300)  # three 128-byte blocks, none XOR-ing to zero
    assert 0 not in (xor(body[:128]), xor(body[128:256]), xor(body[256:]))
    assert checksum(body) == xor(body)
    assert checksum(body[:129]) == xor(body[:129])


def test_a_bad_type_names_itself():
    with pytest.raises(FrameError) as exc:
        encode_frame("GAIN!")
    assert str(exc.value) == "bad TYPE 'GAIN!': 1 to 8 characters of A-Z 0-9 ?"


def test_a_step_of_exactly_half_the_counter_unwraps_the_same_live_and_offline():
    """The live client (unwrap_u32) and the session decoder (unwrap_ticks) resolve every step
    alike, also the one of exactly 2**31 (equally far both ways: taken as a step back)."""
    for raw in ([0, 2**31], [5, 5 + 2**31], [2**32 - 1, 2**31 - 1], [5, 3], [2**32 - 1, 0, 1]):
        live, prev = [], None
        for r in raw:
            prev = unwrap_u32(prev, r)
            live.append(prev)
        assert unwrap_ticks(np.array(raw)).tolist() == live
    assert unwrap_u32(0, 2**31) == -(2**31)
    assert unwrap_ticks(np.array([5, 3])).tolist() == [5, 3]  # a step back stays one
    assert unwrap_ticks(np.array([2**32 - 1, 0, 1])).tolist() == [2**32 - 1, 2**32, 2**32 + 1]


# -- framing -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("body", [b"T,1", b"PONG,1,kardan", b"T," + b"1234567890," * 6 + b"7",
                                  b"GAIN,POS,PITCH,P," + b"123.456789," * 8 + b"0"])
def test_of_the_256_checksums_exactly_the_xor_is_accepted(body):
    """uart-v1.md: HH is the XOR of the bytes between '$' and '*'; every other value is a drop,
    also for a TYPE the decoder has seen before (its fast path)."""
    dec = FrameDecoder()
    good = encode_frame_unchecked(body.decode())
    assert len(dec.feed(good)) == 1  # the TYPE is now known
    stream = b"".join(b"$%s*%02X\r\n" % (body, hh) for hh in range(256))
    frames = dec.feed(stream)
    assert [f.raw for f in frames] == [good]
    assert dec.dropped_checksum == 255


def test_a_known_type_without_its_star_is_dropped():
    dec = FrameDecoder()
    assert len(dec.feed(encode_frame("T", ("1",)))) == 1
    starless = b"$T,12" + b"%02X" % xor(b"T,12") + b"\r\n"  # '2' where the '*' belongs
    assert dec.feed(starless) == [] and dec.dropped_checksum == 1


def test_a_cut_segment_of_128_bytes_is_too_long_and_of_127_truncated():
    """A frame cut by a new '$' is too long if, with its '\\n', it would exceed 128 bytes."""
    seen = []
    dec = FrameDecoder(on_drop=lambda reason, raw: seen.append((reason, raw)))
    ping = encode_frame("PING")
    frames = dec.feed(b"$" + b"A" * 127 + ping + b"$" + b"B" * 126 + ping)
    assert [f.type for f in frames] == ["PING", "PING"]
    assert (dec.dropped_too_long, dec.dropped_truncated) == (1, 1)
    assert seen == [("too_long", b"$" + b"A" * 127), ("truncated", b"$" + b"B" * 126)]


def test_an_unfinished_tail_too_long_is_counted_as_too_long():
    seen = []
    dec = FrameDecoder(on_drop=lambda reason, raw: seen.append(reason))
    assert dec.feed(b"$" + b"A" * 200) == []  # no '\n' yet, already over 128 bytes
    assert dec.feed(b"\n$" + b"C" * 150 + b"," + encode_frame("PING")[1:]) == []
    assert (dec.dropped_too_long, dec.dropped_grammar, dec.dropped_total) == (2, 0, 2)
    assert seen == ["too_long", "too_long"]


def test_reset_forgets_a_partial_frame():
    dec = FrameDecoder()
    assert dec.feed(b"$PIN") == []
    dec.reset()
    frames = dec.feed(b"G*10\r\n" + encode_frame("PING"))
    assert frames == [Frame("PING", (), b"$PING*10\r\n")]
    assert dec.dropped_total == 0  # "G*10" was outside any frame: skipped, not counted


# -- messages: texts of the rejections and the host-side errors ---------------------------------------
def frame_of(type_: str, *fields: str) -> Frame:
    (f,) = FrameDecoder().feed(encode_frame(type_, fields))
    return f


@pytest.mark.parametrize("type_,fields,code,detail", [
    ("FLY", (), "UNKNOWN", "unknown command"),
    ("MODE", ("IDLE", "X"), "FIELDS", "expected 1 fields, got 2"),
    ("SIM", ("FOO",), "FIELDS", "unknown SIM sub-command 'FOO'"),
    ("SIM", (), "FIELDS", "unknown SIM sub-command ''"),
    ("SP", ("JPOS", "1e-3", "0", "0"), "FIELDS", "bad number '1e-3'"),
    ("SP", ("DUTY", "0", "1001", "0"), "RANGE", "duty outside -1000..1000 permille"),
    ("GAIN", ("POS", "YAW", "P", "1", "0", "x"), "FIELDS", "bad number 'x'"),
    ("TRATE", ("-0",), "RANGE", "rate outside 0..100 Hz"),  # a minus sign is out of range, even on 0
])
def test_rejections_name_the_command_code_and_reason(type_, fields, code, detail):
    with pytest.raises(CommandRejected) as exc:
        m.decode_command(frame_of(type_, *fields))
    assert (exc.value.command, exc.value.code, exc.value.detail) == (type_, code, detail)


@pytest.mark.parametrize("type_,fields,message", [
    ("GAIN", ("POS", "YAW", "P", "inf", "0", "0"), "bad $GAIN reply: 'inf' is not finite"),
    ("FOO", ("1", "2"), "unexpected $FOO frame with 2 fields"),
    ("S", ("1", "FLY", "1", "16800", "0", "0"), "bad $S mode/motors 'FLY'/'1'"),
    ("S", ("1", "ATT", "1", "16.8", "0", "0"), "$S field is not an integer"),
    ("R", ("1", "2", "3"), "$R needs 7 fields, got 3"),
    ("T", ("1", "2"), "$T needs 16 fields, got 2"),
    ("T", ("1", *("x",) * 15), "$T field is not an integer"),
    ("TRUTH", ("1", "2"), "$TRUTH needs 13 fields, got 2"),
])
def test_bad_replies_say_what_is_wrong(type_, fields, message):
    with pytest.raises(ProtocolError) as exc:
        m.decode_reply(frame_of(type_, *fields))
    assert str(exc.value) == message


def test_status_with_motors_off():
    s = StatusSample(200, "IDLE", False, 12.0, 0, 0)
    assert m.encode(s) == encode_frame("S", ("200", "IDLE", "0", "12000", "0", "0"))


# -- the batch decoder ---------------------------------------------------------------------------------
def test_a_bad_status_frame_counts_as_one_bad_frame():
    good = m.encode(StatusSample(100, "ATT", True, 16.8, 0, 0))
    bad = good[:-5] + b"00\r\n" if good[-4:-2] != b"00" else good[:-5] + b"11\r\n"
    rows, n_bad = decode_status_frames(index_of([good, bad, good]))
    assert n_bad == 1 and len(rows) == 2
    assert decode_frames(index_of([t_frame(1), bad])).bad_frames == 1


def test_a_plus_sign_is_not_a_plain_integer_for_the_batch_decoder():
    """decode.py: fields must be plain integers (digits and '-'); '+5' is dropped."""
    plus = t_frame(2, "+5")
    out = decode_frames(index_of([t_frame(1), plus]))
    assert out.tick.tolist() == [1] and out.bad_frames == 1


def test_a_reference_joins_the_telemetry_before_it_across_a_half_counter_step():
    """Each $R is unwrapped next to the $T before it in frame order (here tick 0, not the
    next $T's 2**31 step, which unwraps to -2**31)."""
    out = decode_frames(index_of([t_frame(0), r_frame(0), t_frame(2**31)]))
    assert out.tick.tolist() == [0, -(2**31)]
    assert out.values[0, 15:].tolist() == pytest.approx([1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4])
    assert np.isnan(out.values[1, 15:]).all()


def test_receive_times_are_float_seconds_whatever_they_were_given_as():
    out = decode_frames(index_of([t_frame(1), t_frame(2)], t_s=[3, 4]))
    assert out.t_rx_s.dtype == np.float64 and out.t_rx_s.tolist() == [3.0, 4.0]


# -- second round: what the fresh sample of 600 (seed 18) left -----------------------------------------
def test_reply_numbers_as_docs_protocol_uart_lists_them():
    from protocol.uart.codec import format_reply_number

    # at least 6 decimals and 6 significant digits, no exponent, never over 24 characters
    assert [format_reply_number(v) for v in (0.05, -1.6, 1000.0, 0.000001, 0.0)] == [
        "0.0500000", "-1.600000", "1000.000000", "0.00000100000", "0.000000"]
    assert format_reply_number(1e-20) == "0.0000000000000000000100"  # cut to 24 characters
    assert format_reply_number(-1e-20) == "-0.000000000000000000010"


def test_a_nak_echoes_a_command_of_24_characters_and_replaces_a_longer_one():
    assert m.encode_nak("A" * 24, "FIELDS") == encode_frame("NAK", ("A" * 24, "FIELDS"))
    assert m.encode_nak("A" * 25, "FIELDS") == encode_frame("NAK", ("?", "FIELDS"))
    assert m.encode_nak("", "UNKNOWN") == encode_frame("NAK", ("?", "UNKNOWN"))


@pytest.mark.parametrize("type_,fields,code,detail", [
    ("MODE", ("FLY",), "FIELDS", "unknown name 'FLY'"),
    ("GAIN", ("POS", "YAW", "P", "1001", "0", "0"), "RANGE", "K=1001.0 outside 0.0..1000.0"),
    ("SIM", ("BASE", "ROLL", "1.5", "1"), "RANGE", "amplitude 0..1 rad, frequency 0 < hz <= 10"),
])
def test_more_rejection_reasons(type_, fields, code, detail):
    with pytest.raises(CommandRejected) as exc:
        m.decode_command(frame_of(type_, *fields))
    assert (exc.value.command, exc.value.code, exc.value.detail) == (type_, code, detail)


def test_every_bad_status_frame_counts():
    good = m.encode(StatusSample(100, "ATT", True, 16.8, 0, 0))
    bad = encode_frame("S", ("100", "FLY", "1", "0", "0", "0"))
    rows, n_bad = decode_status_frames(index_of([bad, good, bad, bad]))
    assert n_bad == 3 and len(rows) == 1


def test_replies_are_listed_as_other_frames():
    ack = m.encode_ack("MODE")
    out = decode_frames(index_of([t_frame(1), ack, r_frame(1), m.encode_pong("fw")]))
    assert out.other.tolist() == [1, 3]


@pytest.mark.parametrize("frames,joined", [
    # $R of tick 1 arriving after $T 2: unwrapped next to 2 it is 1 (a step back), row 0
    ([t_frame(1), t_frame(2), r_frame(1)], [True, False]),
    # $R 0 after $T 2**31 (unwrapped -2**31): exactly half the counter away is a step back,
    # -2**32, which no $T has
    ([t_frame(0), t_frame(2**31), r_frame(0)], [False, False]),
    # $R 0 after $T 2**32-2 (three forward steps of 2**31-1) is tick 2**32, not 0
    ([t_frame(0), t_frame(2**31 - 1), t_frame(2**32 - 2), r_frame(0)], [False, False, False]),
])
def test_references_join_by_the_tick_unwrapped_next_to_the_t_before_them(frames, joined):
    out = decode_frames(index_of(frames))
    assert (~np.isnan(out.values[:, 15])).tolist() == joined
    if joined[0]:
        assert out.values[0, 15:].tolist() == pytest.approx([1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4])


def test_clean_buffers_take_the_batch_decoders_fast_path(monkeypatch):
    """decode.py: a buffer of well-formed frames is parsed at once by numpy's C reader; only a
    buffer with odd frames is parsed line by line (the cost of a session's decode)."""
    import protocol.uart.decode as d

    def no_line_parse(text):
        raise AssertionError(f"line-by-line parse of {text!r}")

    monkeypatch.setattr(d, "_strict_int", no_line_parse)
    truth = encode_frame("TRUTH", ("1", *(str(k) for k in range(1, 13))))
    for frames in ([t_frame(1)], [t_frame(1), r_frame(1), truth], [t_frame(k, "-7") for k in range(5)]):
        out = decode_frames(index_of(frames))
        assert out.bad_frames == 0 and out.tick.size == sum(f.startswith(b"$T,") for f in frames)


def test_known_valid_frames_take_the_frame_decoders_fast_path(monkeypatch):
    """framing.py: a valid frame of a TYPE seen before is decoded inline; only drops and new
    TYPEs go through the checking slow path."""
    dec = FrameDecoder()
    bodies = ["PING", "T," + ",".join(str(1000 * k) for k in range(16)), "PONG,1,kardan-" + "x" * 90,
              "GAIN,POS,PITCH,P," + ",".join(["123.456789"] * 3)]
    frames = [encode_frame_unchecked(b) for b in bodies]
    assert len(dec.feed(b"".join(frames))) == 4  # each TYPE is now known

    def no_slow_path(self, line, out):
        raise AssertionError(f"slow path for {line!r}")

    monkeypatch.setattr(FrameDecoder, "_line", no_slow_path)
    lf_only = [f[:-2] + b"\n" for f in frames]  # '\r' is optional
    assert [f.raw for f in dec.feed(b"".join(frames + lf_only))] == frames + lf_only


def test_a_too_long_tail_after_complete_frames_is_dropped_and_the_next_frame_decodes():
    seen = []
    dec = FrameDecoder(on_drop=lambda reason, raw: seen.append(reason))
    ping = encode_frame("PING")
    assert [f.type for f in dec.feed(ping + b"$" + b"A" * 200)] == ["PING"]  # the tail: no '\n' yet
    assert [f.type for f in dec.feed(b"A\n" + ping)] == ["PING"]  # its end is outside any frame now
    assert seen == ["too_long"] and dec.dropped_too_long == 1 and dec.dropped_total == 1


def test_truth_round_trip_and_a_status_of_an_unknown_mode():
    from protocol.types import TruthSample

    truth = TruthSample(2**32 + 5, (0.1, -0.2, 0.3), (1.0, -2.0, 3.0), (0.01, 0.02, -0.03), (0.0, 0.5, -0.5))
    assert m.decode_reply(frame_of_raw(m.encode(truth))) == TruthSample(5, *(pytest.approx(v) for v in (
        (0.1, -0.2, 0.3), (1.0, -2.0, 3.0), (0.01, 0.02, -0.03), (0.0, 0.5, -0.5))))  # tick modulo 2**32
    with pytest.raises(ValueError) as exc:
        m.encode(StatusSample(1, "FLY", True, 12.0, 0, 0))
    assert str(exc.value) == "unknown mode 'FLY'"


def frame_of_raw(raw: bytes) -> Frame:
    (f,) = FrameDecoder().feed(raw)
    return f


# -- fourth round: what the fresh sample of 800 (seed 19) left ---------------------------------------
@pytest.mark.parametrize("type_,fields,code,detail", [
    ("MODE", ("I" * 25,), "FIELDS", "field longer than 24 characters"),
    ("TRATE", ("5.0",), "FIELDS", "rate '5.0' is not an integer"),
    ("SIM", ("BASE", "TILT", "0.1", "1"), "FIELDS", "unknown name 'TILT'"),
])
def test_the_last_rejection_reasons(type_, fields, code, detail):
    f = Frame(type_, fields, b"")  # a field over 24 characters cannot be framed by encode_frame
    with pytest.raises(CommandRejected) as exc:
        m.decode_command(f)
    assert (exc.value.command, exc.value.code, exc.value.detail) == (type_, code, detail)


def test_a_bad_field_character_and_a_short_status_say_so():
    with pytest.raises(FrameError) as exc:
        encode_frame("MODE", ("a\tb",))
    assert str(exc.value) == "field 'a\\tb' holds a character that is not allowed"
    with pytest.raises(ProtocolError) as exc:
        m.decode_reply(frame_of("S", "1", "2"))
    assert str(exc.value) == "$S needs 6 fields, got 2"


def test_decode_int_sentence_gives_integers_even_when_nothing_is_kept():
    from protocol.uart.decode import T_SENTENCE, decode_int_sentence

    for frames in ([encode_frame("PING")], [t_frame(1)[:-5] + b"00\r\n"], [t_frame(1, "1.5")]):
        idx, values = decode_int_sentence(index_of(frames), T_SENTENCE)
        assert idx.size == 0 and values.shape == (0, 16) and values.dtype == np.int64


def test_status_frames_among_the_given_indices_only():
    s1 = m.encode(StatusSample(100, "ATT", True, 16.8, 0, 0))
    s2 = m.encode(StatusSample(200, "ATT", True, 16.7, 0, 0))
    rows, bad = decode_status_frames(index_of([s1, t_frame(1), s2]), np.array([2]))
    assert [r[1] for r in rows] == [200] and bad == 0


def test_the_shortest_frames_of_a_telemetry_type_are_telemetry_and_bad():
    short_t = encode_frame("T", ("5",))  # '$T,5*HH\r\n': a $T, of the wrong field count
    short_s = encode_frame("S", ("5",))
    out = decode_frames(index_of([t_frame(1), short_t, short_s, m.encode_ack("MODE")]))
    assert out.tick.tolist() == [1] and out.bad_frames == 2 and out.other.tolist() == [3]


def test_a_known_type_frame_of_129_bytes_is_too_long_and_of_128_kept():
    dec = FrameDecoder()
    assert len(dec.feed(encode_frame("PONG", ("1", "x")))) == 1  # PONG is known now
    for size in (128, 129):
        body = "PONG,1," + "x" * (size - 13)  # "$" body "*HH" "\r\n"
        frame = encode_frame_unchecked(body)
        assert len(frame) == size
        frames = dec.feed(frame)
        assert [f.raw for f in frames] == ([frame] if size == 128 else [])
    assert dec.dropped_too_long == 1 and dec.dropped_total == 1


# -- fifth round: what the fresh sample of 400 (seed 20) left ----------------------------------------
def test_gain_reply_numbers_carry_six_decimals_and_a_bad_truth_switch_names_sim():
    from protocol.types import Gain, GainKey

    reply = m.encode_gain_reply(GainKey("VEL", "PITCH", "P"), Gain(0.05, 1.6, 0.0))
    assert reply == encode_frame("GAIN", ("VEL", "PITCH", "P", "0.0500000", "1.600000", "0.000000"))
    with pytest.raises(CommandRejected) as exc:
        m.decode_command(frame_of("SIM", "TRUTH", "2"))
    assert (exc.value.command, exc.value.code, exc.value.detail) == ("SIM", "FIELDS", "unknown name '2'")


def test_a_field_of_19_digits_is_dropped_whatever_else_is_in_the_buffer():
    """decode.py: a field that is not a plain integer of at most 18 digits is dropped; the
    numpy path (int64 holds 19 digits) kept it in a clean buffer while the line-by-line path
    dropped it in a buffer with an odd frame (fixed in session 4)."""
    ok = t_frame(1)
    big = encode_frame("T", ("2", "1" + "0" * 18, *("0",) * 14))
    neg = encode_frame("T", ("3", "-" + "9" * 19, *("0",) * 14))
    odd = t_frame(4, "+5")
    most = encode_frame("T", ("5", "9" * 18, *("0",) * 14))
    for frames in ([ok, big, neg, most], [ok, big, neg, most, odd]):
        out = decode_frames(index_of(frames))
        assert out.tick.tolist() == [1, 5] and out.bad_frames == len(frames) - 2
        assert out.values[1, 0] == pytest.approx(999999999999999999 / 1e4)
