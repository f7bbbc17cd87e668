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


# -- session 4: what the full protocol-core run (362 mutants) left ---------------------------------
def test_delegating_client_listeners_defaults_and_missing_inner():
    inner = Full()
    d = DelegatingClient(inner)
    got = []

    def listener(event, payload):
        got.append((event, payload))

    d.add_listener(listener)  # the inner client's reader thread emits: the listener lives there
    inner._emit("control", "me")
    d.remove_listener(listener)
    inner._emit("control", "you")
    assert got == [("control", "me")]
    assert d.wait_ticks(3) == ("wait_ticks", 3, 10.0)  # GimbalClient.wait_ticks: 10 s by default
    bare = DelegatingClient.__new__(DelegatingClient)
    with pytest.raises(AttributeError) as exc:
        bare.inner  # noqa: B018
    assert exc.value.args == ("inner",)


def test_remove_listener_of_an_unknown_listener_is_a_no_op_and_a_known_one_goes():
    c = Recorder()
    got = []
    c.add_listener(lambda e, p: got.append(1))
    c.remove_listener(lambda e, p: None)  # never added: nothing happens, no error
    c._emit("status", None)
    assert got == [1]


def test_a_failing_listener_is_logged_with_the_event_and_the_others_still_run(caplog):
    c = Recorder()
    got = []

    def broken(event, payload):
        raise RuntimeError("listener bug")

    c.add_listener(broken)
    c.add_listener(lambda e, p: got.append(e))
    with caplog.at_level("ERROR", logger="protocol.client"):
        c._emit("telemetry", object())
    assert got == ["telemetry"]
    (record,) = [r for r in caplog.records if r.name == "protocol.client"]
    assert record.getMessage() == "listener failed on telemetry"
    assert record.exc_info is not None and str(record.exc_info[1]) == "listener bug"


def test_get_all_gains_reads_the_twelve_sets_each_by_its_key():
    from protocol.types import all_gain_keys

    c = Recorder()
    gains = c.get_all_gains()
    assert list(gains) == all_gain_keys() and len(gains) == 12
    assert all(gains[k] == ("get_gain", k) for k in gains)


def test_unsupported_and_storage_failed_without_detail():
    assert str(Unsupported("CAL")) == "CAL rejected: UNSUPPORTED" and Unsupported("CAL").detail == ""
    assert str(StorageFailed("SAVE")) == "SAVE rejected: UNSUPPORTED" and StorageFailed("SAVE").detail == ""


def test_open_serial_transport_baud_name_and_empty_path():
    t = open_serial_transport("loop://")
    try:
        assert t._port.baudrate == 921600  # uart-v1.md: default 921600 baud
        assert t.name == "loop://" and repr(t) == "SerialTransport('loop://')"
    finally:
        t.close()
    t = open_serial_transport("loop://", 115200)
    try:
        assert t._port.baudrate == 115200
    finally:
        t.close()
    with pytest.raises(LinkError) as exc:
        open_serial_transport("")
    assert str(exc.value) == "no serial port given (e.g. /dev/ttyUSB0, socket://127.0.0.1:5760, loop://)"


def test_open_error_without_errno_is_folded_to_one_line(monkeypatch):
    import serial

    def refuse(*a, **kw):
        raise ValueError("first line\nsecond line")

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    with pytest.raises(LinkError) as exc:
        open_serial_transport("odd://x")
    assert str(exc.value) == "cannot open odd://x: first line second line"


def test_pipe_counts_bytes_written_and_a_lone_end_is_lost():
    from protocol.links import PipeTransport, pipe_pair

    a, b = pipe_pair()
    assert a.bytes_written == 0 and a.closed is False
    a.write(b"abc")
    a.write(b"de")
    assert a.bytes_written == 5 and b.read(100, 1.0) == b"abcde"
    lone = PipeTransport()
    with pytest.raises(LinkLost, match="^pipe: the other end is closed$"):
        lone.write(b"x")
    with pytest.raises(LinkLost, match="^pipe: the other end is closed$"):
        lone.read(1, 0.0)


def test_pipe_read_of_exactly_max_bytes_leaves_nothing_behind():
    from protocol.links import pipe_pair

    a, b = pipe_pair()
    a.write(b"0123")
    assert b.read(4, 1.0) == b"0123"
    assert b.pending_bytes() == 0
    a.close()
    with pytest.raises(LinkLost, match="^device: the other end is closed$"):
        b.read(4, 1.0)  # nothing buffered, not even an empty chunk: the closed peer is reported
    b.close()
    assert b.read(4, 1.0) == b""  # its own end closed: b"" at once


def _blocked_read(end, timeout_s):
    """Start ``end.read(64, timeout_s)`` on a thread; return (thread, result list) once it waits."""
    import threading

    from tests.support.wait import wait_until

    out: list = []

    def run():
        try:
            out.append(end.read(64, timeout_s))
        except LinkLost as exc:
            out.append(exc)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert wait_until(lambda: len(end._cond._waiters) == 1 or out)  # blocked in its wait
    return th, out


