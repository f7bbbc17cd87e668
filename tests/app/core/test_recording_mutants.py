"""Recorder behaviour that mutation testing (scripts/mutation.py, target ``recorder``) found
untested: the session head, file names, values JSON cannot hold, detaching on close, what
``start_recording`` writes, and gap detection.  Formats from docs/log-format.md.

The writer tests below run the recorder on a frozen clock (``recording.time`` replaced), so
when a chunk is written is decided by the test, not by the machine's load: the documented
policy is one chunk when 0.25 s have passed since the last or 128 records are pending.
Chunks are taken apart with ``struct``/``zlib`` (``test_kdlog_mutants.take_apart``)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace

import pytest

from app.core import recording as rec
from protocol.types import DeviceInfo, Gain, GainKey, all_gain_keys
from protocol.uart.codec import encode_frame
from tests.app.core.test_kdlog_mutants import EVENT, META, RX, TX, take_apart
from tests.support.paths import REPO_ROOT


def test_the_head_record_names_the_format_version(tmp_path):
    r = rec.SessionRecorder(tmp_path / "a.kdlog", meta={"link": "x"})
    r.close()
    head = rec.open_session(r.path).events()[0]
    assert head["type"] == "session" and head["format_version"] == 1 and head["link"] == "x"
    assert head["created_utc"].endswith("Z") or "+00:00" in head["created_utc"]


def test_values_json_cannot_hold_are_written_as_text(tmp_path):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    r.write_event("note", path=Path("/tmp/x.toml"))
    r.close()
    (note,) = [e for e in rec.open_session(r.path).events() if e["type"] == "note"]
    assert note["path"] == "/tmp/x.toml"


def test_bad_recorder_settings_are_one_line_errors(tmp_path):
    with pytest.raises(ValueError, match="^max_chunk_records must be at least 1$"):
        rec.SessionRecorder(tmp_path / "a.kdlog", max_chunk_records=0)
    with pytest.raises(ValueError, match=r"^flush_interval_s must be in \(0, 0.5\]$"):
        rec.SessionRecorder(tmp_path / "b.kdlog", flush_interval_s=0.6)


def test_session_names_in_the_same_microsecond_are_numbered(tmp_path, monkeypatch):
    class Frozen(datetime):
        @classmethod
        def now(cls, tz=None):
            return datetime(2026, 12, 17, 23, 0, 0, 123456, tzinfo=UTC)

    monkeypatch.setattr(rec, "datetime", Frozen)
    names = []
    for _ in range(3):
        p = rec.new_session_path(tmp_path, "uart:/dev/ttyUSB0")
        p.touch()
        names.append(p.name)
    stem = "20261217T230000_123456Z-uart--dev-ttyUSB0"
    assert names == [f"{stem}.kdlog", f"{stem}-1.kdlog", f"{stem}-2.kdlog"]


def test_default_log_dir(monkeypatch, tmp_path):
    import platformdirs

    monkeypatch.setenv("KARDAN_DATA_DIR", str(tmp_path))
    assert rec.default_log_dir() == tmp_path / "sessions"
    monkeypatch.delenv("KARDAN_DATA_DIR")
    assert rec.default_log_dir() == Path(platformdirs.user_data_dir("kardan")) / "sessions"


class Client:
    """Just enough of a GimbalClient for start_recording (``fail``: "ping" or "gains" raise)."""

    def __init__(self, protocol_name: str | None = None, fail: str | None = None) -> None:
        self.listeners = []
        self.fail = fail
        if protocol_name:
            self.protocol_name = protocol_name
        self.gains = {k: Gain(1.0 + i, 0.01 * i, 0.0) for i, k in enumerate(all_gain_keys())}

    def add_listener(self, fn):
        self.listeners.append(fn)

    def remove_listener(self, fn):
        self.listeners.remove(fn)

    def ping(self):
        if self.fail == "ping":
            raise TimeoutError("no PONG")
        return DeviceInfo(1, "kardan-sim-1.0")

    def get_all_gains(self):
        if self.fail == "gains":
            raise RuntimeError("no gain parameters")
        return dict(self.gains)


def test_start_recording_writes_the_device_and_its_gains_and_detaches_on_close(tmp_path):
    client = Client()
    r = rec.start_recording(client, link="sim", log_dir=tmp_path)
    assert client.listeners == [r.listener]
    r.close()
    assert client.listeners == []  # closed: no more events into a closed file
    events = rec.open_session(r.path).events()
    (device,) = [e for e in events if e["type"] == "device"]
    assert (device["protocol_version"], device["firmware_id"]) == (1, "kardan-sim-1.0")
    (gain_set,) = [e for e in events if e["type"] == "gain_set"]
    assert gain_set["gains"] == {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in client.gains.items()}
    assert GainKey.parse("VEL.PITCH.P") in client.gains


def _pairs(ticks):
    out = []
    for k in ticks:
        out.append(encode_frame("T", (str(k), *("0",) * 15)))
        out.append(encode_frame("R", (str(k), *("0",) * 6)))
    return out


def test_one_and_three_lost_samples_are_gaps_of_one_and_three(tmp_path):
    ticks = [2 * k for k in range(60)]
    lost = {20, 80, 82, 84}  # one sample at 50 Hz, then three
    r = rec.SessionRecorder(tmp_path / "g.kdlog", meta={"protocol": "uart"})
    for i, frame in enumerate(_pairs([k for k in ticks if k not in lost])):
        r.write_frame("rx", frame, 0.001 * i)
    r.close()
    gaps = rec.decode_telemetry(rec.open_session(r.path)).gaps()
    assert [(g.t_s, g.samples_lost) for g in gaps] == [(pytest.approx(0.18), 1), (pytest.approx(0.78), 3)]
    assert gaps[0].duration_s == pytest.approx(0.04) and gaps[1].duration_s == pytest.approx(0.08)


def test_a_uart_session_names_its_link_and_protocol_and_has_no_tlog(tmp_path):
    client = Client()
    client.protocol_name = "uart"
    r = rec.start_recording(client, link="uart:/dev/ttyUSB0", log_dir=tmp_path)
    r.close()
    head = rec.open_session(r.path).events()[0]
    assert (head["link"], head["protocol"]) == ("uart:/dev/ttyUSB0", "uart") and "app_version" in head
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".kdlog"]  # a .tlog is for MAVLink only
    bare = Client()  # no protocol_name: "?"
    r2 = rec.start_recording(bare, link="x", log_dir=tmp_path / "b", read_gains=False)
    r2.close()
    assert rec.open_session(r2.path).events()[0]["protocol"] == "?"


# -- the writer, on a frozen clock ------------------------------------------------------------
class Clock:
    """``time.monotonic`` of the recorder, moved by the test only."""

    def __init__(self, now: float = 100.0) -> None:
        self.now = now

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(rec, "time", c)
    return c


def chunks(path):
    return take_apart(path.read_bytes())


def payloads(path):
    return [[(t, k, p) for t, k, _fl, _res, p in c] for c in chunks(path)]


def test_the_head_is_on_disk_at_once_and_records_keep_their_times_kinds_and_bytes(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog", meta={"link": "L", "seed": 3}, max_chunk_records=3)
    (head_chunk,) = chunks(r.path)  # written and flushed by the constructor
    ((t, kind, flags, reserved, payload),) = head_chunk
    assert (t, kind, flags, reserved) == (100.0, META, 0, 0)
    head = json.loads(payload)
    assert {k: head[k] for k in ("type", "format_version", "link", "seed")} == {
        "type": "session", "format_version": 1, "link": "L", "seed": 3}
    created = datetime.fromisoformat(head["created_utc"])
    assert created.utcoffset() == timedelta(0) and abs(datetime.now(UTC) - created) < timedelta(minutes=5)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}\+00:00", head["created_utc"])
    assert r.records_written == 1
    r.write_frame("rx", b"$A*41\r\n", 1.5)
    r.write_frame("tx", bytearray(b"xyz"), 2)
    assert len(chunks(r.path)) == 1  # two pending, under the limit of three
    r.write_event("note", 3.25, text="hi", n=2)  # the third: a chunk
    assert payloads(r.path)[1] == [(1.5, RX, b"$A*41\r\n"), (2.0, TX, b"xyz"),
                                   (3.25, EVENT, b'{"type":"note","text":"hi","n":2}')]
    assert r.records_written == 4
    clock.now = 101.0
    r.write_frame("rx", b"late")  # no time given: the recorder's clock
    r.close()
    # due at once (0.75 s since the last chunk); the end event is the last chunk of its own
    assert payloads(r.path)[2:] == [[(101.0, RX, b"late")], [(101.0, EVENT, b'{"type":"end"}')]]
    assert r.records_written == 6 and r.closed
    s = rec.open_session(r.path)
    assert s.end_clean and s.warnings == [] and s.meta["link"] == "L"


def test_a_chunk_is_written_when_the_flush_interval_has_passed(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")  # 0.25 s, the documented default
    assert r.flush_interval_s == 0.25 and r.max_chunk_records == rec.MAX_CHUNK_RECORDS == 128
    clock.now = 100.125
    r.write_frame("rx", b"1", 1.0)
    clock.now = 100.2499
    r.write_frame("rx", b"2", 2.0)
    assert len(chunks(r.path)) == 1  # nothing is due yet
    clock.now = 100.25  # exactly the interval after the head's flush
    r.write_frame("rx", b"3", 3.0)
    assert payloads(r.path)[1] == [(1.0, RX, b"1"), (2.0, RX, b"2"), (3.0, RX, b"3")]
    clock.now = 100.49
    r.write_frame("rx", b"4", 4.0)
    assert len(chunks(r.path)) == 2  # measured from the last chunk, not from the start
    r.close()


def test_a_chunk_is_written_when_max_chunk_records_are_pending(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    for i in range(127):
        r.write_frame("rx", b"%d" % i, float(i))
    assert len(chunks(r.path)) == 1 and r.records_written == 1
    r.write_frame("rx", b"127", 127.0)
    assert [len(c) for c in chunks(r.path)] == [1, 128] and r.records_written == 129
    r.close()
    one = rec.SessionRecorder(tmp_path / "b.kdlog", max_chunk_records=1)  # the least allowed
    one.write_frame("tx", b"a", 1.0)
    one.write_frame("tx", b"b", 2.0)
    assert payloads(one.path)[1:] == [[(1.0, TX, b"a")], [(2.0, TX, b"b")]]
    one.close()


class SteppedEvent:
    """The recorder's stop event: each ``wait`` of its timer returns only when the test steps
    it, so the test knows exactly how many checks the timer has made (no wall-clock sleep)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._waits = self._released = 0
        self._set = False
        self.timeouts: list[float] = []

    def wait(self, timeout=None) -> bool:
        with self._cv:
            self._waits += 1
            self.timeouts.append(timeout)
            self._cv.notify_all()
            self._cv.wait_for(lambda: self._released >= self._waits or self._set)
            return self._set

    def set(self) -> None:
        with self._cv:
            self._set = True
            self._cv.notify_all()

    def step(self) -> None:
        """One check of the timer, returning once it is done (the timer waits again)."""
        with self._cv:
            assert self._cv.wait_for(lambda: self._waits > self._released, timeout=10.0)
            n = self._released = self._waits
            self._cv.notify_all()
            assert self._cv.wait_for(lambda: self._waits > n, timeout=10.0)


