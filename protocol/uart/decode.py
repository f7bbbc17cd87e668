"""Offline batch decoding of recorded UART frames (sessions) into telemetry arrays.

The twin of :mod:`protocol.mavlink.decode`, with the same shape of result
(:class:`DecodedFrames`: ``tick``, ``t_rx_s``, ``values[:, 0:15]`` the ``$T`` columns and
``values[:, 15:21]`` the ``$R`` columns in SI units, ``status`` rows, ``bad_frames``), but
vectorised: a session holds hundreds of thousands of frames, and a per-frame Python parse
costs seconds an hour.  The received frames are given as one byte buffer plus per-frame
offset, length and time (:class:`FrameIndex`), and decoded at once:

1. frames of a type by a vectorised test of their first bytes (:func:`frames_of_type`);
2. checksums from one running XOR over the whole buffer (``xor(b[i+1..j]) = p[j] ^ p[i]``);
3. the fields of every frame joined into one text, checked with ``bytes.translate`` /
   ``count`` (only digits, ``-``, the right number of commas) and parsed by ``np.loadtxt``'s
   C reader; a buffer with odd frames falls back to a strict line-by-line parse
   (:func:`decode_int_sentence`);
4. ``$R`` joined to ``$T`` by unwrapped tick (:func:`join_by_tick`, u32 wrap handled),
   values divided by the integer per SI unit (1e4: the double nearest each decimal).

Frames with a bad checksum, a field that is not a plain integer of at most 18 digits, or
the wrong number of fields are dropped and counted, as the live ``FrameDecoder`` and
:mod:`protocol.uart.messages` drop them.  ``$S`` (once a second) goes through the live
path itself: :class:`protocol.uart.framing.FrameDecoder` and
:func:`protocol.uart.messages.decode_status`, so it is parsed in one place.

The simulator's ``$TRUTH`` sentence (docs/protocol-uart.md, a simulator extension) is joined
by tick like ``$R``: ``truth[:, 0:12]`` holds the true joint angles, joint rates, camera
attitude and base attitude (NaN where a sample has none, as on every real device).

An integer sentence is one :class:`IntSentence` (type and the divisor of each value
field); :data:`TELEMETRY_TYPES` lists the types that are telemetry rather than replies.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

from protocol.errors import ProtocolError
from protocol.uart.codec import ANGLE_LSB_RAD, RATE_LSB_RAD_S
from protocol.uart.framing import FrameDecoder
from protocol.uart.messages import decode_status


@dataclass(frozen=True)
class IntSentence:
    """An integer-only device sentence: ``$TYPE,<tick>,<v1>,...*HH``.

    ``divisors[j]`` turns value field ``j`` into SI (``value = integer / divisor``;
    a divisor, not an LSB factor: ``n / 1e4`` is the double nearest the decimal value,
    ``n * 1e-4`` is not).
    """

    type: bytes
    divisors: tuple[float, ...]

    @property
    def n_fields(self) -> int:
        """Fields after the type, the tick included."""
        return 1 + len(self.divisors)


_PER_RAD = float(round(1 / ANGLE_LSB_RAD))
_PER_RAD_S = float(round(1 / RATE_LSB_RAD_S))
#: ``$T``: theta, omega, gyro, attitude (rad, rad/s), motor (permille), each yaw, roll, pitch
T_SENTENCE = IntSentence(b"T", (_PER_RAD,) * 3 + (_PER_RAD_S,) * 6 + (_PER_RAD,) * 3 + (1.0,) * 3)
#: ``$R``: theta_ref (rad), omega_ref (rad/s)
R_SENTENCE = IntSentence(b"R", (_PER_RAD,) * 3 + (_PER_RAD_S,) * 3)
#: ``$TRUTH`` (simulator only): true theta (rad), omega (rad/s), camera and base attitude (rad)
TRUTH_SENTENCE = IntSentence(b"TRUTH", (_PER_RAD,) * 3 + (_PER_RAD_S,) * 3 + (_PER_RAD,) * 6)
#: the columns of ``DecodedFrames.truth``, in :class:`protocol.types.TruthSample` order
#: (named like the session columns: ``true_att_*`` is the camera attitude, ``true_base_att_*`` the base's)
TRUTH_COLUMNS: tuple[str, ...] = tuple(
    f"{q}_{a}_{u}" for q, u in (("true_theta", "rad"), ("true_omega", "rad_s"), ("true_att", "rad"),
                                ("true_base_att", "rad")) for a in ("yaw", "roll", "pitch"))
#: frame types that are telemetry (the rest are replies, kept as events)
TELEMETRY_TYPES: tuple[bytes, ...] = (b"T", b"R", b"S", b"TRUTH")
N_VALUES = len(T_SENTENCE.divisors) + len(R_SENTENCE.divisors)  # 21
#: longest integer field accepted (int64 holds 18 digits whatever their value)
MAX_INT_DIGITS = 18
_INT_LIMIT = 10**MAX_INT_DIGITS  # the smallest magnitude with one digit too many


class FrameIndex:
    """Frames inside one byte buffer: frame ``k`` is ``data[offset[k] : offset[k] + length[k]]``,
    received at host time ``t_s[k]``.

    ``buf`` is ``data`` as a uint8 array (zero copy); the running XOR of the buffer is
    computed once, on first use, and shared by every sentence decoded from the index.
    """

    def __init__(self, data: bytes, offset: np.ndarray, length: np.ndarray, t_s: np.ndarray) -> None:
        self.data = data
        self.buf = np.frombuffer(data, np.uint8)
        self.offset = np.asarray(offset, np.int64)
        self.length = np.asarray(length, np.int64)
        self.t_s = np.asarray(t_s, float)
        self._xor: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.offset.size)

    def xor_prefix(self) -> np.ndarray:
        """Running XOR of every byte of the buffer: ``xor(b[i+1..j]) = p[j] ^ p[i]``."""
        if self._xor is None:
            self._xor = np.bitwise_xor.accumulate(self.buf)
        return self._xor

    def frame(self, k: int) -> bytes:
        o = int(self.offset[k])
        return self.data[o : o + int(self.length[k])]


@dataclass
class DecodedFrames:
    """What :func:`decode_frames` found; arrays are in frame order, indices into the index."""

    tick: np.ndarray                     # int64 unwrapped control tick of each $T
    t_rx_s: np.ndarray                   # the $T frame's receive time (host monotonic s)
    values: np.ndarray                   # (n, 21) float64: $T values then $R values (NaN: no $R)
    t_index: np.ndarray                  # int64: the $T frame of each row
    status: list[tuple[float, int, str, bool, float, int, int]] = field(default_factory=list)
    #: (t, tick, mode, motors_on, vbat_v, rx_bad, tx_drop)
    bad_frames: int = 0
    #: (n, 12) float64: the ``$TRUTH`` of each row (:data:`TRUTH_COLUMNS`), NaN where none
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, len(TRUTH_SENTENCE.divisors))))
    #: int64: the frames that are not of a :data:`TELEMETRY_TYPES` type (replies and the like)
    other: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


_HEXVAL = np.full(256, -1, np.int16)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i


def frames_of_type(index: FrameIndex, type_: bytes) -> np.ndarray:
    """Indices of the frames that start ``$<type_>,``."""
    b = index.buf
    sel = np.nonzero(index.length >= len(type_) + 6)[0]  # '$' T ',' x '*' HH '\n' at least
    off = index.offset[sel]
    ok = b[off] == ord("$")
    for k, ch in enumerate(type_ + b","):
        ok &= b[off + 1 + k] == ch
    return sel[ok]


def decode_int_sentence(index: FrameIndex, sentence: IntSentence,
                        idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Checksum-verify and parse the frames of ``sentence`` (of its type among ``idx``, or
    all); return ``(kept frame indices, integers[n, n_fields])``, tick in column 0.

    Frames with a bad checksum, bad characters, a field over :data:`MAX_INT_DIGITS` digits
    or the wrong number of fields are left out.
    """
    n_fields = sentence.n_fields
    empty = np.zeros((0, n_fields), np.int64)
    if idx is None:
        idx = frames_of_type(index, sentence.type)
    b = index.buf
    off = index.offset[idx]
    last = off + index.length[idx] - 1
    has_cr = b[last - 1] == ord("\r")
    star = last - 3 - has_cr.astype(np.int64)
    ok = (b[last] == ord("\n")) & (b[star] == ord("*"))
    hi, lo = _HEXVAL[b[star + 1]], _HEXVAL[b[star + 2]]
    # (a '*' right after "$TYPE," leaves an empty field list, dropped by the field count below)
    ok &= (hi >= 0) & (lo >= 0)
    idx, off, star, hi, lo = idx[ok], off[ok], star[ok], hi[ok], lo[ok]
    if idx.size == 0:
        return idx, empty
    # XOR of the body (after '$', before '*') from one running XOR over the whole buffer.
    prefix = index.xor_prefix()
    ok = (prefix[star - 1] ^ prefix[off]) == (hi * 16 + lo)
    idx, off, star = idx[ok], off[ok], star[ok]
    if idx.size == 0:
        return idx, empty
    data = index.data
    skip = 2 + len(sentence.type)  # '$', TYPE, ','
    lines = [data[o + skip : e] for o, e in zip(off.tolist(), star.tolist(), strict=True)]
    text = b"\n".join(lines) + b"\n"
    # Fast path: only digits, '-' and the right number of commas anywhere -> numpy's C reader.
    if not text.translate(None, b"0123456789-,\n") and text.count(b",") == (n_fields - 1) * len(lines):
        try:
            values = np.loadtxt(io.BytesIO(text), delimiter=",", dtype=np.int64, ndmin=2)
            # int64 also holds 19 digits: the same MAX_INT_DIGITS limit as the slow path
            if values.shape == (len(lines), n_fields) and (np.abs(values) < _INT_LIMIT).all():
                return idx, values
        except (ValueError, OverflowError):  # a stray '-' or a field too big for int64
            pass
    # Slow path for a buffer with odd frames: line by line under the strict integer grammar.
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
    digits = text[1:] if text[:1] == b"-" else text
    if not digits.isdigit() or len(digits) > MAX_INT_DIGITS:
        raise ValueError(text)
    return int(text)


