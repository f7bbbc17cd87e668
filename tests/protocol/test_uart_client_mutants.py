"""UartClient behaviour that mutation testing (scripts/mutation.py, target ``protocol-uart``,
sample of 500, seed 17) found untested: its name and read timeouts, the byte counter, raw
event times, the reasons of a lost or crashed reader, replies for another key or axis,
``$SIM,TRUTH``'s field, the wait texts, and the lazy ``protocol.uart.UartClient``."""

import logging
import threading

import pytest

from protocol.errors import LinkLost, ReplyTimeout
from protocol.links import pipe_pair
from protocol.types import Gain, GainKey
from protocol.uart import FrameDecoder
from protocol.uart import messages as m
from protocol.uart.client import UartClient
from protocol.uart.codec import encode_frame
from tests.support.wait import wait_until


class ScriptedPort:
    """A transport whose reads return ``chunks`` one by one (then b"" or ``fail``) once ``go``
    is set (the test's listeners are in place), recording every read's timeout and every write."""

    name = "scripted"

    def __init__(self, chunks=(), fail: BaseException | None = None) -> None:
        self.chunks = list(chunks)
        self.fail = fail
        self.timeouts: list[float] = []
        self.written: list[bytes] = []
        self.closed = threading.Event()
        self.go = threading.Event()

    def read(self, n: int, timeout_s: float) -> bytes:
        self.timeouts.append(timeout_s)
        if not self.go.is_set():
            self.go.wait(timeout_s)
            return b""
        if self.chunks:
            return self.chunks.pop(0)
        if self.fail is not None:
            raise self.fail
        self.closed.wait(timeout_s)
        return b""

    def write(self, data: bytes) -> None:
        self.written.append(data)

    def close(self) -> None:
        self.closed.set()


class LockstepScriptedPort(ScriptedPort):
    """The same on a lock-step device (``advance_ticks``/``produced_bytes``)."""

    def advance_ticks(self, n: int) -> int:
        return n

    def produced_bytes(self) -> int:
        return 0


def t_frame(tick: int) -> bytes:
    return encode_frame("T", (str(tick), *("0",) * 15))


def test_the_client_is_named_after_its_transport_and_reads_in_short_slices():
    port = ScriptedPort()
    port.go.set()
    client = UartClient(port)
    try:
        assert client.name == "scripted"
        assert wait_until(lambda: len(port.timeouts) >= 2)
        # 50 ms per read (bounds how fast close() returns), never the lock-step 2 ms
        assert set(port.timeouts) == {0.05}
    finally:
        client.close()
    assert UartClient(ScriptedPort(), name="gimbal-A").name == "gimbal-A"
    ls = LockstepScriptedPort()
    ls.go.set()
    client = UartClient(ls)
    try:
        assert wait_until(lambda: len(ls.timeouts) >= 2)
        assert set(ls.timeouts) == {0.002}
    finally:
        client.close()


def test_rx_bytes_count_what_arrived_and_raw_events_carry_the_receive_time():
    data = t_frame(1) + b"noise" + t_frame(2)
    port = ScriptedPort([data])
    client = UartClient(port)
    raws = []
    client.add_listener(lambda e, p: raws.append(p) if e == "raw" else None)
    port.go.set()
    try:
        assert wait_until(lambda: client.stats()["rx_frames"] == 2)
        assert client.stats()["rx_bytes"] == len(data)
        assert wait_until(lambda: len(raws) == 2)
        assert [r[:2] for r in raws] == [("rx", t_frame(1)), ("rx", t_frame(2))]
        assert all(isinstance(r[2], float) for r in raws) and raws[0][2] == raws[1][2]  # one chunk, one time
    finally:
        client.close()


@pytest.mark.parametrize("exc,reason", [
    (LinkLost("cable pulled"), "cable pulled"),
    (OSError(5, "Input/output error"), "[Errno 5] Input/output error"),
    (LinkLost(), "LinkLost"),  # no message: the error's type names it
])
def test_link_lost_on_read_gives_the_errors_reason(exc, reason):
    port = ScriptedPort([t_frame(1)], fail=exc)
    client = UartClient(port)
    lost = []
    client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
    port.go.set()
    try:
        assert wait_until(lambda: lost)
        assert lost == [reason] and client.connected is False
        with pytest.raises(LinkLost, match=f"^{reason}$".replace("[", r"\[").replace("]", r"\]")):
            client.ping()
    finally:
        client.close()


