"""Done-when of issue 14 on the simulated gimbal (lock-step, seeded).

A program sends random JPOS steps for 60 s while the session records; ``kardan analyse``
on that session must give the rise time (within 20 %) and overshoot (within 5 percentage
points) of scripted step tests (the engine of ``kardan test step``, +45 and -45 deg: the
log steps both ways) on the same gimbal and gains, on every axis, for the factory set,
the seed hardware set (seed Table 3.1 hardware column, position K = 40) and its stable
variant (POS pitch K = 20).  On the seed hardware set the pitch joint limit-cycles
(README: about +/-5 deg near 8-9 Hz): the spectra at rest show the peak and the buzz
numbers show it; on the stable set (and a factory set that differs from the seed
hardware set) neither does.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.core.experiments import TestEngine, TestSpec
from app.core.links import open_client
from plant.fw_gains import factory_gains
from tests.support.cli import run
from tests.support.random_setpoints import GAIN_SETS, apply_gains, record_random_session, seed_hardware_gains

AXES = ("yaw", "roll", "pitch")
SEED = 3


@pytest.fixture(scope="module", params=list(GAIN_SETS))
def case(request, tmp_path_factory):
    """(set name, its gains or None, session path): one 60 s random-setpoint session per gain set."""
    make = GAIN_SETS[request.param]
    gains = make() if make else None
    folder = tmp_path_factory.mktemp(f"analysis-{request.param}")
    return request.param, gains, str(record_random_session(folder, 60.0, seed=SEED, gains=gains))


def _step_tests(gains) -> dict[str, dict[str, float]]:
    """Mean rise time and overshoot of the +45 and -45 deg scripted position steps, per axis."""
    client = open_client("sim", seed=SEED, record=False)
    try:
        apply_gains(client, gains)
        engine = TestEngine(client)
        out = {}
        for axis in AXES:
            m = [engine.run(TestSpec("step", axis=axis, loop="pos", amplitude_rad=math.radians(a))).metrics
                 for a in (45.0, -45.0)]
            out[axis] = {k: float(np.mean([x[k] for x in m])) for k in ("rise_time_s", "overshoot_pct")}
        return out
    finally:
        client.close()


def _analyse(capsys, session: str, *extra) -> dict:
    code, text, err = run(capsys, "analyse", session, "--json", *extra)
    assert code == 0, err
    return json.loads(text)


def test_analyse_agrees_with_the_scripted_step_test(case, capsys):
    _name, gains, session = case
    doc = _analyse(capsys, session)
    steps = _step_tests(gains)
    for axis in AXES:
        est = doc["axes"][axis]["step_response"]
        ref = steps[axis]
        assert est["windows_used"] >= 40, (axis, est["windows_rejected"])
        assert est["rise_time_s"] == pytest.approx(ref["rise_time_s"], rel=0.20), (axis, est["rise_time_s"], ref)
        assert abs(est["overshoot_pct"] - ref["overshoot_pct"]) <= 5.0, (axis, est["overshoot_pct"], ref)


def test_the_cli_step_test_is_the_engine(tmp_path, capsys):
    """The scripted reference above is what ``kardan test step`` prints (factory set, seed 3; the
    CLI's recorder reads the gains first, so the noise differs by a few ticks)."""
    code, text, _ = run(capsys, "test", "step", "--axis", "roll", "--seed", str(SEED), "--json", "--no-plot",
                        "--log-dir", str(tmp_path))
    assert code in (0, 1)
    client = open_client("sim", seed=SEED, record=False)
    try:
        m = TestEngine(client).run(TestSpec("step", axis="roll", loop="pos", amplitude_rad=math.radians(45))).metrics
    finally:
        client.close()
    assert json.loads(text)["rise_time_s"] == pytest.approx(m["rise_time_s"], abs=0.005)


def test_pitch_limit_cycle_shows_in_spectra_and_buzz_only_on_the_seed_set(case, capsys):
    name, gains, session = case
    doc = _analyse(capsys, session, "--axis", "pitch")
    pitch = doc["axes"]["pitch"]
    assert list(doc["axes"]) == ["pitch"]
    buzz = pitch["buzz"]
    assert buzz["rest_s"] > 20
    peaks = {q: pitch["spectra"][q]["rest"]["peaks"] for q in ("gyro", "encoder_rate", "duty")}
    seed_set = gains == seed_hardware_gains() or (gains is None and factory_gains() == seed_hardware_gains())
    if seed_set:
        for q, p in peaks.items():
            assert 6.0 <= p[0]["freq_hz"] <= 11.0, (q, p[0])  # the largest peak at rest: the limit cycle
        assert peaks["gyro"][0]["level_db"] > 0  # > 1 (rad/s)^2/Hz
        assert buzz["joint_p2p_counts"] > 15 and buzz["duty_rms_permille"] > 300
        assert buzz["sign_flips_per_s"] == pytest.approx(2 * peaks["gyro"][0]["freq_hz"], rel=0.25)
    else:
        for q in ("gyro", "encoder_rate"):
            near = [p for p in peaks[q] if 6.0 <= p["freq_hz"] <= 11.0]
            assert all(p["level_db"] < -20 for p in near), (name, q, near)
        assert buzz["joint_p2p_counts"] < 3 and buzz["duty_rms_permille"] < 100, (name, buzz)


def test_step_test_metrics_carry_the_buzz_so_a_humming_tune_fails_a_limit():
    from tests.support.random_setpoints import stable_gains

    out = {}
    for name, gains in (("seed", seed_hardware_gains()), ("stable", stable_gains())):
        client = open_client("sim", seed=SEED, record=False)
        try:
            apply_gains(client, gains)
            spec = TestSpec("step", axis="pitch", loop="pos", amplitude_rad=math.radians(45),
                            limits={"buzz_joint_p2p_counts": {"max": 4.0}})
            out[name] = TestEngine(client).run(spec)
        finally:
            client.close()
    seed, stable = out["seed"], out["stable"]
    assert seed.metrics["buzz_joint_p2p_counts"] > 15 and seed.metrics["buzz_duty_rms_permille"] > 300
    assert seed.metrics["buzz_sign_flips_per_s"] > 12  # twice the limit cycle's ~9 Hz, less a few
    assert not seed.passed and "buzz_joint_p2p_counts" in seed.failures[0]
    assert stable.metrics["buzz_joint_p2p_counts"] < 3 and stable.passed


def test_vel_loop_from_jvel_use(tmp_path, capsys):
    """Rate steps rest <-> 30-60 deg/s: the rate loop's 3-5 sample rise, within 40 % / 15 points of
    scripted +/-45 deg/s steps (themselves uncertain by ~25 % at this encoder resolution)."""
    from tests.support.random_setpoints import drive_random_jvel

    client = open_client("sim", seed=1, log_dir=tmp_path)
    try:
        apply_gains(client, seed_hardware_gains())  # the rate loops of Table 3.1 (not the factory retune)
        client.set_telemetry_rate(100)
        drive_random_jvel(client, 20.0, seed=1)
    finally:
        client.close()
    doc = _analyse(capsys, str(client.recorder.path), "--loop", "vel")
    assert doc["reference"] == "omega_ref -> omega"
    client = open_client("sim", seed=1, record=False)
    try:
        apply_gains(client, seed_hardware_gains())
        engine = TestEngine(client)
        for axis in AXES:
            m = [engine.run(TestSpec("step", axis=axis, loop="vel", amplitude_rad=math.radians(a),
                                     duration_s=1.5)).metrics for a in (45.0, -45.0)]
            est = doc["axes"][axis]["step_response"]
            assert est["windows_used"] >= 40
            assert est["rise_time_s"] == pytest.approx(np.mean([x["rise_time_s"] for x in m]), rel=0.40), axis
            assert abs(est["overshoot_pct"] - np.mean([x["overshoot_pct"] for x in m])) <= 15.0, axis
    finally:
        client.close()
