"""MAVLink sessions: recorded with a .tlog pymavlink reads, exported and replayed like UART ones.

One session is recorded from a simulated gimbal served over real UDP loopback sockets
(device at 4x real time, so the module takes about a second), through the same
``open_client("mavlink:...")`` path the CLI and GUI use.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.core import experiments as ex
from app.core import export
from app.core import recording as rec
from app.core import replay as rp
from protocol.mavlink import codec
from protocol.types import Gain, GainKey

GIMBAL_IDS = (1, 154)  # the simulated gimbal's system / component (MAV_COMP_ID_GIMBAL)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(session path, what the live client saw, the gain key changed, its new gain, test results)."""
    from app.core.links import open_client
    from plant.device import SimulatedGimbal
    from plant.mavlink_device import MavlinkGimbalServer
    from plant.realtime import RealtimeRunner

    port = _free_udp_port()
    device = SimulatedGimbal(seed=4)
    server = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port}").start()
    runner = RealtimeRunner(device, speed=4.0).start()
    folder = tmp_path_factory.mktemp("mav-sessions")
    live = ex._Collector()
    key = GainKey.parse("VEL.PITCH.P")
    try:
        client = open_client(f"mavlink:udpout:127.0.0.1:{port}", log_dir=folder)
        client.add_listener(live)
        try:
            # a recorded test (a camera attitude step: the columns are not constant)
            spec = ex.TestSpec("step", axis="pitch", loop="att", amplitude_rad=-0.3, duration_s=1.0, pre_s=0.3)
            results = ex.TestEngine(client, recorder=client.recorder).run_all([spec])
            old = client.get_gain(key)
            new = Gain(round(old.K * 1.25, 4), old.Ti_s, old.Td_s)
            client.set_gain(key, new)  # one confirmed gain change in the recording
            client.wait_ticks(60)
        finally:
            client.close()
    finally:
        runner.stop()
        server.close()
    return client.recorder.path, live, key, new, results


def _first_live_tick(live) -> int:
    """The live listener was added just after the recorder: compare from its first sample on
    (the recording holds a few samples more before it, and every one after)."""
    return live.telemetry[0].tick


# -- recording: the .tlog ---------------------------------------------------------------------
def test_tlog_beside_the_session_holds_every_frame_and_pymavlink_reads_it(recorded):
    from pymavlink import mavutil

    path, *_ = recorded
    session = rec.open_session(path)
    tlog = path.with_suffix(".tlog")
    assert session.meta["protocol"] == "mavlink" and session.meta["tlog"] == tlog.name
    assert session.end_clean and tlog.is_file()
    conn = mavutil.mavlink_connection(str(tlog))
    seen, n, stamps = {}, 0, []
    while (msg := conn.recv_match()) is not None:
        n += 1
        stamps.append(msg._timestamp)
        seen.setdefault((msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()), msg)
    conn.close()
    # every raw frame of both directions, and nothing else
    assert n == int(np.isin(session.kind, (rec.KIND_RX, rec.KIND_TX)).sum()) > 100
    hb = seen[("HEARTBEAT", *GIMBAL_IDS)]
    assert hb.type == codec.mav2.MAV_TYPE_GIMBAL
    assert ("GIMBAL_DEVICE_ATTITUDE_STATUS", *GIMBAL_IDS) in seen
    assert ("COMMAND_LONG", 245, 190) in seen  # what Kardan sent is in it too
    # wall-clock stamps of the recording: now-ish, in order, spanning the session
    assert abs(stamps[0] - time.time()) < 120 and stamps == sorted(stamps)
    # the same clock as the session's own frame records (events around them are not in the tlog)
    frames_t = session.t_s[np.isin(session.kind, (rec.KIND_RX, rec.KIND_TX))]
    assert stamps[-1] - stamps[0] == pytest.approx(frames_t[-1] - frames_t[0], abs=1e-3)


