"""The sweep test beside the seed file: a tuned set against Table 3.1's hardware set.

    PYTHONPATH=. python bench/tune_sweep_ab.py [--preset default] [--seed 0] [--json OUT]

Runs ``run_tune`` on the ``direct`` link of a preset of ``tests/app/core/test_tune_presets.py``
with the hardware set present (as ``bench/bench_tune.py --sweep`` does), then, on fresh
simulated gimbals with the same seed, the ``sweep`` test kind (``kardan test sweep``: base
sine of 10 deg, 3 s per frequency) on every axis at 0.5, 1, 2, 3, 4 Hz and the axis's seed
stabilisation frequency, once with each set, and tabulates the residual peak and the
attenuation per frequency side by side.  Not in CI: about a minute of wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile

FREQS_HZ = (0.5, 1.0, 2.0, 3.0, 4.0)
STAB_HZ = {"pitch": 5.0, "roll": 2.0, "yaw": 1.215}


def sweep_rows(params, seed: int, gains, axis: str) -> list[dict]:
    from app.core.gains import apply_and_confirm
    from app.core.links.direct import DirectClient
    from app.core.testkinds import TestSpec
    from app.core.testrun import run_tests

    freqs = sorted(set(FREQS_HZ) | {STAB_HZ[axis]})
    spec = TestSpec("sweep", axis=axis, amplitude_rad=math.radians(10.0), freqs_hz=freqs, duration_s=3.0,
                    name=f"sweep {axis}")
    client = DirectClient(params, seed=seed)
    try:
        client.wait_ticks(1)
        apply_and_confirm(client, gains)
        with tempfile.TemporaryDirectory() as tmp:
            out = run_tests(client, [spec], link="direct", log_dir=tmp, plots=False, seed=seed)
    finally:
        client.close()
    (result,) = out.results
    return result.rows


def main() -> int:
    from app.core.gains import apply_and_confirm
    from app.core.links.direct import DirectClient
    from app.core.tuning.autotune import run_tune
    from tests.app.core.test_tune_presets import _hardware_set, _presets

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    params = _presets()[args.preset]
    hardware = _hardware_set()
    client = DirectClient(params, seed=args.seed)
    try:
        client.wait_ticks(1)
        apply_and_confirm(client, hardware)
        with tempfile.TemporaryDirectory() as tmp:
            out = run_tune(client, link="direct", log_dir=tmp)
    finally:
        client.close()
    print(f"tune {args.preset} seed {args.seed}: verified {out.passed}, device {out.device_s:.1f} s")
    table = []
    print("| axis | f Hz | hardware residual peak deg | tuned | change | hardware attenuation dB | tuned |")
    print("|---|---|---|---|---|---|---|")
    for axis in ("pitch", "roll", "yaw"):
        hw = sweep_rows(params, args.seed, hardware, axis)
        tu = sweep_rows(params, args.seed, out.proposed, axis)
        for a, b in zip(hw, tu, strict=True):
            ch = 100.0 * (b["residual_peak_deg"] / a["residual_peak_deg"] - 1.0)
            table.append({"axis": axis, "freq_hz": a["freq_hz"], "hardware": a, "tuned": b, "change_pct": ch})
            print(f"| {axis} | {a['freq_hz']:g} | {a['residual_peak_deg']:.3f} | {b['residual_peak_deg']:.3f} | "
                  f"{ch:+.0f} % | {a['attenuation_db']:.1f} | {b['attenuation_db']:.1f} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"verified": out.passed, "rows": table}, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
