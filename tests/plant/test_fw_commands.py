"""The firmware's UART command layer and Python API on a real SimulatedGimbal (lock-step)."""

import math
import tomllib

import pytest

from plant.device import SimulatedGimbal
from plant.firmware import Firmware, NvStore, factory_gains
from plant.fw_gains import seed_hardware_gains
from plant.fw_uart import FirmwareUart
from plant.simulator import Simulator
from protocol.errors import CommandRejected
from protocol.types import Gain, GainKey
from protocol.uart.codec import encode_frame, encode_frame_unchecked, format_reply_number
from protocol.uart.framing import FrameDecoder
from protocol.uart.messages import round_trate_hz as nearest_trate
from tests.support.paths import REPO_ROOT

# Expected values from the spec, written here (not imported from the firmware), so a wrong
# constant in the implementation fails: uart-v1.md, docs/firmware.md and seed Table 3.1.
EXPIRY_TICKS_SPEC = 50     # JVEL/RATE/DUTY setpoints expire 0.5 s after the last $SP (100 Hz)
CAL_TICKS_SPEC = 100       # $CAL averages 100 gyro samples (about 1 s), then ACKs


@pytest.fixture()
def dev():
    return SimulatedGimbal(seed=3)


def ask(dev, type_, *fields, ticks=1):
    """Send one command, run ``ticks`` ticks, return the reply frames (telemetry filtered out)."""
    dev.uart_write(encode_frame_unchecked(",".join((type_, *fields))))  # unchecked: over-long fields too
    dev.advance_ticks(ticks)
    frames = FrameDecoder().feed(dev.uart_read())
    return [(f.type, f.fields) for f in frames if f.type not in ("T", "R", "S", "TRUTH")]


def test_ping_and_readbacks(dev):
    assert ask(dev, "PING") == [("PONG", ("1", "kardan-sim-1.0"))]
    (reply,) = ask(dev, "GAIN?", "VEL", "ROLL", "N")
    assert reply[0] == "GAIN" and reply[1][:3] == ("VEL", "ROLL", "N")
    assert [float(x) for x in reply[1][3:]] == [0.4, 0.05, 0.0]
    assert ask(dev, "LIM?", "PITCH") == [("LIM", ("PITCH", "-1.600000", "1.000000"))]


@pytest.mark.parametrize("value", [0.123456, 1000.0, 0.000001, 12.5, 99.999999, 0.05])
def test_reply_numbers_read_back_identical_with_six_significant_digits(value):
    text = format_reply_number(value)
    assert "e" not in text.lower() and len(text) <= 24
    assert float(text) == value
    assert len(text.replace("-", "").replace(".", "").lstrip("0")) >= 6


@pytest.mark.parametrize("hz,used", [(0, 0), (1, 1), (3, 2), (7, 5), (8, 10), (15, 10), (30, 25), (60, 50),
                                     (75, 50), (76, 100), (100, 100)])
def test_trate_rounds_to_the_nearest_divisor_ties_to_lower(hz, used):
    assert nearest_trate(hz) == used


@pytest.mark.parametrize("frame,code", [
    (("FOO",), "UNKNOWN"),
    (("MODE", "FLY"), "FIELDS"),
    (("MODE",), "FIELDS"),
    (("SP", "IDLE", "0", "0", "0"), "FIELDS"),
    (("SP", "JPOS", "1e-3", "0", "0"), "FIELDS"),
    (("SP", "JPOS", "0", "0"), "FIELDS"),
    (("SP", "DUTY", "1001", "0", "0"), "RANGE"),
    (("GAIN", "VEL", "ROLL", "X", "1", "0", "0"), "FIELDS"),
    (("GAIN", "VEL", "ROLL", "P", "1001", "0", "0"), "RANGE"),
    (("GAIN", "VEL", "ROLL", "P", "1", "101", "0"), "RANGE"),
    (("GAIN", "VEL", "ROLL", "P", "1", "0", "10.5"), "RANGE"),
    (("GAIN?", "VEL", "yaw", "P"), "FIELDS"),
    (("LIM?", "TILT"), "FIELDS"),
    (("TRATE", "50.0"), "FIELDS"),
    (("TRATE", "101"), "RANGE"),
    (("TRATE", "-1"), "RANGE"),
    (("SIM", "SHAKE", "PITCH", "0.1", "1"), "FIELDS"),
    (("SIM", "BASE", "PITCH", "1.5", "1"), "RANGE"),
    (("SIM", "BASE", "PITCH", "0.1", "11"), "RANGE"),
    (("SIM", "BASE", "PITCH", "0.1", "0"), "RANGE"),
    (("PING", "x" * 25), "FIELDS"),
    (("STOP", "now"), "FIELDS"),
])
def test_nak_codes(dev, frame, code):
    assert ask(dev, *frame) == [("NAK", (frame[0], code))]