def test_a_reader_crash_is_logged_and_reported_as_link_lost(caplog):
    port = ScriptedPort(fail=RuntimeError("boom"))
    with caplog.at_level(logging.ERROR, logger="protocol.uart.client"):
        client = UartClient(port)
        lost = []
        client.add_listener(lambda e, p: lost.append(p) if e == "link_lost" else None)
        port.go.set()
        try:
            assert wait_until(lambda: lost)
            client._reader.join(5.0)
        finally:
            client.close()
    assert [r.getMessage() for r in caplog.records if r.name == "protocol.uart.client"] == ["UART reader crashed"]
    assert lost == ["reader crashed: boom"]


def test_a_frame_whose_handling_fails_is_logged_and_the_reader_goes_on(monkeypatch, caplog):
    real = m.decode_reply

    def decode(frame):
        if frame.fields[0] == "1":
            raise RuntimeError("decoder bug")
        return real(frame)

    monkeypatch.setattr(m, "decode_reply", decode)
    port = ScriptedPort([t_frame(1), t_frame(2)])
    port.go.set()
    with caplog.at_level(logging.ERROR, logger="protocol.uart.client"):
        client = UartClient(port)
        try:
            assert wait_until(lambda: client.last_tick == 2)
        finally:
            client.close()
    msgs = [r.getMessage() for r in caplog.records if r.name == "protocol.uart.client"]
    assert msgs == [f"handling {t_frame(1)!r} failed"]


class ReplyingDevice:
    """A pipe device that answers every command with ``replies[TYPE]`` (a list of frames)."""

    def __init__(self, replies: dict[str, bytes]) -> None:
        self.host, self.dev = pipe_pair()
        self.replies = replies
        self.fields: list[tuple[str, tuple[str, ...]]] = []
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        dec = FrameDecoder()
        while True:
            try:
                data = self.dev.read(4096, 0.05)
            except LinkLost:
                return
            if not data and self.dev.closed:
                return
            for frame in dec.feed(data):
                self.fields.append((frame.type, frame.fields))
                try:
                    self.dev.write(self.replies.get(frame.type, m.encode_ack(frame.type)))
                except LinkLost:
                    return


def test_a_gain_or_limit_reply_for_another_key_or_axis_does_not_answer():
    key = GainKey("POS", "ROLL", "N")
    other = GainKey("POS", "ROLL", "P")
    device = ReplyingDevice({
        "GAIN?": m.encode_gain_reply(other, Gain(9.0, 0.0, 0.0)) + m.encode_gain_reply(key, Gain(3.5, 0.25, 0.0)),
        "LIM?": m.encode_lim_reply("PITCH", -1.6, 1.0) + m.encode_lim_reply("ROLL", -0.9, 0.9),
    })
    client = UartClient(device.host, timeout_s=1.0)
    try:
        assert client.get_gain(key) == Gain(3.5, 0.25, 0.0)
        assert client.get_limits("ROLL") == (-0.9, 0.9)
        assert client.stats()["rx_unmatched"] == 2
    finally:
        client.close()


def test_sim_truth_sends_its_on_off_field():
    device = ReplyingDevice({})
    client = UartClient(device.host, timeout_s=1.0)
    try:
        client.sim_truth(True)
        client.sim_truth(False)
        assert device.fields == [("SIM", ("TRUTH", "1")), ("SIM", ("TRUTH", "0"))]
    finally:
        client.close()


def test_wait_ticks_texts():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        with pytest.raises(ValueError) as exc:
            client.wait_ticks(-1)
        assert str(exc.value) == "n must be >= 0"
        with pytest.raises(ReplyTimeout) as exc:
            client.wait_ticks(1, timeout_s=0.1)  # no telemetry at all
        assert str(exc.value) == "no first telemetry tick from host"
    finally:
        client.close()


