"""PlotPanel built from a TelemetryStore alone."""

import csv
import math

import numpy as np
import pytest
from PySide6.QtCore import Qt

from app.core.telemetry_store import TelemetryStore
from app.qt.plot_panel import N_BINS, SIGNALS, TRUTH_SIGNALS, PlotPanel
from protocol.types import ReferenceSample, TelemetrySample, TruthSample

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
    tick = [100]

    def new_sample_then_check():
        tick[0] += 1
        fill(store, 1, start=tick[0])  # frames are drawn for new data only
        return p.frames >= 3

    qtbot.waitUntil(new_sample_then_check, timeout=30_000)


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


# -- idle cost -------------------------------------------------------------------------------

def test_no_new_data_no_frame_and_flat_curves_keep_their_data(panel):
    store, p = panel
    fill(store, 1500)
    p.redraw()
    assert p.frames == 1
    p.redraw()  # nothing arrived, the view did not change
    assert p.frames == 1
    flat = p.curves[("motor", "YAW")]  # 100 permille all along
    x_before = flat.getData()[0]
    updates = p.curve_updates
    fill(store, 2, start=1501)
    p.redraw()
    assert p.frames == 2
    # the moving yaw angle and its attitude twin were set again; the flat curves were not
    assert p.curve_updates - updates == 2
    assert flat.getData()[0] is x_before
    _, y = p.curves[("theta", "YAW")].getData()
    assert np.isclose(y[-2:], math.degrees(0.5 * math.sin(15.02))).any()  # the newest bin's min/max pair
    # a flat signal that changes level is drawn at once
    store.append_telemetry(TelemetrySample(1503, (0.0, 0.1, -0.2), (1.0, 0.0, 0.0), (0.0, 0.0, 0.3),
                                           (0.0, 0.1, -0.2), (250.0, 0.0, -500.0)))
    p.redraw()
    assert p.curves[("motor", "YAW")].getData()[1].max() == pytest.approx(250.0)


def test_flat_curve_redrawn_when_its_span_grows(panel):
    store, p = panel
    fill(store, 200)  # 2 s of a 10 s window: the flat lines grow leftwards until it fills
    p.redraw()
    x0 = p.curves[("motor", "ROLL")].getData()[0][0]
    fill(store, 100, start=201)
    p.redraw()
    assert p.curves[("motor", "ROLL")].getData()[0][0] < x0 - 0.9


def test_hidden_signal_shown_again_gets_fresh_data(panel):
    store, p = panel
    fill(store, 1500)
    p.redraw()
    p.set_signal_visible("motor", False)
    fill(store, 500, start=1501)
    p.redraw()
    p.set_signal_visible("motor", True)
    p.redraw()
    x, _ = p.curves[("motor", "PITCH")].getData()
    assert x[-1] == pytest.approx(0.0) and x[0] == pytest.approx(-10.0, abs=0.05)


def test_nothing_drawn_while_minimised(qtbot, panel):
    store, p = panel
    fill(store, 500)
    p.show()
    p.redraw()
    frames = p.frames
    p.setWindowState(Qt.WindowState.WindowMinimized)
    qtbot.waitUntil(p.isMinimized, timeout=30_000)
    fill(store, 100, start=501)
    p.redraw()
    assert p.frames == frames
    p.setWindowState(Qt.WindowState.WindowNoState)
    qtbot.waitUntil(lambda: not p.isMinimized(), timeout=30_000)
    p.redraw()
    assert p.frames == frames + 1
    assert p.visible_range()[1] == pytest.approx(6.0)


def test_curves_are_plain_solid_unsmoothed_and_axes_cached(panel):
    from PySide6.QtWidgets import QGraphicsItem

    _, p = panel
    for curve in p.curves.values():
        assert curve.opts["antialias"] is False
        assert curve.opts["pen"].style() == Qt.PenStyle.SolidLine and curve.opts["pen"].width() <= 1
    axis = p.plots[("ROLL", "rate")].getAxis("left")
    assert axis.cacheMode() == QGraphicsItem.CacheMode.DeviceCoordinateCache


def test_curve_bounds_come_from_the_panel_not_a_scan(panel):
    store, p = panel
    fill(store, 1500)
    p.redraw()
    curve = p.curves[("theta", "YAW")]
    x, y = curve.getData()
    assert curve.dataBounds(0) == (pytest.approx(x[0]), pytest.approx(x[-1]))
    assert curve.dataBounds(1) == (pytest.approx(float(y.min())), pytest.approx(float(y.max())))


