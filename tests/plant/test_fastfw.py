"""The compiled float tick (``plant.fastfw``) equals the reference ``Firmware.tick`` bit for bit.

The reference and the compiled firmware get the same readings and the same commands, in one
process, and every output and every piece of state is compared after every tick with ``==``
and by ``repr`` (so ``-0.0`` against ``0.0`` and ``1`` against ``1.0`` fail too).
"""

import math
import random

import numba
import numpy as np
import pytest

from plant import estimator, fastfw_kernel, firmware
from plant.device import SimulatedGimbal
from plant.fastfw import FastFirmware, make_firmware
from plant.simulator import SensorReading, Simulator
from protocol.errors import CommandRejected
from protocol.types import MODES, Gain, GainKey


def snapshot(fw) -> tuple:
    """Everything the tick reads or writes, as Python values."""
    imu = fw.imu
    return (
        fw.tick_count, fw.mode, tuple(fw.motor_permille), tuple(fw.theta_ref_rad), tuple(fw.omega_ref_rad_s),
        tuple(fw._phi_f), tuple(fw._omega_sp), tuple(fw._duty_sp), fw._rate_active, fw._sp_tick,
        tuple(fw._alpha_d), tuple(fw._r_d),
        tuple((ch._n_prev, ch._unw, ch.theta, ch.omega) for ch in fw.enc),
        tuple(imu.alpha_rad), tuple(imu.rate_rad_s), tuple(imu.bias_rad_s), tuple(imu._euler_rate), imu._started,
        imu._cal_left, tuple(imu._cal_sum),
        tuple((pid.coef_p, pid.coef_n, pid.I, pid.a) for pid in (*fw._pos, *fw._vel)),
    )


def assert_same(ref, fast, where) -> None:
    a, b = snapshot(ref), snapshot(fast)
    assert a == b, where
    assert repr(a) == repr(b), where


def plain(r: SensorReading) -> SensorReading:
    """``r`` in Python numbers, as the compiled sensor read returns it."""
    return SensorReading(float(r.t_s), tuple(map(int, r.encoder_counts)), tuple(map(int, r.gyro_lsb)),
                         tuple(map(float, r.accel_m_s2)), float(r.mag_yaw_rad))


@pytest.fixture(autouse=True)
def python_number_readings(monkeypatch):
    """Under ``NUMBA_DISABLE_JIT=1`` (the mutation run's ``fastfw`` target) the sensor read is
    plain Python and returns numpy scalars, which would make the reference's state numpy
    scalars and its ``repr`` differ from the compiled tick's; the reading is then converted
    to the Python numbers the compiled read gives (with the JIT on, nothing changes)."""
    if numba.config.DISABLE_JIT:
        read = Simulator.read_sensors
        monkeypatch.setattr(Simulator, "read_sensors", lambda self: plain(read(self)))


class Pair:
    """A reference and a compiled firmware on one simulated gimbal; the reference drives it."""

    def __init__(self, seed: int = 3) -> None:
        self.dev = SimulatedGimbal(seed=seed)
        self.ref = self.dev.firmware
        self.fast = FastFirmware.from_params(self.dev.params, sim=self.dev)
        assert type(self.ref) is firmware.Firmware
        self.cal_done = [0, 0]
        self.duty_seen: set[int] = set()

    def both(self, method: str, *args) -> None:
        """The same command on both; both accept it or both reject it with the same code."""
        outcomes = []
        for i, fw in enumerate((self.ref, self.fast)):
            try:
                if method == "calibrate":
                    fw.calibrate(lambda i=i: self.cal_done.__setitem__(i, self.cal_done[i] + 1))
                else:
                    getattr(fw, method)(*args)
                outcomes.append(None)
            except CommandRejected as exc:
                outcomes.append((exc.command, exc.code))
        assert outcomes[0] == outcomes[1], (method, args)

    def run(self, ticks: int) -> None:
        sim = self.dev.sim
        for _ in range(ticks):
            sim.step(10)
            reading = sim.read_sensors()
            d_ref = self.ref.tick(reading)
            d_fast = self.fast.tick(reading)
            assert d_ref == d_fast and repr(d_ref) == repr(d_fast)
            self.duty_seen.update(d_ref)
            assert_same(self.ref, self.fast, self.ref.tick_count)
            sim.set_duty_permille(d_ref)


