"""UartClient against fake devices: replies, NAK, retries, timeouts, link loss, ticks, lock-step."""

import threading
import time

import pytest

from protocol.errors import CommandRejected, LinkLost, ReplyTimeout, Unsupported
from protocol.links import LockstepTransport, PipeTransport, pipe_pair
from protocol.types import Gain, GainKey, TelemetrySample
from protocol.uart import FrameDecoder
from protocol.uart import messages as m
from protocol.uart.client import UartClient
from tests.support.wait import wait_until

KEY = GainKey("VEL", "PITCH", "P")


class FakeDevice:
    """A thread answering commands over a pipe like a tiny firmware.

    ``drop_replies``: how many replies to swallow before answering (retry tests);
    ``silent``: never answer; ``nak``: {TYPE: CODE} to reject.
    """

    def __init__(self, port: PipeTransport, *, drop_replies=0, silent=False, nak=None, cal_delay_s=0.0):
        self.port = port
        self.drop_replies = drop_replies
        self.silent = silent
        self.nak = nak or {}
        self.cal_delay_s = cal_delay_s
        self.gains = {KEY: Gain(1.0, 0.05, 0.0)}
        self.received: list[str] = []
        self.stop_flag = False
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def run(self) -> None:
        dec = FrameDecoder()
        while not self.stop_flag:
            try:
                data = self.port.read(4096, 0.02)
            except LinkLost:
                return
            if not data and self.port.closed:
                return  # its own end was closed (link-loss tests): a closed end reads b"" at once
            for frame in dec.feed(data):
                self.received.append(frame.type)
                try:
                    reply = self.answer(frame)
                except LinkLost:
                    return
                if reply is None or self.silent:
                    continue
                if self.drop_replies > 0:
                    self.drop_replies -= 1
                    continue
                try:
                    self.send(reply)
                except LinkLost:
                    return

    def answer(self, frame) -> bytes | None:
        if frame.type in self.nak:
            return m.encode_nak(frame.type, self.nak[frame.type])
        try:
            cmd = m.decode_command(frame)
        except CommandRejected as exc:
            return m.encode_rejection(exc)
        if isinstance(cmd, m.Ping):
            return m.encode_pong("fake-1")
        if isinstance(cmd, m.GainQuery):
            return m.encode_gain_reply(cmd.key, self.gains.get(cmd.key, Gain(0, 0, 0)))
        if isinstance(cmd, m.GainSet):
            self.gains[cmd.key] = cmd.gain
        if isinstance(cmd, m.LimQuery):
            return m.encode_lim_reply(cmd.axis, -0.9, 0.9)
        if isinstance(cmd, m.Cal):
            time.sleep(self.cal_delay_s)  # a real device's calibration takes wall time too
        return m.encode_ack(frame.type)


def make(timeout_s=1.0, **kw):
    """A client on a FakeDevice.  The reply timeout is 1 s, so a loaded machine never causes a
    retry; the tests that want timeouts pass a short one against a device that never answers."""
    host, dev = pipe_pair()
    device = FakeDevice(dev, **kw)
    client = UartClient(host, timeout_s=timeout_s)
    return client, device


@pytest.fixture
def pair():
    client, device = make()
    yield client, device
    device.stop_flag = True
    client.close()


def test_ping_gain_and_events(pair):
    client, device = pair
    events = []
    client.add_listener(lambda e, p: events.append((e, p)))
    info = client.ping()
    assert (info.protocol_version, info.firmware_id) == (1, "fake-1")
    client.set_gain(KEY, Gain(2.5, 0.1, 0.01))
    assert device.gains[KEY] == Gain(2.5, 0.1, 0.01)
    assert client.get_gain(KEY) == Gain(2.5, 0.1, 0.01)
    assert client.get_limits("roll") == (-0.9, 0.9)
    client.set_mode("jpos")
    client.set_setpoint("JPOS", (0.1, 0.2, 0.3))
    client.stop()
    client.save_gains(), client.load_gains(), client.default_gains(), client.set_telemetry_rate(50)
    client.sim_base("PITCH", 0.17, 5)
    client.calibrate()
    assert device.received == ["PING", "GAIN", "GAIN?", "LIM?", "MODE", "SP", "STOP", "SAVE", "LOAD", "DEFAULTS",
                               "TRATE", "SIM", "CAL"]
    gain_events = [p for e, p in events if e == "gain"]
    assert gain_events == [(KEY, Gain(2.5, 0.1, 0.01))] * 2  # ACKed set, then read back
    raws = [p for e, p in events if e == "raw"]
    assert raws[0][0] == "tx" and raws[0][1] == b"$PING*10\r\n" and raws[1][0] == "rx"
    s = client.stats()
    assert s["tx_frames"] == 13 and s["retries"] == 0 and s["rx_frames"] == 13