def test_a_naked_command_changes_nothing(dev):
    fw = dev.firmware
    key = GainKey("VEL", "YAW", "P")
    before = fw.get_gain(key)
    assert ask(dev, "GAIN", "VEL", "YAW", "P", "2000", "0.1", "0") == [("NAK", ("GAIN", "RANGE"))]
    assert fw.get_gain(key) == before
    assert ask(dev, "SP", "DUTY", "500", "0", "2000") == [("NAK", ("SP", "RANGE"))]
    assert fw.mode == "IDLE"


def test_python_api_raises_where_the_uart_naks(dev):
    fw = dev.firmware
    with pytest.raises(CommandRejected) as exc:
        fw.set_gain(GainKey("POS", "YAW", "P"), Gain(-1.0, 0.0))
    assert exc.value.code == "RANGE"
    with pytest.raises(CommandRejected) as exc:
        fw.set_setpoint("IDLE", (0, 0, 0))
    assert exc.value.code == "FIELDS"
    with pytest.raises(CommandRejected) as exc:
        fw.set_telemetry_rate(3.5)
    assert exc.value.code == "FIELDS"
    (frame,) = FrameDecoder().feed(encode_frame("SIM", ("BASE", "PITCH", "0.1", "1")))
    assert FirmwareUart(Firmware()).handle(frame) == encode_frame("NAK", ("SIM", "UNSUPPORTED"))
    with pytest.raises(CommandRejected) as exc:
        Firmware().sim_base("PITCH", 0.1, 1.0)
    assert exc.value.code == "UNSUPPORTED"


def test_att_setpoint_outside_the_joint_limits_is_range(dev):
    dev.advance_ticks(5)
    assert ask(dev, "SP", "ATT", "0", "1.2", "0") == [("NAK", ("SP", "RANGE"))]  # roll limit 0.9
    assert dev.firmware.mode == "IDLE"
    assert ask(dev, "SP", "ATT", "0.2", "0.1", "-0.3") == [("ACK", ("SP",))]


def test_cal_busy_rules_and_deferred_ack(dev):
    assert ask(dev, "CAL") == []  # no reply yet: ACK comes when done
    assert dev.firmware.calibrating
    assert ask(dev, "GAIN?", "VEL", "YAW", "P") == [("NAK", ("GAIN?", "BUSY"))]
    assert ask(dev, "MODE", "JPOS") == [("NAK", ("MODE", "BUSY"))]
    assert ask(dev, "PING") == [("PONG", ("1", "kardan-sim-1.0"))]
    assert ask(dev, "STOP") == [("ACK", ("STOP",))]
    # five ticks have run since $CAL: the ACK comes after the 100th sample, not one earlier
    assert ask(dev, "PING", ticks=CAL_TICKS_SPEC - 6) == [("PONG", ("1", "kardan-sim-1.0"))]
    assert dev.firmware.calibrating
    assert ask(dev, "PING", ticks=1) == [("PONG", ("1", "kardan-sim-1.0")), ("ACK", ("CAL",))]
    assert not dev.firmware.calibrating
    bias = dev.firmware.gyro_bias_rad_s
    assert any(abs(b) > 1e-4 for b in bias)  # the simulated gyros have Table 2.2 biases


def test_cal_needs_idle_and_a_still_base(dev):
    assert ask(dev, "MODE", "JPOS") == [("ACK", ("MODE",))]
    assert ask(dev, "CAL") == [("NAK", ("CAL", "MODE"))]
    assert ask(dev, "STOP") == [("ACK", ("STOP",))]
    assert ask(dev, "SIM", "BASE", "ROLL", "0.1", "1") == [("ACK", ("SIM",))]
    assert ask(dev, "CAL") == [("NAK", ("CAL", "MODE"))]


