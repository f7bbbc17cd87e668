"""The MAVLink client's receiving side in lock step: heartbeats and link loss, discovery
rules, telemetry / truth / status arrays, device time, bounded buffers, signing.

Expected values written here: a GCS HEARTBEAT is type 6 (MAV_TYPE_GCS), autopilot 8
(MAV_AUTOPILOT_INVALID), base_mode 0, custom_mode 0, system_status 4 (MAV_STATE_ACTIVE),
once a second; link loss after 3 s without the gimbal's heartbeat (the client's default);
the Kardan arrays of docs/mavlink.md: KDN_TLM (id 1) = theta, omega, gyro, alpha, motor,
theta_ref, omega_ref (3 each), KDN_STS (id 2) = mode index, motors on, vbat, rx_bad,
tx_drop, KDN_TRU (id 3) = theta, omega, camera attitude, base attitude; ``time_usec`` =
tick x 10000; modes IDLE, JPOS, JVEL, ATT, RATE, DUTY (uart-v1.md).
"""

from __future__ import annotations

import logging

import pytest

from protocol.errors import LinkLost, ReplyTimeout
from protocol.mavlink import codec
from protocol.types import ReferenceSample, StatusSample, TelemetrySample, TruthSample
from tests.support.mav_harness import GIMBAL, MavHarness

KEY = bytes(range(32))


def _array(h, name, array_id, data, tick, src=GIMBAL):
    enc = h.encoder(src)
    return enc.debug_float_array_encode(tick * 10000, name.encode(), array_id, list(data) + [0.0] * (58 - len(data)))


# -- heartbeats ---------------------------------------------------------------------------------
def test_client_heartbeat_once_a_second(h):
    h.run(300)
    hb = h.sent_of("HEARTBEAT")
    assert len(hb) == 3
    m = hb[0]
    assert (m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status) == (6, 8, 0, 0, 4)
    assert all((x.get_srcSystem(), x.get_srcComponent()) == (245, 190) for x in hb)
    h.run(100)
    assert len(h.sent_of("HEARTBEAT")) == 4


def test_heartbeat_loss_fires_link_lost_once_then_again_after_recovery(hc):
    assert hc.client.connected
    hc.mute_gimbal = True
    last = hc.client._last_heartbeat_mono
    hc.run_until(lambda: hc.events_of("link_lost"), 500)
    assert hc.now() - last == pytest.approx(3.0, abs=0.015)
    assert hc.events_of("link_lost") == ["no heartbeat from the gimbal for 3 s"]
    assert not hc.client.connected
    hc.run(200)
    assert len(hc.events_of("link_lost")) == 1
    hc.mute_gimbal = False
    hc.run_until(lambda: hc.client.connected, 200)
    hc.mute_gimbal = True
    hc.run(400)
    assert len(hc.events_of("link_lost")) == 2


def test_heartbeat_timeout_can_be_chosen():
    h = MavHarness(heartbeat_timeout_s=1.5)
    try:
        h.client.discover()
        h.mute_gimbal = True
        last = h.client._last_heartbeat_mono
        h.run_until(lambda: h.events_of("link_lost"), 300)
        assert h.now() - last == pytest.approx(1.5, abs=0.015)
        assert h.events_of("link_lost") == ["no heartbeat from the gimbal for 1.5 s"]
    finally:
        h.close()


def test_no_link_lost_before_any_heartbeat(h):
    h.mute_gimbal = True
    h.run(500)
    assert h.events_of("link_lost") == []
    assert not h.client.connected


def test_connected_goes_false_on_close(hc):
    assert hc.client.connected
    hc.client.close()
    assert not hc.client.connected


def test_transport_failure_is_link_lost_and_ends_the_reader(hc):
    hc.fail_reads = True
    assert hc.client._read_step(0.0) is False
    assert hc.events_of("link_lost") == ["MAVLink link failed: pipe read failed"]
    hc.client._read_loop()  # returns at once: the link failed
    assert len(hc.events_of("link_lost")) == 1


