"""CPU time of the idle ground-station window, beside today's baseline, same run.

Each measurement starts the real window (``MainWindow`` on a ``Session``, as ``kardan gui``
does) in its own process under Xvfb, lets it warm up, then reads the process's CPU time
(user + system, all threads, from ``/proc/<pid>/stat``) over the measuring time and the plot
frames drawn in it.  Cases:

* ``uart``: the window on ``uart:/dev/pts/N`` to a ``kardan sim --uart pty`` device in
  another process (a pty reports how many bytes wait, as a serial port does), 100 Hz
  telemetry, the gimbal at rest (IDLE) -- the window's CPU alone.  The device runs its
  pacing thread once per tick (``plant.realtime.WAKE_S`` = one tick), so that it writes
  every 10 ms as a gimbal on a UART does, for both trees;
* ``sim``: the window on ``sim`` (the simulated gimbal runs inside the window's process),
  100 Hz telemetry, at rest.

"new" is this checkout; "old" is the tag ``baseline-pre-structure`` (or ``--baseline REF``)
checked out into a temporary git worktree (removed afterwards).  Old and new run one after the other,
interleaved, ``--repeat`` times per case, and the medians are reported: the machine is
shared, so absolute figures move with its load but the ratio of neighbours holds.
Goal: new <= 25 % of one core at the same ~30 fps.  A loaded machine may not give the old
code its 30 fps (its CPU share is then capped by the machine, not by its needs): the CPU
milliseconds per drawn frame are printed too, and ``old @30`` is that times 30 frames.

    .venv/bin/python bench/bench_gui_cpu.py [--seconds 30] [--warmup 10] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_plot import start_xvfb, stop_xvfb  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BASELINE_TAG = "baseline-pre-structure"
SIZE = (1280, 800)

# The start of every measured process: the window as ``kardan gui`` opens it, in the tree under
# test (argv: link, telemetry Hz, warm-up s, measured s, width, height; the baseline's API too).
WINDOW = r"""
import json, os, sys, time
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication
from app.core.session import Session
from app.core.settings import Settings
from app.qt.main_window import MainWindow

link, hz, warm, secs, w, h = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), \
    int(sys.argv[5]), int(sys.argv[6])
app = QApplication(sys.argv[:1])
app.setStyle("Fusion")
kw = {"speed": 1.0} if link == "sim" else {}
session = Session(link, baud=921600, telemetry_hz=hz, **kw)
window = MainWindow(session, Settings())
window.resize(w, h)
window.show()
session.connect()
"""

DRIVER = WINDOW + r"""
tick = os.sysconf("SC_CLK_TCK")