def test_listeners_run_on_reader_thread(pair):
    client, _ = pair
    threads = set()
    client.add_listener(lambda e, p: threads.add(threading.current_thread().name))
    client.ping()
    assert wait_until(lambda: threads)
    assert all(name.startswith("uart-reader") for name in threads)


def test_nak_raises_and_unsupported():
    client, device = make(nak={"SIM": "UNSUPPORTED", "MODE": "BUSY"})
    try:
        with pytest.raises(Unsupported):
            client.sim_base("YAW", 0.1, 1)
        with pytest.raises(CommandRejected) as info:
            client.set_mode("ATT")
        assert info.value.code == "BUSY" and info.value.command == "MODE"
        assert client.stats()["naks"] == 2
        client.ping()  # a NAK leaves the client usable
    finally:
        device.stop_flag = True
        client.close()


def test_client_side_range_checks_send_nothing(pair):
    client, device = pair
    with pytest.raises(ValueError, match="K=1001"):
        client.set_gain(KEY, Gain(1001, 0, 0))
    with pytest.raises(ValueError):
        client.set_setpoint("DUTY", (2000, 0, 0))
    with pytest.raises(ValueError):
        client.set_setpoint("IDLE", (0, 0, 0))
    with pytest.raises(ValueError):
        client.set_setpoint("JPOS", (0, float("nan"), 0))
    with pytest.raises(ValueError):
        client.set_telemetry_rate(101)
    with pytest.raises(ValueError):
        client.get_limits("TILT")
    time.sleep(0.05)
    assert device.received == [] and client.stats()["tx_frames"] == 0


def test_dropped_replies_are_retried():
    # each dropped reply costs one full timeout; 1 s so the third reply is never late (a
    # loaded machine would otherwise cause a third retry)
    client, device = make(timeout_s=1.0, drop_replies=2)
    try:
        assert client.ping().firmware_id == "fake-1"
        s = client.stats()
        assert s["retries"] == 2 and s["timeouts"] == 2 and s["tx_frames"] == 3
        assert device.received == ["PING"] * 3
    finally:
        device.stop_flag = True
        client.close()


def test_no_reply_times_out_after_three_retries():
    client, device = make(timeout_s=0.05, silent=True)
    try:
        t0 = time.monotonic()
        with pytest.raises(ReplyTimeout, match="PING"):
            client.ping()
        assert time.monotonic() - t0 >= 4 * 0.05
        assert wait_until(lambda: len(device.received) >= 4)
        assert device.received == ["PING"] * 4
        s = client.stats()
        assert s["retries"] == 3 and s["timeouts"] == 4
    finally:
        device.stop_flag = True
        client.close()


def test_cal_waits_longer_and_is_not_retried():
    client, device = make(timeout_s=0.05, cal_delay_s=0.3)  # longer than this client's command timeout
    try:
        client.calibrate()
        assert device.received == ["CAL"] and client.stats()["retries"] == 0
    finally:
        device.stop_flag = True
        client.close()