def test_transport_failure_after_close_is_quiet(hc):
    hc.client._closed = True
    hc.fail_reads = True
    assert hc.client._read_step(0.0) is False
    assert hc.events_of("link_lost") == []
    hc.client._closed = False


def test_heartbeat_send_failure_is_link_lost(hc):
    hc.fail_writes = True
    hc.client._next_heartbeat = 0.0
    assert hc.client._read_step(0.0) is False
    assert hc.events_of("link_lost") == ["MAVLink link failed: pipe write failed"]


def test_read_loop_runs_passes_until_closed(hc):
    passes = []

    def step(timeout_s):
        passes.append(timeout_s)
        if len(passes) == 3:
            hc.client._closed = True
        return True

    hc.client._read_step = step
    hc.client._read_loop()
    assert passes == [0.05, 0.05, 0.05]
    hc.client._closed = False


def test_link_lost_wakes_a_waiting_command(hc):
    hc.mute_gimbal = True
    with pytest.raises(LinkLost, match=r"^gimbal heartbeat lost$"):
        hc.client.wait_ticks(1000, timeout_s=20)
    assert hc.events_of("link_lost")


# -- discovery rules ---------------------------------------------------------------------------
def test_only_a_gimbal_heartbeat_is_discovered(h):
    enc = h.encoder((1, 1))
    h.mute_gimbal = True
    h.inject(enc.heartbeat_encode(2, 3, 0, 0, 4), src=(1, 1))  # a quadrotor autopilot
    h.inject(h.encoder((245, 190)).heartbeat_encode(26, 8, 0, 0, 4), src=(245, 190))  # ourselves
    h.run(2)
    assert h.client.target_system is None and h.client.target_component is None
    assert not h.client.connected
    h.inject(h.encoder((3, 171)).heartbeat_encode(26, 8, 0, 0, 4), src=(3, 171))
    h.run(1)
    assert (h.client.target_system, h.client.target_component) == (3, 171)
    assert h.client.connected
    # the first gimbal wins: a later one is not taken
    h.mute_gimbal = False
    h.run(200)
    assert (h.client.target_system, h.client.target_component) == (3, 171)


def test_target_system_filter():
    h = MavHarness(target_system=5)
    try:
        with pytest.raises(ReplyTimeout):
            h.client.wait_for_gimbal(1.2)
        assert h.client.target_system == 5 and h.client.target_component is None
    finally:
        h.close()
    h = MavHarness(target_system=1)
    try:
        assert h.client.wait_for_gimbal() == GIMBAL
    finally:
        h.close()


def test_target_component_filter_accepts_any_type_of_that_component():
    h = MavHarness(target_component=1)
    try:
        h.mute_gimbal = True
        h.inject(h.encoder((4, 1)).heartbeat_encode(2, 3, 0, 0, 4), src=(4, 1))
        assert h.client.wait_for_gimbal(0.5) == (4, 1)
    finally:
        h.close()
    h = MavHarness(target_component=154)
    try:
        h.mute_gimbal = True
        h.inject(h.encoder((4, 1)).heartbeat_encode(26, 8, 0, 0, 4), src=(4, 1))
        with pytest.raises(ReplyTimeout):
            h.client.wait_for_gimbal(0.3)
    finally:
        h.close()


def test_messages_of_other_components_are_ignored(hc):
    other = (1, 1)
    enc = hc.encoder(other)
    raw_rx = len([p for p in hc.events_of("raw") if p[0] == "rx"])
    hc.mute_gimbal = True
    hc.inject(enc.command_ack_encode(245, 0, 0, 0, 245, 190), src=other)
    hc.inject(enc.param_value_encode(b"VEL_PIT_P_K", 9.0, 9, 36, 0), src=other)
    hc.inject(_array(hc, "KDN_TLM", 1, [7.0] * 21, 999999, src=other), src=other)
    hc.run(1)
    assert hc.client._acks == [] or all(a.get_srcComponent() == 154 for a in hc.client._acks)
    assert hc.client._params.get("VEL_PIT_P_K") != 9.0
    assert hc.client.last_tick < 999999
    assert len([p for p in hc.events_of("raw") if p[0] == "rx"]) == raw_rx


