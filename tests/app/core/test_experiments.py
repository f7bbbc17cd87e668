"""The test engine against a fake first-order gimbal (analytic answers) and the simulated gimbal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core import experiments as ex
from protocol.client import GimbalClient
from protocol.errors import Unsupported
from protocol.types import DeviceInfo, Gain, ReferenceSample, TelemetrySample
from tests.support.paths import REPO_ROOT

DT = 0.01
#: the fake gimbal sends its exact joint angle: no (3.7) encoder filter for the analysis to undo
RAW_THETA = {"theta_ema": 1.0}


class FakeGimbal(GimbalClient):
    """A deterministic gimbal: each joint follows its reference through y_k = a y_(k-1) + (1-a) u_k.

    JPOS/ATT track angles with time constant ``tau_s``; JVEL tracks rates and expires 0.5 s
    after the last setpoint, like the device.  ``sim_base`` moves the base about one axis;
    in ATT the joints cancel it through the same lag, so the camera residual is
    (1 - G(z)) times the base motion.  Telemetry is emitted synchronously in ``wait_ticks``.
    """

    protocol_name = "fake"

    def __init__(self, tau_s=0.1, *, base_supported=True):
        super().__init__()
        self.a = math.exp(-DT / tau_s)
        self.tick = 0
        self.theta = np.zeros(3)
        self.omega = np.zeros(3)
        self.mode, self.sp = "IDLE", np.zeros(3)
        self.sp_tick = 0
        self.base = (0, 0.0, 1.0, 0)  # axis, amp, hz, start tick
        self.base_supported = base_supported
        self.sent = []

    def _base(self, tick):
        i, amp, hz, t0 = self.base
        b = np.zeros(3)
        b[i] = amp * math.sin(2 * math.pi * hz * (tick - t0) * DT)
        return b

    def _step(self):
        self.tick += 1
        b = self._base(self.tick)
        if self.mode == "JVEL" and self.tick - self.sp_tick > 50:
            self.sp = np.zeros(3)  # expired
        if self.mode in ("JPOS", "ATT"):
            ref = self.sp - b if self.mode == "ATT" else self.sp
            new = self.a * self.theta + (1 - self.a) * ref
            self.omega = (new - self.theta) / DT
            self.theta = new
        elif self.mode == "JVEL":
            self.omega = self.a * self.omega + (1 - self.a) * self.sp
            self.theta = self.theta + self.omega * DT
        att = b + self.theta  # single-axis motions compose additively
        self._emit("telemetry", TelemetrySample(self.tick, tuple(self.theta), tuple(self.omega), (0.0,) * 3,
                                                tuple(att), (0.0,) * 3))
        ref_theta = self.sp if self.mode == "JPOS" else self.theta
        ref_omega = self.sp if self.mode == "JVEL" else np.zeros(3)
        self._emit("reference", ReferenceSample(self.tick, tuple(ref_theta), tuple(ref_omega)))

    # commands
    def set_setpoint(self, mode, values):
        self.sent.append((self.tick, mode, tuple(values)))
        if mode != self.mode:
            self.omega = np.zeros(3) if mode != "JVEL" else self.omega
        self.mode, self.sp, self.sp_tick = mode, np.array(values, float), self.tick
        self._step()  # a command takes a tick to be answered

    def sim_base(self, axis, amplitude_rad, freq_hz):
        if not self.base_supported:
            raise Unsupported("SIM", "hardware")
        self.base = (("YAW", "ROLL", "PITCH").index(axis), amplitude_rad, freq_hz, self.tick)

    def wait_ticks(self, n, timeout_s=10.0):
        for _ in range(n):
            self._step()
        return self.tick

    @property
    def last_tick(self):
        return self.tick

    def set_telemetry_rate(self, hz):
        pass

    def close(self):
        pass

    connected = True

    def ping(self):
        return DeviceInfo(1, "fake")

    def set_mode(self, mode):
        self.mode = mode

    def stop(self):
        self.mode = "IDLE"

    def get_gain(self, key):
        return Gain(1.0, 0.0)

    def set_gain(self, key, gain):
        pass

    def save_gains(self):
        pass

    def load_gains(self):
        pass

    def default_gains(self):
        pass


def test_position_step_on_a_first_order_gimbal_has_its_analytic_rise_time():
    tau = 0.1
    eng = ex.TestEngine(FakeGimbal(tau))
    spec = ex.TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.5, duration_s=2.0,
                       limits={"rise_time_s": {"max": 0.3}, "overshoot_pct": {"max": 1.0}})
    r = eng.run(spec)
    # the discrete lag sampled at 100 Hz is y_k = 1 - a^k = 1 - exp(-t_k/tau) exactly
    assert r.metrics["rise_time_s"] == pytest.approx(tau * math.log(9), abs=2e-3)
    assert r.metrics["settling_time_s"] == pytest.approx(tau * math.log(50), abs=2e-3)
    assert r.metrics["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    assert r.metrics["steady_state_error_deg"] == pytest.approx(0.0, abs=1e-2)
    assert r.metrics["amplitude_deg"] == pytest.approx(math.degrees(0.5))
    assert r.passed
    tight = ex.TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.5, limits={"rise_time_s": {"max": 0.1}})
    bad = eng.run(tight)
    assert not bad.passed and "rise_time_s" in bad.failures[0]


def test_velocity_step_keeps_the_setpoint_alive_past_the_device_expiry():
    fake = FakeGimbal(0.05)
    r = ex.TestEngine(fake).run(ex.TestSpec("step", axis="yaw", loop="vel", amplitude_rad=0.5, duration_s=2.0))
    # without re-sending every 0.25 s the fake would drop to 0 rad/s after 0.5 s
    assert r.metrics["final_value_deg_s"] == pytest.approx(math.degrees(0.5), rel=1e-3)
    resend = [t for t, mode, v in fake.sent if mode == "JVEL" and v[0] == 0.5]
    assert len(resend) >= 2.0 / 0.25 - 1 and max(np.diff(resend)) <= ex.KEEPALIVE_TICKS + 1
    # the rate step started from the pose that fits the travel: -0.5 rad (half of 1 rad)
    assert fake.sent[0][1:] == ("JPOS", (-0.5, 0.0, 0.0))


def _residual_gain(a, f):
    z1 = np.exp(-1j * 2 * np.pi * f * DT)
    return abs(a * (1 - z1) / (1 - a * z1)), np.angle(a * (1 - z1) / (1 - a * z1))


def test_stabilise_attenuation_matches_the_residual_transfer_function():
    tau = 0.05
    fake = FakeGimbal(tau)
    r = ex.TestEngine(fake).run(ex.TestSpec("stabilise", axis="pitch", params=RAW_THETA, amplitude_rad=math.radians(10),
                                            freq_hz=2.0, limits={"attenuation_db": {"min": 3}}))
    mag, phase = _residual_gain(fake.a, 2.0)
    assert r.metrics["attenuation_db"] == pytest.approx(-20 * math.log10(mag), abs=0.02)
    assert r.metrics["phase_deg"] == pytest.approx(math.degrees(phase), abs=0.5)
    assert r.metrics["base_amplitude_deg"] == pytest.approx(10.0, rel=1e-3)
    assert r.metrics["residual_peak_deg"] == pytest.approx(10.0 * mag, rel=0.02)
    assert r.passed
    assert fake.base[1] == 0.0  # the base was stopped afterwards


def test_sweep_rows_follow_the_analytic_bode_magnitude():
    fake = FakeGimbal(0.05)
    r = ex.TestEngine(fake).run(ex.TestSpec("sweep", axis="yaw", params=RAW_THETA, amplitude_rad=0.1,
                                            freqs_hz=(3.0, 0.5, 1.0),
                                            duration_s=2.0))
    assert [row["freq_hz"] for row in r.rows] == [0.5, 1.0, 3.0]
    for row in r.rows:
        mag, _ = _residual_gain(fake.a, row["freq_hz"])
        assert row["magnitude_db"] == pytest.approx(20 * math.log10(mag), abs=0.05)
    assert r.rows[0]["magnitude_db"] < r.rows[-1]["magnitude_db"]  # low frequencies are rejected better


def test_stabilise_on_hardware_measures_the_hand_moved_base(monkeypatch):
    fake = FakeGimbal(0.05, base_supported=False)
    # the "operator" shakes the base: emulate by setting the base directly when asked
    eng = ex.TestEngine(fake)
    fake.base = (1, 0.1, 1.5, 0)
    r = eng.run(ex.TestSpec("stabilise", axis="roll", amplitude_rad=0.1, freq_hz=1.5, params=RAW_THETA))
    assert "by hand" in eng.notes[0]
    assert r.metrics["base_amplitude_deg"] == pytest.approx(math.degrees(0.1), rel=1e-3)


def test_test_file_errors_name_file_test_and_key(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text('[[test]]\nkind = "step"\naxis = "pitch"\nampltude_deg = 10\n')
    with pytest.raises(ex.TestDefinitionError, match=r"t.toml test 1 .*unknown key.*ampltude_deg"):
        ex.load_test_file(p)
    p.write_text('[[test]]\nkind = "step"\naxis = "tilt"\namplitude_deg = 10\n')
    with pytest.raises(ex.TestDefinitionError, match="unknown axis 'tilt'"):
        ex.load_test_file(p)
    p.write_text("[[test]\n")
    with pytest.raises(ex.TestDefinitionError, match="bad TOML"):
        ex.load_test_file(p)
    p.write_text('[[test]]\nkind = "stabilise"\naxis = "yaw"\nfreq_hz = 12\namplitude_deg = 10\n')
    with pytest.raises(ex.TestDefinitionError, match="0..10 Hz"):
        ex.load_test_file(p)
    p.write_text('[[test]]\nkind = "step"\namplitude_deg = 10\nlimits = { rise_time_s = "fast" }\n')
    with pytest.raises(ex.TestDefinitionError, match="rise_time_s"):
        ex.load_test_file(p)


@pytest.mark.parametrize(("text", "match"), [
    ("test = [1, 2]\n", r"t.toml test 1 \(\?\): a \[\[test\]\] must be a table"),
    ('[[test]]\nkind = "step"\naxis = "pitch"\namplitude_deg = 1e9\n', r"t.toml test 1 .*wider than the pitch joint"),
    ('[[test]]\nkind = "step"\naxis = "pitch"\namplitude_deg = 90\n', r"from level leaves the pitch joint range"),
    ('[[test]]\nkind = "step"\naxis = "pitch"\n', r"amplitude_deg is missing"),
    ('[[test]]\nkind = "stabilise"\naxis = "pitch"\nfreq_hz = 5\n', r"amplitude_deg is missing"),
    ('[[test]]\nkind = "stabilise"\naxis = "pitch"\namplitude_deg = 10\n', r"freq_hz is missing"),
    ('[[test]]\nkind = "step"\namplitude_deg = true\n', r"amplitude_deg must be a finite number, got True"),
    ('[[test]]\nkind = "step"\namplitude_deg = nan\n', r"amplitude_deg must be a finite number"),
    ('[[test]]\nkind = "step"\namplitude_deg = 10\nduration_s = "3"\n', r"duration_s must be a finite number"),
    ('[[test]]\nkind = 3\n', r"kind must be a string"),
    ('[[test]]\nkind = "wobble"\n', r"unknown test kind 'wobble'; use step, stabilise, sweep, hold"),
    ('meta = 1\n[[test]]\nkind = "hold"\n', r"\[meta\] must be a table"),
])
def test_bad_test_files_give_one_line_naming_file_test_and_key(tmp_path, text, match):
    p = tmp_path / "t.toml"
    p.write_text(text)
    with pytest.raises(ex.TestDefinitionError, match=match) as info:
        ex.load_test_file(p)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("data", ['[[test]]\nkind = "hold"\n'.encode("utf-16"), b"\x00\xff\xfe binary \x80"])
def test_binary_or_utf16_test_file_names_the_file(tmp_path, data):
    p = tmp_path / "t.toml"
    p.write_bytes(data)
    with pytest.raises(ex.TestDefinitionError, match=r"t.toml: not UTF-8 text"):
        ex.load_test_file(p)


def test_limits_semantics():
    m = {"a": 1.0, "b": -3.0, "c": float("nan")}
    assert ex.check_limits(m, {"a": {"max": 1.0}, "b": {"abs_max": 3.0}}) == []
    fails = ex.check_limits(m, {"a": {"min": 2}, "b": {"abs_max": 2}, "c": {"max": 1}, "d": {"max": 1}})
    assert len(fails) == 4 and "not reached" in fails[2] and "not measured" in fails[3]


@pytest.fixture(scope="module")
def seed_run():
    from app.core.links import open_client

    _meta, specs = ex.load_test_file(REPO_ROOT / "assets/tests/seed.toml")

    def run():
        client = open_client("sim", seed=0, record=False)
        try:
            return ex.TestEngine(client).run_all(specs)
        finally:
            client.close()

    return run(), run()


def test_seed_file_passes_on_the_simulated_gimbal(seed_run):
    first, _ = seed_run
    failed = [(r.spec.name, r.failures) for r in first if not r.passed]
    assert not failed
    assert len(first) == 15


def test_seed_file_numbers_are_stable_for_a_fixed_seed(seed_run):
    first, second = seed_run
    for a, b in zip(first, second, strict=True):
        assert a.metrics == pytest.approx(b.metrics, nan_ok=True), a.spec.name
