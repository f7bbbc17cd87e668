"""FrameDecoder: golden frames, every drop reason and counter, split safety (property tests)."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.uart import Frame, FrameDecoder, checksum, encode_frame


def frame_bytes(body: bytes, cs: int | None = None, end: bytes = b"\r\n") -> bytes:
    return b"$" + body + b"*%02X" % (checksum(body) if cs is None else cs) + end


def decode_all(data: bytes, chunk: int | None = None) -> tuple[list[Frame], FrameDecoder]:
    dec = FrameDecoder()
    if chunk is None:
        return dec.feed(data), dec
    out = []
    for i in range(0, len(data), chunk):
        out += dec.feed(data[i : i + chunk])
    return out, dec


def counters(dec: FrameDecoder) -> tuple[int, ...]:
    return (dec.frames, dec.dropped_too_long, dec.dropped_truncated, dec.dropped_checksum, dec.dropped_grammar)


def test_golden_ping_with_and_without_cr():
    for data in (b"$PING*10\n", b"$PING*10\r\n", b"$ping*10\n".replace(b"ping", b"PING")):
        frames, dec = decode_all(data)
        assert frames == [Frame("PING", (), data)]
        assert dec.dropped_total == 0


def test_lower_case_hex_accepted():
    # XOR of ASCII is below 0x80, so only the low digit can be a letter: 0x6e and 0x2b have one
    for body, hh in ((b"MODE,ATT", b"6e"), (b"MODE,IDLE", b"2b")):
        assert b"%02x" % checksum(body) == hh and hh != hh.upper()
        for digits in (hh, hh.upper()):
            frames, dec = decode_all(b"$" + body + b"*" + digits + b"\r\n")
            assert [(f.type, f.fields) for f in frames] == [("MODE", (body[5:].decode(),))]
            assert dec.dropped_total == 0
        wrong = b"%02x" % (checksum(body) ^ 0x01)  # the neighbouring letter: a real mismatch
        frames, dec = decode_all(b"$" + body + b"*" + wrong + b"\n")
        assert frames == [] and dec.dropped_checksum == 1


def test_fields_split_including_empty_ones():
    frames, _ = decode_all(frame_bytes(b"X,,a b,"))
    assert frames[0].fields == ("", "a b", "")


def test_garbage_outside_frames_is_skipped_and_not_counted():
    data = b"noise\r\n\x00\xff*12\n" + frame_bytes(b"PING") + b"more noise" + frame_bytes(b"STOP")
    frames, dec = decode_all(data)
    assert [f.type for f in frames] == ["PING", "STOP"]
    assert dec.dropped_total == 0


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (frame_bytes(b"PING", 0x11), "checksum"),
        (b"$PING\n", "checksum"),
        (b"$PING*1\n", "checksum"),
        (b"$PING*G0\n", "checksum"),
        (b"$PING* 10\n", "checksum"),
        (b"$PING*10x\n", "checksum"),
        (frame_bytes(b"ping"), "grammar"),
        (frame_bytes(b"TOOLONGTY"), "grammar"),
        (frame_bytes(b""), "grammar"),
        (frame_bytes(b",A"), "grammar"),
        (frame_bytes(b"A\x01B"), "grammar"),
        (frame_bytes(b"A,x*y"), "grammar"),
        (frame_bytes(b"A,\xe9"), "grammar"),
        (b"$PI" + frame_bytes(b"X")[0:0], None),
    ],
)
def test_each_drop_reason_counted_once(data, reason):
    reasons = []
    dec = FrameDecoder(on_drop=lambda r, raw: reasons.append(r))
    assert dec.feed(data) == []
    if reason is None:
        assert dec.dropped_total == 0  # unfinished, still pending
        return
    assert reasons == [reason]
    assert getattr(dec, f"dropped_{reason}") == 1
    assert dec.dropped_total == 1


def test_cut_short_by_new_dollar():
    frames, dec = decode_all(b"$PIN" + frame_bytes(b"PING") + b"$GA$" + frame_bytes(b"STOP"))
    assert [f.type for f in frames] == ["PING", "STOP"]
    # "$PIN", "$GA" and the lone "$" before "$STOP" were each cut short by a new '$'.
    assert dec.dropped_truncated == 3 and dec.dropped_total == 3


def test_length_limit_is_128_bytes_dollar_to_newline():
    body = b"GAIN," + b"x" * (128 - 1 - 5 - 3 - 2)  # '$' + body + '*HH' + '\r\n' = 128
    ok = frame_bytes(body)
    assert len(ok) == 128
    frames, dec = decode_all(ok)
    assert len(frames) == 1 and dec.dropped_total == 0
    frames, dec = decode_all(frame_bytes(body + b"x"))
    assert frames == [] and dec.dropped_too_long == 1 and dec.dropped_total == 1
    # Without '\r' one more body byte fits.
    frames, dec = decode_all(frame_bytes(body + b"x", end=b"\n"))
    assert len(frames) == 1


def test_long_field_passes_framing():
    """Clarification 6: a field over 24 characters is NAKed by the device, not dropped."""
    frames, dec = decode_all(frame_bytes(b"MODE," + b"J" * 30))
    assert frames[0].fields == ("J" * 30,) and dec.dropped_total == 0


def test_endless_frame_is_dropped_once_and_decoder_recovers():
    dec = FrameDecoder()
    assert dec.feed(b"$" + b"A" * 1000) == []
    assert dec.dropped_too_long == 1
    assert dec.feed(b"B" * 5000) == []
    assert dec.feed(b"C\n" + frame_bytes(b"PING")) == [Frame("PING", (), frame_bytes(b"PING"))]
    assert dec.dropped_too_long == 1 and dec.dropped_total == 1
    assert len(dec._pending) == 0


def test_too_long_then_cut_counts_as_too_long():
    frames, dec = decode_all(b"$" + b"A" * 200 + frame_bytes(b"PING"))
    assert len(frames) == 1 and dec.dropped_too_long == 1 and dec.dropped_total == 1


def test_bare_cr_option():
    dec = FrameDecoder(accept_bare_cr=True)
    assert [f.type for f in dec.feed(b"$PING*10\r$STOP*" + b"%02X\r" % checksum(b"STOP"))] == ["PING", "STOP"]
    assert dec.feed(b"\n") == [] and dec.dropped_total == 0
    assert FrameDecoder().feed(b"$PING*10\r") == []


def test_frames_and_bytes_counters():
    data = frame_bytes(b"PING") * 3
    frames, dec = decode_all(data, chunk=1)
    assert dec.frames == 3 and dec.bytes_in == len(data) and len(frames) == 3


# -- property tests ----------------------------------------------------------------------------
field_text = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$*,"),
                     max_size=24)
type_text = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789?", min_size=1, max_size=8)


@st.composite
def valid_frame(draw):
    fields = draw(st.lists(field_text, max_size=4))
    frame = encode_frame(draw(type_text), fields)
    if draw(st.booleans()):
        frame = frame[:-2] + b"\n"
    if draw(st.booleans()):
        frame = frame[:-4] + frame[-4:].lower()
    return frame


garbage = st.binary(max_size=40).map(lambda b: b.replace(b"$", b""))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(garbage, valid_frame()), max_size=12), garbage, st.data())
def test_interleaved_garbage_yields_exactly_the_valid_frames(pairs, trailing, data):
    stream = b"".join(g + f for g, f in pairs) + trailing
    expected = [f for _, f in pairs]
    # Garbage may end with a frame's start ("...\n" is harmless, "$" was removed): frames stay whole.
    frames, dec = decode_all(stream)
    assert [f.raw for f in frames] == expected
    assert dec.dropped_total == 0
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    dec2 = FrameDecoder()
    out = []
    prev = 0
    for cut in [*cuts, len(stream)]:
        out += dec2.feed(stream[prev:cut])
        prev = cut
    assert out == frames
    assert counters(dec2) == counters(dec)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.tuples(st.just("junk"), st.binary(max_size=60)),
                          st.tuples(st.just("frame"), valid_frame()),
                          st.tuples(st.just("junk"), st.sampled_from([b"$", b"\n", b"*", b"\r"]))),
                max_size=20), st.data())
def test_any_bytes_never_raise_and_chunking_does_not_matter(parts, data):
    stream = b"".join(b for _, b in parts)
    frames, dec = decode_all(stream)
    for chunk in (1, data.draw(st.integers(1, 200))):
        frames2, dec2 = decode_all(stream, chunk)
        assert frames2 == frames
        assert counters(dec2) == counters(dec)
    for f in frames:
        assert f.raw.startswith(b"$") and f.raw.endswith(b"\n") and len(f.raw) <= 128
        assert f.raw.count(b"$") == 1
    # Every '$' starts exactly one frame, one drop, or the one frame still pending.
    assert stream.count(b"$") == dec.frames + dec.dropped_total + (1 if dec._pending else 0)
    # Junk, even with '$' and '\n' in it, never costs a whole valid frame after it.
    raws = iter(f.raw for f in frames)
    for kind, b in parts:
        if kind == "frame":
            assert any(raw == b for raw in raws), b


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.tuples(st.just("junk"), st.binary(max_size=40)),
                          st.tuples(st.just("frame"), valid_frame()),
                          st.tuples(st.just("junk"), st.sampled_from([b"$", b"\n", b"\r", b"\r\n"]))),
                max_size=16), st.integers(1, 50))
def test_bare_cr_mode_is_split_safe_too(parts, chunk):
    stream = b"".join(b for _, b in parts)
    whole = FrameDecoder(accept_bare_cr=True)
    frames = whole.feed(stream)
    pieces = FrameDecoder(accept_bare_cr=True)
    out = []
    for i in range(0, len(stream), chunk):
        out += pieces.feed(stream[i : i + chunk])
    assert out == frames and counters(pieces) == counters(whole)
    # Every whole valid frame of the input comes out, in order (junk may add its own).
    raws = iter(f.raw for f in frames)
    for kind, b in parts:
        if kind == "frame":
            want = b.replace(b"\r", b"")
            assert any(raw == want for raw in raws), want
