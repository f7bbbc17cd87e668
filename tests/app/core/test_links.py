"""``open_client`` link strings, the Link registry, the sim transports' pacings and the real-time runner."""

import time

import pytest

from app.core import recording as rec
from app.core.links import (
    SCHEMES,
    Link,
    LinkScheme,
    LinkTraits,
    LockstepSimTransport,
    RecordingClient,
    known_links,
    open_client,
    traits_of,
)
from app.core.sim_control import SimControl
from plant.device import SimulatedGimbal
from plant.params import SEED_FAITHFUL_PARAMS_PATH
from plant.realtime import BATCH_TICKS, RealtimeRunner
from protocol.client import GimbalClient
from protocol.errors import LinkError
from protocol.links import LockstepTransport, pipe_pair
from protocol.uart.client import UartClient
from tests.support.wait import wait_until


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
        first = c.wait_ticks(10, timeout_s=30.0)
        later = c.wait_ticks(50, timeout_s=30.0)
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
    r._thread.join(30.0)
    assert not r.running and isinstance(r.error, RuntimeError) and seen == [r.error]
    with pytest.raises(ValueError):
        RealtimeRunner(Broken(), 0.0)
    dev = SimulatedGimbal(seed=1)
    r = RealtimeRunner(dev, 50.0).start()
    try:
        assert wait_until(lambda: dev.ticks >= 10)  # it runs without being asked
        r.pause()
        assert r.paused
        paused_at = dev.ticks
        time.sleep(0.5)  # 2500 ticks at 50x if the pause did nothing
        assert dev.ticks - paused_at <= BATCH_TICKS  # at most the batch that was under way
        frozen = dev.ticks
        r.speed = 100.0
        r.resume()
        assert r.speed == 100.0 and not r.paused
        assert wait_until(lambda: dev.ticks >= frozen + 50)  # and runs again
    finally:
        r.stop()
    assert not r.running


# -- the Link value and the scheme registry --------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "scheme", "target"),
    [("sim", "sim", ""), (" SIM ", "sim", ""), ("uart:/dev/ttyUSB0", "uart", "/dev/ttyUSB0"),
     ("uart:socket://127.0.0.1:5760", "uart", "socket://127.0.0.1:5760"),
     ("mavlink:udpin:0.0.0.0:14550", "mavlink", "udpin:0.0.0.0:14550"),
     ("mavlink:/dev/ttyACM0,57600", "mavlink", "/dev/ttyACM0,57600"),
     ("replay:runs/a b.kdlog", "replay", "runs/a b.kdlog")],
)
def test_link_strings_parse_into_scheme_and_target(text, scheme, target):
    link = Link.parse(text)
    assert (link.scheme, link.target) == (scheme, target)
    assert str(link) == text.strip().lower() if scheme == "sim" else str(link) == text
    assert Link.parse(str(link)) == link and hash(link) == hash(Link.parse(str(link)))


def test_traits_say_what_each_kind_of_link_is():
    sim, uart, mav, replay = (Link.parse(t).traits for t in ("sim", "uart:x", "mavlink:udpin:0.0.0.0:1", "replay:f"))
    assert sim.simulator and sim.pacing == "lock-step" and sim.takes_speed and sim.uart_budget and sim.recordable
    assert not uart.simulator and uart.baud and uart.uart_budget and not uart.takes_speed and not uart.mavlink_ids
    assert mav.mavlink_ids and not mav.uart_budget and not mav.baud and mav.recordable
    assert replay.replay and not replay.recordable and replay.takes_speed
    assert traits_of("uart:") is None and traits_of("bogus") is None


@pytest.mark.parametrize(("text", "why"), [("sim:fast", "takes no target"), ("replay:", "needs a target"),
                                           ("mavlink:udpout:127.0.0.1:99999", "not 0..65535"),
                                           ("mavlink:tcp:localhost", "HOST:PORT")])
def test_bad_link_strings_name_what_is_wrong(text, why):
    with pytest.raises(ValueError, match=why):
        Link.parse(text)


def test_a_new_scheme_is_one_module_and_one_entry(monkeypatch, tmp_path):
    monkeypatch.setitem(SCHEMES, "echo", LinkScheme("echo", "tests.support.echo_scheme", LinkTraits(), "echo:<name>"))
    assert "echo:<name>" in known_links()
    with pytest.raises(ValueError, match="identifier"):
        open_client("echo:not a name")
    client = open_client("echo:hello", log_dir=tmp_path)
    try:
        assert client.ping().firmware_id == "hello"
    finally:
        client.close()
    (path,) = tmp_path.glob("*-echo*.kdlog")
    assert rec.open_session(path).meta["echo"] == "hello"


def test_a_recorded_client_is_wrapped_not_patched(tmp_path):
    client = open_client("sim", log_dir=tmp_path)
    inner = client.inner
    assert isinstance(client, RecordingClient) and isinstance(client, GimbalClient)
    assert "close" not in vars(inner) and "recorder" not in vars(inner)  # the live client is untouched
    assert client.transport is inner.transport and client.lockstep and client.protocol_name == "uart"
    seen = []
    client.add_listener(lambda e, p: seen.append(e))
    client.wait_ticks(10)
    assert "telemetry" in seen
    client.close()
    assert not inner.connected and client.recorder.closed
    assert rec.open_session(client.recorder.path).meta["seed"] == 0
    replay = open_client("replay:" + str(client.recorder.path))  # a replay is never recorded again
    try:
        assert not isinstance(replay, RecordingClient)
    finally:
        replay.close()


# -- the simulator-control facade -----------------------------------------------------------------
def test_sim_control_changes_the_plant_of_a_lockstep_sim():
    client = open_client("sim", record=False)
    try:
        sim = SimControl.of(client)
        device = client.transport.device
        base_mass = sim.params.bodies[2].mass_kg
        sim.set_payload(0.3)
        sim.set_payload(0.5)  # replaces, never adds
        assert sim.params.bodies[2].mass_kg == pytest.approx(base_mass + 0.5)
        sim.set_noise(0.0)
        assert device.sim.noise_scale == 0.0
        with pytest.raises(ValueError):
            sim.set_noise(-1.0)
        sim.set_preset(SEED_FAITHFUL_PARAMS_PATH, payload_kg=0.2)
        assert "seed-faithful" in sim.params.source and sim.params.payload["mass_kg"] == 0.2
        sim.set_base_motion("PITCH", 0.1, 2.0)
        assert device.base_moving()
        assert sim.speed is None
        with pytest.raises(LinkError, match="lock-step"):
            sim.set_speed(2.0)
    finally:
        client.close()


def test_sim_control_paces_a_realtime_sim_and_refuses_other_links():
    client = open_client("sim", speed=5.0, record=False)
    try:
        sim = SimControl.of(client)
        sim.set_speed(7.0)
        assert sim.speed == 7.0 and client.transport.runner.speed == 7.0
    finally:
        client.close()
    host, _dev = pipe_pair()
    other = UartClient(host)
    try:
        with pytest.raises(LinkError, match="not an in-process simulated gimbal"):
            SimControl.of(other)
    finally:
        other.close()