def test_raw_events_carry_direction_bytes_and_time(hc):
    hc.events.clear()
    hc.run(3)
    rx = [p for p in hc.events_of("raw") if p[0] == "rx"]
    assert rx
    direction, data, t = rx[-1]
    assert isinstance(data, bytes) and data[0] == 0xFD  # MAVLink 2 frames
    assert hc.now() - 0.025 < t <= hc.now()  # the client's clock: device time here
    hc.events.clear()
    hc.client.save_gains()
    tx = [p for p in hc.events_of("raw") if p[0] == "tx"]
    assert tx and tx[0][1] in hc.pipe.writes


# -- arrays and device time --------------------------------------------------------------------
def test_telemetry_array_fields(hc):
    hc.mute_gimbal = True
    got = []
    hc.client.add_listener(lambda e, p: got.append((e, p)) if e in ("telemetry", "reference") else None)
    hc.inject(_array(hc, "KDN_TLM", 1, [float(i) for i in range(21)], 123456))
    hc.run(1)
    assert got == [("telemetry", TelemetrySample(123456, (0.0, 1.0, 2.0), (3.0, 4.0, 5.0), (6.0, 7.0, 8.0),
                                                 (9.0, 10.0, 11.0), (12.0, 13.0, 14.0))),
                   ("reference", ReferenceSample(123456, (15.0, 16.0, 17.0), (18.0, 19.0, 20.0)))]
    assert hc.client.last_tick == 123456


def test_truth_and_status_arrays(hc):
    hc.mute_gimbal = True
    hc.inject(_array(hc, "KDN_TRU", 3, [float(i) for i in range(12)], 500))
    hc.inject(_array(hc, "KDN_STS", 2, [3.0, 1.0, 11.5, 7.0, 2.0], 501))
    hc.inject(_array(hc, "KDN_STS", 2, [9.0, 0.0, 12.0, 0.0, 0.0], 502))
    hc.inject(_array(hc, "KDN_STS", 2, [-1.0, 0.0, 12.0, 0.0, 0.0], 503))
    hc.inject(_array(hc, "KDN_STS", 2, [5.0, 0.0, 12.0, 0.0, 0.0], 504))
    hc.inject(_array(hc, "KDN_STS", 2, [6.0, 0.0, 12.0, 0.0, 0.0], 505))  # one past DUTY
    hc.run(1)
    assert hc.events_of("truth")[-1] == TruthSample(500, (0.0, 1.0, 2.0), (3.0, 4.0, 5.0), (6.0, 7.0, 8.0),
                                                    (9.0, 10.0, 11.0))
    sts = hc.events_of("status")[-5:]
    assert sts[0] == StatusSample(501, "ATT", True, 11.5, 7, 2)
    assert [s.mode for s in sts[1:]] == ["?", "?", "DUTY", "?"]
    assert sts[1].motors_on is False


def test_arrays_need_their_name_and_id(hc):
    hc.mute_gimbal = True
    n_tlm, n_tru, n_sts = (len(hc.events_of(k)) for k in ("telemetry", "truth", "status"))
    hc.inject(_array(hc, "KDN_TLM", 2, [0.0] * 21, 10**6))
    hc.inject(_array(hc, "KDN_TLX", 1, [0.0] * 21, 10**6))
    hc.inject(_array(hc, "KDN_TRU", 1, [0.0] * 12, 10**6))
    hc.inject(_array(hc, "KDN_STS", 3, [0.0] * 5, 10**6))
    hc.run(1)
    assert (len(hc.events_of("telemetry")), len(hc.events_of("truth")), len(hc.events_of("status"))) == (
        n_tlm, n_tru, n_sts)
    assert hc.client.last_tick < 10**6


