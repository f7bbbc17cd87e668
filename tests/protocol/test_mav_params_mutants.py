"""The MAVLink client's gain parameters against the simulated gimbal in lock step.

Expected values written here: the 36 REAL32 parameters ``<LOOP>_<AXS>_<D>_<TERM>``
(docs/mavlink.md; PARAM_VALUE type 9 = MAV_PARAM_TYPE_REAL32), ranges of uart-v1.md
("Rules": K 0..1000, Ti 0..100 s, Td 0..10 s), the factory gains of the simulated
firmware (docs/firmware.md: POS K 40; VEL yaw K 1, roll K 0.8 / 0.4, pitch K 0.2, Ti 0.05 s),
spec 2.3: PARAM_SET is answered with the value now held (also on failure), PARAM_REQUEST_READ
by name has ``param_index = -1``.
"""

from __future__ import annotations

import math

import pytest

from protocol.errors import CommandRejected, ReplyTimeout
from protocol.types import Gain, GainKey

NAMES = [f"{loop}_{axis}_{d}_{term}" for loop in ("POS", "VEL") for axis in ("YAW", "ROL", "PIT")
         for d in ("P", "N") for term in ("K", "TI", "TD")]
FACTORY = {"POS_YAW_P_K": 40.0, "POS_PIT_N_K": 40.0, "VEL_YAW_P_K": 1.0, "VEL_ROL_P_K": 0.8, "VEL_ROL_N_K": 0.4,
           "VEL_PIT_P_K": 0.2, "VEL_PIT_N_K": 0.2, "VEL_PIT_P_TI": 0.05, "VEL_YAW_N_TI": 0.05, "POS_ROL_P_TI": 0.0,
           "VEL_ROL_N_TD": 0.0}


def _reads(h):
    return h.sent_of("PARAM_REQUEST_READ")


def _sets(h):
    return h.sent_of("PARAM_SET")


def _name(msg):
    raw = msg.param_id
    raw = raw.decode() if isinstance(raw, bytes) else raw
    return raw.split("\x00")[0]


def test_get_param_reads_by_name(hc):
    hc.clear_sent()
    for name, value in FACTORY.items():
        assert hc.client.get_param(name) == value
    reads = _reads(hc)
    assert [_name(m) for m in reads] == list(FACTORY)
    assert all(m.param_index == -1 and (m.target_system, m.target_component) == (1, 154) for m in reads)


def test_get_param_retries_then_times_out(hc):
    hc.mute_client = True
    hc.clear_sent()
    t0 = hc.now()
    with pytest.raises(ReplyTimeout, match=r"^no PARAM_VALUE for VEL_PIT_P_K$"):
        hc.client.get_param("VEL_PIT_P_K")
    assert [_name(m) for m in _reads(hc)] == ["VEL_PIT_P_K"] * 4
    assert hc.now() - t0 == pytest.approx(2.0, abs=0.05)


def test_get_param_timeout_can_be_chosen(hc):
    hc.mute_client = True
    t0 = hc.now()
    with pytest.raises(ReplyTimeout):
        hc.client.get_param("VEL_PIT_P_K", timeout_s=0.1)
    assert hc.now() - t0 == pytest.approx(0.4, abs=0.03)


def test_get_param_wants_a_fresh_value(hc):
    hc.client.get_param("VEL_PIT_P_K")
    hc.clear_sent()
    hc.mute_client = True  # the old value is known, but no new PARAM_VALUE comes
    with pytest.raises(ReplyTimeout):
        hc.client.get_param("VEL_PIT_P_K", timeout_s=0.05)


def test_set_param_returns_what_the_device_holds(hc):
    hc.clear_sent()
    held = hc.client.set_param("VEL_PIT_P_K", 1.23456789)
    # REAL32 on the wire: 7 significant digits of the float32 (docs/mavlink.md)
    assert held == 1.234568
    assert hc.device.firmware.get_gain(GainKey("VEL", "PITCH", "P")).K == 1.234568
    sets = _sets(hc)
    assert len(sets) == 1
    m = sets[0]
    assert (_name(m), m.param_type, m.target_system, m.target_component) == ("VEL_PIT_P_K", 9, 1, 154)
    assert m.param_value == pytest.approx(1.234568, rel=1e-7)
    assert hc.client.set_param("VEL_PIT_P_TI", 0.08) == 0.08
    assert hc.client.get_param("VEL_PIT_P_TI") == 0.08


def test_set_param_out_of_range_is_refused_with_the_held_value(hc):
    with pytest.raises(CommandRejected) as exc:
        hc.client.set_param("VEL_PIT_P_K", 2000.0)
    assert exc.value.code == "RANGE"
    assert str(exc.value).startswith("PARAM_SET VEL_PIT_P_K")
    assert "2000.0 refused, still 0.2" in str(exc.value)
    assert "(" not in str(exc.value).split("still 0.2", 1)[1]
    assert hc.device.firmware.get_gain(GainKey("VEL", "PITCH", "P")).K == 0.2
    for name, bad in (("VEL_PIT_P_TI", 100.5), ("VEL_PIT_P_TD", 10.5), ("VEL_PIT_P_K", -0.1)):
        with pytest.raises(CommandRejected):
            hc.client.set_param(name, bad)
    assert hc.client.set_param("VEL_PIT_P_TD", 10.0) == 10.0
    assert hc.client.set_param("VEL_PIT_P_TI", 100.0) == 100.0
    assert hc.client.set_param("POS_PIT_P_K", 1000.0) == 1000.0


