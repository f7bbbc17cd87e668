"""Replay: the same decoder as live, exact re-measurement of recorded tests, pacing controls."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from app.core import experiments as ex
from app.core import recording as rec
from app.core import replay as rp
from protocol.errors import Unsupported
from protocol.types import GainKey
from tests.support.synthetic import write_synthetic_session


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short recorded run on the lock-step simulator, with what the live client saw."""
    from app.core.links import open_client

    folder = tmp_path_factory.mktemp("sessions")
    client = open_client("sim", seed=3, record=False)
    live = ex._Collector()
    client.add_listener(live)
    recorder = rec.start_recording(client, link="sim", log_dir=folder)
    specs = [ex.TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.5, duration_s=1.5, pre_s=0.5),
             ex.TestSpec("step", axis="yaw", loop="vel", amplitude_rad=-0.6, duration_s=1.0, pre_s=0.5),
             ex.TestSpec("stabilise", axis="pitch", amplitude_rad=0.1, freq_hz=3.0, duration_s=1.0, pre_s=0.5,
                         settle_s=0.5)]
    try:
        results = ex.TestEngine(client, recorder=recorder).run_all(specs)
    finally:
        recorder.close()
        client.close()
    return recorder.path, results, live


def test_replay_reproduces_live_metrics_exactly(recorded):
    path, results, _ = recorded
    pairs = rp.analyse_session(path)
    assert len(pairs) == len(results) == 3
    for (stored, again), live in zip(pairs, results, strict=True):
        assert again.spec.name == live.spec.name
        assert again.metrics == live.metrics  # bit for bit, NaN aside
        assert stored == live.as_json()


def test_vectorised_decode_measures_the_same(recorded):
    path, results, _ = recorded
    session = rec.open_session(path)
    telem = rec.decode_telemetry(session)
    series = ex.Series.from_telemetry(telem, truth=ex.session_truth(session, telem.columns["tick"]))  # + $TRUTH
    again = [r for _live, r in ex.analyse_series_with_marks(series, session.events())]
    for a, live in zip(again, results, strict=True):
        assert a.metrics == live.metrics


def test_replay_client_delivers_what_the_live_client_saw(recorded):
    path, _, live = recorded
    client = rp.open_replay_client(path, speed=None, paused=True)
    got = ex._Collector()
    client.add_listener(got)
    try:
        with pytest.raises(Unsupported):
            client.set_setpoint("JPOS", (0, 0, 0))
        # gains are answered from the recording (read at start), nothing is sent
        gain = client.get_gain(GainKey.parse("VEL.PITCH.P"))
        assert (gain.K, gain.Ti_s) == (0.2, 0.05)  # the factory set (plant/fw_gains.py FACTORY_VEL)
        assert client.ping().firmware_id.startswith("kardan-sim")
        assert all(v for v in client.capabilities().values())
        client.play()
        assert client.transport.wait_drained(30)
    finally:
        client.close()
    # the live client also saw samples from before recording started: compare the overlap
    first = got.telemetry[0].tick
    live_t = [s for s in live.telemetry if s.tick >= first]
    assert [s.tick for s in got.telemetry] == [s.tick for s in live_t]
    assert got.telemetry == live_t
    assert got.references == [r for r in live.references if r.tick >= first]


def test_summary_counts(recorded):
    path, results, _ = recorded
    s = rp.summarise(path)
    assert s["frames"]["rx.T"] == s["frames"]["rx.R"] > 100
    assert s["frames"]["tx.GAIN?"] == 12 and s["frames"]["rx.GAIN"] == 12
    assert s["bad_frames"] == 0 and s["gain_changes"] == 0 and s["clean_end"]
    assert s["tests"] == [r.spec.name for r in results]
    assert s["duration_s"] == pytest.approx(s["frames"]["rx.T"] / 100, abs=0.05)


def test_gain_changes_are_counted(tmp_path):
    r = rec.SessionRecorder(tmp_path / "g.kdlog", meta={"protocol": "uart"})
    r.write_event("gain_set", gains={"VEL.YAW.P": {"K": 1.5, "Ti_s": 0.05, "Td_s": 0.0}})
    r.write_event("gain", key="VEL.YAW.P", K=1.5, Ti_s=0.05, Td_s=0.0)  # read back, unchanged
    r.write_event("gain", key="VEL.YAW.P", K=1.2, Ti_s=0.05, Td_s=0.0)
    r.close()
    assert rp.summarise(r.path)["gain_changes"] == 1


