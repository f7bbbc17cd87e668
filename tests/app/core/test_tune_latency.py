"""The tune's experiments over a link whose commands cost device time (issue 11: "hardware is
the target"; the review's blocking bug: over a pty in real time every DUTY re-send waited for
its reply, each 0.3 s level ran longer and ``identify roll -`` ran into the guard).

:class:`LaggingClient` is a deterministic stand-in for such a link: on the lock-step
simulator every command reaches the device, and its reply comes back, ``lag`` ticks of
device time late (the device keeps running on the previous command meanwhile).  Under it
the identification must time its levels in device time, give the lock-step link's plant
within tolerance, and a staircase that would run out of range must end before the guard.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.core.experiments import TestEngine
from app.core.links.direct import DirectClient
from app.core.testkinds import DEG, TestSpec
from app.core.tuning.autotune import _checked, identify_specs
from app.core.tuning.plant_id import fit_plant, segments
from plant.params import load_params
from protocol.client import DelegatingClient
from protocol.types import DEFAULT_JOINT_LIMITS_RAD

#: the commands a test or the tune sends (each a request answered by the device)
COMMANDS = ("set_setpoint", "stop", "set_gain", "get_gain", "set_mode", "set_telemetry_rate", "sim_base")


class LaggingClient(DelegatingClient):
    """Every command of :data:`COMMANDS` is delivered (and answered) ``lag`` device ticks late."""

    def __init__(self, inner, lag: int) -> None:
        super().__init__(inner)
        self.lag = lag
        self.commands = 0

    def _late(self, name: str, *args):
        self.commands += 1
        self.inner.wait_ticks(self.lag)
        return getattr(self.inner, name)(*args)


for _name in COMMANDS:
    setattr(LaggingClient, _name, lambda self, *a, _n=_name: self._late(_n, *a))


def _identify_all(client) -> dict[str, object]:
    p = load_params(None)
    client.wait_ticks(1)
    engine = TestEngine(client)
    try:
        return {s.name: _checked(engine.run(s)) for s in identify_specs(
            ("yaw", "roll", "pitch"), gear_ratio=p.motor.gear_ratio, Ke=p.motor.Ke, V_batt=p.V_batt)}
    finally:
        engine.close()


@pytest.fixture(scope="module")
def runs():
    out = {}
    for lag in (0, 2):
        inner = DirectClient(load_params(None), seed=0)
        client = inner if lag == 0 else LaggingClient(inner, lag)
        try:
            out[lag] = _identify_all(client)
            if lag:
                assert client.commands > 100  # the runs' commands did go through the lag
        finally:
            inner.close()
    return out


def test_identification_over_a_lagging_link_times_its_levels_in_device_time(runs):
    for name, r in runs[2].items():
        assert not r.metrics["aborted"] and not r.metrics["travel_bound"], name
        duty = np.asarray(r.series["duty_permille"])
        levels = segments(duty)
        # three levels, each 0.36 s of device time as the device applied them (the first
        # starts lag + 1 ticks into the run; a level per command round trip would be 54)
        assert [round(d) for _, _, d in levels] == [round(d) for d in r.spec.params["duties"]], name
        assert [b - a for a, b, _ in levels] == [36, 36, 36], name


def test_identification_over_a_lagging_link_gives_the_lock_step_plant(runs):
    for name, r in runs[2].items():
        ref, got = fit_plant(runs[0][name]), fit_plant(r)
        assert abs(got.K_rad_s / ref.K_rad_s - 1) < 0.10, (name, got, ref)  # seeds 0-2: pitch - by 6 %
        assert abs(got.d0 - ref.d0) < 0.03, (name, got, ref)  # seeds 0-2 scatter yaw + by 0.016
        assert abs(r.metrics["travel_deg"] - runs[0][name].metrics["travel_deg"]) < 3.0, name


@pytest.mark.parametrize("lag", [0, 4])
def test_a_staircase_that_would_leave_the_range_ends_before_the_guard(lag):
    """Roll's strongest levels from 8 deg below level run about 60 deg: more than the 44 deg
    to the -45 deg the joint may use.  The staircase ends early (the levels until then
    fitted), the guard does not fire, the joint stops short of where it would abort."""
    inner = DirectClient(load_params(None), seed=0)
    client = inner if lag == 0 else LaggingClient(inner, lag)
    try:
        client.wait_ticks(1)
        engine = TestEngine(client)
        spec = TestSpec("duty_step", axis="roll", pre_s=1.0, name="roll - long",
                        params={"duties": [-216, -358, -499, -499], "start_rad": -0.14})
        r = engine.run(spec)
        engine.close()
    finally:
        inner.close()
    assert not r.metrics["aborted"]
    assert r.metrics["travel_bound"].startswith("travel bound: stopped in level ")
    lo = DEFAULT_JOINT_LIMITS_RAD["ROLL"][0]
    theta = np.asarray(r.series["theta_rad"])
    abort_at = lo + spec.params["margin_rad"]
    assert np.min(theta) > abort_at  # never within margin_rad of the limit: the guard did not fire
    assert np.min(theta) < abort_at + 8.0 / DEG  # ... and the range was used, not given up early
    model = fit_plant(r)  # the levels measured until then still give the plant
    assert 2.3 < model.K_rad_s < 3.1


def test_whole_tune_over_a_lagging_link_verifies_on_the_default_preset(tmp_path):
    """The whole tune (identify, loops, hunting probes, residual probes, both verification
    runs) with every command two ticks late: it completes in the budget and verifies."""
    from app.core.tuning.autotune import run_tune

    inner = DirectClient(load_params(None), seed=0)
    client = LaggingClient(inner, 2)
    try:
        client.wait_ticks(1)
        out = run_tune(client, link="direct", log_dir=tmp_path)
    finally:
        inner.close()
    assert out.passed and not out.notes and out.device_s <= 300
    assert len(out.models) == 6 and all(m["source"] == "duty_step+loop" for m in out.models.values())
    assert out.hunts and out.residual_probes and len(out.sessions) == 2
    change = {row["axis"]: row["residual_change_pct"] for row in out.verify["tests"] if "residual_change_pct" in row}
    assert set(change) == {"yaw", "roll", "pitch"} and all(c < 0 for c in change.values())