def test_set_param_nan_is_refused(hc):
    with pytest.raises(CommandRejected) as exc:
        hc.client.set_param("VEL_PIT_P_K", float("nan"))
    assert exc.value.code == "RANGE"


def test_set_param_nan_held_when_nan_was_asked_is_accepted(hc):
    enc = hc.encoder()

    def respond(msg):
        if msg.get_type() == "PARAM_SET":
            return [enc.param_value_encode(_name(msg).encode(), float("nan"), 9, 36, 0)]
        return None

    hc.responder = respond
    assert math.isnan(hc.client.set_param("VEL_PIT_P_K", float("nan")))
    with pytest.raises(CommandRejected):
        hc.client.set_param("VEL_PIT_P_K", 1.0)


def test_set_param_without_control_is_denied_with_the_reason(hc):
    hc.server.manager.primary = (7, 8)
    with pytest.raises(CommandRejected) as exc:
        hc.client.set_param("VEL_PIT_P_K", 0.5)
    assert exc.value.code == "DENIED"
    assert str(exc.value).endswith("(0.5 refused, still 0.2 (VEL_PIT_P_K no control))")


def test_set_param_retries_then_times_out(hc):
    hc.mute_client = True
    hc.clear_sent()
    with pytest.raises(ReplyTimeout, match=r"^no PARAM_VALUE for VEL_PIT_P_K after PARAM_SET$"):
        hc.client.set_param("VEL_PIT_P_K", 0.5)
    assert len(_sets(hc)) == 4
    hc.mute_client = False
    t0 = hc.now()
    hc.mute_client = True
    with pytest.raises(ReplyTimeout):
        hc.client.set_param("VEL_PIT_P_K", 0.5, timeout_s=0.1)
    assert hc.now() - t0 == pytest.approx(0.4, abs=0.03)


def test_get_and_set_gain(hc):
    key = GainKey("VEL", "ROLL", "N")
    hc.clear_sent()
    assert hc.client.get_gain(key) == Gain(0.4, 0.05, 0.0)
    assert [_name(m) for m in _reads(hc)] == ["VEL_ROL_N_K", "VEL_ROL_N_TI", "VEL_ROL_N_TD"]
    hc.clear_sent()
    hc.client.set_gain(key, Gain(0.4, 0.07, 0.002))  # K unchanged: not sent
    assert [_name(m) for m in _sets(hc)] == ["VEL_ROL_N_TI", "VEL_ROL_N_TD"]
    assert hc.device.firmware.get_gain(key) == Gain(0.4, 0.07, 0.002)
    hc.clear_sent()
    hc.client.set_gain(key, Gain(0.45, 0.07, 0.002))
    assert [_name(m) for m in _sets(hc)] == ["VEL_ROL_N_K"]
    assert hc.device.firmware.get_gain(key) == Gain(0.45, 0.07, 0.002)


def test_gain_event_once_all_three_terms_are_known(hc):
    key = GainKey("POS", "YAW", "N")
    hc.client.get_param("POS_YAW_N_K")
    hc.client.get_param("POS_YAW_N_TI")
    assert not [g for g in hc.events_of("gain") if g[0] == key]
    hc.client.get_param("POS_YAW_N_TD")
    assert [g for g in hc.events_of("gain") if g[0] == key] == [(key, Gain(40.0, 0.0, 0.0))]


def test_request_all_params_and_gains(hc):
    hc.clear_sent()
    t0 = hc.now()
    values = hc.client.request_all_params()
    assert list(values) == NAMES
    for name, value in FACTORY.items():
        assert values[name] == value
    assert len(hc.sent_of("PARAM_REQUEST_LIST")) == 1
    assert _reads(hc) == []
    assert hc.now() - t0 < 1.0  # paced by the gimbal, not the 3 s timeout
    gains = hc.client.get_all_gains()
    assert len(gains) == 12
    assert gains[GainKey("VEL", "ROLL", "P")] == Gain(0.8, 0.05, 0.0)
    assert gains[GainKey("POS", "PITCH", "N")] == Gain(40.0, 0.0, 0.0)
    assert gains[GainKey("VEL", "YAW", "N")] == Gain(1.0, 0.05, 0.0)


def test_request_all_params_rereads_the_missing_ones(hc):
    enc = hc.encoder()
    missing = {"VEL_ROL_P_TI", "POS_YAW_N_TD"}

    def respond(msg):
        if msg.get_type() == "PARAM_REQUEST_LIST":
            return [enc.param_value_encode(n.encode(), 0.5, 9, 36, i) for i, n in enumerate(NAMES)
                    if n not in missing]
        return None

    hc.responder = respond
    hc.clear_sent()
    t0 = hc.now()
    values = hc.client.request_all_params(timeout_s=1.0)
    assert hc.now() - t0 >= 1.0
    assert sorted(_name(m) for m in _reads(hc)) == sorted(missing)
    assert values["VEL_ROL_P_TI"] == 0.05 and values["POS_YAW_N_TD"] == 0.0
    assert values["VEL_PIT_P_K"] == 0.5


def test_storage_round_trip(hc):
    hc.client.set_param("VEL_PIT_P_K", 0.3)
    hc.client.save_gains()
    hc.client.set_param("VEL_PIT_P_K", 0.6)
    hc.client.load_gains()
    assert hc.client.get_param("VEL_PIT_P_K") == 0.3
    hc.client.default_gains()
    assert hc.client.get_param("VEL_PIT_P_K") == 0.2
