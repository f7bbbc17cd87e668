"""Bit-identity check of the device tick: digests of a fixed lock-step scenario's output.

    python bench/fw_equivalence.py [--seconds 30] [--save FILE | --check FILE]

One scenario (the default preset; $CAL, JPOS steps, a gain change, ATT under base motion,
RATE and JVEL setpoints that expire, DUTY, STOP, back to ATT) is played at fixed ticks on

* ``SimulatedGimbal`` (the UART byte port): every byte ``uart_read`` returns, and the true
  joint state (theta, omega as float64 bytes) after every tick;
* ``DirectGimbal`` (the batch link): the raw telemetry/truth log of its collector and every
  typed sample a listener gets;

each in floating point and in IQ24 (``fixed_point``), with noise on.  Prints one SHA-256
per run; ``--save`` writes them to a JSON file, ``--check`` compares against one (exit 1 on
any difference).  A speed change of the firmware, the sensors or the device bookkeeping
must leave every digest unchanged: save the digests on the tree before the change (e.g. a
``git worktree`` of ``main``), check them on the tree after it.

The digests are of this machine's numba build of the plant.  Every process runs the
kernels as numba's cache holds them (``plant.simulator.load_kernels``: with fastmath a fresh
compile differs from the cached code in the last bits), so the first run after a checkout
gives the same digests as the later ones; they are still of one build, which is why this
is a script and not a test with a stored digest.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.types import Gain, GainKey  # noqa: E402
from protocol.uart import messages as msg  # noqa: E402


def scenario(seconds: float) -> dict[int, list[msg.Command]]:
    """Commands by tick (the same for every run)."""
    ev: dict[int, list[msg.Command]] = {}

    def at(tick: int, *cmds: msg.Command) -> None:
        ev.setdefault(tick, []).extend(cmds)

    at(1, msg.TRate(100), msg.SimTruth(True))
    at(5, msg.Cal())
    at(150, msg.Setpoint("JPOS", (0.3, -0.2, 0.4)))
    at(400, msg.Setpoint("JPOS", (-0.5, 0.3, -0.3)))
    at(600, msg.GainSet(GainKey("VEL", "YAW", "P"), Gain(0.9, 0.05, 0.001)))
    at(650, msg.SimBase("PITCH", 0.1, 2.0), msg.SimBase("ROLL", 0.05, 3.0))
    at(700, msg.Setpoint("ATT", (0.1, 0.05, -0.1)))
    for t in range(1200, 1500, 20):
        at(t, msg.Setpoint("RATE", (0.3, 0.0, 0.1)))
    for t in range(1700, 1850, 30):
        at(t, msg.Setpoint("JVEL", (0.5, -0.3, 0.2)))
    at(1950, msg.Setpoint("DUTY", (100, -50, 30)))
    at(2000, msg.SimBase("PITCH", 0.0, 2.0), msg.TRate(33))
    at(2100, msg.Setpoint("JPOS", (0.0, 0.0, 0.0)))
    at(2300, msg.GainSet(GainKey("POS", "ROLL", "N"), Gain(6.0, 0.0, 0.0)), msg.TRate(100))
    at(2500, msg.Stop())
    at(2600, msg.Setpoint("ATT", (0.0, 0.1, 0.1)))
    at(2800, msg.SimBase("YAW", 0.2, 1.0))
    n = int(seconds * 100)
    return {t: c for t, c in ev.items() if t < n}


def run_uart(seconds: float, fixed_point: bool) -> str:
    from plant.device import SimulatedGimbal

    dev = SimulatedGimbal(seed=7, fixed_point=fixed_point)
    h = hashlib.sha256()
    events = scenario(seconds)
    for tick in range(int(seconds * 100)):
        for cmd in events.get(tick, ()):
            dev.uart_write(cmd.encode())
        dev.advance_ticks(1)
        h.update(dev.uart_read())
        h.update(dev.sim.theta_rad.tobytes())
        h.update(dev.sim.omega_rad_s.tobytes())
    return h.hexdigest()


def run_direct(seconds: float, fixed_point: bool) -> str:
    from app.core.links.direct import DirectClient

    client = DirectClient(seed=7, fixed_point=fixed_point)
    collector = client.series_collector()
    client.add_listener(collector)
    samples: list = []
    h = hashlib.sha256()
    events = scenario(seconds)
    n = int(seconds * 100)
    dev = client.device
    while dev.ticks < n:
        for cmd in events.get(dev.ticks, ()):
            client._request(cmd, object)
        if dev.ticks == 1000:  # a listener for a while: the typed-sample path too
            client.add_listener(lambda event, sample: samples.append((event, sample)))
        dev.advance_ticks(1)
        h.update(dev.sim.theta_rad.tobytes())
    h.update(repr(dev.telemetry_log).encode())
    h.update(repr(dev.truth_log).encode())
    h.update(repr(samples).encode())
    series = collector.series()
    for a in (series.tick, series.theta, series.omega_ref, series.motor, series.truth):
        h.update(a.tobytes())
    return h.hexdigest()


def digests(seconds: float) -> dict[str, str]:
    out = {}
    for fixed in (False, True):
        tag = "iq24" if fixed else "float"
        out[f"uart-{tag}"] = run_uart(seconds, fixed)
        out[f"direct-{tag}"] = run_direct(seconds, fixed)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--save")
    ap.add_argument("--check")
    args = ap.parse_args()
    got = digests(args.seconds)
    for k, v in got.items():
        print(f"{k:<14} {v}")
    if args.save:
        Path(args.save).write_text(json.dumps(got, indent=1))
    if args.check:
        want = json.loads(Path(args.check).read_text())
        bad = [k for k in want if want[k] != got.get(k)]
        print("IDENTICAL" if not bad else f"DIFFERENT: {', '.join(bad)}")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
