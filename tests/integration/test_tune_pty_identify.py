"""``kardan tune``'s identification over a real pty against ``kardan sim --uart pty`` in real
time (issue 11: "the simulated gimbal over a pty is the test bed; hardware is the target").

The review's blocking bug: there every DUTY re-send waited for its reply, each level ran
longer than its 0.3 s, and ``identify roll -`` ran into the guard ("joint at -45.3 deg,
within 3 deg of its limit", exit 2).  Here the six duty-step runs of the identification
(about 15 s of device time, so as much wall time) must end without an abort, each level
last its 0.36 s of device time as the telemetry shows it (the three within a few ticks of
jitter), and every run give a plant near the lock-step one.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.core.experiments import TestEngine
from app.core.links import open_client
from app.core.tuning.autotune import identify_specs
from app.core.tuning.plant_id import fit_plant, segments
from plant.params import load_params
from tests.integration.test_uart_e2e_pty import start_sim, stop_sim

pytestmark = pytest.mark.slow

#: K (rad/s per unit duty) the lock-step identification finds on seeds 0-2
K_LOCKSTEP = {"yaw": (1.59, 1.68), "roll": (2.65, 2.79), "pitch": (5.7, 7.2)}


def test_identification_over_a_pty_in_real_time_does_not_abort():
    proc, path = start_sim("--uart", "pty", "--no-truth", "--seed", "0")
    try:
        client = open_client(f"uart:{path}", record=False)
        try:
            client.set_telemetry_rate(100)
            client.wait_ticks(5, timeout_s=30)
            p = load_params(None)
            engine = TestEngine(client)
            results = []
            for spec in identify_specs(("yaw", "roll", "pitch"), gear_ratio=p.motor.gear_ratio, Ke=p.motor.Ke,
                                       V_batt=p.V_batt):
                results.append(engine.run(spec))
            engine.close()
        finally:
            client.close()
    finally:
        stop_sim(proc)
    for r in results:
        name = r.spec.name
        assert not r.metrics["aborted"], (name, r.metrics["aborted"])
        levels = segments(np.asarray(r.series["duty_permille"]))
        if not r.metrics.get("travel_bound"):  # (a long stall of a loaded machine may end a run early)
            assert len(levels) == 3, name
            # three levels of 36 ticks on a schedule of device ticks that does not drift (the
            # bug's levels, counted in command round trips, took about 126); a few ticks more
            # when the last look comes late on a loaded machine
            span = levels[-1][1] - levels[0][0]
            assert 102 <= span <= 116, (name, [b - a for a, b, _ in levels])
        model = fit_plant(r)
        lo, hi = K_LOCKSTEP[r.spec.axis]
        assert 0.9 * lo < model.K_rad_s < 1.1 * hi, (name, model.K_rad_s)
