"""``open_client`` link strings, the Link registry, the sim transports' pacings and the real-time runner."""

import pytest

from app.core.links import LockstepSimTransport, open_client
from plant.device import SimulatedGimbal
from plant.realtime import RealtimeRunner
from protocol.links import LockstepTransport


def test_unknown_link_lists_the_known_ones():
    with pytest.raises(ValueError) as exc:
        open_client("bluetooth:gimbal")
    assert "sim" in str(exc.value) and "uart:" in str(exc.value) and "replay:" in str(exc.value)
    with pytest.raises(ValueError):
        open_client("uart:")  # a scheme without its target


def test_lockstep_sim_is_deterministic_and_exposes_the_device():
    ticks = []
    for _ in range(2):
        c = open_client("sim", seed=4, record=False)
        try:
            assert isinstance(c.transport, LockstepTransport) and c.lockstep
            assert isinstance(c.transport.device, SimulatedGimbal)
            samples = []
            c.add_listener(lambda ev, p, s=samples: s.append(p) if ev == "telemetry" else None)
            c.set_setpoint("JPOS", (0.2, -0.1, 0.1))
            t = c.wait_ticks(40)
            assert t <= c.transport.device.firmware.tick_count <= t + 1  # 50 Hz: even ticks only
            ticks.append([(s.tick, s.theta_rad, s.motor_permille) for s in samples])
        finally:
            c.close()
    assert ticks[0] == ticks[1] and len(ticks[0]) >= 20  # every 50 Hz sample of the 40+ ticks


def test_write_runs_the_device_until_the_reply_in_lockstep():
    dev = SimulatedGimbal(seed=1)
    tr = LockstepSimTransport(dev)
    tr.write(b"$PING*10\r\n")
    assert dev.ticks == 1 and b"$PONG" in tr.read(4096, 0.0)
    tr.write(b"$CAL*4E\r\n")
    assert 100 <= dev.ticks <= 102 and b"$ACK,CAL" in tr.read(65536, 0.0)
    assert tr.produced_bytes() == dev.bytes_sent
    tr.close()


def test_realtime_sim_link_runs_without_being_asked():
    c = open_client("sim", speed=20.0, record=False)
    try:
        assert not isinstance(c.transport, LockstepTransport) and not c.lockstep
        assert c.ping().protocol_version == 1
        first = c.wait_ticks(10, timeout_s=5.0)
        later = c.wait_ticks(50, timeout_s=5.0)
        assert later >= first + 50
        c.set_setpoint("JPOS", (0.1, 0.0, 0.0))
    finally:
        c.close()
    assert not c.transport.runner.running


def test_runner_speed_pause_and_errors():
    class Broken:
        def advance_ticks(self, n):
            raise RuntimeError("boom")

    seen = []
    r = RealtimeRunner(Broken(), 10.0, on_error=seen.append).start()
    r._thread.join(2.0)
    assert not r.running and isinstance(r.error, RuntimeError) and seen == [r.error]
    with pytest.raises(ValueError):
        RealtimeRunner(Broken(), 0.0)
    dev = SimulatedGimbal(seed=1)
    r = RealtimeRunner(dev, 50.0).start()
    try:
        r.pause()
        assert r.paused
        r.speed = 100.0
        r.resume()
        assert r.speed == 100.0 and not r.paused
    finally:
        r.stop()
    assert not r.running
