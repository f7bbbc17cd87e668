"""TelemetryStore / RingBuffer / min-max decimation / CSV export."""

import csv

import numpy as np
import pytest

from app.core.telemetry_store import (
    REFERENCE_CHANNELS,
    TELEMETRY_CHANNELS,
    TRUTH_CHANNELS,
    TRUTH_FRESH_S,
    RingBuffer,
    TelemetryStore,
    minmax_decimate,
    write_csv,
)
from protocol.types import ReferenceSample, TelemetrySample, TruthSample


def test_ring_keeps_the_newest_rows_in_order_after_wrapping():
    ring = RingBuffer(2, capacity=5)
    for i in range(12):
        ring.append(float(i), (i, -i))
    t, v = ring.window()
    assert t.tolist() == [7, 8, 9, 10, 11]
    assert v[1].tolist() == [-7, -8, -9, -10, -11]
    t, v = ring.window(8.5, 10.0)
    assert t.tolist() == [9, 10] and v[0].tolist() == [9, 10]


def test_ring_window_is_a_copy():
    ring = RingBuffer(1, capacity=4)
    for i in range(3):
        ring.append(float(i), (i,))
    t, v = ring.window()
    v[0, 0] = 99
    assert ring.window()[1][0, 0] == 0


def test_ring_extend_equals_appends_and_keeps_capacity():
    a, b = RingBuffer(2, 7), RingBuffer(2, 7)
    t = np.arange(20.0)
    vals = np.vstack((t, 2 * t))
    for i in range(20):
        a.append(t[i], vals[:, i])
    b.extend(t[:3], vals[:, :3])
    b.extend(t[3:], vals[:, 3:])
    assert np.array_equal(a.window()[0], b.window()[0])
    assert np.array_equal(a.window()[1], b.window()[1])
    assert len(b) == 7


def test_time_going_backwards_starts_afresh():
    ring = RingBuffer(1, 10)
    for i in range(5):
        ring.append(float(i), (i,))
    ring.append(0.5, (42,))  # device restarted
    t, v = ring.window()
    assert t.tolist() == [0.5] and v[0].tolist() == [42]


def test_store_listener_maps_fields_to_named_columns():
    store = TelemetryStore(capacity=100)
    store.on_client_event("telemetry", TelemetrySample(
        7, (1, 2, 3), (4, 5, 6), (7, 8, 9), (10, 11, 12), (13, 14, 15)))
    store.on_client_event("reference", ReferenceSample(7, (0.1, 0.2, 0.3), (0.4, 0.5, 0.6)))
    store.on_client_event("status", object())  # ignored
    snap = store.snapshot()
    assert store.last_t() == pytest.approx(0.07)
    assert snap.channel("gyro_rad_s.ROLL")[1].tolist() == [8]
    assert snap.channel("motor_permille.PITCH")[1].tolist() == [15]
    assert snap.channel("omega_ref_rad_s.YAW")[1].tolist() == [0.4]
    assert len(TELEMETRY_CHANNELS) == 15 and len(REFERENCE_CHANNELS) == 6


def test_minmax_decimation_keeps_every_peak_of_every_row():
    rng = np.random.default_rng(1)
    n = 100_003
    t = np.arange(n) * 0.01
    v = rng.normal(size=(4, n))
    v[2, 12_345] = 50.0
    v[3, 99_999] = -40.0
    td, vd = minmax_decimate(t, v, 500)
    assert vd.shape[0] == 4 and vd.shape[1] <= 2 * 500 + 2
    assert np.allclose(vd.max(axis=1), v.max(axis=1))
    assert np.allclose(vd.min(axis=1), v.min(axis=1))
    assert td[0] == t[0] and td[-1] == t[-1]
    assert np.all(np.diff(td) >= 0)


def test_minmax_decimation_leaves_short_data_alone():
    t = np.arange(10.0)
    v = np.vstack((t, t))
    td, vd = minmax_decimate(t, v, 100)
    assert td is t and vd is v


