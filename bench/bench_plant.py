"""Real-time factor of the plant + sensors at 1 kHz, single core, next to a plain-numpy reference.

    .venv/bin/python bench/bench_plant.py

Compared in one run (figures vary +/-20 % on shared machines; read the ratios):
* ``kernel``: plant.simulator.Simulator (numba kernels), one sensor sample per 10 steps as
  the 100 Hz firmware takes them, while the motors drive all three joints (no stiction short cut);
* ``numpy reference``: the same model from plant.dynamics (trace-form Lagrangian, numpy), RK4.
"""

from __future__ import annotations

import time

import numpy as np

from plant import dynamics as dyn
from plant.simulator import Simulator


def kernel_rtf(seconds: float = 20.0) -> float:
    # free joints (no end stops): 20 s of duty would park them on their stops, where
    # stiction can hold all three and the step becomes the cheap "nothing moves" path
    sim = Simulator(seed=1, end_stops=False)
    sim.set_duty_permille((300, -400, 200))
    sim.set_base_motion("PITCH", 0.1745, 5.0)
    sim.step_and_read(10)  # compile / warm up
    n = int(seconds * 100)
    t0 = time.perf_counter()
    for _ in range(n):
        sim.step_and_read(10)
    return seconds / (time.perf_counter() - t0)


def numpy_rtf(steps: int = 40) -> float:
    sim = Simulator()
    params = sim.params
    dt = 1e-3
    theta = np.zeros(3)
    omega = np.array([0.3, -0.4, 0.6])
    tau = np.array([0.05, -0.05, 0.02])
    g = np.array([0.0, 0.0, 9.81])

    def f(th, om):
        return dyn.forward_dynamics(params, th, om, tau, g)

    t0 = time.perf_counter()
    for _ in range(steps):
        k1 = f(theta, omega)
        k2 = f(theta + 0.5 * dt * omega, omega + 0.5 * dt * k1)
        k3 = f(theta + 0.5 * dt * (omega + 0.5 * dt * k1), omega + 0.5 * dt * k2)
        k4 = f(theta + dt * (omega + 0.5 * dt * k2), omega + dt * k3)
        theta = theta + dt * omega + dt * dt / 6 * (k1 + k2 + k3)
        omega = omega + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return steps * dt / (time.perf_counter() - t0)


def main() -> None:
    ref = numpy_rtf()
    fast = kernel_rtf()
    print(f"numpy reference RK4 (no sensors):  {ref:8.2f} x real time")
    print(f"plant + sensors (numba kernels):   {fast:8.1f} x real time")
    print(f"ratio:                             {fast / ref:8.0f} x  (goal: >= 400 x real time)")


if __name__ == "__main__":
    main()
