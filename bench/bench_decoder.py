"""Decode rate of ``protocol.uart.FrameDecoder`` (with checksums) on realistic telemetry.

The stream is what a gimbal sends at 100 Hz: a ``$T`` + ``$R`` pair per tick and a ``$S``
once a second, with values drawn from a seeded generator.  It is fed in chunks the size a
serial reader gets.  Figures are printed side by side, in the same run, with:

* a naive reference: ``bytes.split`` into lines and ``int`` of every field, no checksum,
  no grammar checks (what a hand-written parser would do);
* the full host path ``FrameDecoder.feed`` + ``messages.decode_reply`` (samples in SI);
* the device side: ``encode_telemetry_t`` + ``encode_telemetry_r`` pairs per second, as a
  multiple of the 100 Hz control loop.

The goal is >= 300x the frame rate of a saturated 921600-baud link (~760 frames/s,
``../shared/TOOLCHAIN.md``).  Run::

    .venv/bin/python bench/bench_decoder.py [--ticks 5000] [--repeat 15]
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.uart import FrameDecoder  # noqa: E402
from protocol.uart import messages as m  # noqa: E402

SATURATED_921600_FRAMES_S = 760.0


def make_stream(ticks: int, seed: int = 0) -> tuple[bytes, int]:
    rng = random.Random(seed)

    def vec(lo, hi):
        return [rng.uniform(lo, hi) for _ in range(3)]

    parts = []
    frames = 0
    for tick in range(ticks):
        parts.append(m.encode_telemetry_t(tick, vec(-3, 3), vec(-8, 8), vec(-8, 8), vec(-3, 3), vec(-1000, 1000)))
        parts.append(m.encode_telemetry_r(tick, vec(-3, 3), vec(-8, 8)))
        frames += 2
        if tick % 100 == 0:
            parts.append(m.encode_status(tick, "ATT", True, 12.1, tick // 1000, 0))
            frames += 1
    return b"".join(parts), frames


def chunks(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


def naive(pieces: list[bytes]) -> int:
    """Line split + int of every field, no checksum: the reference."""
    n = 0
    tail = b""
    for piece in pieces:
        lines = (tail + piece).split(b"\n")
        tail = lines.pop()
        for line in lines:
            star = line.find(b"*")
            fields = line[1:star].split(b",")
            if fields[0] in (b"T", b"R"):
                [int(x) for x in fields[1:]]
            n += 1
    return n


def decoder_only(pieces: list[bytes]) -> int:
    dec = FrameDecoder()
    n = 0
    for piece in pieces:
        n += len(dec.feed(piece))
    assert dec.dropped_total == 0
    return n


def decoder_and_messages(pieces: list[bytes]) -> int:
    dec = FrameDecoder()
    decode = m.decode_reply
    n = 0
    for piece in pieces:
        for frame in dec.feed(piece):
            decode(frame)
            n += 1
    return n


def best_rates(fns, arg, expected: int, repeat: int) -> list[float]:
    """Best-of-``repeat`` frames/s of each function, runs interleaved round-robin.

    Interleaving puts every method under the same share of a busy machine, so the
    ratios stay meaningful even when the absolute figures move.
    """
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            got = fn(arg)
            best[i] = min(best[i], time.perf_counter() - t0)
            if got != expected:
                raise SystemExit(f"{fn.__name__}: {got} frames, expected {expected}")
    return [expected / b for b in best]


def encode_rate(ticks: int, repeat: int) -> float:
    rng = random.Random(1)
    vals = [[rng.uniform(-3, 3) for _ in range(3)] for _ in range(5)]
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for tick in range(ticks):
            m.encode_telemetry_t(tick, vals[0], vals[1], vals[2], vals[3], vals[4])
            m.encode_telemetry_r(tick, vals[0], vals[1])
        best = min(best, time.perf_counter() - t0)
    return ticks / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000, help="control ticks of telemetry (default 5000)")
    ap.add_argument("--repeat", type=int, default=15, help="best of N interleaved runs (default 15)")
    args = ap.parse_args()
    data, frames = make_stream(args.ticks)
    print(f"stream: {frames} frames, {len(data)} bytes ({len(data) / frames:.1f} B/frame), best of {args.repeat}")
    print(f"{'chunk B':>8} {'naive split+int':>17} {'FrameDecoder':>14} {'x760/s':>8} {'vs naive':>9} "
          f"{'+decode_reply':>14} {'x760/s':>8}")
    for size in (64, 512, 4096, 65536):
        pieces = chunks(data, size)
        r_naive, r_dec, r_full = best_rates((naive, decoder_only, decoder_and_messages), pieces, frames,
                                            args.repeat)
        print(f"{size:>8} {r_naive:>15,.0f}/s {r_dec:>12,.0f}/s {r_dec / SATURATED_921600_FRAMES_S:>7.0f}x "
              f"{r_dec / r_naive:>8.2f}x {r_full:>12,.0f}/s {r_full / SATURATED_921600_FRAMES_S:>7.0f}x")
    r_enc = encode_rate(args.ticks, args.repeat)
    print(f"device encode $T+$R: {r_enc:,.0f} pairs/s = {r_enc / 100:.0f}x real time at 100 Hz")


if __name__ == "__main__":
    main()
