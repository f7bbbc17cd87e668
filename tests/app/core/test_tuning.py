"""Auto-tune (issue 11 part 3): the duty-step identification on the simulator and the design rule."""

from __future__ import annotations

import pytest

from app.core.experiments import TestEngine
from app.core.testkinds import TestDefinitionError, TestSpec
from app.core.tuning.design import design_position, design_velocity, margins, velocity_loop
from app.core.tuning.plant_id import PlantModel, fit_plant
from protocol.types import Gain

YAW = PlantModel("yaw", "P", 1.64, 0.07, 0.026, 0, 0.0, ())
PITCH = PlantModel("pitch", "P", 6.5, 0.02, 0.01, 0, 0.0, ())


def test_designed_velocity_pi_meets_the_rule_and_the_position_step_has_margins():
    for model in (YAW, PITCH):
        gain, m = design_velocity(model)
        assert m.pm_deg >= 45 and m.gm_db >= 6 and m.ms <= 1.6
        assert gain.Ti_s > 0
        k_pos, pos_m = design_position([model], [gain])
        assert 4 <= k_pos <= 120 and pos_m[0].pm_deg >= 35 and pos_m[0].ms <= 2.0


def test_margins_see_an_unstable_loop():
    # ten times the designed gain leaves no phase margin: the rule must notice
    gain, _ = design_velocity(PITCH)
    m = margins(velocity_loop(PITCH, Gain(gain.K * 10, gain.Ti_s, 0.0)))
    assert m.pm_deg < 0 or m.gm_db < 0


def test_duty_step_rejects_unbounded_duties():
    with pytest.raises(TestDefinitionError, match="permille"):
        TestSpec("duty_step", axis="yaw", params={"duties": [900]})


def test_duty_step_identifies_the_simulated_yaw_plant():
    from app.core.links import open_client

    client = open_client("sim", record=False)
    try:
        engine = TestEngine(client)
        r = engine.run(TestSpec("duty_step", axis="yaw", pre_s=1.5,
                                params={"duties": [340, 580, 800], "start_rad": -1.0}))
        engine.close()
    finally:
        client.close()
    model = fit_plant(r)
    # motor model: no-load 17 V / (850 * 0.012) = 1.67 rad/s per unit duty; friction lowers it a little
    assert 1.4 < model.K_rad_s < 1.75
    assert 0.03 < model.d0 < 0.15  # Coulomb 0.45 N m over the 5.8 N m stall torque = 0.078
    assert model.tau_s < 0.06


def _preset_client(params):
    from app.core.links.sim import sim_transport
    from app.core.links.uart import uart_client
    from plant.device import SimulatedGimbal

    return uart_client(sim_transport(SimulatedGimbal(params, seed=0), speed=None))


def test_identification_on_unseen_presets_follows_the_supply_and_the_payload():
    """4S 14.8 V: the identified rate per duty drops with the supply; a 200 g camera on the
    cradle: gravity dominates the pitch run and the fit is refused with a clear message
    (after one repeat with larger duties) instead of giving a wrong plant."""
    import dataclasses

    from app.core.tuning.autotune import _identify, identify_specs
    from plant.params import load_params

    base = load_params(None)
    found = {}
    for name, params in (("17V", base), ("4S", dataclasses.replace(base, V_batt=14.8)),
                         ("payload", base.with_payload(0.2, com_m=(0.0, 0.0, 0.01), box_m=(0.06, 0.05, 0.04)))):
        client = _preset_client(params)
        try:
            engine = TestEngine(client)
            axis = "pitch" if name == "payload" else "yaw"
            spec = identify_specs((axis,), gear_ratio=params.motor.gear_ratio, Ke=params.motor.Ke,
                                  V_batt=17.0)[0]  # the same levels on every preset
            if name == "payload":
                with pytest.raises(ValueError, match="pitch \\+: the first-order model does not fit"):
                    _identify(engine, spec)
            else:
                found[name] = _identify(engine, spec)
            engine.close()
        finally:
            client.close()
    ratio = found["4S"].K_rad_s / found["17V"].K_rad_s
    assert abs(ratio - 14.8 / 17.0) < 0.08  # K = a Kt V / (R b): proportional to the supply


@pytest.mark.parametrize(("residuals", "fits", "pick", "probed"), [
    # the rule's P (one below the edge, level 63) wins the A/B with little margin: kept
    ({63.0: 0.33}, True, None, [63.0]),
    # the rule's P loses: the edge (80) is measured and taken when it does not lose
    ({63.0: 0.36, 80.0: 0.30}, True, 80.0, [63.0, 80.0]),
    # ... and not taken when it loses too
    ({63.0: 0.36, 80.0: 0.35}, True, None, [63.0, 80.0]),
    # a large margin: one level lower (50) is measured and taken when it keeps 10 % of margin
    ({63.0: 0.20, 50.0: 0.29}, True, 50.0, [63.0, 50.0]),
    ({63.0: 0.20, 50.0: 0.31}, True, None, [63.0, 50.0]),
    # no budget for a second run: the rule's P stays
    ({63.0: 0.36}, False, None, [63.0]),
])
def test_yaw_position_gain_is_chosen_against_the_present_residual(monkeypatch, residuals, fits, pick, probed):
    from app.core.tuning import residual_probe as rp
    from app.core.tuning.autotune import K_POS_LEVELS, TuneOutcome
    from protocol.types import GainKey

    spec = TestSpec("stabilise", axis="yaw", amplitude_rad=0.17, freq_hz=1.215, name="stab yaw")
    present = {"tests": [{"name": "stab yaw", "kind": "stabilise", "residual_peak_deg": 0.34}]}
    runs = []

    def residual_at(engine, client, out, s, level, present_deg):
        assert s is spec and present_deg == 0.34
        runs.append(level)
        return residuals[level]

    monkeypatch.setattr(rp, "residual_at", residual_at)
    out = TuneOutcome()
    out.proposed[GainKey("POS", "YAW", "P")] = Gain(63.0, 0.0, 0.0)
    budget = iter([True] + [fits] * 3)
    changed = rp.choose_positions(None, None, out, [spec], ("yaw",), present, {"yaw": K_POS_LEVELS.index(80.0)},
                                  K_POS_LEVELS, lambda s: next(budget))
    assert runs == probed
    assert changed == ({} if pick is None else {"yaw": pick})
    if pick is not None:
        assert out.proposed[GainKey("POS", "YAW", "N")].K == out.proposed[GainKey("POS", "YAW", "P")].K == pick
    # no stabilisation test of the axis in the file, or an axis that hunts at every level: no run
    runs.clear()
    assert rp.choose_positions(None, None, out, [spec], ("yaw",), {"tests": []}, {"yaw": 7}, K_POS_LEVELS,
                               lambda s: True) == {}
    assert rp.choose_positions(None, None, out, [spec], ("yaw",), present, {"yaw": -1}, K_POS_LEVELS,
                               lambda s: True) == {}
    assert runs == []
