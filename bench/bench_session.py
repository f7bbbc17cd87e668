"""Session recording, export and the test engine: speed next to references from the same run.

    .venv/bin/python bench/bench_session.py [--minutes 60] [--skip-seed]

1. open + index a synthetic 1 h session at 100 Hz ($T+$R pairs, 720 k frames; goal <= 1 s),
   next to just reading its bytes and a naive per-record ``struct`` walk;
2. CSV export of it (goal <= 5 s), next to per-value ``%`` formatting of the same columns;
3. ``assets/tests/seed.toml`` on the lock-step simulated gimbal (goal >= 100x real time), next
   to the simulated device alone in closed loop with 100 Hz telemetry for the same number of
   ticks (the ceiling: no client decoding), and the same run recorded (as ``kardan test`` does).

Numbers on shared machines vary by about +/-20 %: read the ratios, not the absolutes.
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _t(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def naive_walk(path: Path) -> int:
    """Reference: a per-record Python walk over the same chunks (what a simple reader costs)."""
    from app.core.recording import CHUNK_HEADER, MAGIC, RECORD_DTYPE

    data = path.read_bytes()
    pos = len(MAGIC)
    rec = struct.Struct("<dBBHI")
    n = 0
    offsets = []
    while pos + CHUNK_HEADER.size <= len(data):
        _m, count, body_len, _crc = CHUNK_HEADER.unpack_from(data, pos)
        table = pos + CHUNK_HEADER.size
        off = table + count * RECORD_DTYPE.itemsize
        for i in range(count):
            _t_s, _kind, _f, _r, length = rec.unpack_from(data, table + i * RECORD_DTYPE.itemsize)
            offsets.append(off)
            off += length
            n += 1
        pos = table + body_len
    return n


def bench_session(minutes: float) -> None:
    import numpy as np

    from app.core import export, recording
    from tests.support.synthetic import write_synthetic_session  # the tests' generator, same data

    n = int(minutes * 60 * 100)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hour.kdlog"
        t_gen, _ = _t(lambda: write_synthetic_session(path, n))
        size_mb = path.stat().st_size / 1e6
        print(f"synthetic session: {minutes:g} min at 100 Hz, {2 * n} $T/$R frames, {size_mb:.1f} MB "
              f"(generated in {t_gen:.1f} s)")
        t_read, _ = _t(path.read_bytes)
        t_open, session = _t(lambda: recording.open_session(path))
        t_naive, n_naive = _t(lambda: naive_walk(path))
        assert n_naive == len(session)
        print(f"open + index:      {t_open:6.3f} s  (goal <= 1 s)   | read bytes only {t_read:6.3f} s"
              f" | naive per-record walk {t_naive:6.3f} s ({t_naive / t_open:.1f}x slower)")
        t_dec, telem = _t(lambda: recording.decode_telemetry(session))
        t_csv, text = _t(lambda: export.csv_text(telem))
        out = Path(tmp) / "hour.csv"
        t_total, _ = _t(lambda: export.export_session(path, "csv", out))
        cols = [telem.columns[c] for c in recording.COLUMNS]
        fmt = ",".join("%.2f" if c == "t_s" else "%d" if c == "tick" or c.endswith("permille") else
                       "%.6f" if c == "t_rx_s" else "%.4f" for c in recording.COLUMNS)
        arr = np.column_stack(cols)
        t_ref, ref = _t(lambda: "\n".join(fmt % tuple(r) for r in arr.tolist()))
        print(f"csv export total:  {t_total:6.3f} s  (goal <= 5 s)   | of which decode {t_dec:.3f} s, "
              f"format {t_csv:.3f} s | per-value % formatting {t_ref:.3f} s ({t_ref / t_csv:.1f}x slower)")
        print(f"csv size:          {out.stat().st_size / 1e6:.1f} MB, {len(telem)} rows")
        del text, ref


def bench_seed() -> None:
    from app.core.experiments import TestEngine, load_test_file
    from app.core.links import make_sim_device, open_client

    _meta, specs = load_test_file(REPO / "assets/tests/seed.toml")
    # Warm up the JIT kernels so both numbers below measure steady state.
    warm = open_client("sim", record=False)
    warm.wait_ticks(50)
    warm.close()
    client = open_client("sim", record=False)
    start_tick = client.wait_ticks(1)
    t_run, results = _t(lambda: TestEngine(client).run_all(specs))
    device_s = (client.last_tick - start_tick) * 0.01
    client.close()
    with tempfile.TemporaryDirectory() as tmp:
        rec_client = open_client("sim", log_dir=tmp)  # as `kardan test run` does: recorded
        start = rec_client.wait_ticks(1)
        t_rec, _ = _t(lambda: TestEngine(rec_client, recorder=rec_client.recorder).run_all(specs))
        rec_s = (rec_client.last_tick - start) * 0.01
        rec_client.close()
    # Ceiling: the simulated device alone, closed loop (ATT) with 100 Hz telemetry, its
    # output read and dropped - what is left when no client decodes anything.
    from protocol.uart.codec import encode_frame

    device = make_sim_device()
    device.uart_write(encode_frame("TRATE", ["100"]) + encode_frame("SP", ["ATT", "0", "0", "0"]))
    device.advance_ticks(10)
    device.uart_read()
    ticks = int(device_s * 100)

    def device_alone():
        for _ in range(ticks // 50):
            device.advance_ticks(50)
            device.uart_read()

    t_dev, _ = _t(device_alone)
    passed = sum(r.passed for r in results)
    print(f"seed test file:    {device_s:.1f} s device time in {t_run:.3f} s = {device_s / t_run:6.1f}x real time "
          f"(goal >= 100x), {passed}/{len(results)} passed | device alone, closed loop {device_s / t_dev:6.1f}x"
          f" | recorded {rec_s / t_rec:6.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--skip-seed", action="store_true")
    args = ap.parse_args()
    bench_session(args.minutes)
    if not args.skip_seed:
        bench_seed()


if __name__ == "__main__":
    main()
