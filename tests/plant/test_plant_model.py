"""The plant physics against the seed, the errata and independent formulations."""

import math

import numpy as np
import pytest

from plant import dynamics as dyn
from plant import fastmodel as fm
from plant import kinematics as kin
from plant.params import load_params
from plant.simulator import Simulator

G_LEVEL = np.array([0.0, 0.0, 9.81])


@pytest.fixture(scope="module")
def params():
    return load_params()


def _random_configs(n, seed=0, roll_limit=1.2):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        theta = rng.uniform([-math.pi, -roll_limit, -math.pi], [math.pi, roll_limit, math.pi])
        yield theta, rng.normal(size=3) * 2.0, rng.normal(size=3) * 5.0, rng.normal(size=3) * 6.0


# -- dynamics ---------------------------------------------------------------------------

def test_inverse_of_forward_dynamics_is_identity(params):
    for theta, omega, tau_scale, g in _random_configs(30):
        tau = tau_scale * 0.1
        omega_dot = dyn.forward_dynamics(params, theta, omega, tau, g)
        back = dyn.inverse_dynamics(params, theta, omega, omega_dot, g)
        assert np.allclose(back, tau, rtol=0, atol=1e-12)


def test_mass_matrix_symmetric_positive_definite(params):
    for theta, *_ in _random_configs(200, seed=1):
        d = dyn.mass_matrix(params, theta)
        assert np.allclose(d, d.T, atol=1e-15)
        assert np.linalg.eigvalsh(d).min() > 0


def test_mass_matrix_and_gravity_match_errata_figures(params):
    # ERRATA section 4: D(0) diagonal 7.42e-3, 2.43e-3, 1.97e-4 (no armature); G(0) = (0, 0.105, 0.008)
    d0 = dyn.mass_matrix(params, np.zeros(3)) - np.diag(params.armature_kg_m2)
    assert np.allclose(np.diag(d0), [7.42e-3, 2.43e-3, 1.97e-4], rtol=5e-3)
    g0 = dyn.gravity_vector(params, np.zeros(3), G_LEVEL)
    assert abs(g0[0]) < 1e-12
    assert g0[1] == pytest.approx(0.105, rel=0.01)  # roll is unbalanced at theta = 0
    assert g0[2] == pytest.approx(0.008, rel=0.05)


def test_lagrangian_equals_independent_newton_euler(params):
    """An internally consistent but wrong model conserves its own energy; Newton-Euler catches it."""
    for theta, omega, omega_dot, g in _random_configs(30, seed=2):
        lagrange = dyn.inverse_dynamics(params, theta, omega, omega_dot, g)
        newton_euler = dyn.rnea(params, theta, omega, omega_dot, g)
        assert np.allclose(lagrange, newton_euler, rtol=1e-10, atol=1e-13)


def test_kinetic_energy_equals_sum_of_body_energies(params):
    # K = sum 1/2 m v_c^2 + 1/2 w^T I w, with velocities from finite differences of the kinematics
    for theta, omega, _, _ in _random_configs(10, seed=3):
        h = 1e-7
        frames = kin.fk_transforms(params, theta)
        frames2 = kin.fk_transforms(params, theta + h * omega)
        k_direct = 0.5 * float(omega @ np.diag(params.armature_kg_m2) @ omega)
        for body, t, t2 in zip(params.bodies, frames, frames2, strict=True):
            c = t[:3, :3] @ body.com + t[:3, 3]
            c2 = t2[:3, :3] @ body.com + t2[:3, 3]
            v = (c2 - c) / h
            w_hat = (t2[:3, :3] - t[:3, :3]) / h @ t[:3, :3].T
            w = np.array([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])
            i_world = t[:3, :3] @ body.inertia @ t[:3, :3].T
            k_direct += 0.5 * body.mass_kg * v @ v + 0.5 * w @ i_world @ w
        kinetic, _ = dyn.energy(params, theta, omega, G_LEVEL)
        assert kinetic == pytest.approx(k_direct, rel=1e-5)


