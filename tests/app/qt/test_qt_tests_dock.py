"""The Tests dock on the lock-step simulated gimbal: Run, progress, results, the Runs panel's
A/B overlay, Cancel and STOP during a run, editors locked, a replay link refused."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from app.qt.tests_panel import TestsPanel
from tests.support.wait import parked_at

pytestmark = pytest.mark.gui

SHORT = """
[meta]
name = "short"

[[test]]
name = "pos step roll +20 deg"
kind = "step"
loop = "pos"
axis = "roll"
amplitude_deg = 20
pre_s = 0.5
duration_s = 1.0
limits = { settling_time_s = { max = 1.0 }, limit_cycle = { max = 0 } }

[[test]]
name = "stabilise yaw 10 deg 2 Hz"
kind = "stabilise"
axis = "yaw"
amplitude_deg = 10
freq_hz = 2
pre_s = 0.2
settle_s = 0.8
duration_s = 1.0
"""

LONG = """
[[test]]
name = "long pitch step"
kind = "step"
loop = "pos"
axis = "pitch"
amplitude_deg = 30
duration_s = 20.0
"""


def _file(tmp_path, name, text) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _device(session):
    return session.client.transport.device


def test_dock_opens_with_the_seed_file_all_checked(lockstep_window):
    _, w = lockstep_window
    assert w.docks["Tests"].windowTitle() == "Tests"
    panel = w.tests_panel
    assert panel.file.name == "seed.toml" and panel.list.count() == 15
    assert len(panel.checked_specs()) == 15
    assert panel.run_button.text() == "Run" and panel.cancel_button.text() == "Cancel"


def test_run_shows_results_locks_editors_and_overlays_two_runs(qtbot, lockstep_window, tmp_path):
    session, w = lockstep_window
    panel = w.tests_panel
    assert panel.load_file(_file(tmp_path, "short.toml", SHORT))
    job = panel.run()
    assert job is not None
    assert not w.gains_panel.isEnabled() and not w.setpoint_panel.isEnabled()  # a run must not be disturbed
    assert w.stop_button.isEnabled()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=60_000)
    assert w.gains_panel.isEnabled() and w.setpoint_panel.isEnabled()
    out = panel.outcome
    assert panel.results.rowCount() == 2
    assert [panel.results.item(i, 0).text() for i in range(2)] == ["pos step roll +20 deg", "stabilise yaw 10 deg 2 Hz"]
    assert panel.results.item(0, 1).text() in ("PASS", "FAIL")
    assert panel.progress.format() in ("PASS", "FAIL")
    # recorded exactly as `kardan test run`: session, metrics JSON with the file, one PNG per test
    doc = json.loads(out.metrics_file.read_text())
    assert doc["file"].endswith("short.toml") and len(doc["tests"]) == 2 and len(doc["plots"]) == 2
    assert out.session.parent == w.runs_panel.log_dir
    runs = w.runs_panel
    assert runs.list.currentRow() == runs.runs.index(runs.run_b) and runs.run_b["metrics_file"] == str(out.metrics_file)
    first = out.metrics_file
    # a second run of the same file: A = the previous run, B = this one, overlaid
    panel.outcome = None
    panel.run()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=60_000)
    assert runs.run_a["metrics_file"] == str(first)
    assert runs.run_b["metrics_file"] == str(panel.outcome.metrics_file)
    runs.test_combo.setCurrentText("pos step roll +20 deg")
    runs.update_overlay()
    names = [item.name() for item in runs.plot.getPlotItem().listDataItems()]
    assert any(n.startswith("A ") for n in names) and any(n.startswith("B ") for n in names)


def test_cancel_ends_the_run_holding_the_joints(qtbot, lockstep_window, tmp_path):
    session, w = lockstep_window
    panel = w.tests_panel
    assert panel.load_file(_file(tmp_path, "long.toml", LONG))
    job = panel.run()
    reached, release = parked_at(job, 0.2)
    qtbot.waitUntil(reached.is_set, timeout=60_000)
    qtbot.waitUntil(lambda: "left" in panel.progress.format(), timeout=30_000)
    assert "long pitch step" in panel.progress.format()
    at_cancel = job.fraction
    panel.cancel_button.click()
    release.set()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=30_000)
    # it ended where it was cancelled (a loaded machine may reach any point before the click)
    assert job.state == "cancelled" and job.fraction < 1.0 and job.fraction - at_cancel < 0.1
    assert _device(session).firmware.mode == "JPOS"  # held where it was, motors on
    assert panel.results.item(0, 1).text() == "CANCELLED" and panel.progress.format() == "CANCELLED"
    assert json.loads(panel.outcome.metrics_file.read_text())["cancelled"] == "cancelled"


def test_stop_during_a_run_stops_the_motors_and_ends_it(qtbot, lockstep_window, tmp_path):
    session, w = lockstep_window
    panel = w.tests_panel
    assert panel.load_file(_file(tmp_path, "long.toml", LONG))
    job = panel.run()
    reached, release = parked_at(job, 0.2)
    qtbot.waitUntil(reached.is_set, timeout=60_000)
    w.stop_button.click()
    release.set()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=30_000)
    assert job.state == "cancelled" and job.reason == "STOP"
    qtbot.waitUntil(lambda: _device(session).firmware.mode == "IDLE", timeout=30_000)
    assert panel.progress.format() == "STOPPED" and w.gains_panel.isEnabled()


def test_quick_form_adds_a_single_test(qtbot, lockstep_window):
    _, w = lockstep_window
    panel = w.tests_panel
    panel.kind_combo.setCurrentText("stabilise")
    panel.axis_combo.setCurrentText("roll")
    panel.amp_spin.setValue(5.0)
    panel.freq_spin.setValue(3.0)
    spec = panel.add_quick()
    assert spec.kind == "stabilise" and spec.freq_hz == 3.0 and math.isclose(spec.amplitude_rad, math.radians(5))
    assert panel.list.count() == 16 and panel.list.item(15).text() == spec.name
    panel.kind_combo.setCurrentText("step")
    panel.amp_spin.setValue(300.0)  # beyond the roll joint: refused with the reason
    assert panel.add_quick() is None and "roll joint range" in panel.status_label.text()


def test_a_replay_link_says_why_it_cannot_run(qtbot):
    fake = SimpleNamespace(link="replay:some.kdlog", state="connected", job=None, telemetry_hz=None)
    bridge = SimpleNamespace(event_received=SimpleNamespace(connect=lambda f: None))
    panel = TestsPanel(fake, bridge)
    qtbot.addWidget(panel)
    assert panel.run() is None
    assert "recording cannot run tests" in panel.status_label.text()
