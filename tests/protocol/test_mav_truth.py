"""The simulated gimbal's truth over MAVLink (DEBUG_FLOAT_ARRAY ``KDN_TRU``): sent after each
KDN_TLM, delivered by the client as :class:`protocol.types.TruthSample` (``truth`` event), decoded
from recorded frames beside the telemetry."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.mavlink import codec
from protocol.mavlink.decode import decode_frames
from protocol.types import TruthSample


def _arrays(msgs, array_id):
    return [m for m in msgs if m.get_type() == "DEBUG_FLOAT_ARRAY" and m.array_id == array_id]


def test_truth_follows_each_telemetry_array(lockstep):
    seen = {}

    def record(device) -> None:  # the simulator's state as each tick ends (after the server's hook too)
        camera, base = device.sim.true_attitudes_rad()
        seen[device.firmware.tick_count] = [*device.sim.theta_rad.tolist(), *device.sim.omega_rad_s.tolist(),
                                            *camera, *base]

    lockstep.device.add_tick_hook(record)
    lockstep.device.firmware.set_setpoint("ATT", (0.2, 0.0, -0.3))  # moving: the truth changes
    msgs = lockstep.run(100)
    tlm, truth = _arrays(msgs, codec.TLM_ARRAY_ID), _arrays(msgs, codec.TRUTH_ARRAY_ID)
    assert len(truth) == len(tlm) == 50
    assert [m.time_usec for m in truth] == [m.time_usec for m in tlm]
    assert all(codec.TRUTH_ARRAY_NAME in str(m.name) for m in truth)
    for m in truth:
        want = seen[m.time_usec // codec.TICK_US]
        assert list(m.data[:12]) == pytest.approx([codec.f32(v) for v in want], rel=1e-6, abs=1e-7)
    assert max(abs(m.data[11]) for m in truth) < 1.0 and any(m.data[2] != truth[0].data[2] for m in truth)
    lockstep.device.truth_enabled = False  # the device's switch ($SIM,TRUTH,0 / kardan sim --no-truth)
    msgs = lockstep.run(100)
    assert _arrays(msgs, codec.TLM_ARRAY_ID) and not _arrays(msgs, codec.TRUTH_ARRAY_ID)


def test_decoded_session_has_truth_beside_telemetry(lockstep):
    lockstep.run(10)
    lockstep.transport.sent.clear()
    lockstep.device.advance_ticks(40)
    records = [(i * 0.01, "rx", frame) for i, frame in enumerate(lockstep.transport.sent)]
    lockstep.device.truth_enabled = False
    lockstep.transport.sent.clear()
    lockstep.device.advance_ticks(20)
    records += [(1.0 + i * 0.01, "rx", frame) for i, frame in enumerate(lockstep.transport.sent)]
    out = decode_frames(records)
    assert out.values.shape == (30, 21) and out.truth.shape == (30, 12)
    assert np.isfinite(out.truth[:20]).all() and np.isnan(out.truth[20:]).all()
    assert sum("KDN_TRU" in text for _t, _d, text in out.messages) == 20  # listed like any other frame
    # truth and estimate agree roughly (the estimator tracks the plant): joint angles within 0.05 rad
    assert np.abs(out.truth[:20, 0:3] - out.values[:20, 0:3]).max() < 0.05


def test_client_delivers_truth_samples(live_gimbal):
    from protocol.mavlink.client import open_mavlink_client

    port, _device, _server = live_gimbal
    truths, ticks = [], set()

    def listen(event, payload) -> None:
        if event == "telemetry":
            ticks.add(payload.tick)
        elif event == "truth" and ticks:
            # from the first telemetry heard on: the listener joins a running stream, and the
            # tick whose KDN_TLM came just before it joined would otherwise bring its truth alone
            truths.append(payload)

    client = open_mavlink_client(f"udpout:127.0.0.1:{port}", take_control=False)
    try:
        client.add_listener(listen)
        client.wait_ticks(30)
    finally:
        client.close()
    assert truths and all(isinstance(t, TruthSample) for t in truths)
    assert {t.tick for t in truths} <= ticks | {max(ticks) + 2}  # each truth is a telemetry tick's
