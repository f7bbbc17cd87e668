"""The compiled tick's edges that mutation testing (scripts/mutation.py, target ``fastfw``,
session 5, kernels run as plain Python under ``NUMBA_DISABLE_JIT=1``) found untested: the
IK's clamp of a sine rounded past 1, the motors' clamp of a negative duty beyond a smaller
``pwm_permille_max``, and ``warm``."""

import math

import numba
import numpy as np
import pytest

from plant import estimator, fastfw
from plant import fastfw_kernel as k
from plant.fastmodel import S_DUTY
from plant.simulator import Simulator


@pytest.mark.parametrize("theta,alpha_des", [
    # the same cases as tests/plant/test_estimator_edges_mutants.py: sin(roll target) rounds
    # to 1 + 2^-52 and -1 - 2^-52
    ((0.03, 0.1, -0.12), (0.88, math.pi / 2, 0.02)),
    ((-0.54, -0.08, 0.29), (-0.92, -math.pi / 2, -0.52)),
    ((0.2, -0.3, 0.4), (0.1, 0.2, 0.3)),
])
def test_the_kernels_joint_target_is_the_references_where_the_sine_rounds_past_one(theta, alpha_des):
    F = np.zeros(k.N_F)
    F[k.F_TH:k.F_TH + 3] = theta
    F[k.F_ALPHA:k.F_ALPHA + 3] = theta
    r_d = estimator.rot_zxy(*alpha_des)
    F[k.F_R_D:k.F_R_D + 9] = r_d
    want = estimator.joint_target_from_attitude(theta, theta, alpha_des, r_d)
    got = tuple(k._joint_target(F))
    assert got == want and repr(got) == repr(want)


def test_the_kernels_duty_write_clamps_both_ways_as_the_simulator():
    """With ``pwm_permille_max`` below 1000 a full duty is beyond it either way."""
    sim = Simulator(seed=0)
    S = sim._S.copy()
    I = np.zeros(k.N_I, dtype=np.int64)
    for duty in ((-1000, 1000, 7), (1000, -1000, -7), (-801, 801, 800)):
        I[k.I_MOTOR:k.I_MOTOR + 3] = duty
        k.set_duty(S, I, 800.0)
        sim._pwm_max = 800.0
        sim.set_duty_permille(duty)
        assert S[S_DUTY:S_DUTY + 3].tolist() == sim._S[S_DUTY:S_DUTY + 3].tolist()
        assert S[S_DUTY:S_DUTY + 3].tolist() == [max(-800.0, min(800.0, float(d))) for d in duty]


def test_warm_runs_each_entry_kernel():
    """``warm`` runs both entry kernels once with the types the firmware uses (compiled or
    loaded from the cache with the JIT on; as plain Python without it), and raises nothing."""
    fastfw.warm()
    if not numba.config.DISABLE_JIT:
        for kernel in fastfw.kernels():
            assert kernel.signatures