def test_pacing_pause_seek_and_speed(tmp_path):
    path = write_synthetic_session(tmp_path / "p.kdlog", 200)  # 2 s of device time
    client = rp.open_replay_client(path, speed=10.0, paused=True)
    got = ex._Collector()
    events = []
    client.add_listener(got)
    client.add_listener(lambda e, p: events.append(e) if e.startswith("replay_") else None)
    try:
        t0 = time.monotonic()
        client.play()
        assert client.transport.wait_drained(10)
        wall = time.monotonic() - t0
        # 1.99 s of device time at 10x: about 0.2 s, never faster than the pace
        assert 0.18 <= wall < 2.0
        assert len(got.telemetry) == 200 and "replay_end" in events
        client.pause()
        client.seek(1.0)
        assert "replay_seek" in events
        n = len(got.telemetry)
        client.transport.read(4096, 0.05)  # paused: nothing comes (a direct read, no reader race)
        assert len(got.telemetry) == n
        assert client.position_s == pytest.approx(1.0)
        with pytest.raises(ValueError, match="outside"):
            client.set_speed(20)
    finally:
        client.close()


def test_seek_replays_from_there(tmp_path):
    path = write_synthetic_session(tmp_path / "s.kdlog", 300)
    client = rp.open_replay_client(path, speed=None, paused=True)
    got = ex._Collector()
    client.add_listener(got)
    try:
        client.seek(2.0)
        client.play()
        assert client.transport.wait_drained(10)
    finally:
        client.close()
    ticks = [s.tick for s in got.telemetry]
    assert ticks[0] == 200 and ticks[-1] == 299


def test_a_session_without_gains_cannot_answer_gain_reads(tmp_path):
    client = rp.open_replay_client(write_synthetic_session(tmp_path / "n.kdlog", 10), speed=None)
    try:
        with pytest.raises(Unsupported):
            client.get_gain(GainKey.parse("POS.YAW.P"))
        assert client.ping().firmware_id == "replay"
    finally:
        client.close()


def test_ping_answers_the_first_valid_recorded_pong(tmp_path):
    from protocol.uart.codec import encode_frame_unchecked
    from protocol.uart.messages import encode_pong

    r = rec.SessionRecorder(tmp_path / "p.kdlog", meta={"protocol": "uart"})
    good = encode_pong("kardan-fw-2")
    r.write_frame("rx", good.replace(b"kardan-fw-2", b"kardan-fw-X"), 1.0)  # checksum no longer fits
    r.write_frame("rx", encode_frame_unchecked("PONG,one,two"), 1.1)  # valid frame, not a valid PONG
    r.write_frame("rx", good, 1.2)
    r.close()
    client = rp.open_replay_client(r.path, speed=None)
    try:
        info = client.ping()
        assert (info.protocol_version, info.firmware_id) == (1, "kardan-fw-2")
    finally:
        client.close()


def test_an_empty_mavlink_session_opens_with_nothing_to_play(tmp_path):
    # MAVLink sessions replay through the MAVLink client (test_mavlink_sessions.py)
    r = rec.SessionRecorder(tmp_path / "m.kdlog", meta={"protocol": "mavlink"})
    r.close()
    client = rp.open_replay_client(r.path, speed=None)
    try:
        assert client.duration_s == 0.0 and client.transport.wait_drained(5)
        assert client.ping().firmware_id == "replay" and client.last_tick is None
    finally:
        client.close()
    s = rp.summarise(r.path)
    assert s["protocol"] == "mavlink" and s["frames"] == {} and s["clean_end"]


def test_series_quantisation_makes_decoders_agree():
    a = ex.Series([1], [[0.8460000000000001, 0, 0]], [[0] * 3], [[0] * 3], [[0] * 3], [[math.nan] * 3],
                  [[0] * 3])
    assert a.theta[0, 0] == 0.846 and np.isnan(a.theta_ref).all()


def test_measure_span_and_load_run(recorded):
    path, results, _ = recorded
    # load_run: the same numbers as live, with the series to plot
    again = ex.load_run(path)
    assert [r.metrics for r in again] == [r.metrics for r in results]
    assert again[0].series["y"].size > 100
    # measure_span over the first step's span: the step is found from the $R reference
    session = rec.open_session(path)
    series = ex.Series.from_telemetry(rec.decode_telemetry(session))
    k0 = int(series.tick[0])
    live = results[0]
    t_from = (live.ticks[0] - k0) * 0.01
    span = ex.measure_span(series, t_from, t_from + 1.5, kind="step", axis="roll", loop="pos")
    assert span.metrics["amplitude_deg"] == pytest.approx(math.degrees(0.5), abs=0.01)
    assert span.metrics["rise_time_s"] == pytest.approx(live.metrics["rise_time_s"], abs=0.02)
    stab = results[2]
    t0 = (stab.ticks[0] - k0) * 0.01
    s2 = ex.measure_span(series, t0, t0 + 1.0, kind="stabilise", axis="pitch")  # frequency found by FFT
    assert s2.metrics["freq_hz"] == pytest.approx(3.0, abs=0.6)
    s3 = ex.measure_span(series, t0, t0 + 1.0, kind="stabilise", axis="pitch", freq_hz=3.0)
    assert s3.metrics["attenuation_db"] == pytest.approx(stab.metrics["attenuation_db"], abs=1e-9)
    with pytest.raises(ValueError, match="does not change"):  # yaw is held at 0 during the roll step
        ex.measure_span(series, t_from, t_from + 1.5, kind="step", axis="yaw", loop="pos")