def cpu_s():
    with open("/proc/self/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / tick  # utime + stime, all threads

mark = {}

def start():
    mark.update(cpu=cpu_s(), wall=time.monotonic(), frames=window.plot_panel.frames,
                samples=session.store.telemetry.window()[0].size)

def stop():
    wall = time.monotonic() - mark["wall"]
    out = {"cpu_pct": 100.0 * (cpu_s() - mark["cpu"]) / wall,
           "fps": (window.plot_panel.frames - mark["frames"]) / wall, "wall_s": wall,
           "telemetry": int(session.store.telemetry.window()[0].size)}
    print("RESULT " + json.dumps(out), flush=True)
    window.close()
    app.quit()

QTimer.singleShot(int(warm * 1000), start)
QTimer.singleShot(int((warm + secs) * 1000), stop)
app.exec()
os._exit(0)
"""


def bench_env(tree: Path, config: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    env["KARDAN_CONFIG_DIR"] = config  # fresh settings: no saved window state or rates
    env["KARDAN_DATA_DIR"] = config    # and the session recordings go there too
    env.pop("QT_QPA_PLATFORM", None)
    return env


# ``kardan sim --uart pty``, its pacing thread waking every tick (a no-op on trees without WAKE_S)
DEVICE = r"""
import runpy, sys
import plant.realtime
plant.realtime.WAKE_S = 0.01  # one control tick
sys.argv = ["kardan", "sim", "--uart", "pty"]
runpy.run_module("app", run_name="__main__")
"""


def start_device(tree: Path, env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    """``kardan sim --uart pty`` of ``tree``; returns the process and the link to it."""
    proc = subprocess.Popen([sys.executable, "-c", DEVICE], cwd=tree, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    m = re.search(r"uart: (\S+)", line)
    if m is None:
        proc.kill()
        sys.exit(f"bench_gui_cpu: the device did not say where it listens: {line!r}")
    # keep reading its output so the device never blocks on a full pipe
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    return proc, "uart:" + m.group(1)


def measure(tree: Path, case: str, warmup_s: float, seconds: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="kardan-bench-") as config:
        env = bench_env(tree, config)
        device = None
        link = "sim"
        if case == "uart":
            device, link = start_device(tree, env)
        try:
            proc = subprocess.run(
                [sys.executable, "-c", DRIVER, link, "100", str(warmup_s), str(seconds), *map(str, SIZE)],
                cwd=tree, env=env, capture_output=True, text=True, timeout=warmup_s + seconds + 120)
        finally:
            if device is not None:
                device.send_signal(signal.SIGINT)
                try:
                    device.wait(10)
                except subprocess.TimeoutExpired:
                    device.kill()
                    device.wait(5)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    sys.exit(f"bench_gui_cpu: {case} on {tree} gave no result:\n{proc.stderr[-2000:]}")


PRIME = ("from plant.device import SimulatedGimbal\n"
         "d = SimulatedGimbal()\nd.advance_ticks(10)\nd.uart_read()\n")


def prime(tree: Path) -> None:
    """Compile (and cache) the tree's numba kernels, so no run measures a compilation."""
    subprocess.run([sys.executable, "-c", PRIME], cwd=tree, env=bench_env(tree, tempfile.gettempdir()), check=True,
                   capture_output=True, timeout=600)


def ms_per_frame(r: dict) -> float:
    """CPU milliseconds per plot frame drawn."""
    return 10.0 * r["cpu_pct"] / r["fps"] if r["fps"] > 0 else math.inf


def baseline_tree(tmp: Path, ref: str = BASELINE_TAG) -> Path:
    path = tmp / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), ref],
                   check=True, capture_output=True)
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="measuring time per run (default 30)")
    parser.add_argument("--warmup", type=float, default=10.0, help="warm-up before measuring (default 10)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per tree and case, interleaved (default 3)")
    parser.add_argument("--cases", default="uart,sim", help="comma list of uart, sim (default both)")
    parser.add_argument("--no-baseline", action="store_true", help="measure this checkout only")
    parser.add_argument("--baseline", default=BASELINE_TAG, metavar="REF",
                        help=f"git ref of the \"old\" tree (default {BASELINE_TAG})")
    args = parser.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    xvfb = start_xvfb(f"{SIZE[0] + 100}x{SIZE[1] + 100}")
    tmp = Path(tempfile.mkdtemp(prefix="kardan-baseline-"))
    old = None
    try:
        trees = {"new": ROOT}
        if not args.no_baseline:
            old = baseline_tree(tmp, args.baseline)
            trees = {"old": old, "new": ROOT}
        for tree in trees.values():
            prime(tree)
        if old is not None:
            print(f"old = {args.baseline}")
        print(f"window CPU, {SIZE[0]}x{SIZE[1]} under Xvfb, 100 Hz telemetry, gimbal at rest; "
              f"{args.warmup:g} s warm-up, {args.seconds:g} s measured, {args.repeat} interleaved runs, medians; "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        results: dict[tuple[str, str], list[dict]] = {}
        for rep in range(args.repeat):
            for case in cases:
                for name, tree in trees.items():
                    r = measure(tree, case, args.warmup, args.seconds)
                    results.setdefault((case, name), []).append(r)
                    print(f"  run {rep + 1} {case:<5}{name:<4} {r['cpu_pct']:6.1f} % CPU {r['fps']:6.1f} fps "
                          f"{ms_per_frame(r):6.1f} ms/frame", flush=True)
        print(f"{'case':<6}{'tree':<8}{'CPU % of a core':>16}{'fps':>8}{'CPU ms/frame':>14}")
        for case in cases:
            med = {}
            for name in trees:
                rs = results[(case, name)]
                med[name] = [statistics.median(f(r) for r in rs)
                             for f in (lambda r: r["cpu_pct"], lambda r: r["fps"], ms_per_frame)]
                print(f"{case:<6}{name:<8}{med[name][0]:>16.1f}{med[name][1]:>8.1f}{med[name][2]:>14.1f}")
            if "old" in trees:
                print(f"{case:<6}{'old @30':<8}{med['old'][2] * 30 / 10:>16.1f}{30.0:>8.1f}")
                print(f"{case:<6}{'ratio':<8}{med['new'][0] / med['old'][0]:>16.2f}{'':>8}"
                      f"{med['new'][2] / med['old'][2]:>14.2f}")
        print(f"load average at the end {os.getloadavg()[0]:.1f}")
    finally:
        if old is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)
        stop_xvfb(xvfb)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