@pytest.fixture
def timer(monkeypatch):
    event = SteppedEvent()
    monkeypatch.setattr(rec, "threading", SimpleNamespace(Event=lambda: event, Thread=threading.Thread,
                                                          Lock=threading.Lock))
    return event


def test_the_timer_flushes_a_quiet_link(tmp_path, clock, timer):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    try:
        r.write_frame("rx", b"quiet", 1.0)
        timer.step()
        assert len(chunks(r.path)) == 1  # not due yet
        clock.now = 100.25  # exactly due; nothing more arrives: only the timer can write it
        timer.step()
        assert payloads(r.path)[1] == [(1.0, RX, b"quiet")] and r.records_written == 2
        # it checks at least twice an interval, so a record waits at most 1.5 intervals (< 0.5 s)
        assert timer.timeouts and all(0 < t <= 0.125 for t in timer.timeouts)
    finally:
        r.close()


def test_the_timer_writes_nothing_before_it_is_due_nor_when_nothing_is_pending(tmp_path, clock, timer):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    try:
        assert r._thread.name == "kardan-recorder"  # named for thread dumps
        r.write_frame("rx", b"pending", 1.0)
        for _ in range(3):
            timer.step()
        assert len(chunks(r.path)) == 1 and r.records_written == 1
        r.flush()
        clock.now = 200.0
        timer.step()  # due, but nothing is pending: no empty chunk
        assert [len(c) for c in chunks(r.path)] == [1, 1]
    finally:
        r.close()
    assert not r._thread.is_alive()