def test_a_wait_for_ticks_ends_with_the_reason_when_the_link_dies():
    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    out = []

    def wait():
        try:
            client.wait_ticks(5, timeout_s=60.0)
        except LinkLost as exc:
            out.append(str(exc))

    try:
        dev.write(t_frame(10))
        assert wait_until(lambda: client.last_tick == 10)
        th = threading.Thread(target=wait, daemon=True)
        th.start()
        assert wait_until(lambda: len(client._state._waiters) == 1)
        dev.close()
        th.join(10.0)  # far less than its 60 s: the lost link ends the wait
        assert out == ["host: the other end is closed"]
    finally:
        client.close()


def test_protocol_uart_gives_the_client_on_first_use():
    import protocol.uart

    assert protocol.uart.UartClient is UartClient
    with pytest.raises(AttributeError, match="^module 'protocol.uart' has no attribute 'uartclient'$"):
        protocol.uart.uartclient  # noqa: B018


def test_an_unsupported_nak_names_the_command():
    from protocol.errors import Unsupported

    device = ReplyingDevice({"SIM": m.encode_nak("SIM", "UNSUPPORTED")})
    client = UartClient(device.host, timeout_s=1.0)
    try:
        with pytest.raises(Unsupported) as exc:
            client.sim_base("ROLL", 0.1, 1.0)
        assert (exc.value.command, exc.value.code) == ("SIM", "UNSUPPORTED")
        assert str(exc.value) == "SIM rejected: UNSUPPORTED"
    finally:
        client.close()


def test_a_timeout_without_retries_says_only_how_long():
    host, _dev = pipe_pair()  # a device that never answers
    client = UartClient(host, timeout_s=0.6, retries=0)
    try:
        with pytest.raises(ReplyTimeout) as exc:
            client.ping()
        assert str(exc.value) == "no reply to $PING from host within 600 ms"
    finally:
        client.close()


class BytewiseLockstep(LockstepScriptedPort):
    """A lock-step device whose reads hand out one byte at a time, the last one 0.2 s late."""

    def __init__(self) -> None:
        super().__init__()
        self.go.set()
        self.tick = 0
        self.produced = 0
        self.lock = threading.Lock()
        self.pending = bytearray()

    def advance_ticks(self, n: int) -> int:
        with self.lock:
            for _ in range(n):
                self.tick += 1
                frame = t_frame(self.tick)
                self.pending += frame
                self.produced += len(frame)
        return self.tick

    def produced_bytes(self) -> int:
        return self.produced

    def read(self, n: int, timeout_s: float) -> bytes:
        with self.lock:
            out = bytes(self.pending[:1])
            del self.pending[:1]
            last = out and not self.pending
        if not out:
            self.closed.wait(timeout_s)
        elif last:
            # the final '\n' comes late: a wait that returned before it was handled would show
            # (the client waits for it whatever the delay: no race for the original)
            self.closed.wait(0.2)
        return out


def test_lockstep_wait_returns_after_the_last_byte_is_handled():
    port = BytewiseLockstep()
    client = UartClient(port)
    ticks = []
    client.add_listener(lambda e, p: ticks.append(p.tick) if e == "telemetry" else None)
    try:
        for k in range(1, 4):
            assert client.wait_ticks(1) == k
            assert ticks == list(range(1, k + 1))  # the '\n' of the last $T was handled too
    finally:
        client.close()


def test_last_status_is_none_until_a_status_arrives_and_the_reader_never_holds_the_process():
    from protocol.types import StatusSample

    host, dev = pipe_pair()
    client = UartClient(host, timeout_s=1.0)
    try:
        assert client.last_status is None
        assert client._reader.daemon  # an unclosed client must not keep the interpreter alive
        dev.write(m.encode(StatusSample(100, "IDLE", False, 12.0, 0, 0)))
        assert wait_until(lambda: client.last_status is not None)
        assert client.last_status == StatusSample(100, "IDLE", False, 12.0, 0, 0)
    finally:
        client.close()


# -- fourth round: what the fresh sample of 800 (seed 19) left ---------------------------------------
class NamelessPort(ScriptedPort):
    name = property(lambda self: (_ for _ in ()).throw(AttributeError("name")))


def test_a_transport_without_a_name_gives_the_client_the_name_uart():
    client = UartClient(NamelessPort())
    try:
        assert client.name == "uart" and client._reader.name == "uart-reader:uart"
    finally:
        client.close()