def test_the_compiled_tick_is_the_reference_tick_in_every_mode():
    p = Pair()
    p.run(3)
    p.both("calibrate")
    p.run(120)
    assert p.cal_done == [1, 1]
    # JPOS steps both ways (both PID directions), large enough to saturate the velocity loop
    p.both("set_gain", GainKey("POS", "YAW", "N"), Gain(7.0, 0.0, 0.0))
    p.both("set_gain", GainKey("VEL", "PITCH", "N"), Gain(0.7, 0.02, 0.0005))
    p.both("set_setpoint", "JPOS", (1.5, -0.6, 0.8))
    p.run(150)
    p.both("set_setpoint", "JPOS", (-1.5, 0.6, -1.2))
    p.run(150)
    p.both("set_gain", GainKey("VEL", "YAW", "P"), Gain(0.9, 0.0, 0.001))  # Ti = 0: no integral
    p.both("set_gain", GainKey("POS", "ROLL", "P"), Gain(5.0, 0.3, 0.01))   # an integrating position loop
    p.both("set_setpoint", "JPOS", (0.2, 0.1, -0.1))
    p.run(100)
    # ATT under base motion on all three axes
    p.both("sim_base", "PITCH", 0.1, 2.0)
    p.both("sim_base", "ROLL", 0.05, 3.0)
    p.both("sim_base", "YAW", 0.2, 1.0)
    p.both("set_setpoint", "ATT", (0.1, 0.05, -0.1))
    p.run(200)
    p.both("set_setpoint", "ATT", (3.0, 0.0, 0.0))  # out of reach: RANGE on both
    # RATE (one setpoint beyond the 10 rad/s clamp), kept alive, then expired into a hold
    for _ in range(5):
        p.both("set_setpoint", "RATE", (0.3, -0.1, 0.2))
        p.run(20)
    p.both("set_setpoint", "RATE", (25.0, 0.0, -25.0))
    p.run(80)
    p.both("sim_base", "YAW", 0.0, 1.0)
    p.both("sim_base", "ROLL", 0.0, 3.0)
    p.both("sim_base", "PITCH", 0.0, 2.0)
    # JVEL into the roll limit (the barrier), expiring
    for _ in range(4):
        p.both("set_setpoint", "JVEL", (0.5, 3.0, -0.4))
        p.run(30)
    p.run(60)
    # DUTY, expiring to zero; STOP; mode switches by $MODE
    p.both("set_setpoint", "DUTY", (300, -250, 120))
    p.run(70)
    p.both("stop")
    p.run(20)
    p.both("set_mode", "JPOS")
    p.run(30)
    p.both("default_gains")
    p.both("set_mode", "JVEL")
    p.run(20)
    p.both("set_mode", "RATE")
    p.run(20)
    p.both("set_mode", "IDLE")
    p.both("calibrate")
    p.run(110)
    p.both("set_setpoint", "ATT", (0.0, 0.1, 0.1))
    p.run(100)
    assert p.cal_done == [2, 2]
    assert {1000, -1000} <= p.duty_seen  # the velocity loop saturated both ways (anti-windup)
    assert p.ref.mode == p.fast.mode == "ATT"


def _random_reading(rng: random.Random, t: float) -> SensorReading:
    g = 9.81 if rng.random() < 0.7 else rng.uniform(0.0, 20.0)  # sometimes an untrusted accelerometer
    d = [rng.gauss(0, 1) for _ in range(3)]
    n = math.sqrt(sum(x * x for x in d)) or 1.0
    return SensorReading(t, tuple(rng.randrange(1024) for _ in range(3)),
                         tuple(rng.randint(-32768, 32767) for _ in range(3)),
                         tuple(g * x / n for x in d), rng.uniform(-10.0, 10.0))


