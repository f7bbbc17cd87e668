"""Incremental, split-safe frame decoder of the UART protocol v1.

``FrameDecoder().feed(data)`` takes bytes as they arrive, in chunks of any size, and
returns the complete valid frames they finish.  It never raises and never stops:

* bytes outside frames (before a ``$``) are skipped and **not** counted;
* a frame is counted once, in exactly one of ``dropped_too_long`` (over 128 bytes ``$`` to
  ``\\n`` inclusive, ``\\r`` included), ``dropped_truncated`` (a new ``$`` before its
  ``\\n``), ``dropped_checksum`` (no ``*HH`` at the end, non-hex or wrong checksum) and
  ``dropped_grammar`` (TYPE not 1-8 of ``A-Z 0-9 ?``, or a non-printable byte or ``*``
  inside). A frame too long that is then cut by a ``$`` counts as too long.
* A field over 24 characters is *not* dropped here: the device answers it with
  ``NAK,<TYPE>,FIELDS`` (clarification 6), so it reaches the message layer.

The same input gives the same frames and the same counters whatever the chunking
(property-tested).  Scanning uses ``bytes.split``/``find`` and one big-integer XOR fold
per frame; see ``bench/bench_decoder.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from protocol.uart.codec import MAX_FRAME_BYTES, MAX_TYPE_CHARS, checksum

__all__ = ["Frame", "FrameDecoder"]


class Frame(NamedTuple):
    """One valid frame: ``type`` (``"GAIN?"``), ``fields`` (text), ``raw`` (the whole line)."""

    type: str
    fields: tuple[str, ...]
    raw: bytes


# Two hex digits of either case -> value.  A module-level expression, not a function: it runs
# at import, before mutation testing could switch a mutant of it on (every framing test covers it).
_HEX: dict[bytes, int] = {(a + b).encode(): int(a + b, 16)
                          for a in "0123456789abcdefABCDEF" for b in "0123456789abcdefABCDEF"}
# Bytes allowed between '$' and '*': printable ASCII except '$' and '*' (',' separates).
_BODY_DELETE = bytes(c for c in range(0x20, 0x7F) if c not in b"$*")
_TYPE_DELETE = b"ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789?"

DropListener = Callable[[str, bytes], None]
_new_frame = tuple.__new__  # builds a Frame without NamedTuple's keyword handling (2x faster)


class FrameDecoder:
    """Split-safe decoder of ``$TYPE,F...*HH[\\r]\\n`` frames with drop counters.

    Parameters
    ----------
    on_drop
        Optional ``callback(reason, raw)`` for every dropped frame; ``reason`` is one of
        ``"too_long"``, ``"truncated"``, ``"checksum"``, ``"grammar"``.  ``raw`` is the
        dropped bytes (at most the first 128 for a frame too long).
    accept_bare_cr
        Also end a frame at a lone ``\\r`` (a terminal's Enter key); off by default
        because the spec's grammar ends frames with ``\\n``.  For devices driven by hand.

    Attributes
    ----------
    frames, bytes_in, dropped_too_long, dropped_truncated, dropped_checksum, dropped_grammar
        Cumulative counters (``dropped_total`` is their drop sum).
    """

    __slots__ = (
        "_pending",
        "_types",
        "on_drop",
        "accept_bare_cr",
        "frames",
        "bytes_in",
        "dropped_too_long",
        "dropped_truncated",
        "dropped_checksum",
        "dropped_grammar",
    )

    def __init__(self, on_drop: DropListener | None = None, *, accept_bare_cr: bool = False) -> None:
        self._pending = b""  # bytes from the last '$' not yet ended by '\n'
        self._types: dict[bytes, str] = {}  # TYPE bytes already validated -> str
        self.on_drop = on_drop
        self.accept_bare_cr = accept_bare_cr
        self.frames = 0
        self.bytes_in = 0
        self.dropped_too_long = 0
        self.dropped_truncated = 0
        self.dropped_checksum = 0
        self.dropped_grammar = 0

    @property
    def dropped_total(self) -> int:
        """Every dropped frame, each counted once."""
        return self.dropped_too_long + self.dropped_truncated + self.dropped_checksum + self.dropped_grammar

    def reset(self) -> None:
        """Forget a partial frame (e.g. after reopening the port); counters are kept."""
        self._pending = b""

    def _drop(self, reason: str, raw: bytes) -> None:
        if reason == "too_long":
            self.dropped_too_long += 1
        elif reason == "truncated":
            self.dropped_truncated += 1
        elif reason == "checksum":
            self.dropped_checksum += 1
        else:
            self.dropped_grammar += 1
        if self.on_drop is not None:
            try:
                self.on_drop(reason, raw[:MAX_FRAME_BYTES])
            except Exception:  # a listener must not stop the decoder
                pass

    def _segments(self, chunk: bytes) -> bytes:
        """Resolve every '$'-segment of ``chunk`` except the last one; return the last one.

        ``chunk`` holds no '\\n'.  Earlier segments were cut short by a new '$'.
        """
        first = chunk.find(b"$")
        if first < 0:
            return b""
        parts = chunk[first:].split(b"$")
        # parts[0] is b"" (before the first '$'); parts[1:-1] were cut by the next '$'.
        for seg in parts[1:-1]:
            self._drop("too_long" if len(seg) + 1 >= MAX_FRAME_BYTES else "truncated", b"$" + seg)
        return b"$" + parts[-1]

    def feed(self, data: bytes) -> list[Frame]:
        """Decode ``data`` (any chunk of the stream); return the frames it completes."""
        if not data:
            return []
        self.bytes_in += len(data)
        if self.accept_bare_cr:
            data = data.replace(b"\r", b"\n")  # "\r\n" then ends a frame and an empty line
        if b"\n" not in data:  # fast path for small reads: nothing completes
            tail = self._pending + data
            if tail.rfind(b"$") != 0:
                tail = self._segments(tail)
            if len(tail) >= MAX_FRAME_BYTES:
                self._drop("too_long", tail)
                tail = b""
            self._pending = tail
            return []
        lines = (self._pending + data).split(b"\n")
        out: list[Frame] = []
        append = out.append
        hex_get = _HEX.get
        types_get = self._types.get
        from_bytes = int.from_bytes
        tail = lines.pop()
        ok = 0
        for line in lines:
            if line.rfind(b"$") != 0:  # not exactly one '$', at the start
                line = self._segments(line)
                if not line:
                    continue
            # Fast path for a valid frame with a known TYPE, the checks of _line() inlined;
            # anything else goes to _line(), which classifies the drop.
            n = len(line)
            end = n - 1 if line[-1] == 13 else n  # 13 = '\r' (optional)
            if n < MAX_FRAME_BYTES and end >= 4 and line[end - 3] == 42:  # 42 = '*'
                body = line[1 : end - 3]
                x = from_bytes(body, "little")
                x ^= x >> 512
                x ^= x >> 256
                x ^= x >> 128
                x ^= x >> 64
                x ^= x >> 32
                x ^= x >> 16
                x ^= x >> 8
                if hex_get(line[end - 2 : end]) == x & 0xFF and not body.translate(None, _BODY_DELETE):
                    comma = body.find(b",")
                    if comma < 0:
                        type_ = types_get(body)
                        fields = ()
                    else:
                        type_ = types_get(body[:comma])
                        fields = tuple(body[comma + 1 :].decode("ascii").split(","))
                    if type_ is not None:
                        ok += 1
                        append(_new_frame(Frame, (type_, fields, line + b"\n")))
                        continue
            self._line(line, out)
        self.frames += ok
        # The unfinished tail: resolve cut segments, keep the last one unless too long.
        if tail:
            if tail.rfind(b"$") != 0:
                tail = self._segments(tail)
            if len(tail) >= MAX_FRAME_BYTES:  # even with '\n' next it would be too long
                self._drop("too_long", tail)
                tail = b""
        self._pending = tail
        return out

    def _line(self, line: bytes, out: list[Frame]) -> None:
        """Check one ``$...`` line (without its '\\n') and append it to ``out`` if valid."""
        n = len(line)
        if n + 1 > MAX_FRAME_BYTES:
            self._drop("too_long", line)
            return
        end = n - 1 if line[-1] == 13 else n  # 13 = '\r' (optional)
        if end < 4 or line[end - 3] != 42:  # 42 = '*'; shortest frame is "$X*HH"
            self._drop("checksum", line)
            return
        expected = _HEX.get(line[end - 2 : end])
        body = line[1 : end - 3]
        if expected is None:
            self._drop("checksum", line)
            return
        # the slow path (drops, unknown types): the codec's checksum; only feed()'s fast path inlines it
        if checksum(body) != expected:
            self._drop("checksum", line)
            return
        if body.translate(None, _BODY_DELETE):  # a byte outside printable ASCII, or '*'
            self._drop("grammar", line)
            return
        comma = body.find(b",")
        type_b = body if comma < 0 else body[:comma]
        type_ = self._types.get(type_b)
        if type_ is None:
            if not (1 <= len(type_b) <= MAX_TYPE_CHARS) or type_b.translate(None, _TYPE_DELETE):
                self._drop("grammar", line)
                return
            type_ = type_b.decode("ascii")
            if len(self._types) < 256:  # bounded: random input must not grow it forever
                self._types[type_b] = type_
        fields = tuple(body[comma + 1 :].decode("ascii").split(",")) if comma >= 0 else ()
        self.frames += 1
        out.append(_new_frame(Frame, (type_, fields, line + b"\n")))
