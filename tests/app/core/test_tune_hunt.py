"""The ``hunt`` kind's move pattern (``kardan tune``'s probe: +10, -20, +10 deg) on the lock-step simulator."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.experiments import TestEngine
from app.core.links.direct import DirectClient
from app.core.testkinds.base import DEG, TestDefinitionError, TestSpec
from app.core.testkinds.hunt import HUNT
from app.core.tuning.autotune import HUNT_PATTERN
from plant.params import load_params


def test_pattern_sets_the_holds_and_the_device_time():
    spec = TestSpec("hunt", params=dict(HUNT.param_keys, pattern=HUNT_PATTERN))
    HUNT.validate(spec)
    assert HUNT.device_ticks(spec) == 4 * 150 + 2
    assert HUNT.device_ticks(TestSpec("hunt", params=dict(HUNT.param_keys))) == 3 * 150 + 2
    for bad in ((), (1.0, 2.0), (1.0, 0.0, 1.0, 0.0, 1.0)):
        with pytest.raises(TestDefinitionError, match="pattern"):
            HUNT.validate(TestSpec("hunt", params=dict(HUNT.param_keys, pattern=bad)))


def test_probe_holds_at_each_multiple_of_the_step_and_ends_where_it_started():
    client = DirectClient(load_params(None), seed=0)
    try:
        client.wait_ticks(1)
        engine = TestEngine(client)
        spec = TestSpec("hunt", params={"axes": ("yaw",), "pattern": HUNT_PATTERN})
        result = engine.run(spec)
        series = engine.series(result.ticks[0] - 160)
        start = series.window(result.ticks[0] - 20, result.ticks[0]).theta[:, 0].mean()
        holds = np.array([series.window(t - 20, t).theta[:, 0].mean()
                          for t in (result.ticks[0] + 150, result.ticks[0] + 300, result.ticks[1])])
        # +10, -10 and 0 deg from the start: steps of 10, 20 and 10 deg
        np.testing.assert_allclose((holds - start) * DEG, [10.0, -10.0, 0.0], atol=0.5)
        assert set(result.metrics["axes"]) == {"yaw"}
        engine.close()
    finally:
        client.close()