def test_mavlogdump_prints_the_gimbal_messages(recorded):
    path, *_ = recorded
    script = Path(sys.executable).parent / "mavlogdump.py"
    proc = subprocess.run([sys.executable, str(script), str(path.with_suffix(".tlog"))],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert any("HEARTBEAT {type : 26," in line for line in lines)  # 26 = MAV_TYPE_GIMBAL
    assert sum("GIMBAL_DEVICE_ATTITUDE_STATUS {" in line for line in lines) >= 5
    assert any("DEBUG_FLOAT_ARRAY {" in line and "KDN_TLM" in line for line in lines)


def test_tlog_reaches_the_disk_within_the_flush_interval(tmp_path):
    """Crash safety: with the recorder still open, the .tlog is on disk after a flush
    period, not held in a buffer until close."""
    mav = codec.new_mavlink(*GIMBAL_IDS)
    frame = bytes(mav.heartbeat_encode(codec.mav2.MAV_TYPE_GIMBAL, 8, 0, 0, 4).pack(mav))
    r = rec.SessionRecorder(tmp_path / "q.kdlog", tlog_path=tmp_path / "q.tlog", flush_interval_s=0.1)
    try:
        t0 = time.monotonic()
        for k in range(3):
            r.listener("raw", ("rx", frame, t0 + k * 0.01))
        want = 3 * (8 + len(frame))
        deadline = t0 + 30.0  # bounds a broken test only
        while time.monotonic() < deadline and (tmp_path / "q.tlog").stat().st_size < want:
            time.sleep(0.02)  # the flush thread is real wall-clock behaviour
        assert (tmp_path / "q.tlog").stat().st_size == want
        assert (tmp_path / "q.tlog").read_bytes()[8:8 + len(frame)] == frame
    finally:
        r.close()
    assert r.tlog is not None and r.tlog.frames == 3


def test_uart_sessions_get_no_tlog(tmp_path):
    from app.core.links import open_client

    client = open_client("sim", log_dir=tmp_path)
    client.close()
    assert client.recorder.tlog is None and not list(tmp_path.glob("*.tlog"))
    assert "tlog" not in rec.open_session(client.recorder.path).meta


# -- decoding and export ----------------------------------------------------------------------
def test_csv_export_reads_back_as_what_the_live_client_saw(recorded, tmp_path, capsys):
    path, live, *_ = recorded
    assert main(["export", str(path), "--to", "csv", "-o", str(tmp_path / "m.csv")]) == 0
    files = [Path(line) for line in capsys.readouterr().out.splitlines()]
    assert [f.name for f in files] == ["m.csv", "m.events.csv", "m.status.csv"]
    cols = export.read_csv(files[0])
    assert tuple(cols) == rec.COLUMNS  # the UART column names
    ticks_all = cols["tick"].astype(np.int64)
    np.testing.assert_array_equal(cols["t_s"], (ticks_all - ticks_all[0]) / 100.0)
    # KDN_TLM at 50 Hz, 100 Hz during the test (the engine asks for it); none lost on loopback
    assert set(np.diff(ticks_all).tolist()) == {1, 2}
    rows = ticks_all >= _first_live_tick(live)
    cols = {c: v[rows] for c, v in cols.items()}
    ticks = ticks_all[rows]
    tel, ref = live.telemetry, live.references
    assert len(ticks) > 40 and ticks.tolist() == [s.tick for s in tel] == [s.tick for s in ref]
    fields = (("theta", "theta_rad"), ("omega", "omega_rad_s"), ("gyro", "gyro_rad_s"),
              ("att", "attitude_rad"), ("motor", "motor_permille"))
    want = {f"{q}_{a}": [getattr(s, attr)[j] for s in tel]
            for q, attr in fields for j, a in enumerate(("yaw", "roll", "pitch"))}
    want.update({f"{q}_{a}": [getattr(s, attr)[j] for s in ref]
                 for q, attr in (("theta_ref", "theta_ref_rad"), ("omega_ref", "omega_ref_rad_s"))
                 for j, a in enumerate(("yaw", "roll", "pitch"))})
    for name in (*rec.T_COLUMNS, *rec.R_COLUMNS):
        stem = name.rsplit("_", 2 if name.endswith("_rad_s") else 1)[0]
        # the CSV holds the shortest decimal of each float32: as float32 it is the wire value
        got = cols[name].astype(np.float32).astype(float)
        np.testing.assert_array_equal(got, np.array(want[stem]), err_msg=name)
    assert np.ptp(cols["theta_pitch_rad"]) > 0.1  # the gimbal moved during the recording


def test_every_format_has_the_uart_columns_and_the_same_values(recorded, tmp_path):
    import h5py
    import scipy.io

    path, *_ = recorded
    telem = export.load_telemetry(path)
    assert telem.protocol == "mavlink" and telem.bad_frames == 0
    export.export_session(path, "mat", tmp_path / "m.mat")
    export.export_session(path, "h5", tmp_path / "m.h5")
    export.export_session(path, "mcap", tmp_path / "m.mcap")
    mat = scipy.io.loadmat(tmp_path / "m.mat", squeeze_me=True)["telemetry"]
    mcap = export.read_mcap_telemetry(tmp_path / "m.mcap")
    with h5py.File(tmp_path / "m.h5") as f:
        h5 = {c: f["telemetry"][c][()] for c in f["telemetry"]}
        assert f["telemetry"]["theta_pitch_rad"].attrs["unit"] == "rad"
    assert set(h5) == set(mat.dtype.names) == set(mcap) == set(rec.COLUMNS)
    for c in rec.COLUMNS:
        np.testing.assert_array_equal(h5[c], telem.columns[c])
        np.testing.assert_array_equal(np.atleast_1d(mat[c][()]), telem.columns[c])
        np.testing.assert_array_equal(mcap[c], telem.columns[c])


def test_status_and_events_of_a_mavlink_session(recorded, tmp_path):
    path, _live, key, new, _results = recorded
    telem = export.load_telemetry(path)
    st = telem.status
    assert st["tick"].size >= 1 and set(st["mode"].tolist()) <= {"ATT", "IDLE"} and "ATT" in st["mode"]
    np.testing.assert_array_equal(st["t_s"], (st["tick"] - telem.columns["tick"][0]) / 100.0)
    kinds = [e["type"] for e in telem.events]
    assert kinds[0] == "session" and kinds[-1] == "end" and "device" in kinds and "gain_set" in kinds
    frames = [e["frame"] for e in telem.events if e["type"] in ("rx", "tx")]
    assert any(f.startswith("GIMBAL_MANAGER_SET_ATTITUDE {") for f in frames)
    assert any(f.startswith("PARAM_SET {") for f in frames)
    changed = [e for e in telem.events if e["type"] == "gain" and e["key"] == str(key) and e["K"] == new.K]
    assert changed and 0 < changed[0]["t_s"] <= telem.columns["t_s"][-1] + 0.1
    t_events = [e["t_mono_s"] for e in telem.events]
    assert t_events == sorted(t_events)
    files = export.export_session(path, "csv", tmp_path / "e.csv")
    status_rows = files[2].read_text().splitlines()
    assert status_rows[0] == "t_s,tick,mode,motors,vbat_v,rx_bad,tx_drop" and len(status_rows) == st["tick"].size + 1


def _kdn_tlm(mav, tick: int, values) -> bytes:
    data = [float(v) for v in values] + [0.0] * (58 - len(values))
    return bytes(mav.debug_float_array_encode(tick * codec.TICK_US, codec.TLM_ARRAY_NAME.encode(),
                                              codec.TLM_ARRAY_ID, data).pack(mav))


def test_decode_without_metadata_knows_mavlink_by_its_frames_and_drops_bad_ones(tmp_path):
    mav = codec.new_mavlink(*GIMBAL_IDS)
    rng = np.random.default_rng(5)
    values = rng.normal(0, 1, (20, 21)).astype(np.float32)
    r = rec.SessionRecorder(tmp_path / "s.kdlog", meta={"protocol": "?"})
    for k in range(20):
        frame = _kdn_tlm(mav, 1000 + 2 * k, values[k])
        if k == 7:
            frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])  # bad CRC: dropped, counted
        r.write_frame("rx", frame, 10.0 + 0.02 * k)
    r.close()
    session = rec.open_session(r.path)
    assert rec.session_protocol(session) == "mavlink"
    telem = rec.decode_telemetry(session)
    keep = [k for k in range(20) if k != 7]
    assert telem.columns["tick"].tolist() == [1000 + 2 * k for k in keep]
    assert telem.bad_frames >= 1 and telem.columns["t_s"][-1] == pytest.approx(0.38)
    got = np.column_stack([telem.columns[c] for c in (*rec.T_COLUMNS, *rec.R_COLUMNS)])
    np.testing.assert_array_equal(got, values[keep].astype(float))
    np.testing.assert_allclose(telem.columns["t_rx_s"], [10.0 + 0.02 * k - session.t_s[0] for k in keep])
    # the CSV writer round-trips float32 exactly, tiny and huge values included
    telem.columns["gyro_yaw_rad_s"][:3] = [float(np.float32(1e-7)), float(np.float32(-3.4e38)), np.nan]
    back = export.read_csv(_write(tmp_path / "s.csv", export.csv_text(telem)))
    np.testing.assert_array_equal(back["gyro_yaw_rad_s"].astype(np.float32).astype(float),
                                  telem.columns["gyro_yaw_rad_s"])


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# -- replay -----------------------------------------------------------------------------------
def test_replay_headless_json_summarises_the_mavlink_session(recorded, capsys):
    path, live, *_ = recorded
    code = main(["replay", str(path), "--headless", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    s = json.loads(out)
    telem = export.load_telemetry(path)
    frames = s["frames"]
    assert s["protocol"] == "mavlink" and s["clean_end"] and s["bad_frames"] == 0
    assert frames["rx.KDN_TLM"] == len(telem) > 40
    assert frames["rx.KDN_STS"] == telem.status["tick"].size
    assert frames["rx.HEARTBEAT"] >= 1 and frames["tx.COMMAND_LONG"] >= 1
    assert frames["rx.GIMBAL_DEVICE_ATTITUDE_STATUS"] >= 5 and frames["tx.PARAM_SET"] == 1
    session = rec.open_session(path)
    assert sum(frames.values()) == int(np.isin(session.kind, (rec.KIND_RX, rec.KIND_TX)).sum())
    assert s["gain_changes"] == 1 and s["tests"] == [recorded[4][0].spec.name]
    assert s["duration_s"] == pytest.approx((telem.columns["tick"][-1] - telem.columns["tick"][0]) / 100)


def test_replay_client_feeds_the_window_what_the_live_client_saw(recorded):
    path, live, key, new, _results = recorded
    client = rp.open_replay_client(path, speed=None, paused=True)
    got = ex._Collector()
    raws = []
    client.add_listener(got)
    client.add_listener(lambda e, p: raws.append(p[0]) if e == "raw" else None)
    try:
        info = client.ping()
        assert (info.system_id, info.component_id) == GIMBAL_IDS and info.firmware_id
        assert info.firmware_id == next(e["firmware_id"] for e in rec.open_session(path).events()
                                        if e["type"] == "device")
        assert all(client.capabilities().values()) and client.connected
        client.play()
        assert client.transport.wait_drained(30)
        # the recorded gain at the end of the playback is the changed one
        assert client.get_gain(key) == new
    finally:
        client.close()
    assert not client.connected
    assert len(got.telemetry) == len(got.references) == len(export.load_telemetry(path)) > 40
    first = _first_live_tick(live)
    assert [s for s in got.telemetry if s.tick >= first] == live.telemetry
    assert [r for r in got.references if r.tick >= first] == live.references
    assert raws and set(raws) == {"rx"}  # the replaying client's own heartbeats are not passed on


def test_replay_measures_the_recorded_test_again_exactly(recorded, capsys):
    path, *_, results = recorded
    pairs = rp.analyse_session(path)
    assert len(pairs) == len(results) == 1
    (stored, again), live = pairs[0], results[0]
    assert again.metrics == live.metrics and stored == live.as_json()
    assert 0 < live.metrics["rise_time_s"] < 0.5
    assert main(["replay", str(path), "--headless", "--json", "--analyse"]) == 0
    analysis = json.loads(capsys.readouterr().out)["analysis"]
    assert [t["reproduced"] for t in analysis] == [True]


def test_paced_mavlink_replay_follows_device_time(recorded):
    path, *_ = recorded
    client = rp.open_replay_client(path, speed=10.0, paused=True)
    got = ex._Collector()
    client.add_listener(got)
    try:
        start = client.duration_s - 0.505  # the last half second of device time at 10x: ~50 ms
        client.seek(start)
        t0 = time.monotonic()
        client.play()
        assert client.transport.wait_drained(10)
        elapsed = time.monotonic() - t0
    finally:
        client.close()
    assert 0.03 < elapsed < 2.0
    t_s = export.load_telemetry(path).columns["t_s"]
    assert len(got.telemetry) == int((t_s >= start).sum()) >= 25  # all of that half second, no more


def test_a_session_of_another_protocol_is_refused_in_one_line(tmp_path, capsys):
    r = rec.SessionRecorder(tmp_path / "c.kdlog", meta={"protocol": "canbus"})
    r.close()
    with pytest.raises(ValueError, match="canbus sessions are not supported"):
        rp.open_replay_client(r.path)
    for argv in (["export", str(r.path), "--to", "csv"], ["replay", str(r.path), "--headless"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "canbus sessions are not supported" in err


def test_the_tlog_given_instead_of_the_session_names_it(recorded, capsys):
    path, *_ = recorded
    assert main(["export", str(path.with_suffix(".tlog")), "--to", "csv"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"its session is {path.name}" in err


@pytest.mark.gui
def test_the_window_plays_a_mavlink_session(recorded, qtbot):
    from app.core.session import Session
    from app.qt.main_window import MainWindow

    path, *_ = recorded
    n = len(export.load_telemetry(path))
    session = Session(f"replay:{path}", speed=10.0, paused=True)  # nothing plays before the window listens
    w = MainWindow(session, None, redraw_ms=50)
    qtbot.addWidget(w)
    try:
        session.connect()
        qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
        assert w.replay_panel is not None
        w.replay_panel.play_button.setChecked(True)
        qtbot.waitUntil(lambda: len(session.store.telemetry) == n, timeout=30_000)
        assert session.device_info.system_id == GIMBAL_IDS[0]
        assert session.store.last_t() == export.load_telemetry(path).columns["tick"][-1] * 0.01
    finally:
        w.close()