def test_csv_has_units_and_reference_matched_by_tick(tmp_path):
    store = TelemetryStore(capacity=100)
    for tick in range(1, 4):
        store.append_telemetry(TelemetrySample(tick, (0.1 * tick, 0, 0), (0, 0, 0), (0, 0, 0),
                                               (0, 0, 0), (tick, 0, 0)))
    store.append_reference(ReferenceSample(2, (0.5, 0, 0), (0, 0, 0)))
    path = tmp_path / "w.csv"
    assert write_csv(path, store.snapshot()) == 3
    rows = list(csv.reader(path.open()))
    header = rows[0]
    assert header[0] == "t_s" and "theta_yaw_rad" in header and "motor_pitch_permille" in header
    assert "theta_ref_yaw_rad" in header and "omega_ref_pitch_rad_s" in header
    ref_col = header.index("theta_ref_yaw_rad")
    assert [r[ref_col] for r in rows[1:]] == ["", "0.5", ""]
    assert float(rows[3][header.index("theta_yaw_rad")]) == pytest.approx(0.3)


@pytest.mark.parametrize("fill", ["append", "extend"])
@pytest.mark.parametrize("n_rows", [50, 5_000, 123_457])
def test_block_decimation_matches_raw_peaks_after_wrapping(fill, n_rows):
    rng = np.random.default_rng(n_rows)
    ring = RingBuffer(3, capacity=40_000)
    t = np.arange(n_rows) * 0.01
    v = rng.normal(size=(3, n_rows))
    v[1, n_rows // 2] = 9.0   # a spike inside the window
    v[2, -1] = -9.0           # the newest sample
    if fill == "append":
        for i in range(n_rows):
            ring.append(t[i], v[:, i])
    else:
        for a in range(0, n_rows, 7_777):
            ring.extend(t[a:a + 7_777], v[:, a:a + 7_777])
    t_lo = t[-1] - 300.0
    td, vd = ring.decimated(t_lo, t[-1], 200)
    tw, vw = ring.window(t_lo, t[-1])
    assert vd.shape[1] <= 2 * 200 + 4
    assert np.allclose(vd.max(axis=1), vw.max(axis=1)) and np.allclose(vd.min(axis=1), vw.min(axis=1))
    assert td[0] == pytest.approx(tw[0]) and td[-1] == pytest.approx(tw[-1])
    assert np.all(np.diff(td) >= -1e-12)
    assert vd[2].min() == -9.0


def test_block_decimation_of_a_sub_window_ignores_rows_outside_it():
    ring = RingBuffer(1, capacity=100_000)
    t = np.arange(100_000) * 0.01
    v = np.zeros((1, 100_000))
    v[0, 10] = 100.0     # before the window
    v[0, 99_990] = -100.0  # after it
    ring.extend(t, v)
    td, vd = ring.decimated(10.0, 900.0, 100)
    assert vd.max() == 0.0 and vd.min() == 0.0
    assert td[0] >= 10.0 - 1e-9 and td[-1] <= 900.0 + 1e-9


@pytest.mark.parametrize("n", [1_000, 1_999, 50_001, 200_000])
def test_no_output_segment_spans_more_than_a_few_bins(n):
    # a leftover collapsed into one long min/max pair draws a false straight ramp
    ring = RingBuffer(1, capacity=n)
    t = np.arange(n) * 0.01
    ring.extend(t, np.sin(t)[None, :])
    td, _ = ring.decimated(None, None, 400)
    assert np.diff(td).max() <= 2.5 * (t[-1] - t[0]) / 400


# -- the simulator's truth stream ---------------------------------------------------------------

def _telemetry(tick, theta=(0.0, 0.0, 0.0)):
    return TelemetrySample(tick, theta, (0, 0, 0), (0, 0, 0), theta, (0, 0, 0))


def _truth(tick, k=1.0):
    return TruthSample(tick, (0.1 * k, 0.2 * k, 0.3 * k), (1.0 * k, 2.0 * k, 3.0 * k),
                       (0.4 * k, 0.5 * k, 0.6 * k), (0.01 * k, 0.02 * k, 0.03 * k))


def test_truth_samples_are_kept_by_name_beside_the_telemetry():
    store = TelemetryStore(capacity=100)
    assert len(TRUTH_CHANNELS) == 12
    for tick in (7, 8):
        store.on_client_event("telemetry", _telemetry(tick))
        store.on_client_event("truth", _truth(tick, k=tick))
    snap = store.snapshot()
    assert snap.t_truth_s.tolist() == pytest.approx([0.07, 0.08])
    assert snap.channel("true_theta_rad.ROLL")[1].tolist() == pytest.approx([1.4, 1.6])
    assert snap.channel("true_omega_rad_s.PITCH")[1].tolist() == pytest.approx([21.0, 24.0])
    assert snap.channel("true_attitude_rad.YAW")[1].tolist() == pytest.approx([2.8, 3.2])   # the camera's
    assert snap.channel("true_base_attitude_rad.PITCH")[1].tolist() == pytest.approx([0.21, 0.24])
    assert snap.channel("attitude_rad.YAW")[1].tolist() == [0.0, 0.0]  # the estimate stays the estimate
    assert store.has_truth()
    t, v = store.decimated_truth(0.0, 1.0, 100)
    assert t.tolist() == pytest.approx([0.07, 0.08])
    assert v[TRUTH_CHANNELS.index("true_omega_rad_s.YAW")].tolist() == [7, 8]
    store.clear()
    assert len(store.truth) == 0 and not store.has_truth()


def test_no_truth_without_truth_samples_and_stale_truth_does_not_count():
    store = TelemetryStore(capacity=1000)
    for tick in range(1, 50):  # a real device: telemetry only
        store.on_client_event("telemetry", _telemetry(tick))
    snap = store.snapshot()
    assert snap.truth.shape == (12, 0) and snap.t_truth_s.size == 0 and not store.has_truth()
    store.on_client_event("truth", _truth(49))
    assert store.has_truth()
    # the link stops sending truth ($SIM,TRUTH,0, or a hardware link after sim): it goes stale
    stale_tick = 49 + round(TRUTH_FRESH_S * 100) + 1
    for tick in range(50, stale_tick + 1):
        store.on_client_event("telemetry", _telemetry(tick))
    assert not store.has_truth()


def test_snapshot_between_cuts_every_stream():
    store = TelemetryStore(capacity=100)
    for tick in range(1, 11):
        store.append_telemetry(_telemetry(tick))
        store.append_reference(ReferenceSample(tick, (0, 0, 0), (0, 0, 0)))
        store.append_truth(_truth(tick))
    part = store.snapshot().between(0.03, 0.06)
    assert part.t_s.tolist() == part.t_ref_s.tolist() == part.t_truth_s.tolist() == pytest.approx([0.03, 0.04, 0.05])
    assert part.truth.shape == (12, 3)


def test_csv_gets_truth_columns_only_when_there_is_truth(tmp_path):
    store = TelemetryStore(capacity=100)
    for tick in range(1, 4):
        store.append_telemetry(_telemetry(tick))
    store.append_truth(_truth(3))
    write_csv(tmp_path / "t.csv", store.snapshot())
    rows = list(csv.reader((tmp_path / "t.csv").open()))
    col = rows[0].index("true_attitude_pitch_rad")
    assert "true_base_attitude_yaw_rad" in rows[0] and "true_omega_roll_rad_s" in rows[0]
    assert [r[col] for r in rows[1:]] == ["", "", "0.6"]
    store.truth.clear()
    write_csv(tmp_path / "n.csv", store.snapshot())
    header = next(csv.reader((tmp_path / "n.csv").open()))
    assert not [h for h in header if h.startswith("true_")]


def _sim_session(truth: bool):
    """A Session on the lock-step simulator and the truth samples its client delivered."""
    from app.core.links import open_client
    from app.core.session import Session

    received = []

    def opener():
        client = open_client("sim", seed=4, record=False)
        if not truth:
            client.sim_truth(False)  # what `kardan sim --no-truth` and a real device do
        client.add_listener(lambda event, payload: received.append(payload) if event == "truth" else None)
        return client

    session = Session("sim", opener=opener, telemetry_hz=100)
    session.connect()
    assert session.wait_idle(30.0)
    session.set_mode("JPOS")
    session.set_setpoint("JPOS", (0.0, 0.0, 0.4))  # a pitch step: the true attitude moves
    session.call("run", lambda c: c.wait_ticks(150))
    assert session.wait_idle(30.0)
    return session, received


def test_session_on_sim_stores_exactly_the_truth_it_received():
    session, received = _sim_session(truth=True)
    try:
        snap = session.store.snapshot()
        assert len(received) > 100 and session.store.has_truth()
        assert snap.t_truth_s.tolist() == pytest.approx([s.tick * 0.01 for s in received])
        want = np.array([[*s.theta_rad, *s.omega_rad_s, *s.camera_attitude_rad, *s.base_attitude_rad]
                         for s in received]).T
        assert np.array_equal(snap.truth, want)
        pitch = snap.channel("true_attitude_rad.PITCH")[1]
        assert pitch.max() - pitch.min() > 0.3  # it followed the step
        # the truth is the plant's, not a copy of the estimate
        t_est, est = snap.channel("attitude_rad.PITCH")
        common = np.isin(t_est, snap.t_truth_s)
        assert common.sum() > 100 and not np.array_equal(est[common], pitch[np.isin(snap.t_truth_s, t_est)])
    finally:
        session.close()


def test_session_on_a_link_without_truth_has_none():
    session, received = _sim_session(truth=False)
    try:
        assert received == [] and len(session.store.telemetry) > 100
        assert len(session.store.truth) == 0 and not session.store.has_truth()
    finally:
        session.close()


def test_replay_of_a_sim_recording_brings_its_truth_back(tmp_path):
    from app.core import recording as rec
    from app.core import replay as rp
    from app.core.links import open_client

    client = open_client("sim", seed=5, record=False)
    recorder = rec.start_recording(client, link="sim", log_dir=tmp_path)
    try:
        client.set_telemetry_rate(100)
        client.set_mode("JPOS")
        client.set_setpoint("JPOS", (0.0, 0.0, 0.3))
        client.wait_ticks(150)
    finally:
        recorder.close()
        client.close()
    recorded = rec.decode_telemetry(rec.open_session(recorder.path)).columns
    store = TelemetryStore(capacity=1000)
    replay = rp.open_replay_client(recorder.path, speed=None, paused=True)
    replay.add_listener(store.on_client_event)
    try:
        replay.play()
        assert replay.transport.wait_drained(30)
    finally:
        replay.close()
    snap = store.snapshot()
    assert store.has_truth() and snap.t_truth_s.size == recorded["tick"].size > 100
    assert snap.t_truth_s * 100 == pytest.approx(recorded["tick"])  # recorded from tick 0
    # the live decoder multiplies by the LSB, the batch one divides: the same values to 1 ulp
    for channel, column in (("true_attitude_rad.PITCH", "true_att_pitch_rad"),
                            ("true_omega_rad_s.YAW", "true_omega_yaw_rad_s"),
                            ("true_base_attitude_rad.ROLL", "true_base_att_roll_rad")):
        assert snap.channel(channel)[1] == pytest.approx(recorded[column], rel=1e-12, abs=1e-15)
    assert np.ptp(snap.channel("true_attitude_rad.PITCH")[1]) > 0.2
