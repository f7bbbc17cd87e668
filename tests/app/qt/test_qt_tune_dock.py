"""The Tune dock in the window on the lock-step simulated gimbal: identify friction as a job
(values per axis and direction, the [friction.*] TOML, Cancel, STOP), the tune's verification
runs in the Runs panel as A/B, the margins labelled by where they come from, the Bode page."""

import tomllib

import pytest

from app.core.testkinds import TestSpec
from app.core.tuning.autotune import TuneOutcome
from app.core.tuning.friction import replace_friction
from app.qt.loop_panel import LoopPanel
from app.qt.main_window import MainWindow
from app.qt.tune_panel import TunePanel
from assets import asset_path
from plant.params import load_params
from protocol.types import Gain, GainKey
from tests.support.wait import parked_at

pytestmark = pytest.mark.gui


def _only(panel, axis: str) -> None:
    for a, box in panel.axis_boxes.items():
        box.setChecked(a == axis)


def test_identify_friction_runs_as_a_job_and_offers_the_toml(qtbot, lockstep_window, tmp_path):
    session, w = lockstep_window
    panel = w.tune_panel.friction_panel
    assert panel.runs_panel is w.runs_panel
    _only(panel, "yaw")
    job = panel.start()
    assert job is not None and session.job is job and not panel.identify_button.isEnabled()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=120_000)
    assert job.state == "done" and panel.identify_button.isEnabled() and panel.progress.value() > 900
    truth = load_params(asset_path("gimbal.toml")).friction[0]
    cells = [[panel.table.item(r, c).text() for c in range(panel.table.columnCount())]
             for r in range(panel.table.rowCount())]
    assert [row[:2] for row in cells] == [["yaw", "+"], ["yaw", "-"]]
    for row, tau, mu in ((cells[0], truth.tau_f_pos, truth.mu_pos), (cells[1], truth.tau_f_neg, truth.mu_neg)):
        assert float(row[2]) == pytest.approx(tau, rel=0.15) and float(row[4]) == pytest.approx(mu, rel=0.15)
        assert 0 < float(row[3]) < 0.2 * tau and float(row[6]) == pytest.approx(tau, rel=0.15)  # se, breakaway
        assert 0 < float(row[7]) < 0.2 * tau and float(row[8]) > 0  # breakaway se, residual
    assert "[friction.yaw]" in panel.toml_view.toPlainText() and panel.save_button.isEnabled()
    saved = panel.save_toml(tmp_path / "friction.toml")
    table = tomllib.loads(saved.read_text())["friction"]["yaw"]
    assert table["tau_f_pos"] == pytest.approx(float(cells[0][2]), rel=1e-3)
    params = panel.save_params(tmp_path / "identified.toml")
    assert load_params(params).friction[0].mu_neg == pytest.approx(float(cells[1][4]), rel=1e-3)
    replace_friction(asset_path("gimbal.toml").read_text(), saved.read_text())  # a params file accepts it
    assert w.runs_panel.runs[-1]["session"] == str(panel.outcome.session)  # recorded, in the Runs panel
    assert panel.outcome.session.parent == w.runs_panel.log_dir


@pytest.mark.parametrize("how", ["cancel", "stop"])
def test_identify_friction_cancel_and_stop(qtbot, lockstep_window, how):
    session, w = lockstep_window
    panel = w.tune_panel.friction_panel
    _only(panel, "roll")
    job = panel.start()
    reached, release = parked_at(job, 0.1)
    qtbot.waitUntil(reached.is_set, timeout=60_000)
    assert not w.gains_panel.isEnabled() and not w.setpoint_panel.isEnabled()  # a job must not be disturbed
    (panel.cancel_button if how == "cancel" else panel.stop_button).click()
    release.set()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=60_000)
    assert job.state == "cancelled" and panel.outcome.cancelled == ("STOP" if how == "stop" else
                                                                    "cancelled from the Tune dock")
    assert panel.table.rowCount() == 0 and not panel.save_button.isEnabled()
    assert w.gains_panel.isEnabled() and w.setpoint_panel.isEnabled() and panel.identify_button.isEnabled()
    assert ("STOPPED" if how == "stop" else "cancelled") in panel.status.text()
    device = session.client.transport.device
    if how == "stop":
        qtbot.waitUntil(lambda: device.firmware.mode == "IDLE", timeout=30_000)
    else:
        assert device.firmware.mode != "IDLE"  # held where it was


SHORT = TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.2, pre_s=0.2, duration_s=0.8,
                 name="pos step roll")


def test_tune_end_shows_its_verification_runs_as_a_b(qtbot, lockstep_window):
    """A tune function that records two real verification runs (the shape run_tune leaves)."""
    from app.core.testrun import run_tests

    session, w = lockstep_window
    seen = {}

    def fake_tune(client, *, link, log_dir, progress, token, **_kw):
        out = TuneOutcome()
        key = GainKey("POS", "ROLL", "P")
        out.present = {key: Gain(10.0, 0.0, 0.0)}
        out.proposed = {key: Gain(20.0, 0.0, 0.0)}
        for name in ("present", "proposed"):
            run = run_tests(client, [SHORT], link=link, log_dir=log_dir, title=f"tune verify: {name} set",
                            plots=False, token=token)
            out.sessions.append(str(run.session))
        seen["log_dir"] = log_dir
        out.verify = {"tests": [], "present_session": out.sessions[0], "proposed_session": out.sessions[-1]}
        out.passed = True
        return out

    panel = w.tune_panel
    panel.tune_fn = fake_tune
    panel.start()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=120_000)
    runs = w.runs_panel
    assert seen["log_dir"] == runs.log_dir
    assert runs.run_a["session"] == panel.outcome.sessions[0]
    assert runs.run_b["session"] == panel.outcome.sessions[1]
    assert runs.list.currentRow() == runs.runs.index(runs.run_b)
    assert "A present" in panel.status.text() and "B proposed" in panel.status.text()
    assert runs.test_combo.currentText() == "pos step roll"
    names = [item.name() for item in runs.plot.getPlotItem().listDataItems()]
    assert any(n.startswith("A ") for n in names) and any(n.startswith("B ") for n in names)


