"""PlotPanel built from a TelemetryStore alone."""

import csv
import math

import numpy as np
import pytest

from app.core.telemetry_store import TelemetryStore
from app.qt.plot_panel import N_BINS, PlotPanel
from protocol.types import ReferenceSample, TelemetrySample

pytestmark = pytest.mark.gui


def fill(store, n, start=1):
    for tick in range(start, start + n):
        t = tick * 0.01
        theta = (0.5 * math.sin(t), 0.1, -0.2)
        store.append_telemetry(TelemetrySample(tick, theta, (1.0, 0.0, 0.0), (0.0, 0.0, 0.3),
                                               theta, (100.0, 0.0, -500.0)))
        store.append_reference(ReferenceSample(tick, (0.5, 0.0, 0.0), (0.0, 0.0, 0.0)))


@pytest.fixture
def panel(qtbot):
    store = TelemetryStore(capacity=20_000)
    panel = PlotPanel(store, redraw_ms=0)
    qtbot.addWidget(panel)
    panel.resize(1200, 700)
    return store, panel


def test_redraw_shows_the_window_in_display_units(panel):
    store, p = panel
    fill(store, 3000)  # 30 s
    p.set_window_s(10)
    p.redraw()
    x, y = p.curves[("theta", "ROLL")].getData()
    assert x[0] >= -10.0 - 1e-9 and x[-1] == pytest.approx(0.0)  # 0 = the newest sample
    assert np.allclose(y, math.degrees(0.1))
    _, yr = p.curves[("gyro", "PITCH")].getData()
    assert np.allclose(yr, math.degrees(0.3))
    _, ym = p.curves[("motor", "PITCH")].getData()
    assert np.allclose(ym, -500.0)  # permille stays permille
    lo, hi = p.visible_range()
    assert lo == pytest.approx(20.0) and hi == pytest.approx(30.0)
    assert p.plots[("YAW", "angle")].getAxis("left").labelText.endswith("[deg]")
    assert p.plots[("PITCH", "rate")].getAxis("left").labelText.endswith("[deg/s]")


def test_long_windows_are_decimated_but_keep_peaks(panel):
    store, p = panel
    fill(store, 6000)
    store.append_telemetry(TelemetrySample(6001, (0.0, 1.0, 0.0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
    fill(store, 100, start=6002)
    p.set_window_s(60)
    p.redraw()
    x, y = p.curves[("theta", "ROLL")].getData()
    assert len(x) <= 2 * N_BINS + 2
    assert y.max() == pytest.approx(math.degrees(1.0))


def test_pause_freezes_and_cursor_reads_values(panel):
    store, p = panel
    fill(store, 1000)
    p.redraw()
    p.set_paused(True)
    frozen = p.curves[("theta", "YAW")].getData()[1].copy()
    fill(store, 500, start=1001)
    p.redraw()
    assert np.array_equal(p.curves[("theta", "YAW")].getData()[1], frozen)
    assert p.visible_range()[1] == pytest.approx(10.0)
    p.cursors[0].setValue(-5.0)
    assert all(c.value() == -5.0 for c in p.cursors)  # cursors move together
    text = p.readout.text()
    assert text.startswith("t=5.00 s (-5.00)")
    assert f"θ {math.degrees(0.5 * math.sin(5.0)):.1f}" in text
    p.set_paused(False)
    p.redraw()
    assert p.visible_range()[1] == pytest.approx(15.0)
    assert not p.cursors[0].isVisible()


def test_hide_signal_autoscale_and_state_round_trip(panel):
    store, p = panel
    fill(store, 200)
    p.set_signal_visible("gyro", False)
    assert not p.curves[("gyro", "YAW")].isVisible()
    p.set_autoscale(False)
    p.set_window_s(30)
    state = p.save_state()
    assert state == {"window_s": 30.0, "autoscale": False, "hidden": ["gyro"]}
    other = PlotPanel(TelemetryStore(100), redraw_ms=0)
    other.restore_state(state)
    assert other.save_state() == state and not other.signal_actions["gyro"].isChecked()
    assert other.window_spin.value() == 30
    other.deleteLater()


def test_export_visible_window_csv_and_png(panel, tmp_path):
    store, p = panel
    fill(store, 2000)
    p.set_window_s(5)
    p.redraw()
    n = p.export_csv(tmp_path / "v.csv")
    rows = list(csv.reader(open(tmp_path / "v.csv")))
    assert n == len(rows) - 1 and 490 <= n <= 502
    assert float(rows[1][0]) >= 15.0 - 1e-6
    p.export_png(str(tmp_path / "v.png"))
    assert (tmp_path / "v.png").stat().st_size > 1000


def test_timer_pulls_frames(qtbot):
    store = TelemetryStore(1000)
    fill(store, 100)
    p = PlotPanel(store, redraw_ms=10)
    qtbot.addWidget(p)
    qtbot.waitUntil(lambda: p.frames >= 3, timeout=3000)


def test_panning_while_paused_draws_the_frozen_data_in_view(panel):
    store, p = panel
    fill(store, 3000)  # 30 s
    p.set_window_s(5)
    p.redraw()
    p.set_paused(True)
    p.plots[("YAW", "angle")].getViewBox().setXRange(2.0 - 30.0, 6.0 - 30.0, padding=0)
    assert p.visible_range() == pytest.approx((2.0, 6.0))
    x, _ = p.curves[("theta", "YAW")].getData()
    assert x[0] + 30.0 == pytest.approx(2.0, abs=0.02) and x[-1] + 30.0 == pytest.approx(6.0, abs=0.02)