def test_simulated_gimbal_streams_truth_behind_telemetry(hc):
    hc.events.clear()
    hc.run(20)
    tlm = hc.events_of("telemetry")
    truth = hc.events_of("truth")
    assert len(tlm) == 10
    assert [t.tick for t in truth] == [t.tick for t in tlm]
    assert tlm[-1].theta_rad == pytest.approx(truth[-1].theta_rad, abs=2e-3)
    assert abs(hc.client.last_tick - hc.device.firmware.tick_count) <= 2


def test_device_time_never_goes_back(hc):
    hc.run(100)
    hc.mute_gimbal = True
    now = hc.client.last_tick
    hc.inject(_array(hc, "KDN_TLM", 1, [0.0] * 21, now - 50))
    hc.run(1)
    assert hc.client.last_tick == now
    hc.inject(_array(hc, "KDN_TLM", 1, [0.0] * 21, now + 1))
    hc.run(1)
    assert hc.client.last_tick == now + 1


def test_attitude_status_gives_device_time_only_without_telemetry(hc):
    enc = hc.encoder()
    hc.mute_gimbal = True
    now = hc.client.last_tick
    q = [1.0, 0.0, 0.0, 0.0]
    hc.inject(enc.gimbal_device_attitude_status_encode(0, 0, (now + 100) * 10, 32, q, 0, 0, 0, 0))
    hc.run(1)
    assert hc.client.last_tick == now  # KDN_TLM arrived less than 1 s ago
    assert hc.client.attitude_status.time_boot_ms == (now + 100) * 10
    hc.run(101)
    hc.inject(enc.gimbal_device_attitude_status_encode(0, 0, (now + 200) * 10 + 7, 32, q, 0, 0, 0, 0))
    hc.run(1)
    assert hc.client.last_tick == now + 200


def test_attitude_status_before_any_telemetry_sets_device_time(h):
    h.client.discover()
    h.mute_gimbal = True
    h.client._tlm_mono = None
    h.client._last_tick = None
    h.inject(h.encoder().gimbal_device_attitude_status_encode(0, 0, 43210, 32, [1, 0, 0, 0], 0, 0, 0, 0))
    h.run(1)
    assert h.client.last_tick == 4321


def test_wait_ticks_follows_device_time(hc):
    start = hc.client.last_tick
    end = hc.client.wait_ticks(30)
    assert end >= start + 30
    assert end - start <= 32
    hc.client.set_telemetry_rate(0)
    hc.run(150)
    start = hc.client.last_tick
    assert hc.client.wait_ticks(20) >= start + 20


def test_wait_ticks_without_telemetry_times_out(h):
    h.mute_gimbal = True
    with pytest.raises(ReplyTimeout, match=r"^no telemetry from the gimbal$"):
        h.client.wait_ticks(5, timeout_s=0.2)


def test_wait_ticks_when_time_stands_still(hc):
    hc.mute_gimbal = True
    with pytest.raises(ReplyTimeout, match=r"^device time did not advance 10 ticks within 0.5 s$"):
        hc.client.wait_ticks(10, timeout_s=0.5)


# -- bounded buffers and odd frames ----------------------------------------------------------------
def test_acks_and_rejects_are_bounded(hc):
    enc = hc.encoder()
    hc.mute_gimbal = True
    for i in range(60):
        hc.inject(enc.command_ack_encode(3000 + i, 0, 0, 0, 245, 190))
    for i in range(25):
        hc.inject(enc.statustext_encode(4, f"KDN REJECT 245/190 {i} why".encode()))
    hc.run(1)
    assert [a.command for a in hc.client._acks] == list(range(3010, 3060))
    assert [t for _n, t in hc.client._rejects] == [f"KDN REJECT 245/190 {i} why" for i in range(5, 25)]
    assert [n for n, _t in hc.client._rejects] == list(range(6, 26))


