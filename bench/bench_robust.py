"""Throughput of ``kardan robust``: simulated seconds per wall second per worker, 1 -> 2 workers, Dask overhead.

    python bench/bench_robust.py [--cases 8] [--repeat 2] [--file assets/tests/seed.toml]

Side by side in one run on the same cases (a grid over payload and supply, factory gains):

* a plain loop in this process (``SweepRunner(workers=0)``): the reference;
* the same plain loop with the firmware's Python tick (``KARDAN_FASTFW=0``: the reference
  ``plant.firmware.Firmware`` instead of the compiled ``plant.fastfw`` tick), old against new;
* Dask ``LocalCluster`` with 1 worker, then with 2 (one thread each), every worker warmed
  (imports, compiled kernels loaded) on all workers at once before the clock starts.

The configurations run in turn ``--repeat`` times (interleaved, so that a change of
the machine's load hits all of them); the best wall time of each is kept.  Prints the
simulated seconds per wall second per worker (goal >= 300x, firmware included), the
2-worker speed-up over 1 worker (goal >= 1.7x), Dask's overhead against the plain loop
(1 worker vs the loop; goal <= 10 %), the CPU-time rate of the loop (what one core gives,
which a loaded machine changes less than wall time) and the load average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from app.core.experiments import load_test_file
    from app.core.robust import SweepRunner, grid_cases, parse_vary, sweep_jobs
    from app.core.robust.engine import run_batch
    from plant.params import load_params

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=8, help="cases per configuration (even; default 8)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of the configurations (default 2)")
    ap.add_argument("--file", default="assets/tests/seed.toml")
    args = ap.parse_args()
    _meta, specs = load_test_file(args.file)
    n = max(2, args.cases)
    cases = grid_cases([parse_vary(f"payload_kg=0:0.5:{n // 2}"), parse_vary("vbat_v=14:17:2")])
    jobs = sweep_jobs([("factory", None)], cases)
    base = load_params()
    load0 = os.getloadavg()
    run_batch([s.as_dict() for s in specs], base, jobs[:1], 0)  # compiled kernels loaded outside the clock
    ceiling = _device_alone(base)
    with _python_firmware():
        ceiling_py = _device_alone(base)

    configs = (("plain loop", 0), ("loop, Python fw", 0), ("dask 1 worker", 1), ("dask 2 workers", 2))
    runners = {label: SweepRunner(workers=w).__enter__() for label, w in configs}
    best: dict[str, tuple[float, float, int, float, float]] = {}
    try:
        for runner in runners.values():
            runner.warm_up()
        for _ in range(max(1, args.repeat)):
            for label, workers in configs:
                c0 = time.process_time()
                with _python_firmware(label == "loop, Python fw"):
                    out = runners[label].run(specs, base, jobs, 0)
                cpu = time.process_time() - c0
                sim_s = sum(r["sim_s"] for r in out.rows)
                errors = [r["error"] for r in out.rows if r.get("error")]
                if errors:
                    print(f"{label}: {len(errors)} cases raised: {errors[0]}")
                in_task = sum(r.get("wall_s", 0.0) for r in out.rows)
                if label not in best or out.wall_s < best[label][0]:
                    best[label] = (out.wall_s, sim_s, max(1, workers), cpu, in_task)
    finally:
        for runner in runners.values():
            runner.__exit__(None, None, None)
    load1 = os.getloadavg()
    print(f"{len(jobs)} cases of {args.file} ({sim_s / len(jobs):.1f} simulated s each), best of {args.repeat}")
    print(f"load average (1, 5, 15 min): before {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f}, "
          f"after {load1[0]:.1f} {load1[1]:.1f} {load1[2]:.1f} on {os.cpu_count()} cores")
    print(f"{'configuration':<16} {'wall s':>8} {'sim s / wall s / worker':>25}")
    for label, (wall, sim, w, _cpu, _in) in best.items():
        print(f"{label:<16} {wall:8.2f} {sim / wall / w:24.0f}x")
    loop_wall, loop_sim, _, loop_cpu, _ = best["plain loop"]
    _, py_sim, _, py_cpu, _ = best["loop, Python fw"]
    print(f"plain loop CPU time: {loop_cpu:.2f} s -> {loop_sim / loop_cpu:.0f}x real time per CPU second "
          f"(Python firmware tick: {py_sim / py_cpu:.0f}x)")
    print(f"physics + firmware alone (a direct gimbal holding JPOS, no test, no telemetry log): "
          f"{ceiling:.0f}x real time per CPU second (Python firmware tick: {ceiling_py:.0f}x)")
    w1, w2 = best["dask 1 worker"][0], best["dask 2 workers"][0]
    print(f"scaling 1 -> 2 workers: {w1 / w2:.2f}x (goal >= 1.7x)")
    print(f"Dask overhead (1 worker vs plain loop): {100 * (w1 - loop_wall) / loop_wall:+.1f} % (goal <= 10 %)")
    for label in ("dask 1 worker", "dask 2 workers"):
        wall, _sim, w, _cpu, in_task = best[label]
        print(f"{label}: time outside the cases (scheduling, transfer, idle) "
              f"{100 * (wall * w - in_task) / (wall * w):.1f} % of worker time")
    return 0


@contextlib.contextmanager
def _python_firmware(on: bool = True):
    """``KARDAN_FASTFW=0`` while on: devices built meanwhile run the reference Python tick."""
    old = os.environ.get("KARDAN_FASTFW")
    if on:
        os.environ["KARDAN_FASTFW"] = "0"
    try:
        yield
    finally:
        if on:
            if old is None:
                del os.environ["KARDAN_FASTFW"]
            else:
                os.environ["KARDAN_FASTFW"] = old


def _device_alone(base, ticks: int = 3000) -> float:
    """Simulated s per CPU s of the device's tick alone: the ceiling of a case's rate."""
    from app.core.links.direct import DirectClient

    client = DirectClient(base)
    client.set_telemetry_rate(100)
    client.set_setpoint("JPOS", (0.2, 0.1, 0.3))
    client.wait_ticks(200)
    c0 = time.process_time()
    client.wait_ticks(ticks)
    cpu = time.process_time() - c0
    client.close()
    return ticks * 0.01 / cpu


if __name__ == "__main__":
    raise SystemExit(main())