def test_margins_say_which_are_measured(qtbot, fake_session):
    out = TuneOutcome()
    out.margins = {"VEL.PITCH.P": {"crossover_hz": 7.2, "pm_deg": 83.3, "gm_db": 14.4, "ms": 1.43},
                   "VEL.PITCH.N": {"crossover_hz": 9.0, "pm_deg": 40.0, "gm_db": 8.0, "ms": 1.5},
                   "VEL.ROLL.P": {"crossover_hz": 5.0, "pm_deg": 60.0, "gm_db": 10.0, "ms": 1.3},
                   "POS.PITCH.P": {"crossover_hz": 2.0, "pm_deg": 70.0, "gm_db": 20.0, "ms": 1.2}}
    out.margins_model = {"VEL.PITCH.P": {"crossover_hz": 7.0, "pm_deg": 80.0, "gm_db": 15.0, "ms": 1.4}}
    out.scaled_from_measurement = ["VEL.ROLL.P"]
    panel = TunePanel(fake_session)
    qtbot.addWidget(panel)
    panel.show_outcome(out)
    rows = {panel.margins.item(r, 0).text(): [panel.margins.item(r, c).text() for c in range(6)]
            for r in range(panel.margins.rowCount())}
    assert rows["VEL.PITCH.P"][1:4] == ["measured", "7.2", "83.3"]
    assert rows["VEL.ROLL.P"][1] == "measured, scaled" and rows["POS.PITCH.P"][1] == "model"
    assert "(model)" not in panel.models.text()
    row_of = {panel.margins.item(r, 0).text(): r for r in range(panel.margins.rowCount())}
    assert panel.margins.item(row_of["VEL.PITCH.N"], 3).background().color().name() == "#ffc8c8"  # PM 40 < 45
    assert panel.margins.item(row_of["VEL.PITCH.P"], 3).background().color().name() != "#ffc8c8"
    assert "model predicted PM 80" in panel.margins.item(row_of["VEL.PITCH.P"], 3).toolTip()
    panel.margins.cellDoubleClicked.emit(row_of["VEL.PITCH.N"], 2)  # to the Bode page, that loop chosen
    lp = panel.loop_panel
    assert panel.tabs.currentWidget() is lp
    assert (lp.axis.currentText(), lp.loop.currentText(), lp.direction.currentText()) == ("pitch", "vel", "-")


def test_the_tune_dock_reaches_the_bode_view_and_the_loop_dock_stays(qtbot, fake_session):
    w = MainWindow(fake_session)
    qtbot.addWidget(w)
    tabs = [w.tune_panel.tabs.tabText(i) for i in range(w.tune_panel.tabs.count())]
    assert tabs == ["Tune", "Friction", "Loop (Bode)"]
    assert isinstance(w.tune_panel.loop_panel, LoopPanel) and w.tune_panel.loop_panel is not w.loop_panel
    assert "Loop" in w.docks and isinstance(w.loop_panel, LoopPanel)


def test_a_loop_the_tune_measured_is_drawn_from_that_measurement(qtbot, fake_session):
    import numpy as np

    from app.core.tuning.frf import LoopResponse, margins

    f = np.geomspace(0.5, 40, 30)
    s = 2j * np.pi * f
    resp = {d: margins(LoopResponse(f, k * 40 / s * np.exp(-s * 0.012), np.ones(len(f)))) for d, k in
            (("P", 1.0), ("N", 1.5))}
    out = TuneOutcome()
    out.margins = {f"VEL.PITCH.{d}": {"crossover_hz": r.crossover_hz, "pm_deg": r.phase_margin_deg,
                                      "gm_db": r.gain_margin_db, "ms": r.ms} for d, r in resp.items()}
    out.loop_responses = {f"VEL.PITCH.{d}": r for d, r in resp.items()}
    panel = TunePanel(fake_session)
    qtbot.addWidget(panel)
    panel.show_outcome(out)
    row_of = {panel.margins.item(r, 0).text(): r for r in range(panel.margins.rowCount())}
    panel.margins.cellDoubleClicked.emit(row_of["VEL.PITCH.N"], 0)
    lp = panel.loop_panel
    assert lp.direction.currentText() == "-" and "tune's measurement of VEL.PITCH" in lp.status.text()
    x, y = lp.curves["L"].getData()
    assert np.allclose(y, 20 * np.log10(np.abs(resp["N"].L)))  # the - direction's measured L, not a new run
    assert f"-: crossover {resp['N'].crossover_hz:.3g} Hz, PM {resp['N'].phase_margin_deg:.3g} deg" in lp.margins.text()
    lp.direction.setCurrentText("+")
    assert np.allclose(lp.curves["L"].getData()[1], 20 * np.log10(np.abs(resp["P"].L)))