def test_bad_frames_are_counted_as_an_event(hc):
    frame = bytearray(hc.inject(hc.encoder().statustext_encode(4, b"hello")))
    hc.client._read_step(0.0)
    frame[-1] ^= 0xFF  # a broken checksum
    hc.inject_bytes(bytes(frame))
    hc.client._read_step(0.0)
    assert hc.events_of("bad_frame") == ["1 bad MAVLink frame(s)"]


def test_a_message_that_breaks_the_handler_does_not_stop_the_reader(hc, caplog):
    hc.mute_gimbal = True
    hc.inject(_array(hc, "KDN_STS", 2, [float("nan"), 0.0, 0.0, 0.0, 0.0], 7))
    hc.inject(_array(hc, "KDN_TLM", 1, [0.0] * 21, hc.client.last_tick + 5))
    with caplog.at_level(logging.ERROR):
        assert hc.client._read_step(0.0) is True
    assert "MAVLink message DEBUG_FLOAT_ARRAY" in caplog.text
    assert hc.events_of("telemetry")[-1].tick == hc.client.last_tick


def test_statustext_names_are_trimmed(hc):
    hc.mute_gimbal = True
    hc.inject(hc.encoder().statustext_encode(4, b"KDN REJECT 245/190 1 x  "))
    hc.run(1)
    assert hc.client._rejects[-1][1] == "KDN REJECT 245/190 1 x"
    assert hc.client._msgs["STATUSTEXT"] is not None


def test_parsers_per_source_are_bounded(hc):
    parsers = [hc.client._parser_for(("127.0.0.1", 5000 + i)) for i in range(17)]
    assert len({id(p) for p in parsers[:16]}) == 16
    assert parsers[16] is hc.client._parser
    assert hc.client._parser_for(("127.0.0.1", 5000)) is parsers[0]
    assert not hc.client._datagrams


# -- signing ------------------------------------------------------------------------------------------
def test_signed_link_works_and_client_frames_are_signed_on_link_1():
    h = MavHarness(key=KEY)
    try:
        assert h.client.signed
        h.client.discover()
        h.client.take_control()
        assert h.server.primary == (245, 190)
        frame = h.pipe.writes[-1]
        assert frame[2] & 0x01  # MAVLINK_IFLAG_SIGNED
        assert frame[-13] == 1  # link id of the signature block
        assert h.client.bad_signatures == 0
    finally:
        h.close()


def test_unsigned_gimbal_is_not_heard_by_a_signing_client():
    h = MavHarness(client_key=KEY)
    h.server.link.signed = False
    try:
        with pytest.raises(ReplyTimeout):
            h.client.wait_for_gimbal(1.1)
        assert h.client.bad_signatures >= 2
    finally:
        h.close()


def test_wrong_key_is_not_heard():
    h = MavHarness(client_key=KEY, gimbal_key=bytes(32))
    try:
        with pytest.raises(ReplyTimeout):
            h.client.wait_for_gimbal(1.1)
        assert h.client.bad_signatures >= 2
        assert h.events_of("bad_frame")
    finally:
        h.close()


def test_unsigned_client_sends_unsigned_frames(hc):
    assert not hc.client.signed
    assert not hc.pipe.writes[-1][2] & 0x01
    assert codec.MavParser().feed(hc.pipe.writes[-1])


class _Datagrams:
    """A datagram carrier that hands out the given (bytes, source address) chunks, one a read."""

    datagrams = True

    def __init__(self, chunks):
        self.chunks = chunks

    def read_datagrams(self, timeout_s):
        return [self.chunks.pop(0)] if self.chunks else []

    def write(self, data):
        pass

    def close(self):
        pass


