"""Closed-loop real-time factor of the simulated gimbal, single core.

Run: ``.venv/bin/python bench/bench_closed_loop.py [--seconds 20]``

Every case simulates the same device seconds and prints its real-time factor
(device seconds per wall second) next to the reference measured in the same run: the
plant alone (10 physics steps + one sensor read + a duty write per 10 ms tick, no
firmware).  Goal of issue 3: the closed loop (plant + sensors + firmware + telemetry
encoding) at >= 200x.  Shared machines vary by +/-20 %: read the ratios, not the absolutes.
"""

from __future__ import annotations

import argparse
import math
import time


def _best_of(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="device seconds per case (default 20)")
    ap.add_argument("--repeats", type=int, default=3, help="best of N (default 3)")
    args = ap.parse_args(argv)
    ticks = int(args.seconds * 100)

    from app.core.links import open_client
    from plant.device import SimulatedGimbal
    from protocol.uart.codec import encode_frame

    def plant_alone():
        dev = SimulatedGimbal(seed=1)
        sim = dev.sim

        def run():
            for _ in range(ticks):
                sim.step(10)
                sim.read_sensors()
                sim.set_duty_permille((0, 0, 0))
        return run

    def device(mode: str, *, fixed_point: bool = False, trate: int = 50, base: bool = False):
        dev = SimulatedGimbal(seed=1, fixed_point=fixed_point)
        dev.uart_write(encode_frame("TRATE", (str(trate),)))
        if base:
            dev.uart_write(encode_frame("SIM", ("BASE", "PITCH", "0.1745", "5")))
        if mode == "JPOS":
            dev.uart_write(encode_frame("SP", ("JPOS", "0.3", "0.2", "-0.2")))
        elif mode == "ATT":
            dev.uart_write(encode_frame("SP", ("ATT", "0.1", "0.05", "-0.1")))
        dev.advance_ticks(10)

        def run():
            dev.advance_ticks(ticks)
            dev.uart_read()  # what a host would take off the wire
        return run

    def client_lockstep():
        c = open_client("sim", seed=1)
        c.set_setpoint("ATT", (0.1, 0.05, -0.1))

        def run():
            for _ in range(ticks // 10):
                c.wait_ticks(10)
        return run, c

    cases = [
        ("plant alone (reference)", plant_alone()),
        ("closed loop JPOS, $T/$R 50 Hz", device("JPOS")),
        ("closed loop ATT + 5 Hz base, 100 Hz", device("ATT", trate=100, base=True)),
        ("closed loop ATT, IQ24 fixed point", device("ATT", fixed_point=True)),
        ("closed loop IDLE, telemetry off", device("IDLE", trate=0)),
    ]
    run_client, client = client_lockstep()
    cases.append(("lock-step sim link incl. UartClient decode", run_client))
    print(f"closed-loop bench: {args.seconds:g} device s per case, best of {args.repeats}")
    ref = None
    try:
        for name, fn in cases:
            fn() if ref is None else None  # warm-up of the reference (JIT, caches)
            wall = _best_of(fn, args.repeats)
            rtf = args.seconds / wall
            ref = ref or rtf
            us_tick = wall / ticks * 1e6
            print(f"  {name:45s} {rtf:8.0f}x real time  {us_tick:6.1f} us/tick  {rtf / ref:5.2f} of reference")
    finally:
        client.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
