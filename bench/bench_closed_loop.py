"""Closed-loop real-time factor of the simulated gimbal, single core.

Run: ``.venv/bin/python bench/bench_closed_loop.py [--seconds 20]`` (or ``--chatter`` for the
ERRATA section 4 table of docs/firmware.md).

Every case simulates the same device seconds and prints its real-time factor
(device seconds per wall second) next to the reference measured in the same run: the
plant alone (10 physics steps + one sensor read + a duty write per 10 ms tick, no
firmware).  Goal of issue 3: the closed loop (plant + sensors + firmware + telemetry
encoding) at >= 200x.  Shared machines vary by +/-20 %: read the ratios, not the absolutes.
The cases send what a real device sends; the simulator-only ``$TRUTH`` sentence (on by
default on the simulated gimbal) is switched off there and measured in cases of its own.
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


SEED_SINES = (("PITCH", 5.0), ("ROLL", 2.0), ("YAW", 1.215))  # seed Figs 3.9-3.11, 10 deg


def _stabilise(params, gains, gyro_ema: float, axis: str, hz: float, ticks: int):
    """ATT hold under a 10 deg base sine; returns (peak error deg, flip %, saturated %)."""
    import numpy as np

    from plant.device import SimulatedGimbal

    dev = SimulatedGimbal(params, seed=1)
    fw = dev.firmware
    fw.gyro_ema = gyro_ema
    for key, gain in gains.items():
        fw.set_gain(key, gain)
    fw.calibrate()
    dev.advance_ticks(101)
    fw.set_setpoint("ATT", (0.0, 0.0, 0.0))
    dev.advance_ticks(100)
    fw.sim_base(axis, math.radians(10.0), hz)
    k = ("YAW", "ROLL", "PITCH").index(axis)
    err, duty = [], []
    for _ in range(ticks):
        dev.advance_ticks(1)
        err.append(dev.sim.camera_attitude_rad()[k])
        duty.append(fw.motor_permille[k])
    d = np.array(duty[-200:])
    return (np.degrees(np.abs(err[-200:])).max(), np.mean(np.sign(d[1:]) * np.sign(d[:-1]) < 0) * 100,
            np.mean(np.abs(d) >= 1000) * 100)


def chatter(seconds: float = 3.0) -> None:
    """ERRATA section 4 at 100 Hz: both presets x both gain columns x raw/filtered gyro.

    ATT hold at alpha_d = 0 after ``$CAL``; a 10 deg base sine about one axis at the seed's
    frequency; over the last 2 s: the peak camera attitude error about that axis, and on
    that axis's motor the share of samples where the duty flips sign and where it is
    saturated (+/-1000).  "raw" feeds the gyro to the velocity loop as (3.4) does; "filtered"
    is the firmware default (``GYRO_EMA``).
    """
    import numpy as np

    from plant.device import SimulatedGimbal
    from plant.firmware import GYRO_EMA
    from plant.fw_gains import seed_hardware_gains, seed_simulation_gains
    from plant.params import load_params

    presets = (("default (armature)", "assets/gimbal.toml"),
               ("seed-faithful (armature 0)", "assets/gimbal-seed-faithful.toml"))
    columns = (("hardware", seed_hardware_gains()), ("simulation", seed_simulation_gains()))
    ticks = int(seconds * 100)
    print(f"{'preset':28s} {'gains':10s} {'gyro':8s} {'axis':6s} {'Hz':>6s} {'err deg':>8s} {'flip %':>7s}"
          f" {'sat %':>6s}")
    for pname, path in presets:
        params = load_params(path)
        for gname, gains in columns:
            for gyro, gyro_ema in (("raw", 1.0), ("filtered", GYRO_EMA)):
                for axis, hz in SEED_SINES:
                    err, flips, sat = _stabilise(params, gains, gyro_ema, axis, hz, ticks)
                    print(f"{pname:28s} {gname:10s} {gyro:8s} {axis:6s} {hz:6.3f} {err:8.2f} {flips:7.1f}"
                          f" {sat:6.1f}", flush=True)
    print("\nJPOS step of pi/4 from 0, factory (hardware) gains; over the last 1 s of 3 s:")
    print(f"{'preset':28s} {'axis':6s} {'peak':>7s} {'mean':>7s} {'p-p':>7s} {'flip %':>7s} {'sat %':>6s}")
    for pname, path in presets:
        params = load_params(path)
        for k, axis in enumerate(("YAW", "ROLL", "PITCH")):
            dev = SimulatedGimbal(params, seed=1)
            target = [0.0, 0.0, 0.0]
            target[k] = math.pi / 4
            dev.firmware.set_setpoint("JPOS", target)
            th, duty = [], []
            for _ in range(300):
                dev.advance_ticks(1)
                th.append(dev.sim.theta_rad[k])
                duty.append(dev.firmware.motor_permille[k])
            th, d = np.array(th), np.array(duty[-100:])
            flips = np.mean(np.sign(d[1:]) * np.sign(d[:-1]) < 0) * 100
            sat = np.mean(np.abs(d) >= 1000) * 100
            tail = th[-100:]
            print(f"{pname:28s} {axis:6s} {th.max():7.3f} {tail.mean():7.3f} {np.ptp(tail):7.3f} {flips:7.1f}"
                  f" {sat:6.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="device seconds per case (default 20)")
    ap.add_argument("--repeats", type=int, default=3, help="best of N (default 3)")
    ap.add_argument("--chatter", action="store_true",
                    help="instead: ERRATA section 4 chatter table (presets x gain columns at 100 Hz)")
    args = ap.parse_args(argv)
    if args.chatter:
        chatter()
        return 0
    ticks = int(args.seconds * 100)

    from app.core.links import open_client
    from plant.device import SimulatedGimbal
    from protocol.uart.codec import encode_frame

    def plant_alone(base: bool = False):
        dev = SimulatedGimbal(seed=1)
        sim = dev.sim
        if base:
            sim.set_base_motion("PITCH", math.radians(10.0), 5.0)

        def run():
            for _ in range(ticks):
                sim.step(10)
                sim.read_sensors()
                sim.set_duty_permille((0, 0, 0))
        return run

    def device(mode: str, *, fixed_point: bool = False, trate: int = 50, base: bool = False, truth: bool = False):
        dev = SimulatedGimbal(seed=1, fixed_point=fixed_point, truth=truth)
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

    def client_lockstep(truth: bool = False):
        c = open_client("sim", seed=1, record=False)  # recording is bench_session's business
        c.sim_truth(truth)
        c.set_setpoint("ATT", (0.1, 0.05, -0.1))

        def run():
            for _ in range(ticks // 10):
                c.wait_ticks(10)
        return run, c

    cases = [
        ("plant alone (reference)", plant_alone()),
        ("plant alone + 5 Hz base", plant_alone(base=True)),
        ("closed loop JPOS, $T/$R 50 Hz", device("JPOS")),
        ("closed loop ATT + 5 Hz base, 100 Hz", device("ATT", trate=100, base=True)),
        ("closed loop ATT, IQ24 fixed point", device("ATT", fixed_point=True)),
        ("closed loop IDLE, telemetry off", device("IDLE", trate=0)),
        ("closed loop JPOS, 50 Hz + $TRUTH (sim only)", device("JPOS", truth=True)),
    ]
    run_client, client = client_lockstep()
    run_truth, client_truth = client_lockstep(truth=True)
    cases.append(("lock-step sim link incl. UartClient decode", run_client))
    cases.append(("... the same + $TRUTH (sim only)", run_truth))
    print(f"closed-loop bench: {args.seconds:g} device s per case, best of {args.repeats}")
    ref = None
    cases[0][1]()  # warm-up (JIT-compiled kernels, caches)
    try:
        for name, fn in cases:
            wall = _best_of(fn, args.repeats)
            rtf = args.seconds / wall
            ref = ref or rtf
            us_tick = wall / ticks * 1e6
            print(f"  {name:45s} {rtf:8.0f}x real time  {us_tick:6.1f} us/tick  {rtf / ref:5.2f} of reference")
    finally:
        client.close()
        client_truth.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
