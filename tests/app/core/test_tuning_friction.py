"""Friction identification on the lock-step simulated gimbal: the identified values against the
true ones of several presets (default, asymmetric, heavier), the TOML block loaded back, the
divergence guard.  The identification sees only the link; the presets are params files given
to the simulated device alone."""

from __future__ import annotations

import pytest

from app.core.experiments import TestEngine
from app.core.links import open_client
from app.core.testkinds import TestSpec
from app.core.tuning.friction import FRICTION_KEYS, friction_toml, replace_friction, write_params_with_friction
from app.core.tuning.guard import ExperimentAborted
from app.core.tuning.motor import axis_motor
from assets import asset_path
from plant.params import load_params

DEFAULT = asset_path("gimbal.toml")
UNIT = {"tau_f_pos": "nm", "tau_f_neg": "nm", "mu_pos": "nm_s_rad", "mu_neg": "nm_s_rad"}


def _preset(tmp_path, name: str, friction: dict[str, dict[str, float]]):
    blocks = "\n".join(f"[friction.{ax}]\n" + "\n".join(f"{k} = {v}" for k, v in vals.items()) + "\n"
                       for ax, vals in friction.items())
    return write_params_with_friction(DEFAULT, blocks, tmp_path / f"{name}.toml")


def _identify(axis: str, sim_params=None):
    client = open_client("sim", record=False, params_path=sim_params)
    try:
        spec = TestSpec("friction", axis=axis, params={"motor": axis_motor(axis).as_dict()})
        with TestEngine(client) as engine:
            return engine.run(spec)
    finally:
        client.close()


def _check(result, truth) -> None:
    m = result.metrics
    for k in FRICTION_KEYS:
        true = getattr(truth, k)
        got = m[f"{k}_{UNIT[k]}"]
        assert abs(got - true) <= 0.15 * true, f"{result.spec.axis} {k}: {got:.4f} vs true {true:.4f}"
        assert 0 < m[f"{k}_se_{UNIT[k]}"] < 0.2 * true  # the error is honest: a few SE cover the truth
        assert abs(got - true) <= 4 * m[f"{k}_se_{UNIT[k]}"] + 0.02 * true
    assert m["device_s"] <= 60.0
    assert m["vbat_v"] == pytest.approx(17.0)


@pytest.mark.parametrize("axis", ["yaw", "roll", "pitch"])
def test_default_preset_within_15_percent(axis):
    result = _identify(axis)
    _check(result, load_params(DEFAULT).friction[("yaw", "roll", "pitch").index(axis)])
    # the duty ramps break away near the Coulomb level (the simulated stiction level)
    m = result.metrics
    truth = load_params(DEFAULT).friction[("yaw", "roll", "pitch").index(axis)]
    assert m["breakaway_pos_nm"] == pytest.approx(truth.tau_f_pos, rel=0.15)
    assert m["breakaway_neg_nm"] == pytest.approx(truth.tau_f_neg, rel=0.15)
    for d in ("pos", "neg"):  # each breakaway has its standard error, and a few of them cover the truth
        true = getattr(truth, f"tau_f_{d}")
        assert 0 < m[f"breakaway_{d}_se_nm"] < 0.2 * true
        assert abs(m[f"breakaway_{d}_nm"] - true) <= 3 * m[f"breakaway_{d}_se_nm"] + 0.02 * true


ASYM = {"roll": {"tau_f_pos": 0.10, "tau_f_neg": 0.30, "mu_pos": 0.02, "mu_neg": 0.05},
        "pitch": {"tau_f_pos": 0.09, "tau_f_neg": 0.03, "mu_pos": 0.04, "mu_neg": 0.012},
        "yaw": {"tau_f_pos": 0.30, "tau_f_neg": 0.55, "mu_pos": 0.06, "mu_neg": 0.035}}


@pytest.mark.parametrize("axis", ["yaw", "roll", "pitch"])
def test_asymmetric_preset_within_15_percent(tmp_path, axis):
    path = _preset(tmp_path, "asym", {axis: ASYM[axis]})
    truth = load_params(path).friction[("yaw", "roll", "pitch").index(axis)]
    assert truth.tau_f_pos == ASYM[axis]["tau_f_pos"]
    _check(_identify(axis, path), truth)