def test_an_undecodable_frame_reports_why():
    port = ScriptedPort([encode_frame("FOO", ("1", "2"))])
    client = UartClient(port)
    bad = []
    client.add_listener(lambda e, p: bad.append(p) if e == "bad_frame" else None)
    port.go.set()
    try:
        assert wait_until(lambda: bad)
        assert bad == ["unexpected $FOO frame with 2 fields"] and client.stats()["rx_bad"] == 1
    finally:
        client.close()


def test_close_fails_a_waiting_command_with_link_closed():
    host, _dev = pipe_pair()  # never answers
    client = UartClient(host, timeout_s=30.0)
    out = []

    def ping():
        try:
            client.ping()
        except LinkLost as exc:
            out.append(str(exc))

    th = threading.Thread(target=ping, daemon=True)
    th.start()
    assert wait_until(lambda: client.stats()["tx_frames"] == 1)
    client.close()
    th.join(10.0)  # far less than its 30 s: the close ended the wait
    assert out == ["link host closed"]


def test_no_coalescing_pause_while_a_reply_is_owed():
    """Telemetry that arrives before a command's reply must not put the reader to sleep
    (client docstring, "Coalescing"): the reply is taken at once, without a retry."""
    host, dev = pipe_pair()

    def device():
        dec = FrameDecoder()
        while True:
            try:
                data = dev.read(4096, 0.05)
            except LinkLost:
                return
            if not data and dev.closed:
                return
            for frame in dec.feed(data):
                if frame.type == "PING":
                    dev.write(t_frame(1))
                    wait_until(lambda: host.pending_bytes() == 0)  # the reader has the $T
                    wait_until(lambda: False, timeout_s=0.05)  # and has handled it
                    dev.write(m.encode_pong("fw"))

    threading.Thread(target=device, daemon=True).start()
    client = UartClient(host, timeout_s=5.0, coalesce_s=30.0)  # no retry on a loaded machine; a pause outlasts it
    try:
        assert client.ping().firmware_id == "fw"
        assert client.stats()["retries"] == 0 and client.last_tick == 1
    finally:
        client.close()


# -- fifth round: what the fresh sample of 400 (seed 20) left ----------------------------------------
def test_byte_counters_add_up_over_chunks_and_commands():
    first, second = t_frame(1), t_frame(2) + t_frame(3)
    port = ScriptedPort([first, second])
    client = UartClient(port, timeout_s=1.0)
    port.go.set()
    try:
        assert wait_until(lambda: client.last_tick == 3)
        assert wait_until(lambda: client.stats()["rx_bytes"] == len(first) + len(second))
    finally:
        client.close()
    assert client.connected is False  # closed: False, not just falsy
    device = ReplyingDevice({})
    client = UartClient(device.host, timeout_s=1.0)
    try:
        client.set_mode("IDLE")
        client.stop()
        assert client.stats()["tx_bytes"] == len(b"$MODE,IDLE*" + b"00\r\n") + len(b"$STOP*" + b"00\r\n")
    finally:
        client.close()


def test_a_full_chunk_is_followed_by_the_next_read_at_once():
    """Client docstring, "Coalescing": no pause after a full READ_CHUNK_BYTES chunk."""
    from protocol.uart.client import READ_CHUNK_BYTES

    filler = t_frame(1) * (READ_CHUNK_BYTES // len(t_frame(1)))
    full = (filler + b"x" * READ_CHUNK_BYTES)[:READ_CHUNK_BYTES]  # bytes after the frames: skipped
    port = ScriptedPort([full, b"\n" + t_frame(2)])
    client = UartClient(port, coalesce_s=30.0)  # a pause no test run outlasts
    port.go.set()
    try:
        assert wait_until(lambda: client.last_tick == 2)
    finally:
        client.close()


def test_a_lockstep_grant_whose_telemetry_never_comes_times_out_saying_so():
    class Mute(LockstepScriptedPort):
        def produced_bytes(self) -> int:
            return 100  # bytes it claims to have made readable, never delivered

    port = Mute()
    port.go.set()
    client = UartClient(port)
    try:
        with pytest.raises(ReplyTimeout) as exc:
            client.wait_ticks(1, timeout_s=0.2)
        assert str(exc.value) == "no telemetry of the granted ticks from scripted"
    finally:
        client.close()
