"""protocol/ core behaviour that mutation testing (scripts/mutation.py, target
``protocol-core``) found untested: the typed errors' texts, the base client's "not
available" answers, DelegatingClient forwarding every argument, SerialTransport's reads,
errors and close."""

from __future__ import annotations

import pytest

from protocol.client import DelegatingClient, GimbalClient
from protocol.errors import CommandRejected, LinkError, LinkLost, StorageFailed, Unsupported
from protocol.links import SerialTransport, open_serial_transport
from protocol.types import DeviceInfo, Gain, GainKey


# -- errors -----------------------------------------------------------------------------------------
def test_error_texts_and_fields():
    e = CommandRejected("GAIN", "RANGE", "K above 1000")
    assert (e.command, e.code, e.detail) == ("GAIN", "RANGE", "K above 1000")
    assert str(e) == "GAIN rejected: RANGE (K above 1000)"
    assert str(CommandRejected("MODE", "BUSY")) == "MODE rejected: BUSY"
    s = StorageFailed("SAVE", "cannot write /x: Read-only file system")
    assert (s.command, s.code, s.detail) == ("SAVE", "UNSUPPORTED", "cannot write /x: Read-only file system")
    u = Unsupported("SIM", "simulator only")
    assert (u.command, u.code, u.detail) == ("SIM", "UNSUPPORTED", "simulator only")
    assert str(u) == "SIM rejected: UNSUPPORTED (simulator only)"


# -- the base client and the delegating client ------------------------------------------------------
class Recorder(GimbalClient):
    """A concrete client recording every call (the abstract methods only)."""

    protocol_name = "test"

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []

    def _rec(self, *call):
        self.calls.append(call)
        return call

    def close(self): self._rec("close")
    @property
    def connected(self): return True
    def ping(self): return DeviceInfo(1, "rec")
    def set_mode(self, mode): self._rec("set_mode", mode)
    def set_setpoint(self, mode, values): self._rec("set_setpoint", mode, tuple(values))
    def stop(self): self._rec("stop")
    def get_gain(self, key): return self._rec("get_gain", key)
    def set_gain(self, key, gain): self._rec("set_gain", key, gain)
    def save_gains(self): self._rec("save")
    def load_gains(self): self._rec("load")
    def default_gains(self): self._rec("defaults")
    def set_telemetry_rate(self, hz): self._rec("trate", hz)
    def wait_ticks(self, n, timeout_s=10.0): return self._rec("wait_ticks", n, timeout_s)
    @property
    def last_tick(self): return 41


@pytest.mark.parametrize("call,command,detail", [
    (lambda c: c.calibrate(), "CAL", "not available over test"),
    (lambda c: c.get_limits("YAW"), "LIM?", "not available over test"),
    (lambda c: c.sim_base("PITCH", 0.1, 1.0), "SIM", "simulator only"),
])
def test_the_base_client_says_what_it_cannot_do(call, command, detail):
    with pytest.raises(Unsupported) as exc:
        call(Recorder())
    assert (exc.value.command, exc.value.code, exc.value.detail) == (command, "UNSUPPORTED", detail)


class Full(Recorder):
    def calibrate(self): self._rec("cal")
    def get_limits(self, axis): return self._rec("lim", axis)
    def sim_base(self, axis, amplitude_rad, freq_hz): self._rec("sim", axis, amplitude_rad, freq_hz)
    extra = "an attribute the wrapper does not define"


def test_delegating_client_forwards_every_argument():
    inner = Full()
    d = DelegatingClient(inner)
    key, gain = GainKey("VEL", "ROLL", "N"), Gain(0.4, 0.05, 0.0)
    d.set_mode("JPOS")
    d.set_setpoint("JPOS", (0.1, 0.2, 0.3))
    d.stop()
    assert d.get_gain(key) == ("get_gain", key)
    d.set_gain(key, gain)
    d.save_gains(), d.load_gains(), d.default_gains(), d.set_telemetry_rate(25), d.calibrate()
    assert d.get_limits("ROLL") == ("lim", "ROLL")
    d.sim_base("PITCH", 0.17, 5.0)
    assert d.wait_ticks(7, 3.5) == ("wait_ticks", 7, 3.5)
    assert inner.calls == [
        ("set_mode", "JPOS"), ("set_setpoint", "JPOS", (0.1, 0.2, 0.3)), ("stop",), ("get_gain", key),
        ("set_gain", key, gain), ("save",), ("load",), ("defaults",), ("trate", 25), ("cal",), ("lim", "ROLL"),
        ("sim", "PITCH", 0.17, 5.0), ("wait_ticks", 7, 3.5)]
    assert d.last_tick == 41
    assert d.extra == Full.extra  # anything else reads through to the inner client
    with pytest.raises(AttributeError):
        d.no_such_attribute  # noqa: B018
    bare = DelegatingClient.__new__(DelegatingClient)  # "inner" not set yet (unpickling)
    with pytest.raises(AttributeError):
        bare.inner  # noqa: B018