def test_stop_is_not_held_behind_a_waiting_command(monkeypatch):
    """An emergency STOP goes out while $CAL still waits for its reply."""
    import protocol.uart.client as cmod

    monkeypatch.setattr(cmod, "CAL_TIMEOUT_S", 60.0)  # the whole test runs inside CAL's wait, loaded or not
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=0.05)
    dec = FrameDecoder()
    errors = []
    cal = threading.Thread(target=lambda: _catch(errors, client.calibrate), daemon=True)
    try:
        cal.start()
        frames = []
        deadline = time.monotonic() + 30  # bounds a broken test only
        while not frames and time.monotonic() < deadline:
            frames += dec.feed(dev.read(4096, 0.02))
        assert [f.type for f in frames] == ["CAL"]
        stopper = threading.Thread(target=lambda: _catch(errors, client.stop), daemon=True)
        stopper.start()
        while len(frames) < 2 and time.monotonic() < deadline:
            frames += dec.feed(dev.read(4096, 0.02))
        assert [f.type for f in frames] == ["CAL", "STOP"]  # sent while CAL is unanswered
        dev.write(m.encode_ack("STOP"))
        stopper.join(30)
        assert not stopper.is_alive() and cal.is_alive()
        dev.write(m.encode_ack("CAL"))
        cal.join(30)
        assert not cal.is_alive() and errors == []
    finally:
        client.close()


def _catch(errors, fn):
    try:
        fn()
    except Exception as exc:  # reported to the test thread
        errors.append(exc)


def test_cal_silent_times_out_without_retry():
    client, device = make(timeout_s=0.05, silent=True)
    try:
        import protocol.uart.client as cmod

        old = cmod.CAL_TIMEOUT_S
        cmod.CAL_TIMEOUT_S = 0.1
        try:
            with pytest.raises(ReplyTimeout):
                client.calibrate()
        finally:
            cmod.CAL_TIMEOUT_S = old
        assert wait_until(lambda: device.received)
        time.sleep(0.2)  # a retry would have come by now (none may)
        assert device.received == ["CAL"]
    finally:
        device.stop_flag = True
        client.close()


def test_link_lost_fires_once_and_commands_fail():
    client, device = make()
    lost = []
    client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    client.ping()
    device.stop_flag = True
    device.port.close()
    deadline = time.monotonic() + 30  # bounds a broken test only
    while not lost and time.monotonic() < deadline:
        time.sleep(0.005)
    assert len(lost) == 1 and not client.connected
    with pytest.raises(LinkLost):
        client.ping()
    with pytest.raises(LinkLost):
        client.wait_ticks(1, timeout_s=0.1)
    time.sleep(0.05)
    assert len(lost) == 1
    client.close()


def test_close_does_not_fire_link_lost(pair):
    client, _ = pair
    lost = []
    client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    client.close()
    assert lost == [] and not client.connected
    with pytest.raises(LinkLost):
        client.ping()


def test_pending_command_fails_fast_when_link_dies():
    client, device = make(timeout_s=20.0, silent=True)  # four unanswered tries would take 80 s

    def pull_the_cable():
        if wait_until(lambda: device.received):  # the PING is out and unanswered
            device.port.close()

    threading.Thread(target=pull_the_cable, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(LinkLost):
        client.ping()
    assert time.monotonic() - t0 < 20.0  # woken by the loss, not even by one timeout
    assert device.received == ["PING"]
    client.close()


def telemetry(tick):
    return m.encode_telemetry_t(tick, (0.1, 0.2, 0.3), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))


def test_telemetry_events_and_tick_unwrap(pair):
    client, device = pair
    got = []
    client.add_listener(lambda e, p: got.append(p) if e in ("telemetry", "reference", "status") else None)
    for tick in (2**32 - 2, 2**32 - 1, 0, 1):
        device.send(telemetry(tick) + m.encode_telemetry_r(tick, (0, 0, 0), (0, 0, 0)))
    device.send(m.encode_status(2, "IDLE", False, 12.0, 0, 0))
    client.ping()  # the reply is behind the telemetry: all of it has been handled
    ticks = [s.tick for s in got]
    assert ticks == [2**32 - 2] * 2 + [2**32 - 1] * 2 + [2**32] * 2 + [2**32 + 1] * 2 + [2**32 + 2]
    assert client.last_tick == 2**32 + 2
    assert isinstance(got[0], TelemetrySample) and got[0].theta_rad == pytest.approx((0.1, 0.2, 0.3))
    assert client.last_status.mode == "IDLE"