def test_mode_switch_starts_from_the_present_state(dev):
    fw = dev.firmware
    fw.set_setpoint("JPOS", (0.3, 0.0, 0.0))
    dev.advance_ticks(150)
    fw.set_mode("JVEL")
    theta = fw.joint_angles_rad
    assert fw.theta_ref_rad == pytest.approx(list(theta))
    assert all(p.I == 0.0 for p in fw._vel)  # no integrator carried over
    fw.set_mode("JVEL")  # the present mode again: nothing changes
    dev.advance_ticks(50)
    assert fw.joint_angles_rad[0] == pytest.approx(theta[0], abs=0.02)  # holds, no jump


def test_setpoint_expiry_jvel_and_duty(dev):
    fw = dev.firmware
    fw.set_setpoint("JVEL", (0.5, 0.0, 0.0))
    dev.advance_ticks(EXPIRY_TICKS_SPEC - 1)
    assert fw._rate_active and fw.omega_ref_rad_s[0] == pytest.approx(0.5)
    dev.advance_ticks(1)
    assert not fw._rate_active  # expired exactly 0.5 s after the setpoint: hold
    hold = fw.theta_ref_rad[0]
    dev.advance_ticks(100)
    assert fw.theta_ref_rad[0] == hold
    assert fw.joint_angles_rad[0] == pytest.approx(hold, abs=0.03)
    fw.set_setpoint("DUTY", (300, 0, 0))
    dev.advance_ticks(EXPIRY_TICKS_SPEC - 1)
    assert fw.motor_permille == [300, 0, 0]
    dev.advance_ticks(1)
    assert fw.motor_permille == [0, 0, 0]
    assert fw.mode == "DUTY" and fw.motors_on


def test_stop_zeroes_the_motors_in_the_next_sample(dev):
    fw = dev.firmware
    fw.set_setpoint("DUTY", (800, -600, 400))
    dev.advance_ticks(3)
    assert fw.motor_permille == [800, -600, 400]
    dev.uart_write(encode_frame("STOP"))
    dev.advance_ticks(1)
    assert fw.motor_permille == [0, 0, 0]
    assert list(dev.sim.duty_permille) == [0, 0, 0]
    assert fw.mode == "IDLE"


def test_status_once_a_second_also_at_trate_0_and_counters_wrap():
    dev = SimulatedGimbal(seed=1, tick0=2**32 - 150)
    dev.uart_write(encode_frame("TRATE", ("0",)))
    dev.uart_write(b"$PING*11\r\n$GARBAGE\r\n")  # bad checksum, then no checksum
    dev.advance_ticks(300)
    frames = FrameDecoder().feed(dev.uart_read())
    types = [f.type for f in frames]
    assert "T" not in types and "R" not in types
    status = [f.fields for f in frames if f.type == "S"]
    assert [s[0] for s in status] == ["4294967200", "0", "100"]  # tick wraps at 2**32
    assert status[-1][4] == "2"  # rx_bad counts both dropped frames


