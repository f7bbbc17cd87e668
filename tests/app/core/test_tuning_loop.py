"""Loop frequency response on the lock-step simulated gimbal: the seed hardware set's limit-cycling
pitch position loop shows a negative gain margin, the stable set (POS pitch K 20) a positive one; the
estimator on a known discrete loop; the CLI's JSON and Bode PNG."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.experiments import TestEngine
from app.core.links import open_client
from app.core.testkinds import TestSpec
from app.core.tuning.frf import estimate_loop, line_indices, multisine
from plant.fw_gains import seed_hardware_gains
from protocol.types import Gain, GainKey

ROOT = Path(__file__).resolve().parents[3]


def test_estimator_recovers_a_known_loop():
    # L(z) = k z^-1 / (1 - z^-1) (integrator with a delay): crossover and PM known in closed form
    fs, n = 100.0, 200
    lines = line_indices(n, fs, 0.5, 40.0, 24)
    r = np.tile(multisine(n, lines, 1.0), 4)
    k = 0.3
    y = np.zeros_like(r)
    for t in range(1, len(r)):  # y[t] = y[t-1] + k (r[t-1] - y[t-1])
        y[t] = y[t - 1] + k * (r[t - 1] - y[t - 1])
    resp = estimate_loop(r[n:], y[n:], fs_hz=fs, n_period=n, lines=lines)  # the first period is the transient
    w = 2 * np.pi * resp.freq_hz / fs
    true = k * np.exp(-1j * w) / (1 - np.exp(-1j * w))
    assert np.allclose(resp.L, true, rtol=1e-6)
    # |L| = 1 where k = 2 sin(w/2): the crossover; PM = 90 deg - w/2
    wc = 2 * math.asin(k / 2)
    assert resp.crossover_hz == pytest.approx(wc * fs / (2 * math.pi), rel=0.02)
    assert resp.phase_margin_deg == pytest.approx(90 - math.degrees(wc / 2), abs=2.0)


def _pitch_pos_loop(k_pos=None):
    client = open_client("sim", record=False)
    try:
        for key, gain in seed_hardware_gains().items():  # Table 3.1 hardware column, POS K 40
            client.set_gain(key, gain)
        if k_pos is not None:
            for d in ("P", "N"):
                client.set_gain(GainKey("POS", "PITCH", d), Gain(k_pos, 0.0, 0.0))
        with TestEngine(client) as engine:
            return engine.run(TestSpec("loop", axis="pitch", loop="pos"))
    finally:
        client.close()


def test_limit_cycling_pitch_position_loop_has_no_margin_the_stable_set_has():
    seed = _pitch_pos_loop().metrics
    stable = _pitch_pos_loop(20.0).metrics
    assert seed["gain_margin_db"] < 1.0       # the seed hardware set limit-cycles: no gain margin
    assert stable["gain_margin_db"] > 3.0     # measured 3.6-6 dB (the estimate scatters by about 1 dB)
    assert stable["phase_margin_deg"] > 10.0
    assert stable["crossover_hz"] == pytest.approx(5.5, abs=2.0)
    for d in ("+", "-"):
        assert stable["directions"][d]["bins_used"] >= 10


def test_cli_velocity_loop_json_and_plot(tmp_path):
    png = tmp_path / "bode.png"
    r = subprocess.run([sys.executable, "-m", "app", "loop", "--axis", "pitch", "--loop", "vel", "--json",
                        "--plot", str(png), "--log-dir", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["kind"] == "loop" and doc["loop"] == "vel"
    for d in ("+", "-"):
        m = doc["directions"][d]
        assert m["bins_used"] >= 8
        assert m["crossover_hz"] is not None and 1.0 < m["crossover_hz"] < 20.0
        assert "5" in m["sensitivity_at_hz"]
    assert png.stat().st_size > 10_000


def test_the_bode_plot_draws_both_directions_with_their_margins():
    import numpy as np
    from matplotlib.figure import Figure

    from app.core.tuning.frf import LoopResponse, margins, plot_bode

    f = np.geomspace(0.5, 40, 20)
    s = 2j * np.pi * f
    resp = {d: margins(LoopResponse(f, k * 40 / s * np.exp(-s * 0.012), np.ones(len(f)))) for d, k in
            (("+", 1.0), ("-", 1.6))}
    fig = Figure()
    plot_bode(resp, fig, "t")
    ax1, ax2, _ax3 = fig.axes
    gains = {ln.get_label(): ln.get_ydata() for ln in ax1.get_lines() if ln.get_label().startswith("|L|")}
    assert set(gains) == {"|L| +", "|L| -"}
    assert np.allclose(gains["|L| -"], 20 * np.log10(np.abs(resp["-"].L)))
    notes = {t.get_text() for t in ax2.texts}
    assert notes == {f"{d} PM {r.phase_margin_deg:.0f} deg" for d, r in resp.items()}
