"""Time a full ``kardan tune`` (identify, design, verify) on the lock-step simulator.

    PYTHONPATH=. python bench/bench_tune.py [--axis pitch ...] [--seed 0]

Prints the device time the tune used, the wall time, and device seconds per wall second.
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main() -> int:
    from app.core.links import open_client
    from app.core.tuning.autotune import run_tune

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axis", action="append", choices=("yaw", "roll", "pitch"), default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    axes = tuple(args.axis or ("yaw", "roll", "pitch"))
    with tempfile.TemporaryDirectory() as tmp:
        client = open_client("sim", seed=args.seed, record=False)
        try:
            client.wait_ticks(1)  # the simulator's JIT warm-up is not the tune's time
            t0 = time.perf_counter()
            out = run_tune(client, axes=axes, log_dir=tmp)
            wall = time.perf_counter() - t0
        finally:
            client.close()
    print(f"kardan tune {' '.join(axes)}: device {out.device_s:.1f} s, wall {wall:.1f} s, "
          f"{out.device_s / wall:.2f} device s per wall s; verified: {out.passed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
