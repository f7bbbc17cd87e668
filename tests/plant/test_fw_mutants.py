"""Firmware behaviour that mutation testing (scripts/mutation.py, target ``firmware``) found
untested: the Python API's rejections, power-up state, $DEFAULTS/$LOAD reaching every PID,
duty rounding, the JVEL/RATE references and mode entry without a setpoint.

The firmware runs on synthetic sensor readings (joints held still at chosen angles), so
every expected number is computed here from the spec and the seed's Algorithm 3.1.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from plant.device import SimulatedGimbal
from plant.firmware import Firmware, NvStore
from plant.fw_gains import seed_simulation_gains
from plant.fw_uart import FirmwareUart
from plant.simulator import SensorReading
from protocol.errors import CommandRejected, StorageFailed
from protocol.types import Gain, GainKey, all_gain_keys
from protocol.uart.codec import encode_frame
from protocol.uart.framing import FrameDecoder
from tests.plant.test_fw_commands import ask

COUNTS = 1024  # 10-bit encoders, theta = 2 pi n / 1024 - pi (ERRATA "encoder mapping")


def still(theta=(0.0, 0.0, 0.0)) -> SensorReading:
    """A reading of a gimbal at rest at joint angles ``theta`` (nearest encoder count)."""
    n = tuple(round((t + math.pi) * COUNTS / (2 * math.pi)) % COUNTS for t in theta)
    return SensorReading(0.0, n, (0, 0, 0), (0.0, 0.0, -9.81), 0.0)


def run(fw: Firmware, ticks: int, theta=(0.0, 0.0, 0.0)) -> list[tuple[int, int, int]]:
    r = still(theta)
    return [fw.tick(r) for _ in range(ticks)]


class FakeSim:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float, float]] = []

    def set_base_motion(self, axis, amp, hz) -> None:
        self.calls.append((axis, amp, hz))

    def base_moving(self) -> bool:
        return False


def rejected(call) -> CommandRejected:
    with pytest.raises(CommandRejected) as exc:
        call()
    return exc.value


# -- power-up -------------------------------------------------------------------------------------
def test_power_up_state_before_the_first_tick():
    fw = Firmware()
    assert fw.mode == "IDLE" and not fw.motors_on
    assert fw.motor_permille == [0, 0, 0]
    assert fw.references == ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert fw.trate_hz == 50  # uart-v1.md: power-up default 50 Hz
    assert fw.tick_count == 0 and fw.rx_bad == 0 and fw.tx_drop == 0


# -- the Python API rejects with the UART's command name and NAK code, and says why -------------
def _api_cases(fw: Firmware, sim_fw: Firmware):
    """(call, command, NAK code, the reason a user reads: the MAVLink server and logs show it)."""
    return [
        (lambda: fw.set_mode("FLY"), "MODE", "FIELDS", "unknown mode FLY"),
        (lambda: fw.set_setpoint("IDLE", (0, 0, 0)), "SP", "FIELDS", "no setpoint for mode IDLE"),
        (lambda: fw.set_setpoint("JPOS", ("x", 0, 0)), "SP", "FIELDS", "values must be numbers"),
        (lambda: fw.set_setpoint("JPOS", (0, 0)), "SP", "FIELDS", "three finite values needed"),
        (lambda: fw.set_setpoint("JPOS", (0, math.nan, 0)), "SP", "FIELDS", "three finite values needed"),
        (lambda: fw.set_setpoint("DUTY", (0, 1001, 0)), "SP", "RANGE", "duty outside -1000..1000 permille"),
        (lambda: fw.set_setpoint("ATT", (0, 1.2, 0)), "SP", "RANGE",   # roll limit 0.9 rad
         "ROLL would need 1.2000 rad, limits -0.9..0.9"),
        (lambda: fw.set_gain(GainKey("VEL", "YAW", "P"), Gain(1001.0, 0.0, 0.0)), "GAIN", "RANGE", None),
        (lambda: fw.set_telemetry_rate(3.5), "TRATE", "FIELDS", "integer Hz needed"),
        (lambda: fw.set_telemetry_rate(True), "TRATE", "FIELDS", "integer Hz needed"),
        (lambda: fw.set_telemetry_rate(101), "TRATE", "RANGE", "0..100 Hz"),
        (lambda: fw.get_limits("TILT"), "LIM?", "FIELDS", "unknown axis TILT"),
        (lambda: fw.sim_base("PITCH", 0.1, 1.0), "SIM", "UNSUPPORTED", "not a simulator"),
        (lambda: sim_fw.sim_base("TILT", 0.1, 1.0), "SIM", "FIELDS", "unknown axis TILT"),
        (lambda: sim_fw.sim_base("PITCH", 1.5, 1.0), "SIM", "RANGE", "0 <= amp <= 1 rad, 0 < hz <= 10"),
        (lambda: sim_fw.sim_base("PITCH", 0.0, 0.0), "SIM", "RANGE", "0 <= amp <= 1 rad, 0 < hz <= 10"),
    ]


def test_api_rejections_name_the_command_and_code_and_give_a_reason():
    fw, sim_fw = Firmware(), Firmware(sim=FakeSim())
    run(fw, 2)
    for call, command, code, detail in _api_cases(fw, sim_fw):
        exc = rejected(call)
        assert (exc.command, exc.code) == (command, code), (command, code, exc)
        assert isinstance(exc.detail, str) and len(exc.detail) > 3, (command, exc.detail)
        assert detail is None or exc.detail == detail
    assert fw.mode == "IDLE"  # a rejected command changes nothing
    assert sim_fw.sim.calls == []
    fw.set_mode("JPOS")
    exc = rejected(fw.calibrate)
    assert (exc.command, exc.code, exc.detail) == ("CAL", "MODE", "needs IDLE and a still base")
    exc = rejected(lambda: fw.set_gain(GainKey("POS", "ROLL", "N"), Gain(1.0, 0.0, 10.5)))
    assert "Td" in exc.detail or "10.5" in exc.detail  # the reason names the term out of range


def test_every_command_but_stop_is_busy_during_calibration_with_its_own_name():
    fw = Firmware(sim=FakeSim())
    run(fw, 2)
    fw.calibrate()
    key = GainKey("VEL", "ROLL", "P")
    for call, command in [
        (lambda: fw.set_mode("JPOS"), "MODE"), (lambda: fw.set_setpoint("JPOS", (0, 0, 0)), "SP"),
        (lambda: fw.get_gain(key), "GAIN?"), (lambda: fw.set_gain(key, Gain(1.0, 0.0, 0.0)), "GAIN"),
        (fw.save_gains, "SAVE"), (fw.load_gains, "LOAD"), (fw.default_gains, "DEFAULTS"),
        (lambda: fw.set_telemetry_rate(10), "TRATE"), (fw.calibrate, "CAL"),
        (lambda: fw.get_limits("YAW"), "LIM?"), (lambda: fw.sim_base("YAW", 0.1, 1.0), "SIM"),
    ]:
        exc = rejected(call)
        assert (exc.command, exc.code, exc.detail) == (command, "BUSY", "calibration running")
    fw.stop()  # STOP is allowed; calibration goes on
    assert fw.calibrating


def test_sim_base_passes_amplitude_and_frequency_and_a_stop_as_zero():
    fw = Firmware(sim=FakeSim())
    fw.sim_base("roll", 0.2, 1.5)
    fw.sim_base("ROLL", 0.0, 1.5)
    assert fw.sim.calls == [("ROLL", 0.2, 1.5), ("ROLL", 0.0, 0.0)]


def test_save_load_defaults_are_acked_by_name_over_the_uart():
    dev = SimulatedGimbal(seed=3)
    assert ask(dev, "SAVE") == [("ACK", ("SAVE",))]
    assert ask(dev, "LOAD") == [("ACK", ("LOAD",))]
    assert ask(dev, "DEFAULTS") == [("ACK", ("DEFAULTS",))]


# -- $DEFAULTS and $LOAD reach every PID, both loops, both directions ------------------------------
def _odd_gains() -> dict[GainKey, Gain]:
    out = {}
    for i, key in enumerate(all_gain_keys()):
        out[key] = Gain(0.3 + 0.7 * i if key.loop == "VEL" else 5.0 + 3.0 * i, 0.02 + 0.01 * i, 0.0)
    return out


def _response(fw: Firmware) -> list:
    """Duty and velocity reference through a JPOS step each way (P and N sets of both loops)."""
    out = []
    run(fw, 3)
    for sp in ((0.004, -0.004, 0.004), (-0.004, 0.004, -0.004)):
        fw.set_setpoint("JPOS", sp)
        for _ in range(8):
            out.append((run(fw, 1)[0], tuple(fw.omega_ref_rad_s)))
    return out


def test_defaults_restore_the_factory_pids_not_only_the_table():
    reference = _response(Firmware())
    fw = Firmware()
    for key, gain in _odd_gains().items():
        fw.set_gain(key, gain)
    changed = _response(Firmware(nv_store=_store(_odd_gains())))
    assert changed != reference  # the scenario sees the gains
    fw.default_gains()
    fw.set_mode("IDLE")
    assert _response(fw) == reference


def _store(gains) -> NvStore:
    nv = NvStore()
    nv.write(gains)
    return nv


def test_load_restores_the_stored_pids():
    stored = _odd_gains()
    powered_up = _response(Firmware(nv_store=_store(stored)))  # power-up reads the stored set
    fw = Firmware(nv_store=_store(stored))
    fw.default_gains()
    assert _response(Firmware()) != powered_up
    fw.load_gains()
    fw.set_mode("IDLE")
    assert fw.all_gains() == stored
    assert _response(fw) == powered_up


# -- the duty is the rounded permille of the velocity PID output; P/N sets; the limit barrier ------
def _p_only(fw: Firmware, pos=(1.0, 1.0), vel=(0.1, 0.1)) -> None:
    """P-only loops (Ti = Td = 0), gains (P set, N set) per loop: duty = 1000 K_vel K_pos e."""
    for key in all_gain_keys():
        k_p, k_n = pos if key.loop == "POS" else vel
        fw.set_gain(key, Gain(k_p if key.direction == "P" else k_n, 0.0, 0.0))


@pytest.mark.parametrize("fixed_point", [False, True])
@pytest.mark.parametrize("vel,setpoint,duty", [
    (0.1, (0.0512, -0.0512, 0.0568), (5, -5, 6)),          # 5.12, -5.12, 5.68 permille
    (1.0, (0.5004, -0.2006, 0.3006), (500, -201, 301)),     # 500.4 (x 1001 would be 500.9)
])
def test_duty_is_the_rounded_permille_of_the_pid_output(fixed_point, vel, setpoint, duty):
    fw = Firmware(fixed_point=fixed_point)
    _p_only(fw, vel=(vel, vel))
    run(fw, 2)
    fw.set_setpoint("JPOS", setpoint)
    assert run(fw, 1) == [duty]


@pytest.mark.parametrize("fixed_point", [False, True])
def test_each_loop_picks_its_gain_set_by_the_sign(fixed_point):
    fw = Firmware(fixed_point=fixed_point)
    _p_only(fw, pos=(1.0, 2.0), vel=(0.1, 0.3))
    run(fw, 2)
    fw.set_setpoint("JPOS", (0.05, -0.05, 0.02))
    # + error: P sets, 0.1 x 1 x 0.05; - error: N sets, 0.3 x 2 x -0.05 (uart-v1.md: P for >= 0)
    assert run(fw, 1) == [(5, -30, 2)]
    assert fw.omega_ref_rad_s == pytest.approx([0.05, -0.1, 0.02], abs=1e-4)  # IQ24 encoder offset 9e-6 rad


@pytest.mark.parametrize("fixed_point", [False, True])
def test_velocity_reference_is_held_back_near_the_joint_limits(fixed_point):
    fw = Firmware(fixed_point=fixed_point)
    _p_only(fw, pos=(100.0, 100.0))
    theta = (3.0, -0.85, 0.0)             # yaw 0.1 rad below +3.1, roll 0.05 above -0.9
    run(fw, 20, theta)
    th = fw.joint_angles_rad
    fw.set_setpoint("JPOS", (3.1, -0.9, th[2]))  # pitch: no error (its IQ24 angle is not exactly 0)
    run(fw, 1, theta)
    # no faster than 40 1/s x the distance left to the limit (docs/firmware.md)
    top, bottom = 40.0 * (3.1 - th[0]), 40.0 * (-0.9 - th[1])
    assert 100.0 * (3.1 - th[0]) > top and 100.0 * (-0.9 - th[1]) < bottom
    assert fw.omega_ref_rad_s == pytest.approx([top, bottom, 0.0], abs=1e-5)


# -- JVEL and RATE references ---------------------------------------------------------------------
def test_jvel_reference_integrates_the_setpoint_and_stays_within_the_limits():
    fw = Firmware()
    run(fw, 2)
    fw.set_setpoint("JVEL", (0.5, -0.5, 20.0))   # pitch clamped to the 10 rad/s maximum
    run(fw, 10)
    theta_r, omega_r = fw.references
    assert theta_r[0] == pytest.approx(0.05) and theta_r[1] == pytest.approx(-0.05)
    assert theta_r[2] == pytest.approx(1.0)       # 10 x 0.1 rad, at the pitch limit 1.0 rad
    assert omega_r[:2] == pytest.approx((0.5, -0.5))
    fw.set_setpoint("JVEL", (0.0, -10.0, 0.0))
    run(fw, 20)
    assert fw.references[0][1] == pytest.approx(-0.9)  # the roll limit, not beyond
    assert fw.references[0][0] == pytest.approx(0.05)


@pytest.mark.parametrize("fixed_point", [False, True])
def test_rate_joint_rate_reference_is_clamped_both_ways(fixed_point):
    fw = Firmware(fixed_point=fixed_point)
    theta = (0.0, 0.8, 0.0)
    run(fw, 3, theta)
    roll = fw.joint_angles_rad[1]
    fw.set_setpoint("RATE", (10.0, 0.0, 0.0))
    run(fw, 1, theta)
    # J^-1 at roll 0.8: yaw rate 10 / cos(roll) = 14.4 -> 10; pitch -tan(roll) 10 = -10.3 -> -10
    assert math.tan(roll) * 10.0 > 10.0
    assert fw.omega_ref_rad_s == pytest.approx([10.0, 0.0, -10.0], abs=1e-3)  # IQ24: pitch 9e-6 rad off 0
    fw.set_setpoint("RATE", (-10.0, 0.0, 0.0))
    run(fw, 1, theta)
    assert fw.omega_ref_rad_s == pytest.approx([-10.0, 0.0, 10.0], abs=1e-3)


@pytest.mark.parametrize("fixed_point", [False, True])
@pytest.mark.parametrize("mode", ["JVEL", "RATE"])
def test_rate_modes_entered_without_a_setpoint_hold_with_the_position_loop(mode, fixed_point):
    fw = Firmware(fixed_point=fixed_point)
    run(fw, 3)
    fw.set_mode(mode)
    moved = (0.06, 0.0, 0.0)  # pushed away by hand: the position loop pushes back
    run(fw, 30, moved)
    theta = fw.joint_angles_rad[0]
    assert theta > 0.05
    assert fw.theta_ref_rad == pytest.approx([0.0, 0.0, 0.0], abs=1e-5)
    hold = fw.theta_ref_rad[0]
    assert fw.omega_ref_rad_s[0] == pytest.approx(-40.0 * (theta - hold))  # factory POS K = 40
    run(fw, 40, moved)  # the same after the 0.5 s expiry
    assert fw.omega_ref_rad_s[0] == pytest.approx(-40.0 * (fw.joint_angles_rad[0] - hold))


def test_duty_mode_entered_without_a_setpoint_outputs_zero():
    fw = Firmware()
    run(fw, 2)
    fw.set_mode("DUTY")
    assert run(fw, 3) == [(0, 0, 0)] * 3
    assert fw.motors_on


# -- the gain sets and the flash ------------------------------------------------------------------
def test_seed_simulation_gains_are_the_table_3_1_simulation_column():
    table = {("YAW", "P"): (1.5, 0.007), ("YAW", "N"): (1.8, 0.008), ("ROLL", "P"): (0.8, 0.02),
             ("ROLL", "N"): (0.5, 0.02), ("PITCH", "P"): (0.08, 0.005), ("PITCH", "N"): (0.07, 0.005)}
    gains = seed_simulation_gains()
    assert len(gains) == 12
    for (axis, d), (k, ti) in table.items():
        assert gains[GainKey("VEL", axis, d)] == Gain(k, ti, 0.0)
        assert gains[GainKey("POS", axis, d)] == Gain(40.0, 0.0, 0.0)


def test_nv_file_errors_name_the_file_and_the_reason(tmp_path):
    with pytest.raises(ValueError, match=f"non-volatile memory file {tmp_path}: is a directory"):
        NvStore(tmp_path)
    path = tmp_path / "sub" / "nv.json"
    with pytest.raises(ValueError, match="directory .*sub does not exist"):
        NvStore(path)
    (tmp_path / "sub").mkdir()
    nv = NvStore(path)
    (tmp_path / "sub").rmdir()  # the flash's directory vanished after power-up
    with pytest.raises(StorageFailed) as exc:
        nv.write(Firmware().all_gains())
    assert exc.value.command == "SAVE" and exc.value.code == "UNSUPPORTED"
    assert exc.value.detail == f"cannot write {path}: No such file or directory"


# -- ATT: the joint reference follows the base within the limits; the gyro feed-forward ----------
GYRO_LSB_RAD_S = math.radians(2000.0) / 32768  # sign + 15 bits at +/-2000 deg/s


def _reading(theta, gyro_rad_s) -> SensorReading:
    r = still(theta)
    return r._replace(gyro_lsb=tuple(round(g / GYRO_LSB_RAD_S) for g in gyro_rad_s))


@pytest.mark.parametrize("fixed_point", [False, True])
@pytest.mark.parametrize("roll_d,camera_roll_rate,limit", [(0.85, -10.0, 0.9), (-0.85, 10.0, -0.9)])
def test_att_reference_is_clamped_to_the_joint_limits_when_the_base_moves(fixed_point, roll_d, camera_roll_rate,
                                                                          limit):
    fw = Firmware(fixed_point=fixed_point)
    run(fw, 2)
    for yaw in (1.2, -1.2):  # beyond the roll and pitch limits, inside yaw's
        fw.set_setpoint("ATT", (yaw, 0.0, 0.0))
        run(fw, 1)
        assert fw.theta_ref_rad[0] == pytest.approx(yaw, abs=1e-3)
    fw.set_setpoint("ATT", (0.0, roll_d, 0.0))
    run(fw, 1)
    assert fw.theta_ref_rad[1] == pytest.approx(roll_d, abs=1e-3)
    fw.tick(_reading((0.0, 0.0, 0.0), (0.0, camera_roll_rate, 0.0)))  # the camera rolled 0.1 rad away
    assert abs(fw.attitude_rad[1]) > 0.09
    assert fw.theta_ref_rad[1] == limit  # the joint solution is beyond the limit: clamped (clar. 16)


@pytest.mark.parametrize("fixed_point", [False, True])
def test_att_feed_forward_cancels_the_measured_camera_rate(fixed_point):
    """With the position loop off (K = 0) the ATT velocity reference is the feed-forward
    Omega - J^-1(theta) Phi_f: the joint rates that undo the camera rate the gyro measures."""
    fw = Firmware(fixed_point=fixed_point)
    for key in all_gain_keys():
        if key.loop == "POS":
            fw.set_gain(key, Gain(0.0, 0.0, 0.0))
    theta, phi = (0.0, 0.3, -0.4), (0.5, -0.3, 0.2)   # camera rates yaw (z3), roll (x3), pitch (y3)
    run(fw, 5, theta)
    fw.set_mode("ATT")
    for _ in range(40):
        fw.tick(_reading(theta, phi))
    th = fw.joint_angles_rad
    measured = fw.gyro_rad_s
    w = np.array(fw.omega_ref_rad_s)
    # J(theta): body rates of frame 3 per unit joint rate, by central differences of Rz Rx Ry
    h = 1e-6
    r0 = Rotation.from_euler("ZXY", th).as_matrix()
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        dr = (Rotation.from_euler("ZXY", np.add(th, d)).as_matrix()
              - Rotation.from_euler("ZXY", np.subtract(th, d)).as_matrix()) / (2 * h)
        s = r0.T @ dr
        cols.append((s[1, 0], s[2, 1], s[0, 2]))  # (z, x, y) = (yaw, roll, pitch)
    jac = np.array(cols).T
    assert jac @ (-w) == pytest.approx(measured, abs=1e-4)
    assert np.abs(w).min() > 0.05


@pytest.mark.parametrize("fixed_point", [False, True])
def test_a_zero_joint_rate_reference_uses_the_positive_velocity_gains(fixed_point):
    fw = Firmware(fixed_point=fixed_point)
    _p_only(fw, vel=(0.5, 1.0))
    run(fw, 3)
    fw.set_setpoint("JVEL", (0.0, 0.0, 0.0))
    n = 512
    for _ in range(6):  # yaw turns one count a tick: omega about +0.6 rad/s, omega_r exactly 0
        n += 1
        duty = fw.tick(SensorReading(0.0, (n, 512, 512), (0, 0, 0), (0.0, 0.0, -9.81), 0.0))
    om = fw.joint_rates_rad_s[0]
    assert om > 0.3 and fw.omega_ref_rad_s[0] == 0.0
    assert duty[0] == pytest.approx(-500.0 * om, abs=1.0)  # the P set, K 0.5 (the N set would give -1000 om)


# -- mode entry and STOP ----------------------------------------------------------------------------
def test_entering_duty_clears_the_rate_reference():
    fw = Firmware()
    run(fw, 2)
    fw.set_setpoint("JPOS", (0.1, -0.1, 0.1))
    run(fw, 3)
    assert min(abs(w) for w in fw.omega_ref_rad_s) > 0.1
    fw.set_setpoint("DUTY", (100, 0, 0))
    run(fw, 2)
    assert fw.omega_ref_rad_s == [0.0, 0.0, 0.0]
    assert fw.motor_permille == [100, 0, 0]


def test_stop_turns_the_motors_off_at_once_not_at_the_next_tick():
    fw = Firmware()
    run(fw, 2)
    fw.set_setpoint("DUTY", (500, -500, 200))
    run(fw, 2)
    fw.set_mode("JPOS")  # another mode keeps its last output until its first tick
    fw.set_setpoint("DUTY", (500, -500, 200))
    run(fw, 1)
    fw.stop()
    assert fw.motor_permille == [0, 0, 0] and fw.mode == "IDLE"


def test_duty_of_full_scale_is_accepted():
    fw = Firmware()
    run(fw, 2)
    fw.set_setpoint("DUTY", (1000, -1000, 0))  # uart-v1.md: -1000..1000 permille, both ends included
    assert run(fw, 1) == [(1000, -1000, 0)]


def test_status_sentence_fields():
    fw = Firmware(vbat_v=16.8)
    uart = FirmwareUart(fw)
    run(fw, 100)
    assert uart.encode_s() == encode_frame("S", ("100", "IDLE", "0", "16800", "0", "0"))
    fw.set_mode("JPOS")
    fw.rx_bad, fw.tx_drop = 2**32 + 5, 7  # cumulative, unsigned 32-bit, wrapping (clarification 10)
    assert uart.encode_s() == encode_frame("S", ("100", "JPOS", "1", "16800", "5", "7"))


def test_encoder_filters_have_the_seeds_weights_by_default():
    """(3.7) theta = theta/2 + theta_raw/2, (3.8) omega = 3/4 omega + 1/4 omega_raw."""
    fw = Firmware()
    fw.tick(SensorReading(0.0, (512, 512, 512), (0, 0, 0), (0.0, 0.0, -9.81), 0.0))
    fw.tick(SensorReading(0.0, (522, 512, 512), (0, 0, 0), (0.0, 0.0, -9.81), 0.0))
    step = 10 * 2 * math.pi / 1024
    assert fw.joint_angles_rad[0] == pytest.approx(step / 2)
    assert fw.joint_rates_rad_s[0] == pytest.approx(step * 100 / 4)


def test_the_filtered_gyro_starts_at_zero():
    fw = Firmware()
    fw.set_setpoint("RATE", (0.0, 0.0, 0.0))
    run(fw, 1)
    assert fw.omega_ref_rad_s == [0.0, 0.0, 0.0]


def test_the_flash_keeps_every_term_of_every_gain(tmp_path):
    gains = {key: Gain(1.0 + i, 0.01 * i, 0.001 * (i + 1)) for i, key in enumerate(all_gain_keys())}
    NvStore(tmp_path / "nv.json").write(gains)
    assert NvStore(tmp_path / "nv.json").read() == gains


# -- the UART layer's order of checks (plant/fw_uart.py): BUSY and UNSUPPORTED before the grammar ----
def test_busy_comes_before_the_grammar_and_covers_sim_truth():
    dev = SimulatedGimbal(seed=3)
    assert ask(dev, "CAL") == []
    assert ask(dev, "MODE", "FLY") == [("NAK", ("MODE", "BUSY"))]
    assert ask(dev, "SIM", "TRUTH", "0") == [("NAK", ("SIM", "BUSY"))]
    assert dev.firmware.sim.truth_enabled


def test_sim_on_hardware_is_unsupported_whatever_its_fields():
    uart = FirmwareUart(Firmware())
    for fields in (("BASE", "PITCH", "5", "1"), ("TRUTH", "1"), ("SHAKE",)):
        (frame,) = FrameDecoder().feed(encode_frame("SIM", fields))
        assert uart.handle(frame) == encode_frame("NAK", ("SIM", "UNSUPPORTED"))


def test_every_handler_failure_is_counted(monkeypatch):
    fw = Firmware()
    uart = FirmwareUart(fw)

    def broken(*_a):
        raise RuntimeError("bug")

    monkeypatch.setattr(fw, "get_limits", broken)
    (frame,) = FrameDecoder().feed(encode_frame("LIM?", ("YAW",)))
    for n in (1, 2, 3):
        assert uart.handle(frame) == encode_frame("NAK", ("LIM?", "UNSUPPORTED"))
        assert uart.errors == n


def test_idle_references_are_the_present_angles_and_zero_rates():
    fw = Firmware()
    run(fw, 3, (0.2, -0.1, 0.3))
    theta_r, omega_r = fw.references
    assert theta_r == pytest.approx(fw.joint_angles_rad) and omega_r == (0.0, 0.0, 0.0)