def test_compiled_kernel_matches_reference(params):
    p = fm.pack_params(params)
    bufs = (np.empty((3, 3)), np.empty(3), np.empty((fm.WORK_ROWS, 3)), np.empty((3, 3, 3)), np.empty((3, 3)),
            np.empty((3, 3, 3)))
    for theta, omega, base_rate, g in _random_configs(20, seed=4):
        d, h, w, r, o, iw = bufs
        base_acc = base_rate[::-1] * 3.0
        fm.dyn_terms(p, theta, omega, *base_rate, *base_acc, *g, d, h, w, r, o, iw)
        assert np.allclose(d, dyn.mass_matrix(params, theta), atol=1e-15)
        ref = dyn.rnea(params, theta, omega, np.zeros(3), g, base_rate, base_acc)
        assert np.allclose(h, ref, atol=1e-13)
        fixed = dyn.coriolis_vector(params, theta, omega) + dyn.gravity_vector(params, theta, g)
        fm.dyn_terms(p, theta, omega, 0, 0, 0, 0, 0, 0, *g, d, h, w, r, o, iw)
        assert np.allclose(h, fixed, atol=1e-13)


def test_pseudo_inertia_uses_second_moments_about_frame_origin(params):
    body = params.bodies[1]
    ibar = dyn.pseudo_inertia(body)
    second = 0.5 * np.trace(body.inertia) * np.eye(3) - body.inertia + body.mass_kg * np.outer(body.com, body.com)
    assert np.allclose(ibar[:3, :3], second)
    # its trace relation: int (y^2 + z^2) dm = I_O,xx about the origin (parallel axis)
    i_origin = body.inertia + body.mass_kg * (body.com @ body.com * np.eye(3) - np.outer(body.com, body.com))
    assert ibar[1, 1] + ibar[2, 2] == pytest.approx(i_origin[0, 0])


# -- energy -----------------------------------------------------------------------------

