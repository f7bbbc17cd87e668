"""Recorder behaviour that mutation testing (scripts/mutation.py, target ``recorder``) found
untested: the session head, file names, values JSON cannot hold, detaching on close, what
``start_recording`` writes, and gap detection.  Formats from docs/log-format.md."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pytest

from app.core import recording as rec
from protocol.types import DeviceInfo, Gain, GainKey, all_gain_keys
from protocol.uart.codec import encode_frame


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
    """Just enough of a GimbalClient for start_recording."""

    def __init__(self) -> None:
        self.listeners = []
        self.gains = {k: Gain(1.0 + i, 0.01 * i, 0.0) for i, k in enumerate(all_gain_keys())}

    def add_listener(self, fn):
        self.listeners.append(fn)

    def remove_listener(self, fn):
        self.listeners.remove(fn)

    def ping(self):
        return DeviceInfo(1, "kardan-sim-1.0")

    def get_all_gains(self):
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
