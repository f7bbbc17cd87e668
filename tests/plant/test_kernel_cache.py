"""Every process runs the same compiled plant: the first one after a checkout included.

With ``fastmath``, numba's freshly compiled kernels and the ones it loads back from its
cache differ in the last bits; ``plant.simulator.load_kernels`` makes every process run the
cached code (a cold cache is filled by a child process first).  The firmware's compiled tick
(``plant.fastfw``, no fastmath) is loaded the same way, before the first tick.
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
# the batch link's compiled firmware tick: loaded before the first tick, the cached code
from app.core.links.direct import DirectClient
from plant import fastfw
c = DirectClient(seed=3)
if sys.argv[1] != "fresh":
    stats = [k.stats for k in fastfw.kernels()]
    assert all(sum(s.cache_hits.values()) == 1 and not s.cache_misses for s in stats), stats
c.set_setpoint("JPOS", (0.2, -0.1, 0.3))
c.wait_ticks(300)
h.update(repr(c.device.firmware.motor_permille).encode() + c.device.sim.theta_rad.tobytes())
print(h.hexdigest())
"""


def run_scenario(cache_dir, mode="loader") -> str:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    out = subprocess.run([sys.executable, "-c", SCENARIO, mode], cwd=REPO_ROOT, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


@pytest.mark.timeout(1500)  # a cold compile is about 21 s of CPU: minutes on a slow, loaded machine
def test_first_process_on_a_cold_cache_gives_the_numbers_of_every_later_one(tmp_path):
    cold = run_scenario(tmp_path)  # compiles (in a child), then runs the cached kernels
    assert any(tmp_path.rglob("*.nbi")), "the cold run left no numba cache"
    assert len(cold) == len(hashlib.sha256().hexdigest())
    assert run_scenario(tmp_path) == cold