def test_bad_frames_counted_and_reported(pair):
    client, device = pair
    bad = []
    client.add_listener(lambda e, p: bad.append(p) if e == "bad_frame" else None)
    device.send(b"$PING*11\r\n$T,1,2*" + b"%02X\r\n" % (ord("T") ^ ord(",") ^ ord("1") ^ ord(",") ^ ord("2")))
    client.ping()
    assert client.stats()["rx_bad"] == 2 and len(bad) == 2
    assert "checksum" in bad[0]


def test_wait_ticks_on_hardware_waits_for_telemetry(pair):
    client, device = pair
    done = threading.Event()

    def feeder():  # telemetry every 2 ticks until the test has what it needs
        tick = 100
        while not done.is_set() and tick < 100_000:
            time.sleep(0.01)
            device.send(telemetry(tick))
            tick += 2

    threading.Thread(target=feeder, daemon=True).start()
    try:
        assert wait_until(lambda: client.last_tick is not None)
        t0 = client.last_tick
        assert t0 >= 100 and client.wait_ticks(6, timeout_s=30) >= t0 + 6
    finally:
        done.set()
    with pytest.raises(ReplyTimeout):
        client.wait_ticks(100, timeout_s=0.1)


class LockstepPipeTransport(PipeTransport):
    """A lock-step device: ``advance_ticks`` queues n ticks of telemetry for the reader."""

    def __init__(self):
        super().__init__("lockstep")
        self._peer = self  # reads see what advance_ticks produced; writes are answered inline
        self.tick = 0
        self.produced = 0

    def write(self, data: bytes) -> None:
        for frame in FrameDecoder().feed(data):
            self._out(m.encode_ack(frame.type) if frame.type != "PING" else m.encode_pong("ls"))

    def _out(self, data: bytes) -> None:
        self.produced += len(data)
        self._deliver(data)

    def advance_ticks(self, n: int) -> int:
        for _ in range(n):
            self.tick += 1
            self._out(telemetry(self.tick) + m.encode_telemetry_r(self.tick, (0, 0, 0), (0, 0, 0)))
        return self.tick

    def produced_bytes(self) -> int:
        return self.produced


def test_wait_ticks_lockstep_delivers_every_sample_before_returning():
    transport = LockstepPipeTransport()
    assert isinstance(transport, LockstepTransport) and not isinstance(PipeTransport(), LockstepTransport)
    client = UartClient(transport)
    seen = []
    client.add_listener(lambda e, p: seen.append(p.tick) if e == "telemetry" else None)
    try:
        for k in range(1, 60):
            tick = client.wait_ticks(k % 4)
            assert tick == transport.tick or transport.tick == 0
            assert seen == list(range(1, transport.tick + 1))  # nothing still in flight
        assert client.ping().firmware_id == "ls"
    finally:
        client.close()


def test_reader_coalesces_at_rest_and_a_command_ends_the_pause():
    host, dev = pipe_pair()
    device = FakeDevice(dev)
    client = UartClient(host, timeout_s=1.0, coalesce_s=30.0)  # a pause no test run outlasts
    ticks = []
    client.add_listener(lambda e, p: ticks.append(p.tick) if e == "telemetry" else None)
    try:
        device.send(telemetry(1))
        assert wait_until(lambda: ticks == [1])
        device.send(telemetry(2))
        time.sleep(0.2)  # the reader without a pause takes it within a millisecond or two
        assert ticks == [1] and host.pending_bytes() > 0  # waiting for the next wake-up
        assert client.ping().firmware_id == "fake-1"  # a command ends the pause at once...
        assert ticks == [1, 2]  # ...and what came before its reply is handled first
    finally:
        device.stop_flag = True
        client.close()  # ends a pause too
    assert not client._reader.is_alive()


def test_lockstep_reader_never_coalesces():
    transport = LockstepPipeTransport()
    client = UartClient(transport, coalesce_s=30.0)
    try:
        for k in range(5):  # each wait needs the reader to read again right after the last chunk
            assert client.wait_ticks(1, timeout_s=5.0) == k + 1
    finally:
        client.close()
