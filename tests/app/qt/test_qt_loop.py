"""The Loop dock: a measured loop result shown as a Bode view with its margins."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pytestqt")

from app.core.testkinds import TestResult, TestSpec  # noqa: E402
from app.core.tuning.frf import estimate_loop, line_indices, multisine  # noqa: E402
from app.qt.loop_panel import LoopPanel  # noqa: E402


class _Session:
    link = "sim"

    def stop(self):
        pass

    def cancel_job(self, reason):
        pass


def _result():
    fs, n = 100.0, 200
    lines = line_indices(n, fs, 0.5, 40.0, 24)
    r = np.tile(multisine(n, lines, 1.0), 4)
    y = np.zeros_like(r)
    for t in range(1, len(r)):
        y[t] = y[t - 1] + 0.3 * (r[t - 1] - y[t - 1])
    resp = estimate_loop(r[n:], y[n:], fs_hz=fs, n_period=n, lines=lines)
    m = {**resp.metrics(), "sensitivity_at_hz": {}}
    return TestResult(TestSpec("loop", axis="pitch", loop="vel"), {"directions": {"+": m, "-": m}}, [],
                      {"responses": {"+": resp, "-": resp}})


def test_loop_dock_draws_bode_and_margins(qtbot):
    panel = LoopPanel(_Session())
    qtbot.addWidget(panel)
    res = _result()
    panel.show_result(res)
    x, y = panel.curves["L"].getData()
    assert len(x) == len(res.series["responses"]["+"].freq_hz) > 10
    assert y[0] > 0 > y[-1]  # |L| falls through 0 dB
    assert "crossover 4.79 Hz, PM 81.4 deg, GM n/a" in panel.margins.text()
    assert panel.markers[0].value() == pytest.approx(np.log10(4.79), abs=0.01)
    panel.direction.setCurrentText("-")
    assert len(panel.curves["phase"].getData()[0]) == len(x)