def test_the_timer_keeps_running_after_a_failed_flush(tmp_path, clock, timer, caplog):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    calls = []
    real = r.flush

    def flaky():
        calls.append(1)
        if len(calls) == 1:
            raise OSError("disk full")
        real()

    r.flush = flaky
    try:
        r.write_frame("rx", b"x", 1.0)
        clock.now = 101.0
        timer.step()
        assert len(chunks(r.path)) == 1 and "session flush failed" in caplog.text
        timer.step()  # the next check writes it
        assert len(chunks(r.path)) == 2 and len(calls) == 2
    finally:
        r.flush = real
        r.close()


@pytest.mark.parametrize(("interval", "ok"), [(0.0, False), (-0.1, False), (1e-3, True), (0.5, True),
                                              (0.5001, False)])
def test_flush_interval_is_in_0_to_half_a_second(tmp_path, clock, interval, ok):
    path = tmp_path / "a.kdlog"
    if ok:
        rec.SessionRecorder(path, flush_interval_s=interval).close()
        assert rec.open_session(path).end_clean
    else:
        with pytest.raises(ValueError, match=r"^flush_interval_s must be in \(0, 0.5\]$"):
            rec.SessionRecorder(path, flush_interval_s=interval)
        assert not path.exists()  # refused before any file is made