def test_datagrams_are_parsed_per_source_address(hc):
    """On UDP every source address has its own parser: a torn frame from one never costs
    another's frame."""
    base = hc.client.last_tick + 100
    a = bytes(_array(hc, "KDN_TLM", 1, [1.0] * 21, base).pack(hc.encoder()))
    b = bytes(_array(hc, "KDN_TLM", 1, [2.0] * 21, base + 1).pack(hc.encoder()))

    hc.mute_gimbal = True
    hc.client._transport = _Datagrams([(a[:20], ("127.0.0.1", 1)), (b, ("127.0.0.1", 2)), (a[20:], ("127.0.0.1", 1))])
    hc.client._datagrams = True
    for _ in range(3):
        hc.client._read_step(0.0)
    assert [t.tick for t in hc.events_of("telemetry")[-2:]] == [base + 1, base]
    assert len(hc.client._parsers) == 2
    assert hc.client.bad_signatures == 0
    assert hc.events_of("bad_frame") == []


def test_datagram_parsers_share_the_signing_state():
    """With a key, an unsigned datagram from a new address is dropped and counted too."""
    h = MavHarness(key=KEY)
    try:
        h.client.discover()
        unsigned = bytes(_array(h, "KDN_TLM", 1, [1.0] * 21, 10**6).pack(h.encoder()))

        h.client._transport = _Datagrams([(unsigned, ("127.0.0.1", 9))])
        h.client._datagrams = True
        h.client._read_step(0.0)
        assert h.client.last_tick < 10**6
        assert h.client.bad_signatures == 1
        assert h.events_of("bad_frame")[-1] == "1 bad MAVLink frame(s)"
    finally:
        h.client._transport = h.pipe
        h.close()


def test_first_reader_pass_sends_a_heartbeat_at_once(h):
    assert h.now() == 0.0
    h.client._read_step(0.0)
    assert len(h.sent_of("HEARTBEAT")) == 1
    h.client._read_step(0.0)
    assert len(h.sent_of("HEARTBEAT")) == 1


def test_array_name_given_as_bytes(hc):
    from types import SimpleNamespace

    msg = SimpleNamespace(name=b"KDN_TLM\x00\x00", array_id=1, time_usec=(hc.client.last_tick + 3) * 10000,
                          data=[0.5] * 21 + [0.0] * 37)
    hc.client._on_array(msg)
    assert hc.events_of("telemetry")[-1].theta_rad == (0.5, 0.5, 0.5)


def _forged(src, link_id, key=bytes(32)):
    """A frame signed with the wrong key, stamped near the end of MAVLink's 48-bit time."""
    from protocol.mavlink.signing import setup_signing

    mav = codec.new_mavlink(*src)
    setup_signing(mav, key, link_id=link_id)
    mav.signing.timestamp = (1 << 48) - 1000
    return mav


def test_a_forged_frame_does_not_lock_the_gimbal_out():
    """pymavlink records a stream's timestamp before checking its signature; a frame with the
    gimbal's ids, a wrong signature and a far-future timestamp must not make the gimbal's real
    frames look like replays (MAVLink 2 signing: only a valid signature moves a stream on)."""
    h = MavHarness(key=KEY)
    try:
        h.client.discover()
        h.client.take_control()
        forger = _forged(GIMBAL, 0)  # the gimbal signs on link 0
        h.inject_bytes(bytes(forger.heartbeat_encode(26, 8, 0, 0, 4).pack(forger)))
        # ... and one with the client's ids at the gimbal
        client_forger = _forged((245, 190), 1)
        h.server.feed(bytes(client_forger.heartbeat_encode(6, 8, 0, 0, 4).pack(client_forger)))
        h.run(500)
        assert h.events_of("link_lost") == []
        assert h.client.bad_signatures == 1
        assert h.server.bad_signatures == 1
        h.client.save_gains()  # the gimbal still hears the client
        assert h.client.connected
    finally:
        h.close()


