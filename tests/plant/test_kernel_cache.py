"""Every process runs the same compiled plant: the first one after a checkout included.

With ``fastmath``, numba's freshly compiled kernels and the ones it loads back from its
cache differ in the last bits; ``plant.simulator.load_kernels`` makes every process run the
cached code (a cold cache is filled by a child process first).
"""

import hashlib
import os
import subprocess
import sys

import pytest

from tests.support.paths import REPO_ROOT

pytestmark = pytest.mark.slow

SCENARIO = """
import hashlib, sys
import plant.simulator as ps
if sys.argv[1] == "fresh":
    ps._kernels_loaded = True  # what a process without the loader does: compile here
from plant.simulator import Simulator
sim = Simulator(seed=3)
sim.set_duty_permille((300, -400, 200))
sim.set_base_motion("PITCH", 0.1745, 5.0)
h = hashlib.sha256()
for _ in range(300):
    r = sim.step_and_read(10)
    h.update(sim.theta_rad.tobytes() + sim.omega_rad_s.tobytes() + repr(r).encode())
print(h.hexdigest())
"""


def run_scenario(cache_dir, mode="loader") -> str:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    out = subprocess.run([sys.executable, "-c", SCENARIO, mode], cwd=REPO_ROOT, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


def test_first_process_on_a_cold_cache_gives_the_numbers_of_every_later_one(tmp_path):
    cold = run_scenario(tmp_path)  # compiles (in a child), then runs the cached kernels
    assert any(tmp_path.rglob("*.nbi")), "the cold run left no numba cache"
    assert len(cold) == len(hashlib.sha256().hexdigest())
    assert run_scenario(tmp_path) == cold
