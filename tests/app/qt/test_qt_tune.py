"""The Tune dock (issue 11 part 4): a tune runs as a job; differences highlighted; apply only when verified."""

from __future__ import annotations

from app.core.tuning.autotune import TuneOutcome
from app.qt.tune_panel import TunePanel
from protocol.types import Gain, GainKey

P = GainKey("VEL", "PITCH", "P")
N = GainKey("VEL", "PITCH", "N")


def _outcome(passed: bool) -> TuneOutcome:
    out = TuneOutcome()
    out.present = {P: Gain(0.08, 0.01, 0.0), N: Gain(0.07, 0.01, 0.0)}
    out.proposed = {P: Gain(0.36, 0.386, 0.0), N: Gain(0.07, 0.01, 0.0)}
    out.models = {"pitch.P": {"K_rad_s": 6.5, "d0": 0.02, "tau_s": 0.01, "delay_ticks": 0}}
    out.margins = {"VEL.PITCH.P": {"crossover_hz": 7.2, "pm_deg": 83.3, "gm_db": 14.4, "ms": 1.43}}
    out.verify = {"tests": [{"name": "stabilise roll", "failures": [] if passed else ["worse residual"]}]}
    out.passed = passed
    out.sessions = ["/x/a.kdlog", "/x/b.kdlog"]
    return out


def test_tune_runs_as_a_job_and_shows_the_differences(qtbot, fake_session):
    calls = []

    def fake_tune(client, **kw):
        calls.append(kw)
        kw["progress"](0.5, "identify: pitch +")
        return _outcome(passed=False)

    panel = TunePanel(fake_session, tune_fn=fake_tune)
    qtbot.addWidget(panel)
    panel.objective.setCurrentText("track")
    panel.start()
    qtbot.waitUntil(lambda: panel.outcome is not None, timeout=30_000)
    assert calls[0]["objective"] == "track" and calls[0]["token"] is not None
    assert panel.table.rowCount() == 2
    rows = panel.differing_rows()
    assert [panel.table.item(r, 0).text() for r in rows] == [str(P)]  # only the changed key is highlighted
    assert "NOT verified" in panel.status.text() and "worse residual" in panel.status.text()
    assert not panel.apply_button.isEnabled() and not panel.save_button.isEnabled()
    assert panel.tune_button.isEnabled()


def test_apply_writes_only_a_verified_set_and_only_what_changed(qtbot, fake_session):
    sent = []
    fake_session.set_gain = lambda key, gain: sent.append((key, gain))
    saved = []
    fake_session.save_gains = lambda: saved.append(True)
    panel = TunePanel(fake_session)
    qtbot.addWidget(panel)
    panel.show_outcome(_outcome(passed=False))
    panel.apply(save=True)
    assert sent == [] and saved == []
    panel.show_outcome(_outcome(passed=True))
    assert panel.apply_button.isEnabled()
    panel.save_button.click()
    assert sent == [(P, Gain(0.36, 0.386, 0.0))] and saved == [True]


def test_main_window_has_the_tune_dock(qtbot, fake_session):
    from app.qt.main_window import MainWindow

    w = MainWindow(fake_session)
    qtbot.addWidget(w)
    assert "Tune" in w.docks and isinstance(w.tune_panel, TunePanel)