@pytest.mark.gui
def test_replay_panel_controls_and_measures(recorded, qtbot):
    from app.qt.replay_panel import ReplayPanel

    path, results, _ = recorded
    client = rp.open_replay_client(path, speed=1.0, paused=True)
    try:
        panel = ReplayPanel(client, poll_ms=50)
        qtbot.addWidget(panel)
        assert ReplayPanel.applies_to(f"replay:{path}") and not ReplayPanel.applies_to("sim")
        panel.speed_combo.setCurrentIndex(panel.speed_combo.findData(10.0))
        assert client.transport.speed == 10.0
        panel.play_button.setChecked(True)
        assert not client.transport.paused
        panel.play_button.setChecked(False)
        assert client.transport.paused
        with qtbot.waitSignal(panel.seeked, timeout=30_000):
            panel.seek(2.0)
        assert client.position_s == pytest.approx(2.0)
        panel.refresh()
        assert "2.00 /" in panel.time_label.text()
        k0 = int(rec.decode_telemetry(client.session).columns["tick"][0])
        panel.from_spin.setValue((results[0].ticks[0] - k0) * 0.01)
        panel.to_spin.setValue(panel.from_spin.value() + 1.5)
        panel.kind_combo.setCurrentIndex(0)
        panel.axis_combo.setCurrentText("roll")
        panel.measure(wait=True)
        qtbot.waitUntil(lambda: panel.last_result is not None, timeout=30_000)
        assert "rise_time_s" in panel.result_label.text()
        assert panel.last_result.metrics["rise_time_s"] == pytest.approx(results[0].metrics["rise_time_s"],
                                                                          abs=0.02)
    finally:
        client.close()


@pytest.mark.gui
def test_runs_panel_lists_runs_and_overlays_a_and_b(tmp_path, qtbot, capsys):
    from app.cli import main
    from app.qt.runs_panel import RunsPanel

    for amp in ("20", "30"):  # the same test twice, e.g. before and after a gain change
        assert main(["test", "step", "--axis", "pitch", "--amplitude", amp, "--duration", "1", "--json",
                     "--no-plot", "--log-dir", str(tmp_path)]) == 0
    capsys.readouterr()
    panel = RunsPanel(log_dir=tmp_path)
    qtbot.addWidget(panel)
    assert len(panel.runs) == 2 and panel.list.count() == 2
    assert panel.table.rowCount() == 1 and panel.table.item(0, 1).text() == "PASS"
    panel.set_ab("A", 0)
    panel.set_ab("B", 1)
    assert panel.test_combo.count() == 2  # +20 deg and +30 deg steps have different names
    panel.test_combo.setCurrentIndex(0)
    items = panel.plot.getPlotItem().listDataItems()
    assert len(items) >= 2  # at least run A's (or B's) response and setpoint
    rows = {panel.compare.item(i, 0).text() for i in range(panel.compare.rowCount())}
    assert "rise_time_s" in rows


def test_export_reimport_equals_what_the_live_client_saw(recorded, tmp_path):
    from app.core import export

    path, _, live = recorded
    (csv, *_sidecars) = export.export_session(path, "csv", tmp_path / "live.csv")
    cols = export.read_csv(csv)
    by_tick = {s.tick: s for s in live.telemetry}
    ticks = cols["tick"].astype(np.int64)
    assert len(ticks) > 300 and all(int(k) in by_tick for k in ticks)
    for name, attr, j in (("theta_roll_rad", "theta_rad", 1), ("omega_yaw_rad_s", "omega_rad_s", 0),
                          ("att_pitch_rad", "attitude_rad", 2), ("motor_roll_permille", "motor_permille", 1)):
        want = np.array([getattr(by_tick[int(k)], attr)[j] for k in ticks])
        np.testing.assert_array_equal(cols[name], np.round(want * 1e4) / 1e4 if "permille" not in name else want)
