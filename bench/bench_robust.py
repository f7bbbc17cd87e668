"""Throughput of ``kardan robust``: simulated seconds per wall second per worker, 1 -> 2 workers, Dask overhead.

    python bench/bench_robust.py [--cases 8] [--file assets/tests/seed.toml]

Side by side in one run on the same cases (a grid over payload and supply, factory gains):

* a plain loop in this process (``SweepRunner(workers=0)``): the reference;
* Dask ``LocalCluster`` with 1 worker, then with 2 (one thread each).

Prints the simulated seconds per wall second per worker (goal >= 300x, firmware included),
the 2-worker speed-up over 1 worker (goal >= 1.7x) and Dask's overhead against the plain loop
(1 worker vs the loop; goal <= 10 %).  Also the CPU-time rate of the loop (what one
uncontended core gives), which a loaded machine does not change as much as wall time.
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--file", default="assets/tests/seed.toml")
    args = ap.parse_args()
    _meta, specs = load_test_file(args.file)
    n = max(2, args.cases)
    cases = grid_cases([parse_vary(f"payload_kg=0:0.5:{n // 2}"), parse_vary("vbat_v=14:17:2")])
    jobs = sweep_jobs([("factory", None)], cases)
    base = load_params()
    run_batch([s.as_dict() for s in specs], base, jobs[:1], 0)  # JIT warm-up outside the clock

    results = {}
    for label, workers in (("plain loop", 0), ("dask 1 worker", 1), ("dask 2 workers", 2)):
        with SweepRunner(workers=workers) as runner:
            if workers:  # warm each worker (numba cache load, imports) before timing
                runner.run(specs, base, jobs[:workers], 0)
            c0 = time.process_time()
            out = runner.run(specs, base, jobs, 0)
            cpu = time.process_time() - c0
        sim_s = sum(r["sim_s"] for r in out.rows)
        results[label] = (out.wall_s, sim_s, max(1, workers), cpu)
        errors = [r["error"] for r in out.rows if r.get("error")]
        if errors:
            print(f"{label}: {len(errors)} cases raised: {errors[0]}")
    print(f"{len(jobs)} cases of {args.file} ({sim_s / len(jobs):.1f} simulated s each)")
    print(f"{'configuration':<16} {'wall s':>8} {'sim s / wall s / worker':>25}")
    for label, (wall, sim, w, _cpu) in results.items():
        print(f"{label:<16} {wall:8.2f} {sim / wall / w:24.0f}x")
    loop_wall, loop_sim, _, loop_cpu = results["plain loop"]
    print(f"plain loop CPU time: {loop_cpu:.2f} s -> {loop_sim / loop_cpu:.0f}x real time per CPU second")
    w1, w2 = results["dask 1 worker"][0], results["dask 2 workers"][0]
    print(f"scaling 1 -> 2 workers: {w1 / w2:.2f}x (goal >= 1.7x)")
    print(f"Dask overhead (1 worker vs plain loop): {100 * (w1 - loop_wall) / loop_wall:+.1f} % (goal <= 10 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
