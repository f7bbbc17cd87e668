"""Soak: the window on ``sim`` in real time for an hour, resident memory sampled; growth < 50 MB.

The window (``MainWindow`` on a ``Session``, as ``kardan gui`` opens it, with its session
recording) runs in its own process under Xvfb, 100 Hz telemetry, and the gimbal is kept
busy the way a bench session would: a JPOS step every ``--step-s`` seconds (pitch and yaw
+/-10 deg, the reference ghost and every curve moving).  This process reads the window
process's resident set (``VmRSS`` of ``/proc/<pid>/status``) every ``--sample-s`` seconds.
Growth is the last sample minus the one at the end of the warm-up (the telemetry buffers
fill during the first minutes of a session, then hold their size); the peak and a
least-squares slope over the run are printed too.

    nice .venv/bin/python bench/bench_gui_soak.py [--duration-s 3600] [--warmup-s 120] [--csv FILE]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_gui_cpu import ROOT, SIZE, WINDOW, bench_env  # noqa: E402
from bench_plot import start_xvfb, stop_xvfb  # noqa: E402

LIMIT_MB = 50.0

# The window, plus JPOS steps, ending itself after warm-up + duration (argv as WINDOW, + step s).
DRIVER = WINDOW + r"""
step_s = float(sys.argv[7])
targets = [(0.0, 0.0, 0.0), (0.17, 0.0, -0.17), (-0.17, 0.0, 0.17)]
state = {"i": 0}

def step():
    state["i"] += 1
    session.set_setpoint("JPOS", targets[state["i"] % len(targets)])

def stop():
    print("FRAMES", window.plot_panel.frames, flush=True)
    window.close()
    app.quit()

stepper = QTimer()
stepper.timeout.connect(step)
stepper.start(int(step_s * 1000))
QTimer.singleShot(int((warm + secs) * 1000), stop)
app.exec()
os._exit(0)
"""


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=3600.0,
                        help="measured time after the warm-up (default 3600 = 1 h)")
    parser.add_argument("--warmup-s", type=float, default=120.0, help="warm-up before the reference sample (120)")
    parser.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period (default 10 s)")
    parser.add_argument("--step-s", type=float, default=5.0, help="JPOS step period (default 5 s)")
    parser.add_argument("--csv", help="write the samples (t_s, rss_mb) to this file")
    args = parser.parse_args()
    if not (args.duration_s > 0 and args.warmup_s >= 0 and args.sample_s > 0 and args.step_s > 0
            and math.isfinite(args.duration_s)):
        parser.error("durations must be finite and > 0")
    xvfb = start_xvfb(f"{SIZE[0] + 100}x{SIZE[1] + 100}")
    samples: list[tuple[float, float]] = []
    try:
        with tempfile.TemporaryDirectory(prefix="kardan-soak-") as config, \
                open(Path(config) / "stderr.txt", "w+") as err_file:  # a file: an hour of warnings cannot block it
            proc = subprocess.Popen(
                [sys.executable, "-c", DRIVER, "sim", "100", str(args.warmup_s), str(args.duration_s),
                 *map(str, SIZE), str(args.step_s)],
                cwd=ROOT, env=bench_env(ROOT, config), stdout=subprocess.PIPE, stderr=err_file, text=True)
            t0 = time.monotonic()
            next_print = 0.0
            print(f"soak: window on sim, 100 Hz telemetry, JPOS step every {args.step_s:g} s; warm-up "
                  f"{args.warmup_s:g} s, then {args.duration_s:g} s; RSS every {args.sample_s:g} s", flush=True)
            while proc.poll() is None:
                t = time.monotonic() - t0
                mb = rss_mb(proc.pid)
                if mb is not None:
                    samples.append((t, mb))
                    if t >= next_print:
                        print(f"  t={t:7.0f} s  RSS {mb:7.1f} MB", flush=True)
                        next_print += 300.0
                time.sleep(args.sample_s)
            out, _ = proc.communicate()
            err_file.seek(0)
            err = err_file.read()
    finally:
        stop_xvfb(xvfb)
    frames = next((int(line.split()[1]) for line in out.splitlines() if line.startswith("FRAMES")), None)
    if frames is None or not samples:
        print(f"bench_gui_soak: the window ended early (exit {proc.returncode}):\n{err[-2000:]}")
        return 1
    if args.csv:
        Path(args.csv).write_text("t_s,rss_mb\n" + "".join(f"{t:.1f},{mb:.2f}\n" for t, mb in samples))
    after = [(t, mb) for t, mb in samples if t >= args.warmup_s]
    if len(after) < 2:
        print("bench_gui_soak: too few samples after the warm-up")
        return 1
    ref, last = after[0][1], after[-1][1]
    peak = max(mb for _, mb in after)
    ts, mbs = np.array([t for t, _ in after]), np.array([mb for _, mb in after])
    slope_mb_h = float(np.polyfit(ts, mbs, 1)[0]) * 3600.0
    growth = last - ref
    verdict = "PASS" if growth < LIMIT_MB else "FAIL"
    print(f"RSS after warm-up {ref:.1f} MB, at the end {last:.1f} MB, peak {peak:.1f} MB; growth "
          f"{growth:+.1f} MB over {after[-1][0] - after[0][0]:.0f} s (slope {slope_mb_h:+.1f} MB/h); "
          f"{frames} frames ({frames / (args.warmup_s + args.duration_s):.1f} fps); limit {LIMIT_MB:g} MB: {verdict}")
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    raise SystemExit(main())
