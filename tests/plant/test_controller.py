"""Algorithm 3.1 (ERRATA section 2) sample by sample against a reference written from the seed's
pseudo code: both directions, limited and unlimited, Ti and Td on, saturation of both signs,
the exact |v| = 1 boundary, and the IQ24 block against the same algorithm in target integers."""

import numpy as np
import pytest

from plant import iq24
from plant.controller import Pid, PidIQ24, coefficients, coefficients_iq
from protocol.types import Gain

ONE = 1 << 24
I32_MAX, I32_MIN = 2**31 - 1, -(2**31)


def reference(ts_s, limited, gain_p, gain_n, samples):
    """(u, I, a) after each sample of the pseudo code with the ERRATA fix (I += K Ts/Ti e)."""
    integral = pre = 0.0
    out = []
    for e, positive in samples:
        k, ti, td = (gain_p if positive else gain_n)
        ki = k * ts_s / ti if ti > 0 else 0.0
        kd = k * td / ts_s
        v = pre + (k + ki + kd) * e
        u = (1.0 if v >= 1.0 else -1.0 if v <= -1.0 else v) if limited else v
        if not limited or abs(u) != 1.0:  # conditional integration (anti-windup)
            integral += ki * e
        pre = integral - kd * e
        out.append((u, integral, pre))
    return out


def sat(n):
    return max(I32_MIN, min(I32_MAX, n))


def reference_iq(ts_s, limited, gain_p, gain_n, samples):
    """The same in IQ24 integers: products (a * b) >> 24 (floor), every sum saturated to int32."""
    def coef(k, ti, td):
        ki = k * ts_s / ti if ti > 0 else 0.0
        kd = k * td / ts_s
        return round((k + ki + kd) * ONE), round(ki * ONE), round(kd * ONE)

    integral = pre = 0
    out = []
    for e, positive in samples:
        b, ki, kd = coef(*(gain_p if positive else gain_n))
        v = sat(pre + sat((b * e) >> 24))
        u = (ONE if v >= ONE else -ONE if v <= -ONE else v) if limited else v
        if not limited or abs(u) != ONE:
            integral = sat(integral + sat((ki * e) >> 24))
        pre = sat(integral - sat((kd * e) >> 24))
        out.append((u, integral, pre))
    return out


GAIN_PAIRS = [((1.5, 0.05, 0.0), (0.8, 0.02, 0.0)),      # PI, different per direction
              ((0.4, 0.03, 0.004), (0.9, 0.0, 0.002)),   # PID / PD
              ((40.0, 0.5, 0.0), (20.0, 0.0, 0.01))]      # position-loop sized


def run_block(block, samples, to_input=float):
    out = []
    for e, positive in samples:
        u = block.step(to_input(e), positive)
        out.append((u, block.I, block.a))
    return out


@pytest.mark.parametrize("limited", [True, False])
@pytest.mark.parametrize("pair", range(len(GAIN_PAIRS)))
def test_float_block_is_algorithm_3_1(limited, pair):
    gp, gn = GAIN_PAIRS[pair]
    rng = np.random.default_rng(pair)
    # errors big enough to saturate both ways; the direction is chosen independently of the sign
    samples = [(float(e), bool(d)) for e, d in zip(rng.uniform(-3.0, 3.0, 300), rng.integers(0, 2, 300),
                                                    strict=True)]
    got = run_block(Pid(0.01, limited, Gain(*gp), Gain(*gn)), samples)
    want = reference(0.01, limited, gp, gn, samples)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-9, atol=1e-12)
    if limited:
        us = [u for u, _, _ in got]
        assert 1.0 in us and -1.0 in us and max(us) == 1.0 and min(us) == -1.0


@pytest.mark.parametrize("limited", [True, False])
@pytest.mark.parametrize("pair", range(len(GAIN_PAIRS)))
def test_iq24_block_is_algorithm_3_1_in_target_integers(limited, pair):
    gp, gn = GAIN_PAIRS[pair]
    rng = np.random.default_rng(10 + pair)
    errors = [int(x) for x in rng.integers(-3 * ONE, 3 * ONE, 300)] + [100 * ONE, -127 * ONE, 127 * ONE]
    samples = [(e, bool(d)) for e, d in zip(errors, rng.integers(0, 2, len(errors)), strict=True)]
    got = run_block(PidIQ24(0.01, limited, Gain(*gp), Gain(*gn)), samples, to_input=int)
    assert got == reference_iq(0.01, limited, gp, gn, samples)
    if limited:
        us = [u for u, _, _ in got]
        assert ONE in us and -ONE in us


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_output_exactly_at_the_limit_does_not_integrate(sign):
    # K = 0.5, Ts = Ti = 0.5: ki = 0.5, b = 1, so e = +/-1 gives v = +/-1 exactly: |u| = 1, no integration
    pid = Pid(0.5, True, Gain(0.5, 0.5), Gain(0.5, 0.5))
    assert coefficients(Gain(0.5, 0.5), 0.5) == (1.0, 0.5, 0.0)
    assert pid.step(sign, True) == sign and pid.I == 0.0 and pid.a == 0.0
    q = PidIQ24(0.5, True, Gain(0.5, 0.5), Gain(0.5, 0.5))
    assert coefficients_iq(Gain(0.5, 0.5), 0.5) == (ONE, ONE // 2, 0)
    assert q.step(int(sign) * ONE, True) == int(sign) * ONE and q.I == 0 and q.a == 0


def test_direction_switch_keeps_a_and_uses_the_new_b():
    pid = Pid(0.01, False, Gain(2.0, 0.0, 0.01), Gain(1.0, 0.0, 0.0))
    assert pid.step(0.5, True) == pytest.approx(0.5 * (2.0 + 2.0))   # b_P = K + K Td/Ts = 4
    assert pid.a == pytest.approx(-1.0)                              # a = I - kd e = -2 * 0.5
    assert pid.step(0.5, False) == pytest.approx(-1.0 + 0.5 * 1.0)   # old a, new b_N = 1
    assert pid.a == 0.0


def test_set_gain_keeps_the_integral_and_reset_forgets_it():
    pid = Pid(0.01, True, Gain(1.0, 0.05), Gain(1.0, 0.05))
    for _ in range(5):
        pid.step(0.1, True)
    integral = pid.I
    assert integral == pytest.approx(5 * 1.0 * 0.01 / 0.05 * 0.1)
    pid.set_gain(True, Gain(2.0, 0.1))
    assert pid.I == integral and pid.coef_p == coefficients(Gain(2.0, 0.1), 0.01)
    assert pid.coef_n == coefficients(Gain(1.0, 0.05), 0.01)
    pid.set_gain(False, Gain(3.0, 0.0))
    assert pid.coef_n == (3.0, 0.0, 0.0) and pid.coef_p == coefficients(Gain(2.0, 0.1), 0.01)
    pid.reset()
    assert pid.I == 0.0 and pid.a == 0.0
    q = PidIQ24(0.01, True, Gain(1.0, 0.05), Gain(1.0, 0.05))
    q.step(iq24.to_iq(0.1), True)
    assert q.I != 0
    q.reset()
    assert q.I == 0 and q.a == 0 and isinstance(q.I, int)