def test_pose_view_skips_a_still_pose_and_slows_down_until_it_moves(qtbot):
    from app.qt.pose_view import IDLE_REFRESH_MS, PoseView

    store = TelemetryStore(1000)
    view = PoseView(store, refresh_ms=100)
    qtbot.addWidget(view)
    view.show()

    def sample(tick, theta):
        store.append_telemetry(TelemetrySample(tick, theta, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
        store.append_reference(ReferenceSample(tick, (0.0, 0.0, 0.0), (0, 0, 0)))

    sample(1, (0.2, 0.0, 0.0))
    view.refresh()
    draws = view.draws
    for tick in range(2, 13):  # 1.1 s at rest (encoder noise far below a pixel)
        sample(tick, (0.2 + 1e-5 * (tick % 2), 0.0, 0.0))
        view.refresh()
    assert view.draws == draws  # nothing moved: nothing redrawn
    assert view._timer.interval() == IDLE_REFRESH_MS
    sample(13, (0.3, 0.0, 0.0))
    view.refresh()
    assert view.draws == draws + 1 and view.theta_rad[0] == pytest.approx(0.3)
    assert view._timer.interval() == 100  # full rate again on the first motion
    view.setWindowState(Qt.WindowState.WindowMinimized)
    qtbot.waitUntil(view.isMinimized, timeout=30_000)
    sample(14, (0.6, 0.0, 0.0))
    view.refresh()
    assert view.draws == draws + 1  # minimised: not drawn


# -- the simulator's truth traces ---------------------------------------------------------------

def true_pitch_rad(tick):
    return 0.3 + 0.05 * np.sin(0.02 * tick)


def fill_truth(store, n, start=1):
    """Telemetry as ``fill`` plus a truth sample per tick whose camera pitch differs from the estimate."""
    fill(store, n, start)
    for tick in range(start, start + n):
        store.append_truth(TruthSample(tick, (0.01, 0.02, 0.03), (0.1, 0.2, 0.3),
                                       (-0.4, 0.25, true_pitch_rad(tick)), (0.0, 0.0, 0.05)))


def truth_curves(p):
    return [curve for (name, _axis), curve in p.curves.items() if name in TRUTH_SIGNALS]


def legend_texts(p, column="angle"):
    return [label.text for _, label in p._legends[column].items]


def test_truth_traces_exist_but_are_hidden_by_default(panel):
    store, p = panel
    assert set(TRUTH_SIGNALS) == {"true_theta", "true_attitude", "true_base", "true_omega"}
    assert {s.column for s in SIGNALS if s.stream == "truth"} == {"angle", "rate"}
    fill_truth(store, 500)
    p.redraw()
    assert p.truth_available  # offered: the link sends truth ...
    for name in TRUTH_SIGNALS:  # ... but off until the user turns it on
        assert p.signal_actions[name].isEnabled() and not p.signal_actions[name].isChecked()
    assert not any(c.isVisible() for c in truth_curves(p))
    assert all(c.getData()[0] is None or len(c.getData()[0]) == 0 for c in truth_curves(p))
    assert "α true" not in legend_texts(p) and "α estimate" in legend_texts(p)
    assert p.curves[("theta", "YAW")].isVisible()


def test_truth_trace_toggled_on_draws_the_truth_samples(panel):
    store, p = panel
    fill_truth(store, 200)  # 2 s: few enough samples to be drawn undecimated
    p.set_window_s(5)
    p.redraw()
    p.signal_actions["true_attitude"].trigger()  # the user ticks "α true" in Signals
    assert "true_attitude" not in p.hidden
    p.redraw()
    curve = p.curves[("true_attitude", "PITCH")]
    assert curve.isVisible() and "α true" in legend_texts(p)
    x, y = curve.getData()
    assert x[-1] == pytest.approx(0.0) and x[0] == pytest.approx(-1.99)  # every sample of the window
    ticks = np.arange(1, 201)
    assert y == pytest.approx(np.degrees(true_pitch_rad(ticks)))
    _, est = p.curves[("attitude", "PITCH")].getData()
    assert np.abs(est - y).min() > 10.0  # the truth, not the estimate (-0.2 rad)
    _, yaw = p.curves[("true_attitude", "YAW")].getData()
    assert np.allclose(yaw, math.degrees(-0.4))
    assert not p.curves[("true_theta", "YAW")].isVisible()  # the others stay off
    # Y autoscale takes the truth in: 0.25..0.35 rad lies far above the estimate's -0.2 rad
    lo, hi = p.plots[("PITCH", "angle")].getViewBox().viewRange()[1]
    assert lo < math.degrees(-0.2) and hi > math.degrees(0.35)
    p.set_paused(True)
    p.cursors[0].setValue(-1.0)
    assert f"α true {math.degrees(true_pitch_rad(100)):.1f}" in p.readout.text()
    p.set_paused(False)
    p.signal_actions["true_attitude"].trigger()
    assert not curve.isVisible() and "α true" not in legend_texts(p)


def test_truth_rate_trace_in_the_rate_column(panel):
    store, p = panel
    fill_truth(store, 300)
    p.set_signal_visible("true_omega", True)
    p.redraw()
    _, y = p.curves[("true_omega", "ROLL")].getData()
    assert np.allclose(y, math.degrees(0.2)) and "ω true" in legend_texts(p, "rate")


def test_no_truth_no_truth_traces(panel):
    store, p = panel
    fill(store, 500)  # a real device: no truth
    p.redraw()
    assert not p.truth_available
    for name in TRUTH_SIGNALS:
        action = p.signal_actions[name]
        assert not action.isEnabled() and "only the simulated gimbal" in action.toolTip()
    p.signal_actions["true_attitude"].trigger()  # disabled: nothing happens
    assert "true_attitude" in p.hidden
    p.set_signal_visible("true_attitude", True)  # asked for by code: wanted, but nothing to draw
    p.redraw()
    assert not any(c.isVisible() for c in truth_curves(p)) and "α true" not in legend_texts(p)


def test_truth_traces_go_when_the_truth_stops(panel):
    store, p = panel
    fill_truth(store, 300)
    p.set_signal_visible("true_attitude", True)
    p.redraw()
    assert p.curves[("true_attitude", "ROLL")].isVisible()
    fill(store, 300, start=301)  # e.g. a hardware link after sim: telemetry goes on, truth does not
    p.redraw()
    assert not p.truth_available and not p.signal_actions["true_attitude"].isEnabled()
    assert not p.curves[("true_attitude", "ROLL")].isVisible() and "α true" not in legend_texts(p)
    fill_truth(store, 100, start=601)  # back on sim: the wanted trace comes back
    p.redraw()
    assert p.curves[("true_attitude", "ROLL")].isVisible()
    _, y = p.curves[("true_attitude", "ROLL")].getData()
    assert np.allclose(y, math.degrees(0.25))


def test_hidden_truth_is_never_read(panel, monkeypatch):
    store, p = panel
    fill_truth(store, 500)
    reads = []
    real = store.decimated_truth
    monkeypatch.setattr(store, "decimated_truth", lambda *a: reads.append(a) or real(*a))
    p.redraw()
    fill_truth(store, 2, start=501)
    p.redraw()
    assert p.frames == 2 and reads == []  # hidden: it costs a frame nothing
    p.set_signal_visible("true_theta", True)
    p.redraw()
    assert len(reads) == 1


def test_truth_is_not_kept_in_the_settings(panel):
    store, p = panel
    fill_truth(store, 100)
    p.redraw()
    p.set_signal_visible("true_attitude", True)
    p.set_signal_visible("gyro", False)
    state = p.save_state()
    assert state["hidden"] == ["gyro"]
    other = PlotPanel(TelemetryStore(100), redraw_ms=0)
    other.restore_state({"hidden": ["gyro", "true_attitude"]})
    assert "true_attitude" in other.hidden and not other.signal_actions["true_attitude"].isChecked()
    other.restore_state(state)
    assert set(TRUTH_SIGNALS) <= other.hidden  # a new window starts with truth off
    other.deleteLater()


def test_truth_of_the_sim_link_in_the_window_plots(qtbot):
    """End to end: the lock-step simulator behind a Session, its truth events drawn when asked."""
    from app.core.links import open_client
    from app.core.session import Session

    received = []

    def opener():
        client = open_client("sim", seed=6, record=False)
        client.add_listener(lambda event, payload: received.append(payload) if event == "truth" else None)
        return client

    session = Session("sim", opener=opener, telemetry_hz=100)
    try:
        session.connect()
        assert session.wait_idle(30.0)
        session.set_mode("JPOS")
        session.set_setpoint("JPOS", (0.0, 0.0, 0.5))  # a pitch step
        session.call("run", lambda c: c.wait_ticks(200))
        assert session.wait_idle(30.0)
        p = PlotPanel(session.store, redraw_ms=0)
        qtbot.addWidget(p)
        p.resize(1200, 700)
        p.set_window_s(5)
        p.redraw()
        assert p.truth_available and not p.curves[("true_attitude", "PITCH")].isVisible()
        p.signal_actions["true_attitude"].trigger()
        p.redraw()
        x, y = p.curves[("true_attitude", "PITCH")].getData()
        newest = received[-1].tick
        want = [s for s in received if s.tick > newest - 500]  # the 5 s window, every sample (not decimated)
        assert len(y) == len(want) > 150
        assert y == pytest.approx([math.degrees(s.camera_attitude_rad[2]) for s in want])
        assert x == pytest.approx([(s.tick - newest) * 0.01 for s in want])
        assert y.max() - y.min() > 20.0  # the camera really pitched
    finally:
        session.close()
