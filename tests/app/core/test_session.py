"""Session against the fake client: state machine, worker queue, gains, reconnect."""

import threading
import time

import pytest

from app.core.gains import GainState
from app.core.session import Session, link_budget
from protocol.types import Gain, GainKey
from tests.support.fake_client import FakeOpener

KEY = GainKey("POS", "PITCH", "P")


def wait_for(cond, timeout_s=30.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def events():
    return []


def make(events, **kw):
    opener = FakeOpener(**kw)
    s = Session("fake", opener=opener, telemetry_hz=100, backoff_s=(0.01, 0.02))
    s.add_listener(lambda e, p: events.append((e, p)))
    return s, opener.clients


def test_connect_reads_gains_sets_rate_and_feeds_the_store(events):
    s, clients = make(events)
    try:
        s.connect()
        assert s.wait_idle(30)
        assert s.state == "connected"
        assert ("state", ("connecting", "fake")) in events
        assert s.device_info.firmware_id == "fake-fw-0.1"
        assert clients[0].trate_hz == 100
        assert s.gains.entry(KEY).state is GainState.CONFIRMED
        assert not s.gains.entry(KEY).differs_from_flash("K")
        clients[0].emit_ticks(150)
        assert len(s.store.telemetry) == 150 and s.stats.rx_frames >= 300
        assert s.last_status is not None and any(e == "status" for e, _ in events)
    finally:
        s.close()


def test_gain_edit_confirmed_by_read_back_and_rejected_keeps_old(events):
    s, clients = make(events)
    try:
        s.connect()
        s.set_gain(KEY, Gain(33.0, 0.0, 0.0))
        assert s.wait_idle(30)
        entry = s.gains.entry(KEY)
        assert entry.state is GainState.CONFIRMED and entry.confirmed.K == 33.0
        assert entry.differs_from_flash("K")
        assert ("GAIN?", KEY) in clients[0].commands[-1:]  # confirmed means read back
        s.set_gain(KEY, Gain(5000.0, 0.0, 0.0))
        assert s.wait_idle(30)
        entry = s.gains.entry(KEY)
        assert entry.state is GainState.REJECTED and "RANGE" in entry.reason
        assert entry.confirmed.K == 33.0 and clients[0].gains[KEY].K == 33.0
        assert any(e == "error" and "RANGE" in p for e, p in events)
        s.save_gains()
        assert s.wait_idle(30)
        assert not s.gains.entry(KEY).differs_from_flash("K")
    finally:
        s.close()


def test_confirmed_is_the_value_the_device_reads_back_not_the_one_sent(events):
    s, clients = make(events)
    try:
        s.connect()
        assert s.wait_idle(30)
        s.set_gain(KEY, Gain(33.1234567, 0.0123456789, 0.0))  # more digits than a $GAIN reply carries
        assert s.wait_idle(30)
        entry = s.gains.entry(KEY)
        assert entry.state is GainState.CONFIRMED
        assert entry.confirmed == Gain(33.123457, 0.0123457, 0.0) == clients[0].gains[KEY]
        clients[0].device.clamp = True  # a device that clamps instead of refusing
        s.set_gain(KEY, Gain(5000.0, 500.0, 0.0))
        assert s.wait_idle(30)
        entry = s.gains.entry(KEY)
        assert entry.state is GainState.CONFIRMED and entry.confirmed == Gain(1000.0, 100.0, 0.0)
    finally:
        s.close()


def test_calls_never_block_the_caller_on_a_slow_device(events):
    s, clients = make(events)
    try:
        s.connect()
        assert s.wait_idle(30)
        clients[0].gate = gate = threading.Event()  # the device answers nothing until the gate opens
        for _ in range(5):
            s.set_gain(KEY, Gain(20.0, 0.0))
        s.set_setpoint("JPOS", (0, 0, 0.1))
        # here already: every call queued behind a device that has answered none of them
        assert s.gains.entry(KEY).state is GainState.PENDING
        assert s.pending_commands() >= 1 and clients[0].mode == "IDLE"
        gate.set()
        assert s.wait_idle(30)
        assert s.gains.entry(KEY).state is GainState.CONFIRMED and clients[0].mode == "JPOS"
    finally:
        s.close()


def test_stop_jumps_the_queue_and_drops_unsent_setpoints(events):
    s, clients = make(events)
    gate = threading.Event()
    try:
        s.connect()
        assert s.wait_idle(30)
        s.call("block", lambda c: gate.wait(60))
        for i in range(5):
            s.set_setpoint("JVEL", (0.1 * i, 0, 0))
        assert s.pending_commands() == 1 + 1  # the setpoints coalesced into the newest one
        s.set_mode("JPOS")  # same coalescing key: replaces it
        stopped = s.stop()  # straight to the client's stop path, not behind "block"
        assert stopped.wait(30)
        gate.set()
        assert s.wait_idle(30)
        sent = [c for c in clients[0].commands if c[0] in ("SP", "MODE", "STOP")]
        assert sent == [("STOP",)]
        assert clients[0].mode == "IDLE"
    finally:
        s.close()


def test_link_lost_then_reconnects_with_backoff(events):
    s, clients = make(events)
    try:
        s.connect()
        assert s.wait_idle(30)
        clients[0].kill()
        assert wait_for(lambda: s.state == "connected" and len(clients) == 2)
        states = [p[0] for e, p in events if e == "state"]
        assert states[-3:] == ["lost", "reconnecting", "connected"]
        assert any(e == "error" and "link lost" in p for e, p in events)
    finally:
        s.close()


def test_reconnect_keeps_trying_until_the_device_is_back(events):
    opener = FakeOpener(fail_attempts=(2, 3))
    s = Session("fake", opener=opener, backoff_s=(0.01,))
    s.add_listener(lambda e, p: events.append((e, p)))
    try:
        s.connect()
        assert s.wait_idle(30)
        s.client.kill()
        assert wait_for(lambda: s.state == "connected" and opener.attempts == 4)
        assert sum(1 for e, p in events if e == "state" and p[0] == "reconnecting") == 3
    finally:
        s.close()


def test_dead_port_fails_with_a_message_not_an_exception(events):
    def opener():
        raise OSError("could not open port /dev/ttyUSB9: No such file or directory")
    s = Session("uart:/dev/ttyUSB9", opener=opener)
    s.add_listener(lambda e, p: events.append((e, p)))
    try:
        s.connect()
        assert s.wait_idle(30)
        assert s.state == "disconnected"
        errors = [p for e, p in events if e == "error"]
        assert len(errors) == 1 and "/dev/ttyUSB9" in errors[0] and "\n" not in errors[0]
        s.set_gain(KEY, Gain(1.0, 0.0))
        assert s.wait_idle(30)
        assert s.gains.entry(KEY).state is GainState.REJECTED  # not left "pending" forever
    finally:
        s.close()


def test_timeouts_become_messages(events):
    s, clients = make(events)
    try:
        s.connect()
        assert s.wait_idle(30)
        clients[0].hang = True
        s.set_gain(KEY, Gain(1.0, 0.0))
        s.set_mode("JPOS")
        assert s.wait_idle(30)
        assert s.gains.entry(KEY).reason == "no reply (timeout)"
        assert any(e == "error" and "MODE JPOS: no reply" in p for e, p in events)
        assert s.state == "connected"
    finally:
        s.close()


def test_link_budget():
    b = link_budget(100, 115200)
    assert b.capacity_bytes_s == 11520 and not b.fits
    assert link_budget(50, 115200).fits
    assert link_budget(100, 921600).fits and link_budget(100, 921600).load < 0.2


def test_silent_device_counts_as_lost_and_is_reconnected(events):
    opener = FakeOpener()
    clients = opener.clients
    s = Session("fake", opener=opener, backoff_s=(0.01,), silence_s=1.0)
    s.add_listener(lambda e, p: events.append((e, p)))
    try:
        s.connect()
        assert s.wait_idle(30)
        clients[0].hang = True  # no telemetry, no replies: the device hung
        assert wait_for(lambda: len(clients) == 2 and s.state == "connected")
        assert any(e == "error" and "silent" in p for e, p in events)
        # a talking device is left alone (gaps of 20 ms against a 1 s silence limit)
        for _ in range(75):
            clients[1].emit_ticks(1)
            time.sleep(0.02)
        assert len(clients) == 2 and s.state == "connected"
    finally:
        s.close()