@pytest.mark.parametrize("mode", ["JPOS", "JVEL", "ATT", "RATE", "DUTY"])
def test_the_compiled_tick_is_the_reference_on_random_readings(mode):
    """Arbitrary readings (wrapping counts, full-scale gyro words, untrusted accelerometer)."""
    rng = random.Random(mode)
    ref, fast = firmware.Firmware(), FastFirmware()
    for tick in range(400):
        if tick % 37 == 1:
            values = (rng.uniform(-900, 900) for _ in range(3)) if mode == "DUTY" else (
                rng.uniform(-2, 2) for _ in range(3))
            vals = tuple(values)
            for fw in (ref, fast):
                try:
                    fw.set_setpoint(mode, vals)
                except CommandRejected:
                    pass
        if tick % 91 == 5:
            key = GainKey(rng.choice(("POS", "VEL")), rng.choice(("YAW", "ROLL", "PITCH")), rng.choice("PN"))
            gain = Gain(rng.uniform(0.1, 5.0), rng.choice((0.0, rng.uniform(0.01, 1.0))), rng.uniform(0, 0.01))
            ref.set_gain(key, gain)
            fast.set_gain(key, gain)
        r = _random_reading(rng, tick * 0.01)
        assert ref.tick(r) == fast.tick(r)
        assert_same(ref, fast, tick)


def test_the_kernels_helpers_are_the_references_on_awkward_numbers():
    rng = random.Random(5)
    xs = [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, -2 * math.pi, 1e-300, -1e-300, 1e17, -1e17, 3 * math.pi]
    xs += [rng.uniform(-50, 50) for _ in range(2000)]
    for x in xs:
        assert repr(fastfw_kernel._wrap(x)) == repr(estimator.wrap(x))
    for _ in range(2000):
        v = [rng.uniform(-4, 4) for _ in range(5)]
        assert fastfw_kernel._jinv_apply(*v) == estimator.jinv_apply(*v)
        assert fastfw_kernel._rot(*v[:3]) == estimator.rot_zxy(*v[:3])
    assert fastfw_kernel._jinv_apply(math.pi / 2, 0.3, 1.0, 2.0, 3.0) == estimator.jinv_apply(math.pi / 2, 0.3,
                                                                                              1.0, 2.0, 3.0)
    for x in [0.5, 1.5, 2.5, -0.5, -1.5, 999.5, -999.5, 0.49999999999999994]:
        assert int(np.rint(x)) == round(x)


def test_the_kernels_constants_are_the_firmwares():
    k = fastfw_kernel
    assert (k.EXPIRY_TICKS, k.MAX_JOINT_RATE_RAD_S, k.LIMIT_GAIN_1_S, k.TICK_S, k.ACCEL_TRUST) == (
        firmware.EXPIRY_TICKS, firmware.MAX_JOINT_RATE_RAD_S, firmware.LIMIT_GAIN_1_S, firmware.TICK_S,
        estimator.ACCEL_TRUST)
    assert MODES[k.IDLE] == "IDLE" and MODES[k.DUTY] == "DUTY" and MODES[k.ATT] == "ATT"
    assert estimator.GATE_COUNTS == 1  # the kernel's gate is |dn| >= 1


def test_make_firmware_picks_the_compiled_tick_for_float_only(monkeypatch):
    assert type(make_firmware()) is FastFirmware
    assert type(make_firmware(fixed_point=True)) is firmware.Firmware
    monkeypatch.setenv("KARDAN_FASTFW", "0")
    assert type(make_firmware()) is firmware.Firmware
    with pytest.raises(ValueError, match="IQ24"):
        FastFirmware(fixed_point=True)


