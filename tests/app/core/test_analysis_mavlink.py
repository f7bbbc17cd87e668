"""``kardan analyse`` on a MAVLink session: commanded against estimated camera attitude.

A ground station streams random attitude setpoints for 24 s to the simulated gimbal
served over MAVLink (real UDP loopback, device at 25x real time, about 1 s on a quiet machine); the
recorded ``.kdlog`` (and its ``.tlog``) is analysed.  The step response of the attitude
loop must agree with scripted attitude steps (+/-35 deg, the log's mean step) on the
same gimbal model and gains: rise time within 20 %, overshoot within 5 points.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.core.experiments import TestEngine, TestSpec
from app.core.links import open_client
from tests.support.cli import run
from tests.support.mavlink import free_udp_port
from tests.support.random_setpoints import drive_random_att

SEED = 3


@pytest.fixture(scope="module")
def mav_session(tmp_path_factory):
    from plant.device import SimulatedGimbal
    from plant.mavlink_device import MavlinkGimbalServer
    from plant.realtime import RealtimeRunner

    port = free_udp_port()
    device = SimulatedGimbal(seed=SEED)
    server = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port}").start()
    runner = RealtimeRunner(device, speed=25.0).start()
    folder = tmp_path_factory.mktemp("mav-analysis")
    try:
        client = open_client(f"mavlink:udpout:127.0.0.1:{port}", log_dir=folder)
        try:
            client.set_setpoint("ATT", (0.0, 0.0, 0.0))
            client.wait_ticks(100)
            drive_random_att(client, 24.0, seed=SEED)
        finally:
            client.close()
    finally:
        runner.stop()
        server.close()
    return client.recorder.path


def test_mavlink_session_gives_the_attitude_step_response(mav_session, capsys):
    tlog = mav_session.with_suffix(".tlog")
    assert tlog.is_file()
    code, out, err = run(capsys, "analyse", str(tlog), "--json")  # the .tlog names its session
    assert code == 0, err
    doc = json.loads(out)
    assert doc["protocol"] == "mavlink" and doc["reference"] == "att_cmd -> att" and doc["fs_hz"] == 50.0
    client = open_client("sim", seed=SEED, record=False)
    try:
        engine = TestEngine(client)
        for axis in ("yaw", "roll", "pitch"):
            steps = [engine.run(TestSpec("step", axis=axis, loop="att", amplitude_rad=math.radians(a),
                                         duration_s=1.5)).metrics
                     for a in (35.0, -35.0)]
            est = doc["axes"][axis]["step_response"]
            rise = float(np.mean([m["rise_time_s"] for m in steps]))
            overshoot = float(np.mean([m["overshoot_pct"] for m in steps]))
            assert est["windows_used"] >= 15, (axis, est["windows_rejected"])
            assert est["rise_time_s"] == pytest.approx(rise, rel=0.20), (axis, est["rise_time_s"], rise)
            assert abs(est["overshoot_pct"] - overshoot) <= 5.0, (axis, est["overshoot_pct"], overshoot)
            # rest follows the commanded attitude (the joint reference moves every tick in ATT)
            assert doc["axes"][axis]["buzz"]["rest_s"] > 10
    finally:
        client.close()
