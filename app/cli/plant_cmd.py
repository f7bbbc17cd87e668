"""``kardan plant ...``: the bare plant, without firmware (the seed's open-loop tests).

``kardan plant step --axis pitch --volts 8.5 --duration 2 [--csv FILE]`` applies a motor
voltage step (seed Figs 2.4-2.13) and prints the steady speed; ``--from-volts`` holds a first
voltage for ``--pre`` seconds before the step (the roll test is 5.1 -> 17 V).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys

import numpy as np

from app.cli import CliError

AXES = ("yaw", "roll", "pitch")


def register(sub) -> None:
    plant = sub.add_parser("plant", help="open-loop plant experiments (no firmware)")
    psub = plant.add_subparsers(dest="plant_command", metavar="PLANT_COMMAND")
    step = psub.add_parser("step", help="motor voltage step on one axis; prints the steady speed")
    step.add_argument("--axis", required=True, choices=AXES)
    step.add_argument("--volts", type=float, required=True, help="step voltage (V), sign = direction")
    step.add_argument("--from-volts", type=float, default=0.0, help="voltage held before the step (V)")
    step.add_argument("--pre", type=float, default=None,
                      help="seconds at --from-volts before the step (default 1 s when --from-volts is set, else 0)")
    step.add_argument("--duration", type=float, default=2.0, help="seconds after the step")
    step.add_argument("--csv", metavar="FILE", help="write the 1 kHz trace here")
    step.add_argument("--params", metavar="FILE", help="parameter file or preset (physical, seed-faithful)")
    step.add_argument("--dt", type=float, default=1e-3, help="integration step, s (default 1 ms)")
    step.add_argument("--no-friction", action="store_true", help="switch Table 2.1 friction off")
    step.set_defaults(func=run_step)
    plant.set_defaults(func=lambda args: plant.print_help() or 2)


def run_step(args: argparse.Namespace) -> int:
    from plant.params import load_params
    from plant.simulator import Simulator

    params = load_params(args.params)
    k = AXES.index(args.axis)
    v_batt = params.V_batt
    for name, volts in (("--volts", args.volts), ("--from-volts", args.from_volts)):
        if not math.isfinite(volts) or abs(volts) > v_batt:
            raise CliError(f"{name} {volts} V is beyond the supply (+/-{v_batt:g} V)")
    if not (0 < args.duration <= 3600):
        raise CliError("--duration must be in (0, 3600] s")
    if not (1e-5 <= args.dt <= 1e-2):
        raise CliError("--dt must be between 1e-5 and 1e-2 s")
    pre_s = args.pre if args.pre is not None else (1.0 if args.from_volts != 0.0 else 0.0)
    if pre_s < 0:
        raise CliError("--pre must be >= 0")

    sim = Simulator(params, dt_s=args.dt, noise_scale=0.0, friction=not args.no_friction)
    n_pre = int(round(pre_s / args.dt))
    n_post = int(round(args.duration / args.dt))
    rows = np.empty((n_pre + n_post + 1, 8))

    def duty_of(volts: float) -> list[float]:
        d = [0.0, 0.0, 0.0]
        d[k] = volts / v_batt * 1000.0
        return d

    def record(i: int, volts: float) -> None:
        th, om = sim.theta_rad, sim.omega_rad_s
        rows[i] = (sim.t_s - pre_s, volts, th[0], th[1], th[2], om[0], om[1], om[2])

    sim.set_duty_permille(duty_of(args.from_volts))
    record(0, args.from_volts)
    for i in range(n_pre):
        sim.step(1)
        record(i + 1, args.from_volts)
    sim.set_duty_permille(duty_of(args.volts))
    for i in range(n_post):
        sim.step(1)
        record(n_pre + i + 1, args.volts)

    post = rows[n_pre + 1:]
    omega = post[:, 5 + k]
    tail = omega[int(len(omega) * 0.8):]
    steady = float(np.mean(tail))
    start = float(rows[n_pre, 5 + k])
    target = start + 0.632 * (steady - start)
    reached = np.nonzero((omega - target) * np.sign(steady - start) >= 0)[0]
    tau_s = float(post[reached[0], 0]) if len(reached) else float("nan")

    print(f"plant step on {args.axis}: {args.from_volts:g} V -> {args.volts:g} V "
          f"(duty {duty_of(args.from_volts)[k]:.0f} -> {duty_of(args.volts)[k]:.0f} permille of {v_batt:g} V), "
          f"{args.duration:g} s after {pre_s:g} s pre-step, dt {args.dt * 1e3:g} ms, "
          f"friction {'off' if args.no_friction else 'on'}, params {params.name}")
    print(f"  speed before step   {start:+.4f} rad/s")
    print(f"  steady speed        {steady:+.4f} rad/s  (mean of the last 20 % of the run)")
    print(f"  63 % rise time      {tau_s * 1e3:.1f} ms")
    final_rad = float(post[-1, 2 + k])
    stop = params.end_stops[k]
    at_stop = " (at its mechanical end stop)" if not stop.min_rad < final_rad < stop.max_rad else ""
    print(f"  final angle         {final_rad:+.4f} rad{at_stop}, end stops {stop.min_rad:+.3f} .. "
          f"{stop.max_rad:+.3f} rad")
    if args.csv:
        try:
            with open(args.csv, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["t_s", "volts_v", "theta_yaw_rad", "theta_roll_rad", "theta_pitch_rad",
                            "omega_yaw_rad_s", "omega_roll_rad_s", "omega_pitch_rad_s"])
                w.writerows(np.round(rows, 9).tolist())
        except OSError as exc:
            raise CliError(f"cannot write {args.csv}: {exc.strerror}") from None
        print(f"  trace               {args.csv} ({len(rows)} rows at {1 / args.dt:g} Hz)")
    sys.stdout.flush()
    return 0