def test_telemetry_at_trate_and_tx_drop_at_low_baud():
    dev = SimulatedGimbal(seed=1)
    dev.advance_ticks(100)
    frames = FrameDecoder().feed(dev.uart_read())
    assert sum(f.type == "T" for f in frames) == 50 and sum(f.type == "R" for f in frames) == 50
    t = next(f for f in frames if f.type == "T")
    assert len(t.fields) == 16 and int(t.fields[0]) % 2 == 0
    # free joints (no end stops) keep moving: long numbers, ~150-byte $T/$R pairs
    slow = SimulatedGimbal(baud=115200, simulator=Simulator(seed=1, end_stops=False))
    slow.uart_write(encode_frame("TRATE", ("100",)))
    for _ in range(5):
        slow.uart_write(encode_frame("SP", ("DUTY", "-900", "900", "-900")))
        slow.advance_ticks(40)
    slow.uart_write(encode_frame("PING"))
    slow.advance_ticks(20)
    slow.uart_write(encode_frame("TRATE", ("0",)))  # let the transmit buffer drain: no pair half-sent
    slow.advance_ticks(30)
    host = FrameDecoder()
    frames = host.feed(slow.uart_read())
    assert slow.firmware.tx_drop >= 10          # 100 Hz does not fit 11.5 kB/s
    assert host.dropped_total == 0 and host.frames == len(frames)  # whole sentences dropped, none torn
    assert "PONG" in [f.type for f in frames]   # replies are never dropped
    tr = [(f.type, f.fields[0]) for f in frames if f.type in ("T", "R")]
    assert len(tr) >= 100
    assert [t for t, _ in tr] == ["T", "R"] * (len(tr) // 2)  # $T and $R always as a pair...
    assert all(tr[i][1] == tr[i + 1][1] for i in range(0, len(tr), 2))  # ...of the same tick
    ticks = [int(tick) for t, tick in tr if t == "T"]
    assert max(b - a for a, b in zip(ticks, ticks[1:], strict=False)) > 1  # and some pairs were dropped
    assert sum(len(f.raw) for f in frames) <= 115200 / 10 * slow.t_s + 1  # never above the baud budget


def test_gains_save_load_defaults_with_a_file_backed_store(tmp_path):
    path = tmp_path / "nv.json"
    fw = Firmware(nv_store=NvStore(path))
    key = GainKey("VEL", "PITCH", "P")
    fw.set_gain(key, Gain(0.1, 0.02, 0.0))
    fw.load_gains()  # nothing stored yet: factory (clarification 12)
    assert fw.get_gain(key) == factory_gains()[key]
    fw.set_gain(key, Gain(0.1, 0.02, 0.0))
    fw.save_gains()
    fw.default_gains()
    assert fw.get_gain(key) == factory_gains()[key]
    fw.load_gains()
    assert fw.get_gain(key) == Gain(0.1, 0.02, 0.0)
    # power-up reads the store
    assert Firmware(nv_store=NvStore(path)).get_gain(key) == Gain(0.1, 0.02, 0.0)
    path.write_text("{not json")
    assert Firmware(nv_store=NvStore(path)).get_gain(key) == factory_gains()[key]


#: seed Table 3.1, hardware column: VEL (K, Ti s) per axis and direction; Td = 0, position K 40
TABLE_3_1_HARDWARE = {("YAW", "P"): (1.5, 0.05), ("YAW", "N"): (1.5, 0.05), ("ROLL", "P"): (0.8, 0.05),
                      ("ROLL", "N"): (0.4, 0.05), ("PITCH", "P"): (0.08, 0.01), ("PITCH", "N"): (0.07, 0.01)}


#: the factory set: Table 3.1 hardware except yaw K 1.0 and pitch K 0.2, Ti 0.05 s (docs/test-metrics.md)
FACTORY_VEL = {**TABLE_3_1_HARDWARE, ("YAW", "P"): (1.0, 0.05), ("YAW", "N"): (1.0, 0.05),
               ("PITCH", "P"): (0.2, 0.05), ("PITCH", "N"): (0.2, 0.05)}


def test_seed_hardware_gains_are_table_3_1_hardware_with_pos_40():
    g = seed_hardware_gains()
    assert len(g) == 12
    for (axis, d), (k, ti) in TABLE_3_1_HARDWARE.items():
        assert g[GainKey("VEL", axis, d)] == Gain(k, ti, 0.0), (axis, d)
        assert g[GainKey("POS", axis, d)] == Gain(40.0, 0.0, 0.0), (axis, d)


#: seed Table 3.1, the simulation column (in parentheses in the thesis)
TABLE_3_1_SIMULATION = {("YAW", "P"): (1.5, 0.007), ("YAW", "N"): (1.8, 0.008), ("ROLL", "P"): (0.8, 0.02),
                        ("ROLL", "N"): (0.5, 0.02), ("PITCH", "P"): (0.08, 0.005), ("PITCH", "N"): (0.07, 0.005)}


@pytest.mark.parametrize("name,table", [("seed-hardware", TABLE_3_1_HARDWARE),
                                        ("seed-simulation", TABLE_3_1_SIMULATION)])
def test_seed_gain_files_hold_the_table_3_1_columns(name, table):
    # read as plain TOML (not through the app's loader): the file itself must say Table 3.1
    doc = tomllib.loads((REPO_ROOT / "assets" / "gains" / f"{name}.toml").read_text())
    assert sorted(k for k in doc if k != "meta") == ["POS", "VEL"]
    for (axis, d), (k, ti) in table.items():
        assert doc["VEL"][axis][d] == {"K": k, "Ti_s": ti, "Td_s": 0.0}, (name, axis, d)
        assert doc["POS"][axis][d] == {"K": 40.0, "Ti_s": 0.0, "Td_s": 0.0}, (name, axis, d)


def test_factory_gains_are_the_stable_set_with_pos_40():
    g = factory_gains()
    assert len(g) == 12
    for (axis, d), (k, ti) in FACTORY_VEL.items():
        assert g[GainKey("VEL", axis, d)] == Gain(k, ti, 0.0), (axis, d)
        assert g[GainKey("POS", axis, d)] == Gain(40.0, 0.0, 0.0), (axis, d)
    dev = SimulatedGimbal(seed=0)  # and the device reads them back over the UART
    for (axis, d), (k, ti) in FACTORY_VEL.items():
        (reply,) = ask(dev, "GAIN?", "VEL", axis, d)
        assert [float(x) for x in reply[1][3:]] == [k, ti, 0.0]


@pytest.mark.parametrize("term,ok,bad", [(0, ("0", "1000"), ("1000.000001", "-0.000001")),
                                          (1, ("0", "100"), ("100.000001", "-0.000001")),
                                          (2, ("0", "10"), ("10.000001", "-0.000001"))])
def test_gain_ranges_are_the_specs(dev, term, ok, bad):
    # uart-v1.md: 0 <= K <= 1000, 0 <= Ti <= 100 s, 0 <= Td <= 10 s, both ends included
    def gain(value):
        fields = ["1", "0.05", "0"]
        fields[term] = value
        return ask(dev, "GAIN", "VEL", "YAW", "P", *fields)
    for value in ok:
        assert gain(value) == [("ACK", ("GAIN",))], value
    for value in bad:
        assert gain(value) == [("NAK", ("GAIN", "RANGE"))], value


def test_same_seed_same_bytes():
    outs = []
    for _ in range(2):
        dev = SimulatedGimbal(seed=5)
        dev.uart_write(encode_frame("SP", ("JPOS", "0.5", "0.2", "-0.3")))
        dev.advance_ticks(120)
        outs.append(dev.uart_read())
    assert outs[0] == outs[1] and len(outs[0]) > 5000


def test_fixed_point_firmware_runs_the_loop_and_quantises():
    fl, fx = SimulatedGimbal(seed=2), SimulatedGimbal(seed=2, fixed_point=True)
    assert fx.firmware.firmware_id.endswith("-iq24")
    duty = {}
    for d in (fl, fx):
        d.firmware.set_setpoint("JPOS", (0.4, 0.3, 0.0))
        duty[d] = []
        for _ in range(200):
            d.advance_ticks(1)
            duty[d].append(list(d.firmware.motor_permille))
    assert fx.firmware.joint_angles_rad[0] == pytest.approx(0.4, abs=0.03)
    assert fx.firmware.joint_angles_rad[1] == pytest.approx(0.3, abs=0.03)
    # the encoder angle in IQ24 is an exact multiple of 2^-24
    assert all(float(th * 2**24).is_integer() for th in fx.firmware.joint_angles_rad)
    # same seed, same commands: only the arithmetic differs, and it shows in most samples
    assert sum(a != b for a, b in zip(duty[fl], duty[fx], strict=True)) > 100
    assert math.isfinite(fx.firmware.omega_ref_rad_s[0])


def test_a_terminal_enter_ends_a_frame(dev):
    dev.uart_write(b"$PING*10\r")  # picocom sends a lone CR on Enter
    dev.advance_ticks(1)
    assert b"$PONG,1," in dev.uart_read()


def test_tick_hooks_run_before_physics_and_after_telemetry(dev):
    seen = []

    def before(d):
        seen.append(("before", d.ticks))

    def after(d):
        seen.append(("after", d.ticks, d.output_pending > 0))

    dev.add_tick_hook(before, before=True)
    dev.add_tick_hook(after)
    dev.advance_ticks(2)
    assert seen == [("before", 0), ("after", 1, False), ("before", 1), ("after", 2, True)]  # $T/$R on even ticks
    dev.remove_tick_hook(before)
    dev.remove_tick_hook(after)
    dev.advance_ticks(1)
    assert len(seen) == 4