def test_an_existing_file_is_never_overwritten(tmp_path, clock):
    path = tmp_path / "a.kdlog"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        rec.SessionRecorder(path)
    assert path.read_bytes() == b"precious"


def test_listener_records_raw_frames_gains_and_the_low_rate_events_only(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    r.listener("raw", ("rx", b"$T,1*00\r\n", 5.0))
    r.listener("raw", ("tx", b"$PING*10\r\n", 5.5))
    r.listener("gain", (GainKey.parse("VEL.PITCH.P"), Gain(1.5, 0.25, 0.125)))
    r.listener("bad_frame", ("checksum", b"$X*00"))
    r.listener("link_lost", 2.5)
    r.listener("control", "taken")
    r.listener("telemetry", object())  # telemetry is decoded from the raw frames, not stored twice
    r.listener("status", object())
    assert r.error is None
    r.close()
    assert rec.RECORDED_EVENTS == ("gain", "bad_frame", "link_lost", "control")
    (recs,) = [c for c in payloads(r.path)[1:]]
    assert recs == [
        (5.0, RX, b"$T,1*00\r\n"), (5.5, TX, b"$PING*10\r\n"),
        (100.0, EVENT, b'{"type":"gain","key":"VEL.PITCH.P","K":1.5,"Ti_s":0.25,"Td_s":0.125}'),
        (100.0, EVENT, b'{"type":"bad_frame","detail":"(\'checksum\', b\'$X*00\')"}'),
        (100.0, EVENT, b'{"type":"link_lost","detail":"2.5"}'),
        (100.0, EVENT, b'{"type":"control","detail":"taken"}'),
        (100.0, EVENT, b'{"type":"end"}'),
    ]


def test_a_listener_failure_is_kept_in_error_and_never_raised(tmp_path, clock, caplog):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    r.listener("raw", ("rx", b"only two"))
    assert r.error == "ValueError: not enough values to unpack (expected 3, got 2)"
    assert "recording raw failed" in caplog.text
    r.listener("gain", None)
    assert r.error.startswith("TypeError: ")
    r.listener("raw", ("rx", b"fine", 1.0))  # and it goes on recording
    r.close()
    assert payloads(r.path)[1][0] == (1.0, RX, b"fine")


def test_close_is_idempotent_detaches_and_ignores_later_records(tmp_path, clock):
    client = Client()
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    r.attach(client)
    assert client.listeners == [r.listener] and not r.closed
    r.close()
    size = r.path.stat().st_size
    r.close()  # a second close writes no second end
    r.write_frame("rx", b"after", 1.0)
    r.write_event("after")
    r.flush()
    assert r.path.stat().st_size == size and client.listeners == [] and r.closed
    assert [k for c in payloads(r.path) for _, k, _ in c] == [META, EVENT]
    with rec.SessionRecorder(tmp_path / "b.kdlog") as w:
        w.write_frame("rx", b"ctx", 1.0)
    assert w.closed and rec.open_session(w.path).end_clean


def test_close_stops_the_timer_thread(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    assert r._thread.is_alive()
    r.close()
    assert not r._thread.is_alive()  # stopped, not left to the 2 s join bound


def test_a_tlog_that_cannot_be_made_closes_the_session_file(tmp_path, clock):
    before = threading.active_count()
    with pytest.raises(FileNotFoundError):
        rec.SessionRecorder(tmp_path / "a.kdlog", tlog_path=tmp_path / "missing" / "a.tlog")
    assert (tmp_path / "a.kdlog").read_bytes() == b"KDLOG\x00\x01\n"  # closed: its magic on disk
    assert threading.active_count() == before  # no timer thread left behind


def test_flush_with_nothing_pending_writes_no_empty_chunk(tmp_path, clock):
    r = rec.SessionRecorder(tmp_path / "a.kdlog")
    r.flush()
    r.flush()
    assert len(chunks(r.path)) == 1 and r.records_written == 1
    r.close()
    assert [len(c) for c in chunks(r.path)] == [1, 1]


def test_a_tlog_gets_every_frame_before_its_chunk_is_on_disk(tmp_path, clock):
    tlog = tmp_path / "a.tlog"
    r = rec.SessionRecorder(tmp_path / "a.kdlog", tlog_path=tlog, max_chunk_records=2)
    assert r.tlog_path == tlog
    r.listener("raw", ("rx", b"\xfd\x01frame-one", 7.0))
    r.listener("gain", (GainKey.parse("POS.YAW.P"), Gain(2.0, 0.0, 0.0)))  # not a frame: not in the tlog
    # the chunk is on disk: so are the frames in the tlog (flushed with it), closed or not
    data = tlog.read_bytes()
    assert data[8:] == b"\xfd\x01frame-one" and len(data) == 8 + 11
    r.listener("raw", ("tx", b"\xfd\x02two", 8.0))
    r.close()
    assert tlog.read_bytes()[8 + 11 + 8:] == b"\xfd\x02two" and r.tlog._f.closed
    r.tlog.flush()  # flushing a closed tlog is harmless


def test_slug_and_names_of_sessions(tmp_path):
    assert rec._slug("uart:/dev/ttyUSB0") == "uart--dev-ttyUSB0"
    assert rec._slug("mavlink:udpin:0.0.0.0:14550") == "mavlink-udpin-0-0-0-0-14550"
    assert rec._slug("a_b-c") == "a_b-c" and rec._slug("sim") == "sim"
    assert rec._slug("") == "link" and rec._slug(":/:") == "link"
    assert rec._slug("--" + "x" * 50) == "x" * 40
    folder = tmp_path / "deep" / "er"
    p = rec.new_session_path(folder, "mavlink:udpin:0.0.0.0:14550")
    assert p.parent == folder and folder.is_dir() and not p.exists()
    assert re.fullmatch(r"\d{8}T\d{6}_\d{6}Z-mavlink-udpin-0-0-0-0-14550\.kdlog", p.name)


def _events_on_disk(path):
    return [json.loads(p) for c in payloads(path) for _t, k, p in c if k in (META, EVENT)]


def test_start_recording_has_the_device_and_gains_on_disk_before_close(tmp_path, clock):
    client = Client("uart")
    r = rec.start_recording(client, link="sim", log_dir=tmp_path, meta={"param_file": "p.toml", "link": "over"})
    head, device, gain_set = _events_on_disk(r.path)  # flushed, nothing waiting for the timer
    assert {k: head[k] for k in ("type", "link", "protocol", "param_file")} == {
        "type": "session", "link": "over", "protocol": "uart", "param_file": "p.toml"}
    from app import __version__

    assert head["app_version"] == __version__ and "tlog" not in head and r.tlog is None
    assert device == {"type": "device", "protocol_version": 1, "firmware_id": "kardan-sim-1.0"}
    assert gain_set == {"type": "gain_set", "gains": {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s}
                                                      for k, g in client.gains.items()}}
    assert r.path.name.endswith("-sim.kdlog")
    r.close()


@pytest.mark.parametrize(("fail", "error", "device"), [
    ("ping", "TimeoutError: no PONG", False), ("gains", "RuntimeError: no gain parameters", True)])
def test_start_recording_records_a_failed_read_and_goes_on(tmp_path, clock, fail, error, device):
    r = rec.start_recording(Client("uart", fail=fail), link="sim", log_dir=tmp_path)
    events = _events_on_disk(r.path)
    assert [e["type"] for e in events] == ["session", *(["device"] if device else []), "gain_set"]
    assert events[-1] == {"type": "gain_set", "error": error}
    r.close()


def test_start_recording_without_reading_gains_and_of_a_mavlink_client(tmp_path, clock):
    r = rec.start_recording(Client("uart"), link="sim", log_dir=tmp_path / "u", read_gains=False)
    assert [e["type"] for e in _events_on_disk(r.path)] == ["session"]
    r.close()
    m = rec.start_recording(Client("mavlink"), link="mavlink:udpin:0.0.0.0:14550", log_dir=tmp_path / "m")
    head = _events_on_disk(m.path)[0]
    assert head["protocol"] == "mavlink" and head["tlog"] == m.path.with_suffix(".tlog").name
    assert m.tlog_path == m.path.with_suffix(".tlog") and m.tlog_path.exists()
    m.close()
    assert m.tlog._f.closed


KILLED_CHILD = """
import sys
from app.core import recording as rec

class Clock:  # frozen: only the record count closes chunks
    @staticmethod
    def monotonic():
        return 100.0

rec.time = Clock
r = rec.SessionRecorder(sys.argv[1], meta={"link": "child"}, max_chunk_records=4)
for i in range(10):
    r.write_frame("rx", b"frame-%d" % i, float(i))
print("written", r.records_written, flush=True)
sys.stdin.read()  # until killed
"""


def test_sigkill_loses_only_the_pending_records_and_the_file_reads_clean(tmp_path):
    path = tmp_path / "k.kdlog"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_CHILD, str(path)], cwd=REPO_ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    try:
        line = proc.stdout.readline()  # the child has written its chunks: kill it now
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert line == "written 9\n"  # the head, then two chunks of four; two records pending
    s = rec.open_session(path)
    assert [(float(t), int(k)) for t, k in zip(s.t_s, s.kind, strict=True)] == [
        (100.0, META), *((float(i), RX) for i in range(8))]
    assert [s.payload(i) for i in range(1, 9)] == [b"frame-%d" % i for i in range(8)]
    assert s.warnings == [] and s.torn_tail_bytes == 0 and not s.end_clean and s.meta["link"] == "child"