def test_heavy_friction_preset_pitch(tmp_path):
    vals = {"tau_f_pos": 0.12, "tau_f_neg": 0.10, "mu_pos": 0.03, "mu_neg": 0.045}
    path = _preset(tmp_path, "heavy", {"pitch": vals})
    _check(_identify("pitch", path), load_params(path).friction[2])


def test_toml_block_loads_back(tmp_path):
    result = _identify("pitch")
    from app.core.tuning.friction import FrictionFit

    m = result.metrics
    fit = FrictionFit("pitch", {k: m[f"{k}_{UNIT[k]}"] for k in FRICTION_KEYS},
                      {k: m[f"{k}_se_{UNIT[k]}"] for k in FRICTION_KEYS}, (0, 0), (0, 0), 0.0, 1)
    text = replace_friction(DEFAULT.read_text(encoding="utf-8"), friction_toml([fit]))
    out = tmp_path / "identified.toml"
    out.write_text(text, encoding="utf-8")
    p = load_params(out)
    assert p.friction[2].mu_neg == pytest.approx(m["mu_neg_nm_s_rad"], rel=1e-4)
    assert p.friction[0] == load_params(DEFAULT).friction[0]  # the other tables are kept


def test_divergence_aborts_with_motors_off(tmp_path):
    # friction far beyond what the duty can drive: the rate loop saturates and the guard stops it
    path = _preset(tmp_path, "stuck", {"pitch": {"tau_f_pos": 0.9, "tau_f_neg": 0.9, "mu_pos": 0.0, "mu_neg": 0.0}})
    client = open_client("sim", record=False, params_path=path)
    modes = []
    client.add_listener(lambda e, p: modes.append(p.mode) if e == "status" else None)
    try:
        spec = TestSpec("friction", axis="pitch", params={"motor": axis_motor("pitch").as_dict()})
        with TestEngine(client) as engine, pytest.raises(ExperimentAborted, match="duty saturated"):
            engine.run(spec)
        client.wait_ticks(120)
    finally:
        client.close()
    assert modes[-1] == "IDLE"


def test_test_file_friction_kind_takes_the_motor_from_a_params_file(tmp_path):
    from app.core.experiments import TestDefinitionError, load_test_file

    f = tmp_path / "id.toml"
    f.write_text('[[test]]\nkind = "friction"\naxis = "roll"\nbudget_s = 45\n', encoding="utf-8")
    _meta, (spec,) = load_test_file(f)
    assert spec.params["motor"] == axis_motor("roll").as_dict()
    assert spec.device_ticks() == 4500
    f.write_text('[[test]]\nkind = "friction"\naxis = "roll"\nparams_file = "nope.toml"\n', encoding="utf-8")
    with pytest.raises(TestDefinitionError, match="params_file.*nope.toml"):
        load_test_file(f)
    f.write_text('[[test]]\nkind = "friction"\naxis = "roll"\nbudget_s = 5\n', encoding="utf-8")
    with pytest.raises(TestDefinitionError, match="budget_s"):
        load_test_file(f)


def test_cancel_through_the_job_lane_ends_the_identification(tmp_path):
    from app.core.jobs import JobLane
    from app.core.testrun import start_test_run

    client = open_client("sim", record=False)
    try:
        spec = TestSpec("friction", axis="pitch", params={"motor": axis_motor("pitch").as_dict()})
        seen = []

        def progress(job):
            seen.append(job.fraction)
            if job.fraction > 0.1:
                job.cancel("user cancel")

        job = start_test_run(JobLane(client), [spec], link="sim", log_dir=tmp_path, plots=False,
                             on_progress=progress)
        assert job.wait(120)
        outcome = job.result
        assert outcome.cancelled == "user cancel"
        assert outcome.results[0].cancelled == "user cancel" and not outcome.results[0].metrics
        # ended soon after the cancel (at 10 % of the 60 s budget), not at the end of the run
        assert client.last_tick < 0.3 * 6000
        assert max(seen[:-1]) < 0.3
    finally:
        client.close()