def unwrap_ticks(raw: np.ndarray) -> np.ndarray:
    """Unwrap a u32 tick counter (each step taken as the nearest, +/-2**31), vectorised."""
    raw = np.asarray(raw, np.int64) & 0xFFFFFFFF
    if raw.size == 0:
        return raw
    d = np.diff(raw) & 0xFFFFFFFF
    d = np.where(d >= 0x80000000, d - 0x100000000, d)
    return np.concatenate([raw[:1], raw[0] + np.cumsum(d)])


def join_by_tick(tick: np.ndarray, t_idx: np.ndarray, idx: np.ndarray, raw_tick: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the ``$T`` samples (unwrapped ``tick``, frames ``t_idx``) that frames ``idx``
    with u32 ticks ``raw_tick`` belong to.

    Each tick is unwrapped next to the nearest ``$T`` before it in frame order.  Returns
    ``(rows, hit)``: ``rows[hit]`` are the rows of the frames ``idx[hit]``; frames whose
    tick has no ``$T`` are not hit.
    """
    if idx.size == 0 or tick.size == 0:
        return np.zeros(0, np.int64), np.zeros(idx.size, bool)
    raw_tick = np.asarray(raw_tick, np.int64) & 0xFFFFFFFF
    pos = np.searchsorted(t_idx, idx, side="right") - 1
    near = tick[np.clip(pos, 0, tick.size - 1)]
    delta = (raw_tick - near) & 0xFFFFFFFF
    unwrapped = near + np.where(delta >= 0x80000000, delta - 0x100000000, delta)
    order = np.argsort(tick, kind="stable")
    at = np.clip(np.searchsorted(tick[order], unwrapped), 0, tick.size - 1)
    hit = tick[order][at] == unwrapped
    return order[at[hit]], hit


def decode_status_frames(index: FrameIndex, idx: np.ndarray | None = None) -> tuple[list[tuple], int]:
    """``$S`` frames (among ``idx``, or all) through the live frame decoder and
    :func:`decode_status`: ``(rows (t, tick, mode, motors_on, vbat_v, rx_bad, tx_drop),
    frames dropped)``."""
    rows, bad = [], 0
    decoder = FrameDecoder()
    for k in (frames_of_type(index, b"S") if idx is None else idx).tolist():
        frames = decoder.feed(index.frame(k))  # a frame ends in the record that holds its '\n'
        try:
            if len(frames) != 1:
                raise ProtocolError("not one valid frame")
            s = decode_status(frames[0].fields)
        except ProtocolError:
            bad += 1
            continue
        rows.append((float(index.t_s[k]), s.tick, s.mode, s.motors_on, s.vbat_v, s.rx_bad, s.tx_drop))
    return rows, bad


def decode_frames(index: FrameIndex) -> DecodedFrames:
    """Decode every ``$T``/``$R``/``$S`` frame of ``index`` at once.

    One row per valid ``$T`` (file order); the ``$R`` of the same tick fills
    ``values[:, 15:21]`` (NaN where none).  ``bad_frames`` counts the telemetry frames
    dropped.
    """
    typed = {type_: frames_of_type(index, type_) for type_ in TELEMETRY_TYPES}
    t_idx = typed[T_SENTENCE.type]
    t_keep, t_vals = decode_int_sentence(index, T_SENTENCE, t_idx)
    tick = unwrap_ticks(t_vals[:, 0])
    values = np.full((tick.size, N_VALUES), np.nan)
    values[:, :15] = t_vals[:, 1:] / np.array(T_SENTENCE.divisors)
    bad = t_idx.size - t_keep.size
    truth = np.full((tick.size, len(TRUTH_SENTENCE.divisors)), np.nan)
    for sentence, out in ((R_SENTENCE, values[:, 15:]), (TRUTH_SENTENCE, truth)):
        idx = typed[sentence.type]
        keep, vals = decode_int_sentence(index, sentence, idx)
        rows, hit = join_by_tick(tick, t_keep, keep, vals[:, 0])
        out[rows] = vals[hit, 1:] / np.array(sentence.divisors)
        bad += idx.size - keep.size
    status, bad_status = decode_status_frames(index, typed[b"S"])
    is_telemetry = np.zeros(len(index), bool)
    for found in typed.values():
        is_telemetry[found] = True
    return DecodedFrames(tick, index.t_s[t_keep], values, t_keep, status, bad + bad_status, truth,
                         np.nonzero(~is_telemetry)[0])


__all__ = [
    "MAX_INT_DIGITS", "N_VALUES", "R_SENTENCE", "TELEMETRY_TYPES", "TRUTH_COLUMNS", "TRUTH_SENTENCE", "T_SENTENCE",
    "DecodedFrames", "FrameIndex", "IntSentence",
    "decode_frames", "decode_int_sentence", "decode_status_frames", "frames_of_type", "join_by_tick",
    "unwrap_ticks",
]
