"""The simulator-only ``$TRUTH`` sentence: sent with each telemetry sample, switchable, decoded
live (``truth`` events) and from recordings (``protocol.uart.decode``)."""

import math

import numpy as np
import pytest

from app.core.links import open_client
from plant.device import SimulatedGimbal
from plant.firmware import Firmware
from plant.fw_uart import FirmwareUart
from protocol.types import TruthSample
from protocol.uart import messages as m
from protocol.uart.codec import encode_frame
from protocol.uart.decode import TRUTH_COLUMNS, FrameIndex, decode_frames
from protocol.uart.framing import FrameDecoder


def moving_gimbal(**kw):
    dev = SimulatedGimbal(seed=2, **kw)
    dev.uart_write(encode_frame("SP", ("JPOS", "0.3", "-0.2", "0.1")))
    dev.uart_write(encode_frame("SIM", ("BASE", "ROLL", "0.1", "2")))
    dev.advance_ticks(60)
    return dev


def test_truth_follows_each_telemetry_pair_with_the_plant_state():
    dev = moving_gimbal()
    dev.uart_read()
    dev.advance_ticks(1)  # an odd tick: nothing at 50 Hz
    dev.advance_ticks(1)
    frames = FrameDecoder().feed(dev.uart_read())
    assert [f.type for f in frames] == ["T", "R", "TRUTH"]
    assert len({f.fields[0] for f in frames}) == 1  # one tick
    truth = m.decode_reply(frames[2])
    sim = dev.sim
    assert truth.theta_rad == pytest.approx(sim.theta_rad.tolist(), abs=1e-4)
    assert truth.omega_rad_s == pytest.approx(sim.omega_rad_s.tolist(), abs=1e-4)
    assert truth.camera_attitude_rad == pytest.approx(sim.camera_attitude_rad().tolist(), abs=1e-4)
    assert truth.base_attitude_rad == pytest.approx(sim.base_attitude_rad().tolist(), abs=1e-4)
    assert abs(truth.base_attitude_rad[1]) > 0.01  # the base really moves about roll
    measured = m.decode_reply(frames[0])
    assert measured.theta_rad != truth.theta_rad  # the encoders quantise: truth is another signal


def test_sim_truth_switches_it_and_hardware_says_unsupported():
    dev = moving_gimbal()
    dev.uart_write(m.SimTruth(False).encode())
    dev.advance_ticks(1)
    dev.uart_read()
    dev.advance_ticks(20)
    types = [f.type for f in FrameDecoder().feed(dev.uart_read())]
    assert "TRUTH" not in types and types.count("T") == 10
    dev.uart_write(m.SimTruth(True).encode())
    dev.advance_ticks(20)
    frames = FrameDecoder().feed(dev.uart_read())
    assert ("ACK", ("SIM",)) == (frames[0].type, frames[0].fields)
    assert sum(f.type == "TRUTH" for f in frames) == 10
    quiet = moving_gimbal(truth=False)
    assert b"$TRUTH" not in quiet.uart_read()
    (frame,) = FrameDecoder().feed(m.SimTruth(True).encode())
    assert FirmwareUart(Firmware()).handle(frame) == m.encode_nak("SIM", "UNSUPPORTED")


def test_the_uart_client_delivers_truth_samples_on_the_sim_link():
    client = open_client("sim", record=False)
    got = []
    client.add_listener(lambda event, payload: got.append((event, payload)))
    try:
        client.set_setpoint("JPOS", (0.2, 0.0, 0.0))
        client.wait_ticks(100)
        stats = client.stats()
    finally:
        client.close()
    truths = [p for e, p in got if e == "truth"]
    telemetry = [p for e, p in got if e == "telemetry"]
    assert truths and all(isinstance(t, TruthSample) for t in truths)
    assert [t.tick for t in truths] == [t.tick for t in telemetry]
    assert truths[-1].theta_rad[0] == pytest.approx(0.2, abs=0.03)
    assert stats["rx_bad"] == 0


def test_recorded_truth_decodes_by_tick():
    dev = moving_gimbal()
    frames = FrameDecoder().feed(dev.uart_read())
    data = b"".join(f.raw for f in frames)
    lengths = np.array([len(f.raw) for f in frames])
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    dec = decode_frames(FrameIndex(data, offsets, lengths, np.arange(len(frames)) * 0.01))
    assert dec.truth.shape == (dec.tick.size, len(TRUTH_COLUMNS)) == (30, 12)
    assert not np.isnan(dec.truth).any() and dec.bad_frames == 0
    last = m.decode_reply([f for f in frames if f.type == "TRUTH"][-1])
    assert dec.truth[-1, 9:12] == pytest.approx(last.base_attitude_rad, abs=1e-12)
    assert TRUTH_COLUMNS[0] == "true_theta_yaw_rad" and TRUTH_COLUMNS[-1] == "true_base_att_pitch_rad"
    assert math.isfinite(dec.truth[-1, 0])


def test_a_recorded_sim_session_has_the_truth_columns(tmp_path):
    from app.core import recording as rec

    client = open_client("sim", log_dir=tmp_path)
    try:
        client.sim_base("PITCH", 0.1, 2.0)
        client.wait_ticks(200)
        path = client.recorder.path
    finally:
        client.close()
    tel = rec.decode_telemetry(rec.open_session(path))
    base = tel.columns["true_base_att_pitch_rad"]
    assert base.size == tel.columns["t_s"].size > 90
    assert np.nanmax(np.abs(base)) == pytest.approx(0.1, abs=0.01)  # the commanded 0.1 rad base sine
    assert not any(e.get("frame", "").startswith("$TRUTH") for e in tel.events)  # telemetry, not replies