def _drift(params, theta0, omega0, dt, duration_s=10.0):
    # free joints: the end stops' spring energy is not in energy(), and their damping is a loss
    sim = Simulator(params, dt_s=dt, friction=False, noise_scale=0.0, motors=False, end_stops=False)
    sim.set_state(theta0, omega0)
    energies = []
    n = int(round(duration_s / dt))
    chunk = max(1, n // 200)
    k_max = 0.0
    for _ in range(n // chunk):
        kinetic, potential = sim.energy()
        energies.append(kinetic + potential)
        k_max = max(k_max, kinetic)
        sim.step(chunk)
    e = np.array(energies)
    return float(np.max(np.abs(e - e[0]))), k_max


@pytest.mark.parametrize("theta0, omega0", [((0.0, 0.3, -0.4), (0, 0, 0)), ((0.3, -0.5, 0.8), (1, -2, 3))])
def test_energy_conserved_rk4_fourth_order(params, theta0, omega0):
    drift_1ms, k_max = _drift(params, theta0, omega0, 1e-3)
    assert drift_1ms < 1e-8 * k_max
    drift_half, _ = _drift(params, theta0, omega0, 5e-4)
    assert drift_1ms / drift_half >= 8.0


def test_energy_never_rises_with_friction(params):
    sim = Simulator(params, friction=True, noise_scale=0.0)
    sim.set_state((0.2, 0.5, -0.6), (1.5, -2.0, 4.0))
    k, v = sim.energy()
    e_prev = k + v
    for _ in range(2000):
        sim.step(1)
        k, v = sim.energy()
        assert k + v <= e_prev + 1e-9
        e_prev = k + v
    assert np.all(sim.omega_rad_s == 0.0)  # friction has stopped every joint, really


def test_joint_under_torque_below_tau_f_stays_at_rest(params):
    sim = Simulator(params, noise_scale=0.0)
    # pitch: tau_f 0.05 N m; gravity 0.008; motor torque at duty d: Kt a d V / R
    m = params.motor
    tau_per_permille = m.Kt * m.gear_ratio[2] * m.gear_efficiency * params.V_batt / m.R / 1000
    duty = 0.03 / tau_per_permille
    sim.set_duty_permille((0, 0, duty))
    sim.step(2000)
    assert sim.omega_rad_s[2] == 0.0 and sim.theta_rad[2] == 0.0
    # and above tau_f (+ gravity) it breaks away
    sim.set_duty_permille((0, 0, 0.08 / tau_per_permille))
    sim.step(200)
    assert sim.omega_rad_s[2] > 0.1


def test_roll_axis_is_unbalanced(params):
    # with friction off and no motor torque the roll axis falls from theta = 0
    sim = Simulator(params, friction=False, noise_scale=0.0, motors=False)
    sim.step(200)
    # ERRATA: gravity helps negative roll; the yaw axis only follows by inertial coupling
    assert sim.theta_rad[1] < -1e-2 and abs(sim.theta_rad[0]) < abs(sim.theta_rad[1]) / 10


def test_friction_direction_dependent_speeds(params):
    # ERRATA section 4: speed at 17 V (+)/(-) roll 2.44/2.76 rad/s: roll is faster negative
    speeds = []
    for sign in (1, -1):
        sim = Simulator(params, noise_scale=0.0)
        sim.set_duty_permille((0, 1000 * sign, 0))
        sim.step(300)
        speeds.append(abs(sim.omega_rad_s[1]))
    assert speeds[1] > speeds[0] * 1.05
    assert speeds[0] == pytest.approx(2.44, rel=0.08)
    assert speeds[1] == pytest.approx(2.76, rel=0.08)


@pytest.mark.parametrize("axis, duty", [(0, 800), (1, -1000), (2, 500), (2, -500)])
def test_voltage_step_steady_speed_is_analytic(params, axis, duty):
    # without gravity the steady speed solves Kt a (u - Ke a w) / R = tau_f + mu w (seed 2.65-2.70);
    # pitch at that speed would reach its end stop within the 0.8 s, so the joints are free
    sim = Simulator(params, noise_scale=0.0, gravity_m_s2=0.0, end_stops=False)
    d = [0, 0, 0]
    d[axis] = duty
    sim.set_duty_permille(d)
    sim.step(800)
    m, f = params.motor, params.friction[axis]
    a = m.gear_ratio[axis]
    u = abs(duty) / 1000 * params.V_batt
    tau_f, mu = (f.tau_f_pos, f.mu_pos) if duty > 0 else (f.tau_f_neg, f.mu_neg)
    expected = (m.Kt * a * u / m.R - tau_f) / (m.Kt * m.Ke * a * a / m.R + mu)
    assert abs(sim.omega_rad_s[axis]) == pytest.approx(expected, rel=2e-3)
    assert np.sign(sim.omega_rad_s[axis]) == np.sign(duty)


# -- kinematics ---------------------------------------------------------------------------

def test_ik_of_fk_is_identity_away_from_gimbal_lock():
    rng = np.random.default_rng(5)
    for _ in range(2000):
        theta = rng.uniform([-math.pi, -1.4, -math.pi], [math.pi, 1.4, math.pi])
        back = kin.inverse_kinematics(kin.camera_rotation(theta))
        assert np.allclose(kin.wrap_angle(back - theta), 0, atol=1e-12)


def test_camera_jacobian_equals_finite_differences():
    rng = np.random.default_rng(6)
    for _ in range(50):
        theta = rng.uniform(-1.2, 1.2, 3)
        jac = kin.camera_jacobian(theta)
        h = 1e-6
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            r_plus, r_minus = kin.camera_rotation(theta + e), kin.camera_rotation(theta - e)
            w_hat = kin.camera_rotation(theta).T @ (r_plus - r_minus) / (2 * h)
            w = np.array([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])  # frame-3 x, y, z
            assert np.allclose(jac[:, j], [w[2], w[0], w[1]], atol=1e-8)  # rows yaw z, roll x, pitch y
        assert np.allclose(kin.camera_jacobian_inv(theta) @ jac, np.eye(3), atol=1e-12)
        assert np.linalg.det(jac) == pytest.approx(math.cos(theta[1]))


def test_translational_jacobian_equals_finite_differences(params):
    # column i of J_D = axis_i x (p3 - pivot_i) (ERRATA on (2.39))
    rng = np.random.default_rng(7)
    for _ in range(20):
        theta = rng.uniform(-1.2, 1.2, 3)
        frames = kin.fk_transforms(params, theta)
        axes = [np.array([0, 0, 1.0]), frames[0][:3, 0], frames[1][:3, 1]]
        pivots = kin.joint_pivots(params, theta)
        p3 = kin.camera_position(params, theta)
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1e-6
            fd = (kin.camera_position(params, theta + e) - kin.camera_position(params, theta - e)) / 2e-6
            assert np.allclose(fd, np.cross(axes[i], p3 - pivots[i]), atol=1e-8)


def test_exact_base_rate_mapping_cancels_base_motion():
    rng = np.random.default_rng(8)
    for _ in range(50):
        theta = rng.uniform(-1.2, 1.2, 3)
        phi0 = rng.normal(size=3)
        omega = -kin.joint_rates_from_base_rate(theta, phi0)
        # camera rate in frame 0 = base rate + A omega = 0
        assert np.allclose(phi0 + kin.joint_axes_base(theta) @ omega, 0, atol=1e-12)


def test_attitude_error_rotation_reaches_target_exactly():
    rng = np.random.default_rng(9)
    for _ in range(100):
        theta = rng.uniform(-0.8, 0.8, 3)
        base = rng.uniform(-0.3, 0.3, 3)
        alpha = kin.euler_zxy_from_rotation(kin.attitude_rotation(base) @ kin.camera_rotation(theta))
        alpha_des = alpha + rng.uniform(-0.4, 0.4, 3)
        new = kin.joint_target_from_attitude(theta, alpha, alpha_des)
        reached = kin.euler_zxy_from_rotation(kin.attitude_rotation(base) @ kin.camera_rotation(new))
        assert np.allclose(kin.wrap_angle(reached - alpha_des), 0, atol=1e-10)


def test_gravity_from_attitude_matches_2_55():
    theta = np.array([0.2, -0.1, 0.3])
    base = np.array([0.4, 0.15, -0.2])
    alpha = kin.euler_zxy_from_rotation(kin.attitude_rotation(base) @ kin.camera_rotation(theta))
    assert np.allclose(kin.gravity_base_from_attitude(theta, alpha), kin.gravity_base_from_base_attitude(base))
    assert np.allclose(kin.gravity_base_from_attitude(np.zeros(3), np.zeros(3)), G_LEVEL)


# -- end stops --------------------------------------------------------------------------

@pytest.mark.parametrize("axis, duty", [(2, 1000), (2, -1000), (1, 1000), (1, -1000), (0, 1000)])
def test_full_duty_stops_at_the_end_stop_a_little_beyond_the_limit(params, axis, duty):
    # DUTY mode drives the motor open loop: the metal stop, not the firmware, ends the travel
    lo, hi = ((-3.1, 3.1), (-0.9, 0.9), (-1.6, 1.0))[axis]
    sim = Simulator(params, noise_scale=0.0)
    d = [0, 0, 0]
    d[axis] = duty
    sim.set_duty_permille(d)
    peak = 0.0
    for _ in range(500):  # 5 s
        sim.step(10)
        th = sim.theta_rad[axis]
        peak = max(peak, th - hi if duty > 0 else lo - th)
    assert 0.0 < peak < math.radians(3.0)  # reached the stop, overshot it by at most a few degrees
    stop = params.end_stops[axis]
    rest = sim.theta_rad[axis]
    assert abs(sim.omega_rad_s[axis]) < 1e-3  # pressed against it, not bouncing
    assert (rest > stop.max_rad if duty > 0 else rest < stop.min_rad)  # a stiff contact: a little way in
    assert abs(rest - (stop.max_rad if duty > 0 else stop.min_rad)) < math.radians(1.0)


def test_without_end_stops_full_duty_pitch_runs_past_the_limit(params):
    sim = Simulator(params, noise_scale=0.0, end_stops=False)
    sim.set_duty_permille((0, 0, 1000))
    sim.step(1000)
    assert sim.theta_rad[2] > 2.0


def test_end_stop_kernel_matches_reference(params):
    p = fm.pack_params(params)
    p[59] = 0.0  # no motor torque: the applied torque is the end stops' alone
    s = np.zeros(fm.N_STATE)
    s[fm.S_GRAVITY] = 9.81
    bufs = [np.empty((3, 3)), np.empty(3), np.empty((fm.WORK_ROWS, 3)), np.empty((3, 3, 3)), np.empty((3, 3)),
            np.empty((3, 3, 3)), np.empty(3)]
    free = np.ones(3, dtype=np.bool_)
    rng = np.random.default_rng(3)
    n_pushing = 0
    for _ in range(40):
        # each joint inside, just beyond its upper stop, or just beyond its lower one
        side = rng.integers(-1, 2, 3)
        depth = rng.uniform(0.0, 0.05, 3)
        theta = np.array([st.max_rad + d if sd > 0 else st.min_rad - d if sd < 0 else 0.0
                          for st, sd, d in zip(params.end_stops, side, depth, strict=True)])
        omega = rng.normal(size=3) * 3.0
        tau = dyn.end_stop_torque(params, theta, omega)
        n_pushing += int(np.count_nonzero(tau))
        acc = np.empty(3)
        fm._accel(p, s, theta, omega, 0.0, free, np.zeros(3), acc, *bufs, False)
        assert np.allclose(acc, dyn.forward_dynamics(params, theta, omega, tau, G_LEVEL), rtol=1e-9, atol=1e-9)
    assert n_pushing > 20


def test_end_stop_reference_is_one_sided_spring_damper(params):
    stop = params.end_stops[2]
    k, c = stop.stiffness_nm_rad, stop.damping_nm_s_rad
    inside = dyn.end_stop_torque(params, (0, 0, stop.max_rad - 1e-3), (0, 0, 5.0))
    assert inside[2] == 0.0
    pressed = dyn.end_stop_torque(params, (0, 0, stop.max_rad + 0.01), (0, 0, 0.5))
    assert pressed[2] == pytest.approx(-(k * 0.01 + c * 0.5))
    # leaving fast: the damper would pull, the contact does not
    assert dyn.end_stop_torque(params, (0, 0, stop.max_rad + 1e-4), (0, 0, -2.0))[2] == 0.0
    below = dyn.end_stop_torque(params, (0, 0, stop.min_rad - 0.02), (0, 0, -1.0))
    assert below[2] == pytest.approx(k * 0.02 + c * 1.0)


def test_one_zxy_rotation_serves_scalar_vector_and_batched_callers():
    from app.core import metrics
    from plant import estimator

    assert metrics.rotation_zxy is kin.rotation_zxy and estimator.rot_zxy is kin.rot_zxy
    assert metrics.base_attitude_from_imu is kin.base_attitude_from_imu
    rng = np.random.default_rng(5)
    angles = rng.uniform(-1.2, 1.2, (20, 3))
    batched = kin.rotation_zxy(angles)
    assert batched.shape == (20, 3, 3)
    for a, r in zip(angles, batched, strict=True):
        expected = kin.rot_z(a[0]) @ kin.rot_x(a[1]) @ kin.rot_y(a[2])
        assert np.allclose(r, expected, atol=1e-15)
        assert np.allclose(np.reshape(kin.rot_zxy(*a), (3, 3)), expected, atol=1e-15)
        assert np.allclose(kin.ik_zxy(kin.rot_zxy(*a)), a, atol=1e-12)
    assert np.allclose(kin.euler_zxy_from_rotation(batched), angles, atol=1e-12)
    theta, base = angles[:10], angles[10:] * 0.3
    alpha = kin.euler_zxy_from_rotation(kin.rotation_zxy(base) @ kin.rotation_zxy(theta))
    assert np.allclose(kin.base_attitude_from_imu(alpha, theta), base, atol=1e-12)
    assert np.allclose(kin.base_attitude_from_imu(alpha[0], theta[0]), base[0], atol=1e-12)
