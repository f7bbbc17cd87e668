"""Done-when of issue 14 on the simulated gimbal (lock-step, seeded).

A program sends random JPOS steps for 60 s while the session records; ``kardan analyse``
on that session must give the rise time (within 20 %) and overshoot (within 5 percentage
points) of ``kardan test step`` on the same gimbal and gains, on every axis, for the
factory (= seed hardware) set and for its stable variant (POS pitch K = 20).  On the
seed hardware set the pitch joint limit-cycles (README: about +/-5 deg near 8-9 Hz): the
spectra at rest show the peak and the buzz numbers show it; on the stable set neither.
"""

from __future__ import annotations

import json
import math

import pytest

from app.core.experiments import TestEngine, TestSpec
from app.core.links import open_client
from tests.support.cli import run
from tests.support.random_setpoints import apply_stable_gains, record_random_session

AXES = ("yaw", "roll", "pitch")
SEED = 3


def _step_tests(stable: bool, capsys, folder) -> dict[str, dict]:
    """``kardan test step --axis A`` (default +45 deg) per axis; the stable set through the same
    engine with the gains applied first (the CLI has no gains option)."""
    if not stable:
        out = {}
        for axis in AXES:
            code, text, _ = run(capsys, "test", "step", "--axis", axis, "--seed", str(SEED), "--json", "--no-plot",
                                "--log-dir", str(folder))
            assert code in (0, 1)
            out[axis] = json.loads(text)
        return out
    client = open_client("sim", seed=SEED, record=False)
    try:
        apply_stable_gains(client)
        engine = TestEngine(client)
        return {a: engine.run(TestSpec("step", axis=a, loop="pos", amplitude_rad=math.radians(45))).metrics
                for a in AXES}
    finally:
        client.close()


@pytest.fixture(scope="module", params=[False, True], ids=["seed-hardware", "stable"])
def case(request, tmp_path_factory):
    """(stable?, folder, session path): one 60 s random-setpoint session per gain set."""
    folder = tmp_path_factory.mktemp("analysis-sim")
    return request.param, folder, str(record_random_session(folder, 60.0, seed=SEED, stable=request.param))


def _analyse(capsys, session: str, *extra) -> dict:
    code, text, err = run(capsys, "analyse", session, "--json", *extra)
    assert code == 0, err
    return json.loads(text)


def test_analyse_agrees_with_the_scripted_step_test(case, capsys):
    stable, folder, session = case
    doc = _analyse(capsys, session)
    steps = _step_tests(stable, capsys, folder)
    for axis in AXES:
        est = doc["axes"][axis]["step_response"]
        ref = steps[axis]
        assert est["windows_used"] >= 40, (axis, est["windows_rejected"])
        assert est["rise_time_s"] == pytest.approx(ref["rise_time_s"], rel=0.20), axis
        assert abs(est["overshoot_pct"] - ref["overshoot_pct"]) <= 5.0, (axis, est["overshoot_pct"],
                                                                        ref["overshoot_pct"])


def test_pitch_limit_cycle_shows_in_spectra_and_buzz_only_on_the_seed_set(case, capsys):
    stable, _folder, session = case
    doc = _analyse(capsys, session, "--axis", "pitch")
    pitch = doc["axes"]["pitch"]
    assert list(doc["axes"]) == ["pitch"]
    buzz = pitch["buzz"]
    assert buzz["rest_s"] > 20
    peaks = {q: pitch["spectra"][q]["rest"]["peaks"] for q in ("gyro", "encoder_rate", "duty")}
    if not stable:
        for q, p in peaks.items():
            assert 6.0 <= p[0]["freq_hz"] <= 11.0, (q, p[0])  # the largest peak at rest: the limit cycle
        assert peaks["gyro"][0]["level_db"] > 0  # > 1 (rad/s)^2/Hz
        assert buzz["joint_p2p_counts"] > 15 and buzz["duty_rms_permille"] > 300
        assert buzz["sign_flips_per_s"] == pytest.approx(2 * peaks["gyro"][0]["freq_hz"], rel=0.25)
    else:
        for q in ("gyro", "encoder_rate"):
            near = [p for p in peaks[q] if 6.0 <= p["freq_hz"] <= 11.0]
            assert all(p["level_db"] < -20 for p in near), (q, near)
        assert buzz["joint_p2p_counts"] < 3 and buzz["duty_rms_permille"] < 100