def test_the_batch_links_fused_tick_is_the_reference_loop(monkeypatch):
    """``DirectGimbal`` with the compiled tick (read + firmware + duty in one call, state pulled
    and pushed around commands, ``$CAL`` and listeners) against its reference loop."""
    from app.core.links.direct import DirectClient

    monkeypatch.setenv("KARDAN_FASTFW", "0")
    ref = DirectClient(seed=9)
    monkeypatch.setenv("KARDAN_FASTFW", "1")
    fast = DirectClient(seed=9)
    assert type(ref.device.firmware) is firmware.Firmware and type(fast.device.firmware) is FastFirmware
    events: list[list] = [[], []]
    for c in (ref, fast):
        c.add_listener(c.series_collector())
        c.device.sim.set_state((0.1, -0.05, 0.2))

    def both(method: str, *args, ticks: int = 0) -> None:
        for c in (ref, fast):
            getattr(c, method)(*args)
            if ticks:
                c.wait_ticks(ticks)
        assert ref.device.telemetry_log == fast.device.telemetry_log
        assert repr(ref.device.telemetry_log) == repr(fast.device.telemetry_log)
        assert ref.device.truth_log == fast.device.truth_log
        assert ref.device.sim._S.tobytes() == fast.device.sim._S.tobytes()
        assert_same(ref.device.firmware, fast.device.firmware, method)

    both("set_telemetry_rate", 100)
    both("calibrate", ticks=30)
    both("set_setpoint", "JPOS", (0.8, -0.4, 0.5), ticks=120)
    both("set_gain", GainKey("VEL", "ROLL", "N"), Gain(0.6, 0.04, 0.0), ticks=5)
    both("sim_base", "PITCH", 0.1, 2.0)
    both("set_setpoint", "ATT", (0.1, 0.05, -0.1), ticks=150)
    for i, c in enumerate((ref, fast)):  # a listener: typed samples and status, pulled state
        c.add_listener(lambda event, sample, i=i: events[i].append((event, sample)))
    both("set_setpoint", "RATE", (0.3, 0.0, 0.1), ticks=90)
    both("set_telemetry_rate", 33)
    both("set_setpoint", "JVEL", (0.5, -0.3, 0.2), ticks=70)
    both("set_setpoint", "DUTY", (100, -50, 30), ticks=60)
    both("stop", ticks=20)
    assert events[0] == events[1] and repr(events[0]) == repr(events[1])
    assert any(e == "status" for e, _ in events[1]) and any(e == "telemetry" for e, _ in events[1])


def test_the_direct_links_row_log_grows_searches_and_reads_back_typed_rows():
    from app.core.links.rowlog import RowLog

    log = RowLog(4, (0, 3), capacity=2)
    for t in range(5):
        if t % 2:
            log.append((t * 10, -0.0, t + 0.5, -t))
        else:
            i = log.slot()
            log.buf[i] = (t * 10, 1e300, -1.5, 7)
            log.commit()
    assert len(log) == 5 and log.buf.shape[0] == 8
    rows = log.rows()
    assert rows[1] == (10, -0.0, 1.5, -1) and repr(rows[1]) == "(10, -0.0, 1.5, -1)"
    assert repr(rows[4]) == "(40, 1e+300, -1.5, 7)"
    assert [log.search(t) for t in (-5, 0, 1, 10, 11, 40, 41)] == [0, 0, 1, 1, 2, 4, 5]
    assert log.search(10, lo=3) == 3 and log.last_tick() == 40
    assert log.array(3).tolist() == [[30.0, -0.0, 3.5, -3.0], [40.0, 1e300, -1.5, 7.0]]


@pytest.mark.parametrize("kw", [
    dict(encoder_counts=256, ema_theta=0.3, ema_omega=0.6, gyro_ema=1.0, vbat_v=14.0),
    dict(encoder_counts=4096, gyro_lsb_rad_s=math.radians(500.0) / 32768, encoder_offset_rad=0.0, tick0=0xFFFFFF00),
])
def test_the_compiled_tick_takes_the_firmwares_constants(kw):
    """Sensor and filter constants as ``kardan robust`` varies them (encoder bits, gyro scale),
    and the 32-bit tick counter wrapping during an expiry."""
    rng = random.Random(repr(kw))
    ref, fast = firmware.Firmware(**kw), FastFirmware(**kw)
    for tick in range(300):
        if tick % 60 == 2:
            mode = ("JPOS", "ATT", "JVEL", "RATE", "DUTY")[tick // 60]
            vals = tuple(rng.uniform(-300, 300) if mode == "DUTY" else rng.uniform(-0.3, 0.3) for _ in range(3))
            for fw in (ref, fast):
                try:
                    fw.set_setpoint(mode, vals)
                except CommandRejected:
                    pass
        r = _random_reading(rng, tick * 0.01)
        counts = tuple(n * kw["encoder_counts"] // 1024 for n in r.encoder_counts)
        r = r._replace(encoder_counts=counts)
        assert ref.tick(r) == fast.tick(r)
        assert_same(ref, fast, tick)
