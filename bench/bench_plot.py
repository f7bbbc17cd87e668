"""Frames per second of the live plot panel, next to a naive pyqtgraph ``setData``, same run.

Cases (each with 15 telemetry + 6 reference channels = 21 curves in the 3 x 3 grid, data
at 100 Hz, seeded noise, new samples appended every frame so nothing can be cached):

* ``60 s``: a 60 s buffer, the 60 s window drawn (6 000 points per curve);
* ``1 h``: a 1 h replay-sized buffer (360 000 points per curve), all of it in view.

"panel" is :class:`app.qt.plot_panel.PlotPanel` (one min/max decimation over all curves,
linked X axes, one bottom axis row, ``updateMatrix`` after ``setXRange``); "naive" is the
same grid of ``PlotItem`` curves given the full arrays with ``setData`` every frame.
A frame is counted once Qt has processed its paint events.  Goal: >= 30 fps in both cases.

Run under a real X server (it starts ``Xvfb`` itself when there is no ``DISPLAY``)::

    .venv/bin/python bench/bench_plot.py [--seconds 4] [--size 1280x800]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

RATE_HZ = 100


def start_xvfb(size: str) -> subprocess.Popen | None:
    if os.environ.get("DISPLAY") or os.environ.get("QT_QPA_PLATFORM"):
        return None
    if shutil.which("Xvfb") is None:
        sys.exit("bench_plot: no DISPLAY and no Xvfb (run scripts/bootstrap.sh)")
    for n in range(120, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            break
    proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", f"{size}x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{n}").exists():
        if proc.poll() is not None or time.monotonic() > end:
            sys.exit("bench_plot: Xvfb did not start")
        time.sleep(0.05)
    os.environ["DISPLAY"] = f":{n}"
    return proc


def stop_xvfb(proc: subprocess.Popen | None) -> None:
    """End the Xvfb that :func:`start_xvfb` started (None: there was a display already)."""
    if proc is not None:
        proc.terminate()
        proc.wait(5)


def synthetic(n: int, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    phase = rng.uniform(0, 2 * np.pi, (rows, 1))
    values = 0.3 * np.sin(2 * np.pi * 0.4 * t + phase) + rng.normal(0.0, 0.01, (rows, n))
    return t, values


def fill_store(store, n: int, seed: int = 0) -> None:
    t, tel = synthetic(n, store.telemetry.n_cols, seed)
    store.telemetry.extend(t, tel)
    _, ref = synthetic(n, store.reference.n_cols, seed + 1)
    store.reference.extend(t, ref)


def append_frame(store, t_next: float, k: int, rng) -> float:
    """A frame's worth of new samples (100 Hz at 60 fps ~ 2 samples)."""
    t = t_next + np.arange(k) / RATE_HZ
    store.telemetry.extend(t, rng.normal(0.0, 0.3, (store.telemetry.n_cols, k)))
    store.reference.extend(t, rng.normal(0.0, 0.3, (store.reference.n_cols, k)))
    return float(t[-1] + 1 / RATE_HZ)


def run_panel(app, n_points: int, seconds: float, size) -> float:
    from app.core.telemetry_store import TelemetryStore
    from app.qt.plot_panel import PlotPanel

    store = TelemetryStore(capacity=n_points)
    fill_store(store, n_points)
    panel = PlotPanel(store, redraw_ms=0)
    panel.resize(*size)
    panel.show()
    span_s = n_points / RATE_HZ

    def frame(end: float) -> None:
        panel._draw((end - span_s, end))  # the panel's frame, with the whole buffer in view
    return measure(app, store, panel, frame, n_points, seconds)


def measure(app, store, widget, frame, n_points: int, seconds: float) -> float:
    """Frames per second of ``frame(newest_t)`` + Qt painting, new samples before each frame."""
    rng = np.random.default_rng(5)
    t_next = n_points / RATE_HZ
    frames, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        t_next = append_frame(store, t_next, 2, rng)
        frame(t_next - 1 / RATE_HZ)
        app.processEvents()
        frames += 1
    fps = frames / (time.perf_counter() - t0)
    widget.close()
    widget.deleteLater()
    app.processEvents()
    return fps


def run_naive(app, n_points: int, seconds: float, size) -> float:
    import pyqtgraph as pg

    from app.core.telemetry_store import TelemetryStore

    store = TelemetryStore(capacity=n_points)
    fill_store(store, n_points)
    win = pg.GraphicsLayoutWidget()
    win.resize(*size)
    curves_tel, curves_ref = [], []
    for row in range(3):
        for col in range(3):
            plot = win.addPlot(row=row, col=col)
            # the same 21 curves, in the same plots as the panel
            for q in {0: (0, 3), 1: (1, 2), 2: (4,)}[col]:
                curves_tel.append((plot.plot(pen=pg.mkPen("y", width=1)), q * 3 + row))
            for q in {0: (0,), 1: (1,), 2: ()}[col]:
                curves_ref.append((plot.plot(pen=pg.mkPen("w", width=1)), q * 3 + row))
    win.show()

    def frame(_end: float) -> None:
        snap = store.snapshot()
        for curve, i in curves_tel:
            curve.setData(snap.t_s, snap.telemetry[i])
        for curve, i in curves_ref:
            curve.setData(snap.t_ref_s, snap.reference[i])
    return measure(app, store, win, frame, n_points, seconds)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="measuring time per case")
    parser.add_argument("--size", default="1280x800", help="window size WxH")
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    xvfb = start_xvfb(f"{w + 100}x{h + 100}")
    try:
        from PySide6.QtWidgets import QApplication

        app = QApplication.instance() or QApplication([])
        print(f"plot fps, 21 curves (15 telemetry + 6 reference), window {w}x{h}, "
              f"platform {app.platformName()}, {args.seconds:g} s per case")
        print(f"{'case':<8}{'points/curve':>14}{'panel fps':>12}{'naive fps':>12}{'ratio':>8}")
        for name, n in (("60 s", 60 * RATE_HZ), ("1 h", 3600 * RATE_HZ)):
            panel = run_panel(app, n, args.seconds, (w, h))
            naive = run_naive(app, n, args.seconds, (w, h))
            print(f"{name:<8}{n:>14,}{panel:>12.1f}{naive:>12.1f}{panel / naive:>7.1f}x")
    finally:
        stop_xvfb(xvfb)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
