"""The Analyse view of the replay panel and the live spectrum beside the plots (pytest-qt)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.telemetry_store import TelemetryStore
from protocol.types import ReferenceSample, TelemetrySample
from tests.support.random_setpoints import record_random_session

pytestmark = pytest.mark.gui


@pytest.fixture(scope="module")
def session_path(tmp_path_factory):
    return record_random_session(tmp_path_factory.mktemp("qt-analysis"), 20.0, seed=2)


def test_replay_panel_analyse_shows_step_response_and_spectra_of_the_span(session_path, qtbot):
    from app.core import replay as rp
    from app.core.analysis import analyse_session
    from app.qt.replay_panel import ReplayPanel

    client = rp.open_replay_client(session_path, speed=1.0, paused=True)
    try:
        panel = ReplayPanel(client, poll_ms=50)
        qtbot.addWidget(panel)
        runner = panel.analyse_runner
        assert runner.button.text() == "Analyse"
        panel.from_spin.setValue(2.0)
        panel.to_spin.setValue(18.0)
        panel.axis_combo.setCurrentText("pitch")
        runner.analyse(wait=True)
        qtbot.waitUntil(lambda: runner.view is not None and runner.view.isVisible(), timeout=30_000)
        view = runner.view
        qtbot.addWidget(view)
        assert view.axis == "pitch" and runner.last.span_s == pytest.approx((2.0, 18.0))
        expect = analyse_session(session_path, axes=("pitch",), t_from_s=2.0, t_to_s=18.0)
        got = runner.last.axes["pitch"].step
        assert got.metrics["rise_time_s"] == expect.axes["pitch"].step.metrics["rise_time_s"]
        assert "rise" in view.summary.text() and "rise" in panel.result_label.text()
        # the step plot draws the mean (and its band); the spectra plot rest and moving
        assert any(item.opts.get("name") == "mean" for item in view.step_plot.listDataItems())
        names = [item.opts.get("name") or "" for item in view.spec_plot.listDataItems()]
        assert any(n.startswith("rest") for n in names) and any(n.startswith("moving") for n in names)
        view.quantity_combo.setCurrentIndex(2)
        assert "motor duty" in view.spec_plot.titleLabel.text
        panel.from_spin.setValue(19.9)  # an empty span: an error in the panel, no exception
        panel.to_spin.setValue(19.95)
        runner.analyse(wait=True)
        qtbot.waitUntil(lambda: runner.error is not None, timeout=30_000)
        assert "cannot analyse" in panel.result_label.text()
    finally:
        client.close()


def _fill(store: TelemetryStore, seconds: float, freq_hz: float) -> None:
    n = int(seconds * 100)
    for k in range(n):
        g = math.radians(20) * math.sin(2 * math.pi * freq_hz * k / 100)
        store.append_telemetry(TelemetrySample(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, g), (0.0, 0.0, 0.0),
                                               (0, 0, 0)))
        store.append_reference(ReferenceSample(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))


def _spectrum_panel(qtbot):
    """A shown plot panel on an empty store with the live spectrum attached: (store, panel, view)."""
    from app.qt.plot_panel import PlotPanel
    from app.qt.spectrum_view import attach_spectrum

    store = TelemetryStore()
    panel = PlotPanel(store, redraw_ms=0)
    qtbot.addWidget(panel)
    view = attach_spectrum(panel)
    panel.show()
    return store, panel, view


def test_live_spectrum_toggles_beside_the_plots_and_finds_the_peak(qtbot):
    store, panel, view = _spectrum_panel(qtbot)
    assert not view.isVisible() and panel.spectrum_button.isCheckable()
    assert panel.graphics.parent() is view.parent()  # side by side in one splitter
    panel.spectrum_button.setChecked(True)
    assert view.isVisible() and view.peak_label.text() == "no telemetry yet"
    _fill(store, 30.0, 7.5)
    view.seconds_spin.setValue(20)
    view.signal_combo.setCurrentIndex(view.signal_combo.findData("gyro"))
    view.axis_combo.setCurrentText("pitch")
    view.redraw()
    assert list(view.peaks) == ["pitch"]
    assert view.peaks["pitch"][0]["freq_hz"] == pytest.approx(7.5, abs=0.3)
    assert "pitch 7.5 Hz" in view.peak_label.text()
    view.axis_combo.setCurrentIndex(0)  # all axes overlaid
    assert len(view.plot.getPlotItem().listDataItems()) == 3
    panel.spectrum_button.setChecked(False)
    assert not view.isVisible()


def test_live_psd_needs_a_segment():
    from app.qt.spectrum_view import live_psd

    assert live_psd(np.arange(10) * 0.01, np.zeros(10)) is None
    f, p, fs = live_psd(np.arange(500) * 0.02, np.sin(2 * math.pi * 5 * np.arange(500) * 0.02))
    assert fs == pytest.approx(50.0) and f[np.argmax(p)] == pytest.approx(5.0, abs=0.8)


def _fill_truth(store: TelemetryStore, start: int, n: int, freq_hz: float) -> None:
    """Telemetry plus, per tick, a truth sample whose true camera pitch swings at ``freq_hz``."""
    from protocol.types import TruthSample

    for k in range(start, start + n):
        a = math.radians(5) * math.sin(2 * math.pi * freq_hz * k / 100)
        store.append_telemetry(TelemetrySample(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                               (0.0, 0.0, 0.0), (0, 0, 0)))
        store.append_truth(TruthSample(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, a), (0.0, 0.0, 0.0)))


def _truth_items(view):
    from app.qt.plot_panel import TRUTH_SIGNALS

    model = view.signal_combo.model()
    items = [model.item(view.signal_combo.findData(name)) for name in TRUTH_SIGNALS]
    assert len(items) == 4
    return items


def test_live_spectrum_offers_truth_only_while_the_link_delivers_it(qtbot):
    from app.qt.plot_panel import NO_TRUTH_TIP

    store, panel, view = _spectrum_panel(qtbot)
    panel.spectrum_button.setChecked(True)
    _fill(store, 10.0, 7.5)  # a real device: telemetry, no truth
    view.redraw()
    assert all(not item.isEnabled() and "only the simulated gimbal" in item.toolTip() for item in _truth_items(view))
    assert view.signal_combo.model().item(view.signal_combo.findData("gyro")).isEnabled()
    _fill_truth(store, 1000, 1000, 3.0)  # now sim: truth with every sample
    view.redraw()
    assert all(item.isEnabled() for item in _truth_items(view))
    view.signal_combo.setCurrentIndex(view.signal_combo.findData("true_attitude"))
    view.axis_combo.setCurrentText("pitch")
    view.redraw()
    assert view.peaks["pitch"][0]["freq_hz"] == pytest.approx(3.0, abs=0.3)
    # a hardware link after sim: telemetry goes on, the truth stops (its last sample > 1 s old)
    for k in range(2000, 2200):
        store.append_telemetry(TelemetrySample(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                               (0, 0, 0)))
    view.redraw()
    assert all(not item.isEnabled() for item in _truth_items(view))
    assert view.peaks == {} and view.peak_label.text() == NO_TRUTH_TIP  # says why, not "too few samples"
    assert view.plot.getPlotItem().listDataItems() == []
