"""Session files: round trip, vectorised decoding vs a per-frame decode, torn tails, SIGKILL."""

from __future__ import annotations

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
        deadline = time.monotonic() + 3.0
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


def test_sigkill_keeps_everything_but_the_last_half_second(tmp_path):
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
            if len(seen) >= 40:  # ~1 s of recording
                break
    finally:
        kill_t = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    s = rec.open_session(path)
    assert not s.end_clean
    n_rx = int(np.sum(s.kind == rec.KIND_RX))
    # every frame handed over more than 0.5 s before the kill is on disk
    must = max(i for i, t in seen if t < kill_t - 0.5)
    assert n_rx >= must + 1
    assert s.t_s[-1] <= kill_t
