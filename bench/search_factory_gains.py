"""How the simulated gimbal's factory gains were found (docs/test-metrics.md "Factory gains").

A grid search on the lock-step simulator, default preset: for each candidate velocity PI of
one axis (both directions alike; position K stays 40, the other axes keep the seed's
hardware column) the seed test file's tests of that axis are run with the new limits, and a
candidate is kept when every test passes and no position step limit-cycles.  The kept
candidates of all axes are then checked together on seeds 0-2 and at rest at three poses
(peak-to-peak of every joint over 3 s after 3 s of hold, in encoder counts; at most 2).

    .venv/bin/python bench/search_factory_gains.py pitch --k 0.06,0.08,0.1,0.12,0.15,0.2,0.25 --ti 0.01,0.02,0.03,0.05
    .venv/bin/python bench/search_factory_gains.py yaw --k 1.0,1.5,2.0 --ti 0.05,0.1,0.2
    .venv/bin/python bench/search_factory_gains.py check            # the factory set as shipped

Each candidate takes about 1 s (an axis's 5 tests, 20 s of device time).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.core.experiments import TestEngine, _Collector, load_test_file  # noqa: E402
from app.core.links import open_client  # noqa: E402
from assets import asset_path  # noqa: E402
from plant.fw_gains import factory_gains, seed_hardware_gains  # noqa: E402
from protocol.types import Gain, GainKey  # noqa: E402

COUNT_RAD = 2 * math.pi / 1024
POSES = ((0.0, 0.0, 0.0), (0.5, 0.5, 0.5), (-0.5, -0.5, -0.5))


def run_tests(gains, specs, seed=0):
    client = open_client("sim", seed=seed, record=False)
    try:
        for key, gain in gains.items():
            client.set_gain(key, gain)
        with TestEngine(client) as engine:
            return engine.run_all(specs)
    finally:
        client.close()


def rest_counts(gains, pose, seed=0) -> float:
    """Largest joint peak-to-peak (encoder counts) over 3 s at rest after 3 s of hold."""
    import numpy as np

    client = open_client("sim", seed=seed, record=False)
    collector = _Collector()
    try:
        for key, gain in gains.items():
            client.set_gain(key, gain)
        client.add_listener(collector)
        client.set_telemetry_rate(100)
        client.set_setpoint("JPOS", pose)
        client.wait_ticks(300)
        tick = client.last_tick
        client.wait_ticks(300)
        theta = collector.series(tick).theta
        return float(np.max(np.ptp(theta, axis=0)) / COUNT_RAD)
    finally:
        client.close()


def verdict(results) -> str:
    fails = [r.spec.name for r in results if not r.passed]
    cycles = [r.spec.name for r in results if r.metrics.get("limit_cycle")]
    return "PASS" if not fails and not cycles else f"fails {fails} limit cycles {cycles}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("axis", choices=("yaw", "roll", "pitch", "check"))
    ap.add_argument("--k", default="", help="comma-separated K values")
    ap.add_argument("--ti", default="", help="comma-separated Ti values, s")
    ap.add_argument("--file", default=str(asset_path("tests", "seed.toml")))
    args = ap.parse_args()
    _, specs = load_test_file(args.file)
    if args.axis == "check":
        gains = factory_gains()
        for seed in (0, 1, 2):
            rest = [rest_counts(gains, p, seed) for p in POSES]
            print(f"seed {seed}: {verdict(run_tests(gains, specs, seed))}; at rest max "
                  f"{max(rest):.2f} counts p2p")
        return 0
    mine = [s for s in specs if s.axis == args.axis]
    for k, ti in itertools.product((float(x) for x in args.k.split(",")), [float(x) for x in args.ti.split(",")]):
        gains = dict(seed_hardware_gains())
        gains.update({GainKey("VEL", args.axis.upper(), d): Gain(k, ti, 0.0) for d in "PN"})
        print(f"K={k:g} Ti={ti:g}: {verdict(run_tests(gains, mine))}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