def test_pipe_read_waits_its_timeout_for_data():
    from protocol.links import pipe_pair

    a, b = pipe_pair()
    th, out = _blocked_read(b, 30.0)
    a.write(b"late")
    th.join(10.0)
    assert out == [b"late"]


def test_closing_one_pipe_end_wakes_a_read_blocked_on_the_other():
    from protocol.links import pipe_pair

    a, b = pipe_pair()
    th, out = _blocked_read(b, 60.0)
    a.close()
    th.join(10.0)  # far less than the read's 60 s: the close woke it
    assert len(out) == 1 and isinstance(out[0], LinkLost)


class SocketLikePort(FakePort):
    """pyserial's ``socket://`` port: records each read's size with the timeout in force."""

    def __init__(self, data: bytes = b"") -> None:
        super().__init__(data)
        self.reads: list[tuple[int, float]] = []

    def read(self, n: int) -> bytes:
        self.reads.append((n, self.timeout))
        return super().read(n)


def test_socket_read_takes_the_first_byte_with_the_timeout_and_the_rest_without_waiting():
    port = SocketLikePort(b"abcdef")
    t = SerialTransport(port, "sock", in_waiting_counts=False)
    assert t.read(2, 0.5) == b"ab"
    assert port.reads == [(1, 0.5), (1, 0)]  # the rest: a zero timeout, one call
    assert t.read(1, 0.5) == b"c"
    assert port.reads[2:] == [(1, 0.5)]  # one byte wanted: no second read
    port.buf.clear()
    assert t.read(10, 0.25) == b""
    assert port.reads[3:] == [(1, 0.25)]  # nothing came: no second read either


def test_counting_read_of_two_bytes_gets_both_and_of_one_reads_once():
    port = SocketLikePort(b"xyzw")
    t = SerialTransport(port, "tty")
    assert t.read(2, 0.1) == b"xy"  # first byte by read(1), the second from in_waiting
    port.first_read_empty_waiting = True
    port.reads.clear()
    assert t.read(1, 0.1) == b"z" and port.reads == [(1, 0.1)]  # "w" waits: no read(0) for it


def test_serial_read_error_after_close_from_another_thread_is_an_empty_read():
    class ClosingPort(FakePort):
        def read(self, n):
            transport.close()  # another thread closed the link while this read was blocked
            raise TypeError("'NoneType' object is not iterable")

    transport = SerialTransport(ClosingPort(), "fake")
    assert transport.read(10, 0.1) == b""


def test_serial_error_texts_in_full():
    import serial

    t = SerialTransport(FakePort(fail=OSError(5, "Input/output error")), "/dev/ttyFAKE")
    assert t.closed is False
    with pytest.raises(LinkLost) as exc:
        t.read(10, 0.1)
    assert str(exc.value) == "link /dev/ttyFAKE lost on read: [Errno 5] Input/output error"
    slow = SerialTransport(FakePort(fail=serial.SerialTimeoutException("Write timeout")), "/dev/ttyS9")
    with pytest.raises(LinkError) as exc:
        slow.write(b"x")
    assert type(exc.value) is LinkError and str(exc.value) == "write to /dev/ttyS9 timed out (Write timeout)"


def test_gain_key_parse_plain_and_bad_and_the_smallest_nonzero_term():
    assert GainKey.parse("pos.pitch.p") == GainKey("POS", "PITCH", "P")
    assert GainKey.parse(" VEL / YAW / N ") == GainKey("VEL", "YAW", "N")
    with pytest.raises(ValueError) as exc:
        GainKey.parse("POS.PITCH")
    assert str(exc.value) == "bad gain key 'POS.PITCH': expected LOOP.AXIS.DIR"
    # docs/protocol-uart.md: each term 0 or at least 0.000001
    Gain(0.000001, 0.000001, 0.000001).check()
    Gain(0.0, 0.0, 0.0).check()
    with pytest.raises(ValueError) as exc:
        Gain(0.0000005, 0.0, 0.0).check()
    assert str(exc.value) == "K=5e-07 below the smallest non-zero value 0.000001"
    with pytest.raises(ValueError, match="^Td=5e-07 below"):
        Gain(1.0, 1.0, 0.0000005).check()


def test_pipe_read_of_a_second_waits_for_data_that_comes_within_it():
    from protocol.links import pipe_pair

    a, b = pipe_pair()
    th, out = _blocked_read(b, 1.0)  # the suite's smallest wall-clock bound; the write follows at once
    a.write(b"soon")
    th.join(10.0)
    assert out == [b"soon"]


def test_a_bad_gain_key_names_its_parts():
    with pytest.raises(ValueError) as exc:
        GainKey("POS", "PITCH", "X")
    assert str(exc.value) == "bad gain key POS/PITCH/X"