def test_bad_frame_event_counts_only_this_pass():
    h = MavHarness(key=KEY)
    try:
        h.client.discover()
        forger = _forged((9, 9), 3)
        h.inject_bytes(bytes(forger.heartbeat_encode(26, 8, 0, 0, 4).pack(forger)))
        h.client._read_step(0.0)
        assert h.events_of("bad_frame") == ["1 bad MAVLink frame(s)"]
        frame = bytearray(h.inject(h.encoder().statustext_encode(4, b"x")))
        h.client._read_step(0.0)
        frame[-1] ^= 0xFF  # a broken signature (and a replayed timestamp)
        h.inject_bytes(bytes(frame))
        h.client._read_step(0.0)
        assert h.events_of("bad_frame") == ["1 bad MAVLink frame(s)", "1 bad MAVLink frame(s)"]
    finally:
        h.close()


def test_names_given_as_bytes_are_cut_at_the_nul_and_survive_bad_bytes(hc):
    from types import SimpleNamespace

    from protocol.mavlink.client_rx import _text

    assert _text(b"Kardan\x00\xff junk") == "Kardan"
    assert _text(bytearray(b" G\xff3 ")) == "G\ufffd3"
    assert _text("abc\x00def\x00") == "abc"
    msg = SimpleNamespace(name=b"KDN_TLM\x00\xff", array_id=1, time_usec=(hc.client.last_tick + 3) * 10000,
                          data=[0.25] * 21 + [0.0] * 37)
    hc.client._on_array(msg)
    assert hc.events_of("telemetry")[-1].theta_rad == (0.25, 0.25, 0.25)


def test_a_udp_transport_is_read_as_datagrams():
    from protocol.mavlink.transport import MavTransport
    from tests.support.mav_harness import LockStepClient
    from tests.support.mavlink import free_udp_port

    h = MavHarness()
    t = MavTransport(f"udpin:127.0.0.1:{free_udp_port()}")
    c = LockStepClient(h, t)
    try:
        assert c._datagrams is True
        assert h.client._datagrams is False  # the pipe is one byte stream
    finally:
        c.close()
        h.close()


def test_reader_passes_its_timeout_to_the_transport(hc):
    asked = []

    class Slow:
        datagrams = False

        def read(self, timeout_s):
            asked.append(timeout_s)
            return b""

        def write(self, data):
            pass

        def close(self):
            pass

    hc.client._transport = Slow()
    hc.client._read_step(0.25)
    assert asked == [0.25]


def test_a_serial_transport_is_one_byte_stream():
    import os
    import tty

    from protocol.mavlink.transport import MavTransport
    from tests.support.mav_harness import LockStepClient

    master, slave = os.openpty()
    tty.setraw(slave)
    h = MavHarness()
    try:
        c = LockStepClient(h, MavTransport(os.ttyname(slave)))
        assert c._datagrams is False
        c.close()
    finally:
        h.close()
        os.close(master)
        os.close(slave)


def test_a_forged_frame_does_not_reopen_a_known_stream_to_replays():
    from protocol.mavlink.signing import setup_signing

    genuine = codec.new_mavlink(*GIMBAL)
    setup_signing(genuine, KEY)
    a = bytes(genuine.heartbeat_encode(26, 8, 0, 0, 4).pack(genuine))
    b = bytes(genuine.heartbeat_encode(26, 8, 0, 0, 4).pack(genuine))
    forger = _forged(GIMBAL, 0)
    f = bytes(forger.heartbeat_encode(26, 8, 0, 0, 4).pack(forger))
    decoder = codec.new_mavlink(0, 0)
    setup_signing(decoder, KEY)
    p = codec.MavParser(decoder)
    assert len(p.feed(a + b)) == 2
    assert p.feed(f) == [] and p.bad_signatures == 1
    assert p.feed(a) == []  # still a replay: the stream kept its newest timestamp
    assert p.bad_signatures == 2
