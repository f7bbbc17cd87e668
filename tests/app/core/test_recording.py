"""Session files: round trip, vectorised decoding vs a per-frame decode, torn tails, SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from app.core import recording as rec
from protocol.types import Gain, GainKey
from protocol.uart.codec import encode_frame_unchecked
from tests.support.paths import REPO_ROOT
from tests.support.synthetic import synthetic_frames, write_synthetic_session

REPO = REPO_ROOT


def _slow_decode(frames):
    """Reference decoder: one frame at a time, the plain way."""
    t_rows, r_rows = {}, {}
    for _t, kind, raw in frames:
        if kind != rec.KIND_RX:
            continue
        body, _, hh = raw.rstrip(b"\r\n")[1:].rpartition(b"*")
        x = 0
        for c in body:
            x ^= c
        if x != int(hh, 16):
            continue
        f = body.decode().split(",")
        if not all(v.lstrip("-").isdigit() for v in f[1:]):
            continue
        if f[0] == "T":
            t_rows[int(f[1])] = [int(v) for v in f[2:]]
        elif f[0] == "R":
            r_rows[int(f[1])] = [int(v) for v in f[2:]]
    return t_rows, r_rows


def test_recorder_round_trip_and_vectorised_decode(tmp_path):
    frames = synthetic_frames(1234, seed=3)
    # a corrupted checksum and a frame with a letter in a field must both be dropped
    bad_ck = bytearray(frames[10][2])
    bad_ck[5] ^= 0x01
    frames[10] = (frames[10][0], rec.KIND_RX, bytes(bad_ck))
    frames[20] = (frames[20][0], rec.KIND_RX, encode_frame_unchecked("T,999999,1,2,3,4,5,6,7,8,9,1,2,3,4,5,x"))
    r = rec.SessionRecorder(tmp_path / "a.kdlog", meta={"link": "test"})
    for t, kind, raw in frames:
        r.write_frame("rx" if kind == rec.KIND_RX else "tx", raw, t)
    r.write_frame("tx", b"$PING*10\r\n", 100.0)
    r.listener("gain", (GainKey.parse("VEL.PITCH.P"), Gain(0.08, 0.01, 0.0)))
    r.close()
    s = rec.open_session(r.path)
    assert s.meta["link"] == "test" and s.end_clean and not s.warnings
    assert len(s) == len(frames) + 4  # meta, ping, gain, end
    tel = rec.decode_telemetry(s)
    t_ref, r_ref = _slow_decode(frames)
    assert len(tel) == len(t_ref)
    ticks = tel.columns["tick"]
    assert sorted(t_ref) == ticks.tolist()
    expected = np.array([t_ref[k] for k in ticks.tolist()])
    got = np.column_stack([tel.columns[c] for c in rec.T_COLUMNS])
    np.testing.assert_allclose(got[:, :12], expected[:, :12] * 1e-4, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got[:, 12:], expected[:, 12:])
    for k, row in zip(ticks.tolist(), np.column_stack([tel.columns[c] for c in rec.R_COLUMNS]), strict=True):
        if k in r_ref:
            np.testing.assert_allclose(row, np.array(r_ref[k]) * 1e-4, atol=1e-12)
        else:
            assert np.isnan(row).all()
    assert tel.bad_frames == 2
    assert tel.columns["t_s"][0] == 0.0 and tel.columns["t_s"][1] == pytest.approx(0.01)
    kinds = [e["type"] for e in tel.events]
    assert kinds[0] == "session" and "gain" in kinds and kinds[-1] == "end" and "tx" in kinds
    gain = next(e for e in tel.events if e["type"] == "gain")
    assert gain["key"] == "VEL.PITCH.P" and gain["K"] == 0.08
    assert tel.status["mode"].tolist()[:1] == ["JPOS"]


def test_tick_wrap_is_unwrapped(tmp_path):
    path = write_synthetic_session(tmp_path / "w.kdlog", 300, tick0=2**32 - 100)
    tel = rec.decode_telemetry(rec.open_session(path))
    assert np.all(np.diff(tel.columns["tick"]) == 1)
    assert tel.columns["tick"][-1] == 2**32 + 199
    assert not np.isnan(tel.columns["theta_ref_pitch_rad"]).any()


def test_torn_tail_and_corrupt_chunk_are_reported_not_fatal(tmp_path):
    path = write_synthetic_session(tmp_path / "t.kdlog", 500)
    full = rec.open_session(path)
    data = path.read_bytes()
    torn = tmp_path / "torn.kdlog"
    torn.write_bytes(data[:-37])
    s = rec.open_session(torn)
    assert s.torn_tail_bytes > 0 and "torn tail" in s.warnings[0]
    assert not s.end_clean
    assert len(s) == len(full) - 1  # only the last chunk (the 'end' event) is lost
    # flip one byte inside the second data chunk: that chunk is skipped, the rest read
    bad = bytearray(data)
    second = data.index(rec.CHUNK_MAGIC, data.index(rec.CHUNK_MAGIC) + 4)
    bad[second + 40] ^= 0xFF
    p2 = tmp_path / "bad.kdlog"
    p2.write_bytes(bytes(bad))
    s2 = rec.open_session(p2)
    assert s2.bad_chunks == 1 and s2.end_clean and len(s2) < len(full)
    with pytest.raises(rec.SessionFormatError, match="not a Kardan session"):
        rec.open_session(_write(tmp_path / "x.kdlog", b"hello"))


def _write(path, data):
    path.write_bytes(data)
    return path


def test_quiet_link_is_flushed_by_the_timer(tmp_path):
    r = rec.SessionRecorder(tmp_path / "q.kdlog", flush_interval_s=0.1)
    try:
        r.write_frame("rx", b"$PONG,1,x*00\r\n")
        deadline = time.monotonic() + 30.0  # bounds a broken test only
        while time.monotonic() < deadline:  # the flush thread is real wall-clock behaviour
            if len(rec.open_session(r.path)) == 2:
                break
            time.sleep(0.02)
        assert len(rec.open_session(r.path)) == 2
    finally:
        r.close()


def test_default_dir_follows_env(tmp_path, monkeypatch):
    monkeypatch.setenv("KARDAN_DATA_DIR", str(tmp_path))
    assert rec.default_log_dir() == tmp_path / "sessions"
    p = rec.new_session_path(None, "uart:/dev/ttyUSB0")
    assert p.parent == tmp_path / "sessions" and p.name.endswith("-uart--dev-ttyUSB0.kdlog")


CHILD = textwrap.dedent(
    """
    import sys, time
    from app.core import recording as rec
    from tests.support.synthetic import synthetic_frames
    r = rec.SessionRecorder(sys.argv[1], meta={"link": "child"})
    frames = synthetic_frames(100000)
    for i, (_t, _k, raw) in enumerate(frames):
        now = time.monotonic()
        r.write_frame("rx", raw, now)
        if i % 50 == 0:
            print(i, now, flush=True)
        time.sleep(0.0005)
    """
)


def test_sigkill_keeps_everything_but_the_last_second(tmp_path):
    path = tmp_path / "k.kdlog"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    seen = []
    try:
        for line in proc.stdout:
            i, t = line.split()
            seen.append((int(i), float(t)))
            if seen[-1][1] - seen[0][1] > 2.0:  # 2 s of recording
                break
    finally:
        kill_t = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    s = rec.open_session(path)
    assert not s.end_clean
    n_rx = int(np.sum(s.kind == rec.KIND_RX))
    # every frame handed over more than 1 s before the kill is on disk (the recorder flushes
    # every 0.25 s, within 0.5 s; 1 s leaves room for a loaded machine's scheduling)
    must = max(i for i, t in seen if t < kill_t - 1.0)
    assert n_rx >= must + 1
    assert s.t_s[-1] <= kill_t


# -- damaged files (issue 13 item 3) --------------------------------------------------------
def _chunked(path, records):
    """A session of one chunk per record (each crafted record is damage of its own)."""
    with open(path, "wb") as f:
        f.write(rec.MAGIC)
        for r in records:
            f.write(rec.chunk_bytes([r]))
    return path


_META = (0.0, rec.KIND_META, b'{"type":"session","protocol":"uart","link":"crafted"}')
CRAFTED = {
    "metadata is a JSON list": ([(0.0, rec.KIND_META, b"[1,2,3]")], "metadata record 0 is not a JSON object"),
    "event is not an object": ([_META, (9.0, rec.KIND_EVENT, b"[1]"), (9.1, rec.KIND_EVENT, b'"x"')],
                               "2 event record(s) not a JSON object"),
    "tick of 1e20": ([_META, (9.0, rec.KIND_RX, encode_frame_unchecked("T,1" + "0" * 20 + ",1" * 15))], None),
    "zero-length rx record": ([_META, (9.0, rec.KIND_RX, b"")], None),
}


@pytest.mark.parametrize("case", list(CRAFTED))
def test_crafted_records_cost_only_themselves(tmp_path, capsys, case):
    from app.core import replay as rp
    from tests.support.cli import run

    extra, warning = CRAFTED[case]
    good = synthetic_frames(50)
    head = [r for r in extra if r[1] == rec.KIND_META]
    path = _chunked(tmp_path / "c.kdlog", head + good + [r for r in extra if r[1] != rec.KIND_META])
    s = rec.open_session(path)
    assert isinstance(s.meta, dict) and all(isinstance(e, dict) for e in s.events())
    if warning:
        assert any(w.startswith(warning) for w in s.warnings), s.warnings
    tel = rec.decode_telemetry(s)
    assert len(tel) == 50 and tel.columns["tick"].tolist() == list(range(50))  # every good sample
    assert tel.bad_frames == (1 if "tick" in case else 0)
    assert all(isinstance(e, dict) and "t_s" in e for e in tel.events)
    assert rp.summarise(path)["samples"] == 50
    code, out, err = run(capsys, "export", str(path), "--to", "csv", "-o", str(tmp_path / "o.csv"))
    assert code == 0 and "Traceback" not in err
    assert (tmp_path / "o.csv").read_text().count("\n") == 51
    if warning:  # one line, naming the file
        assert err.count("\n") == 1 and str(path) in err and warning in err
    code, out, err = run(capsys, "replay", str(path), "--headless", "--json")
    assert code == 0 and json.loads(out)["samples"] == 50
    client = rp.open_replay_client(path, speed=None)
    try:
        assert client.transport.wait_drained(10.0) and client.ping().firmware_id == "replay"
    finally:
        client.close()


@pytest.mark.parametrize("content", [
    "a text file\n".encode("utf-16"), bytes(range(256)) * 4, b"KDLOG garbage \xff\xfe", b"",
    "KDLOG\x00\x01\n".encode("utf-16-le"),
], ids=["utf16", "binary", "garbage", "empty", "utf16-magic"])
def test_non_session_files_give_one_line_naming_the_file(tmp_path, capsys, content):
    from app.core import replay as rp
    from tests.support.cli import run

    path = _write(tmp_path / "not-a-session.kdlog", content)
    for argv in (("export", str(path), "--to", "csv"), ("replay", str(path), "--headless")):
        code, out, err = run(capsys, *argv)
        assert code == 2 and out == ""
        assert err.startswith("kardan: error:") and str(path) in err and err.count("\n") == 1
    with pytest.raises(rec.SessionFormatError, match="not a Kardan session"):
        rp.open_replay_client(path)


def test_chunks_are_closed_by_record_count_too(tmp_path):
    # a lock-step simulation hands over thousands of frames per wall second: the time limit
    # alone would put seconds of device time into one chunk
    r = rec.SessionRecorder(tmp_path / "n.kdlog", max_chunk_records=64)
    frames = synthetic_frames(1000)
    for t, _kind, raw in frames:
        r.write_frame("rx", raw, t)
    r.close()
    data = r.path.read_bytes()
    sizes = []
    pos = len(rec.MAGIC)
    while pos < len(data):
        _m, n, body, _crc = rec.CHUNK_HEADER.unpack_from(data, pos)
        sizes.append(n)
        pos += rec.CHUNK_HEADER.size + body
    assert max(sizes) == 64 and sum(sizes) == len(frames) + 2  # + meta and end
    assert len(rec.open_session(r.path)) == len(frames) + 2
    assert rec.MAX_CHUNK_RECORDS / 2 / 100 <= 1.0  # the default chunk: at most ~1 s of 100 Hz $T/$R


def _lockstep_recording(tmp_path, ticks=460):
    from app.core.links import open_client

    client = open_client("sim", log_dir=tmp_path)
    try:
        client.set_telemetry_rate(100)  # ~460 samples, as in the example
        client.wait_ticks(ticks)
    finally:
        client.close()
    (path,) = tmp_path.glob("*.kdlog")
    return path


@pytest.mark.parametrize("where", ["data", "header"])
def test_a_flipped_bit_costs_at_most_about_a_second(tmp_path, where):
    from app.core import replay as rp

    path = _lockstep_recording(tmp_path)
    full = rec.decode_telemetry(rec.open_session(path))
    assert len(full) > 400 and not full.gaps()
    data = bytearray(path.read_bytes())
    if where == "data":
        at = len(data) // 2
    else:  # the body length of the chunk header nearest the middle: resynchronised, not "torn"
        at = data.rfind(rec.CHUNK_MAGIC, 0, len(data) // 2) + 8 + 2
    data[at] ^= 0x10
    bad = tmp_path / "flipped.kdlog"
    bad.write_bytes(bytes(data))
    s = rec.open_session(bad)
    assert s.bad_chunks == 1 and s.torn_tail_bytes == 0 and s.end_clean
    tel = rec.decode_telemetry(s)
    assert len(tel) >= 0.8 * len(full)  # most samples survive
    (gap,) = tel.gaps()
    assert 0 < gap.duration_s <= 1.1 and gap.samples_lost == len(full) - len(tel)
    summary = rp.summarise(bad)
    assert summary["duration_s"] == pytest.approx(full.columns["t_s"][-1])  # the span stays ...
    # ... and the summary says what is lost
    assert summary["samples"] == len(tel) and summary["samples_lost"] == len(full) - len(tel)
    assert summary["gaps"] == [gap.as_json()] and summary["corrupt_chunks"] == 1
    assert summary["recovered_s"] == pytest.approx(summary["duration_s"] - gap.duration_s)
    assert any("corrupt chunk" in w for w in summary["warnings"])


def test_summary_reports_the_gap_of_a_lost_chunk(tmp_path, capsys):
    from app.core import replay as rp
    from tests.support.cli import run

    path = write_synthetic_session(tmp_path / "g.kdlog", 1000)  # 0.25 s (25 samples) a chunk
    data = bytearray(path.read_bytes())
    third = -1
    for _ in range(8):  # the 7th data chunk: samples 149..173 (a $S record shifts them by one)
        third = data.index(rec.CHUNK_MAGIC, third + 1)
    data[third + 100] ^= 0x01
    path.write_bytes(bytes(data))
    s = rp.summarise(path)
    assert s["samples"] == 975 and s["samples_lost"] == 25 and s["duration_s"] == pytest.approx(9.99)
    assert s["gaps"] == [{"t_s": pytest.approx(1.48), "duration_s": pytest.approx(0.26), "samples_lost": 25}]
    code, out, err = run(capsys, "replay", str(path), "--headless")
    assert code == 0 and "samples:      975 recovered, 25 lost in 1 gap(s)" in out
    assert err.count("\n") == 1 and str(path) in err and "corrupt chunk" in err
