"""Time a full ``kardan tune`` on the lock-step simulator, or sweep it over presets and seeds.

    PYTHONPATH=. python bench/bench_tune.py [--axis pitch ...] [--seed 0]
    PYTHONPATH=. python bench/bench_tune.py --sweep [--seeds 0-4] [--preset NAME ...] [--json OUT]

The first form prints the device time the tune used, the wall time, and device seconds per
wall second (the ``sim`` link over the UART text path, the factory set as the present set).

``--sweep`` runs ``run_tune`` on the ``direct`` link for each preset of
``tests/app/core/test_tune_presets.py`` (default, 4S 14.8 V, 200 g camera, other friction)
and each seed, the present set Table 3.1's hardware column, and tabulates per run: verified,
the kept axes, the residual change per axis (proposed against hardware, same run), the worst
measured PM and Ms of the proposed velocity loops, what the tool lists as unmet, and the
device time.  Not in CI: about 20-40 s of wall time per run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def _vals(out, key: str) -> list[float]:
    """The proposed set's ``key`` over the position steps of the verification."""
    return [row[key]["proposed"] for row in out.verify["tests"]
            if row["kind"] == "step" and row["name"].startswith("pos") and row.get(key, {}).get("proposed") is not None]


def sweep_row(name: str, seed: int, out) -> dict:
    """One line of the sweep from a :class:`app.core.tuning.autotune.TuneOutcome`."""
    from protocol.types import GainKey

    vel = [m for k, m in out.margins.items() if k.startswith("VEL.")]
    change = {row["axis"]: row.get("residual_change_pct") for row in out.verify["tests"] if row["kind"] == "stabilise"}
    return {"preset": name, "seed": seed, "verified": out.passed, "kept": list(out.kept_present),
            "residual_change_pct": change,
            "worst_pm_deg": min((m["pm_deg"] for m in vel if m["pm_deg"] is not None), default=None),
            "worst_ms": max((m["ms"] for m in vel if m["ms"] is not None), default=None),
            "unmet": list(out.unmet), "device_s": round(out.device_s, 1),
            "k_pos": {a: out.proposed[GainKey("POS", a.upper(), "P")].K for a in ("yaw", "roll", "pitch")},
            "vel": {f"{k.axis}.{k.direction}": [g.K, g.Ti_s, g.Td_s]
                    for k, g in out.proposed.items() if k.loop == "VEL"},
            "residual_deg": {row["axis"]: row["residual_peak_deg"] for row in out.verify["tests"]
                             if row["kind"] == "stabilise"},
            "pos_settling_s": [min(_vals(out, "settling_time_s"), default=None),
                               max(_vals(out, "settling_time_s"), default=None)],
            "pos_overshoot_max_pct": max(_vals(out, "overshoot_pct"), default=None),
            "hunts": out.hunts,
            "residual_probes": out.residual_probes,
            "loops": [{"stage": lp["stage"], "axis": lp["axis"], "gains": lp["gains"],
                       "ms": {d: m.get("ms") for d, m in lp["directions"].items()},
                       "pm": {d: m.get("pm_deg") for d, m in lp["directions"].items()}} for lp in out.loops],
            "proposed": {str(k): [g.K, g.Ti_s, g.Td_s] for k, g in out.proposed.items()},
            "models": out.models,
            "failures": sorted({f"{row['name']}: {f}" for row in out.verify["tests"] for f in row["failures"]})}


def run_sweep(presets: list[str] | None, seeds: list[int]) -> list[dict]:
    from app.core.gains import apply_and_confirm
    from app.core.links.direct import DirectClient
    from app.core.tuning.autotune import run_tune
    from tests.app.core.test_tune_presets import _hardware_set, _presets

    rows = []
    for name, params in _presets().items():
        if presets and name not in presets:
            continue
        for seed in seeds:
            with tempfile.TemporaryDirectory() as tmp:
                client = DirectClient(params, seed=seed)
                try:
                    client.wait_ticks(1)
                    apply_and_confirm(client, _hardware_set())
                    t0 = time.perf_counter()
                    out = run_tune(client, link="direct", log_dir=tmp)
                    row = sweep_row(name, seed, out)
                    row["wall_s"] = round(time.perf_counter() - t0, 1)
                finally:
                    client.close()
            rows.append(row)
            print(format_row(row), flush=True)
    return rows


def format_row(r: dict) -> str:
    ch = r["residual_change_pct"]
    res = " ".join(f"{a} {ch.get(a):+.0f}%" if ch.get(a) is not None else f"{a} -" for a in ("pitch", "roll", "yaw"))
    pm = "-" if r["worst_pm_deg"] is None else f"{r['worst_pm_deg']:.0f}"
    ms = "-" if r["worst_ms"] is None else f"{r['worst_ms']:.2f}"
    return (f"| {r['preset']} | {r['seed']} | {'yes' if r['verified'] else 'no'} | {', '.join(r['kept']) or '-'} | "
            f"{res} | {pm} / {ms} | {'; '.join(r['unmet'] + r['failures']) or '-'} | {r['device_s']} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axis", action="append", choices=("yaw", "roll", "pitch"), default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweep", action="store_true", help="run the presets over seeds (see the docstring)")
    ap.add_argument("--seeds", default="0-4", help="seeds of --sweep: 0-4 or 0,2,3")
    ap.add_argument("--preset", action="append", default=None, help="only this preset (repeatable)")
    ap.add_argument("--json", default=None, help="write the sweep's rows to this file")
    args = ap.parse_args()
    if args.sweep:
        print("| preset | seed | verified | kept | residual change | worst PM / Ms | unmet | device s |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        rows = run_sweep(args.preset, _seeds(args.seeds))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        n = len(rows)
        print(f"verified {sum(r['verified'] for r in rows)}/{n}, no axis kept {sum(not r['kept'] for r in rows)}/{n}")
        return 0

    from app.core.links import open_client
    from app.core.tuning.autotune import run_tune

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