# -- SerialTransport ----------------------------------------------------------------------------------
class FakePort:
    """A pyserial-like port: ``chunks`` arrive one per read; records timeouts and calls."""

    def __init__(self, data: bytes = b"", *, fail: Exception | None = None) -> None:
        self.buf = bytearray(data)
        self.fail = fail
        self.timeouts: list[float] = []
        self.cancelled = self.closed = False
        self.first_read_empty_waiting = True
        self.write_timeout = None

    @property
    def timeout(self):
        return self.timeouts[-1] if self.timeouts else None

    @timeout.setter
    def timeout(self, value):
        self.timeouts.append(value)

    @property
    def in_waiting(self) -> int:
        if self.fail:
            raise self.fail
        if self.first_read_empty_waiting:  # nothing yet: the first byte comes with read(1)
            return 0
        return len(self.buf)

    def read(self, n: int) -> bytes:
        self.first_read_empty_waiting = False
        out, self.buf = bytes(self.buf[:n]), self.buf[n:]
        return out

    def write(self, data: bytes) -> None:
        if self.fail:
            raise self.fail
        self.buf += data

    def cancel_read(self) -> None:
        self.cancelled = True

    def close(self) -> None:
        self.closed = True


def test_serial_read_returns_at_most_max_bytes_after_the_first():
    port = FakePort(b"0123456789")
    t = SerialTransport(port, "fake")
    assert t.read(4, 0.1) == b"0123"
    assert t.read(100, 0.1) == b"456789"
    assert port.timeouts == [0.1]  # the port's timeout is set only when it changes
    t.read(10, 0.2)
    assert port.timeouts == [0.1, 0.2]
    assert port.write_timeout == 2.0


def test_serial_errors_are_one_line_link_errors_naming_the_link_and_the_operation():
    t = SerialTransport(FakePort(fail=OSError(5, "Input/output\nerror")), "/dev/ttyFAKE")
    with pytest.raises(LinkLost, match=r"^link /dev/ttyFAKE lost on write: \[Errno 5\] Input/output error$"):
        t.write(b"x")
    with pytest.raises(LinkLost, match=r"^link /dev/ttyFAKE lost on read: "):
        t.read(10, 0.1)
    assert t.name == "/dev/ttyFAKE" and repr(t) == "SerialTransport('/dev/ttyFAKE')"


def test_serial_close_cancels_a_blocked_read_and_then_refuses():
    port = FakePort()
    t = SerialTransport(port, "fake")
    t.close()
    assert t.closed is True and port.cancelled and port.closed
    with pytest.raises(LinkLost, match="link fake is closed"):
        t.write(b"x")
    with pytest.raises(LinkLost, match="link fake is closed"):
        t.read(1, 0.0)


def test_serial_loopback_round_trip():
    t = open_serial_transport("loop://", 115200)
    try:
        t.write(b"$PING*10\r\n")
        assert t.read(64, 1.0) == b"$PING*10\r\n"
    finally:
        t.close()


def test_open_errors_give_the_os_reason_in_one_line(tmp_path):
    missing = str(tmp_path / "ttyNONE")
    with pytest.raises(LinkError, match=f"^cannot open {missing}: No such file or directory$"):
        open_serial_transport(missing)
    with pytest.raises(LinkError) as exc:
        open_serial_transport("nosuchscheme://x")
    assert str(exc.value).startswith("cannot open nosuchscheme://x: ") and "\n" not in str(exc.value)
    assert len(str(exc.value)) > len("cannot open nosuchscheme://x: ") + 5


# -- types and the in-process pipe -------------------------------------------------------------------
def test_gain_key_aliases_and_sim_base_ranges():
    from protocol.types import sim_base_in_range

    assert GainKey.parse("vel/roll/+") == GainKey("VEL", "ROLL", "P")
    assert GainKey.parse("POS.PITCH.-") == GainKey("POS", "PITCH", "N")
    assert GainKey.parse("pos.yaw.pos") == GainKey("POS", "YAW", "P")
    assert GainKey.parse("pos.yaw.neg") == GainKey("POS", "YAW", "N")
    # clarification 8: 0 <= amp <= 1 rad and 0 < hz <= 10, both upper ends included
    assert sim_base_in_range(1.0, 10.0) and sim_base_in_range(0.0, 0.1)
    assert not sim_base_in_range(1.0001, 1.0) and not sim_base_in_range(0.5, 0.0)


def test_pipe_ends_are_named_and_closing_one_ends_both():
    from protocol.links import PipeTransport, pipe_pair

    a, b = pipe_pair()
    assert (a.name, b.name) == ("host", "device") and not a.closed
    assert PipeTransport().name == "pipe"
    a.write(b"x")
    assert b.read(10, 1.0) == b"x"
    b.close()
    with pytest.raises(LinkLost, match=f"^{a.name}: the other end is closed$"):
        a.write(b"y")
    with pytest.raises(LinkLost):
        b.write(b"z")
