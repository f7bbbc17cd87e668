"""Rigid-body dynamics of the gimbal: the seed's Lagrangian model (2.45) with the ERRATA fixes.

    D(theta) omega_dot + H(theta, omega) + G(theta, g_base) = tau

* D from the trace form (2.51) with the pseudo-inertia (2.54) taken about the **frame
  origin** (second moments int r r^T dm), i.e. (2.43) without the 1/2, plus the reflected
  rotor inertia a^2 J_m on the diagonal (``[armature]``).
* H from the corrected (2.52): H_i = sum_jk h_ijk w_j w_k,
  h_ijk = sum_{r >= max(i,j,k)} tr(d2T_r/dtheta_j dtheta_k  Ibar_r  dT_r^T/dtheta_i).
* G from (2.53) with the sign of the corrected (2.50): G_i = -sum_{r>=i} m_r gbar^T dT_r/dtheta_i rbar_r.

This is the numpy *reference* (clear, slow).  :func:`rnea` is an independent Newton-Euler
formulation used to cross-check it; :func:`end_stop_torque` is the mechanical end stops;
``plant.fastmodel`` holds the compiled kernels the simulator runs.  Vectors ordered (yaw,
roll, pitch); SI units; ``g_base`` is the gravity acceleration vector in frame 0 (z down:
(0, 0, +9.81) with a level base).
"""

from __future__ import annotations

import numpy as np

from plant.kinematics import fk_transforms, link_transforms

# 4x4 generators of rotation about x, y, z: dR(a)/da = R(a) Q (for the rotation block).
_Q = {
    "x": np.array([[0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 0]], dtype=float),
    "y": np.array([[0, 0, 1, 0], [0, 0, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 0]], dtype=float),
    "z": np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=float),
}
_AXES = ("z", "x", "y")  # joint axes: yaw about z0, roll about x1, pitch about y2


def _split_link(params, theta, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Link i as Pre @ Rot(theta_i) and Post (Trans . R . Trans factorisation of ERRATA 1)."""
    l1, l2, h1, h3, b2 = params.l1, params.l2, params.h1, params.h3, params.b2
    pre = [np.array([0, 0, h1]), np.array([l2, 0, 0]), np.array([0, b2 / 2, 0])][i]
    post = [np.array([-l1, 0, 0]), np.array([0, -b2 / 2, 0]), np.array([0, 0, h3])][i]
    rot = link_transforms(params, theta)[i].copy()
    rot[:3, 3] = pre  # Trans(pre) R: rotation block of the link, translation pre
    t_post = np.eye(4)
    t_post[:3, 3] = post
    return rot, t_post


def _link_derivatives(params, theta):
    """For each link: A_i, dA_i/dtheta_i, d2A_i/dtheta_i^2."""
    out = []
    for i in range(3):
        pre_rot, post = _split_link(params, theta, i)
        q = _Q[_AXES[i]]
        out.append((pre_rot @ post, pre_rot @ q @ post, pre_rot @ q @ q @ post))
    return out


def _chain(links, r: int, d: dict[int, int]) -> np.ndarray:
    """T_r with link i replaced by its d[i]-th derivative."""
    t = np.eye(4)
    for i in range(r + 1):
        t = t @ links[i][d.get(i, 0)]
    return t


def pseudo_inertia(body) -> np.ndarray:
    """(2.54) about the frame origin: [[int r r^T dm, m c], [m c^T, m]]."""
    m, c, i_cm = body.mass_kg, body.com, body.inertia
    second_moment_cm = 0.5 * np.trace(i_cm) * np.eye(3) - i_cm  # int (r-c)(r-c)^T dm
    out = np.zeros((4, 4))
    out[:3, :3] = second_moment_cm + m * np.outer(c, c)
    out[:3, 3] = m * c
    out[3, :3] = m * c
    out[3, 3] = m
    return out


def _terms(params, theta):
    links = _link_derivatives(params, theta)
    ibar = [pseudo_inertia(b) for b in params.bodies]
    d_t = [[_chain(links, r, {i: 1}) if i <= r else None for i in range(3)] for r in range(3)]
    return links, ibar, d_t


def mass_matrix(params, theta) -> np.ndarray:
    """D(theta) (3, 3), kg m^2: (2.51) plus armature a^2 J_m on the diagonal."""
    _, ibar, d_t = _terms(params, theta)
    d = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for r in range(max(i, j), 3):
                d[i, j] += np.trace(d_t[r][i] @ ibar[r] @ d_t[r][j].T)
    d += np.diag(params.armature_kg_m2)
    return d


def coriolis_vector(params, theta, omega) -> np.ndarray:
    """H(theta, omega) (3,), N m: corrected (2.52)."""
    links, ibar, d_t = _terms(params, theta)
    omega = np.asarray(omega, dtype=float)
    h = np.zeros(3)
    for i in range(3):
        for j in range(3):
            for k in range(3):
                for r in range(max(i, j, k), 3):
                    dd = _chain(links, r, {j: 2} if j == k else {j: 1, k: 1})
                    h[i] += np.trace(dd @ ibar[r] @ d_t[r][i].T) * omega[j] * omega[k]
    return h


def gravity_vector(params, theta, g_base) -> np.ndarray:
    """G(theta, g) (3,), N m: (2.53), G_i = -sum_{r>=i} m_r gbar^T dT_r/dtheta_i rbar_r."""
    _, _, d_t = _terms(params, theta)
    gbar = np.append(np.asarray(g_base, dtype=float), 0.0)
    g = np.zeros(3)
    for i in range(3):
        for r in range(i, 3):
            body = params.bodies[r]
            rbar = np.append(body.com, 1.0)
            g[i] -= body.mass_kg * gbar @ d_t[r][i] @ rbar
    return g


def end_stop_torque(params, theta, omega) -> np.ndarray:
    """Torque (3,), N m, of the mechanical end stops: a spring-damper beyond a stop that only pushes.

    Beyond ``max_rad``: -max(0, k (theta - max) + c omega); below ``min_rad``: max(0, k (min - theta) - c omega).
    """
    tau = np.zeros(3)
    for i, stop in enumerate(params.end_stops):
        th, om = float(theta[i]), float(omega[i])
        k, c = stop.stiffness_nm_rad, stop.damping_nm_s_rad
        if th > stop.max_rad:
            tau[i] = -max(0.0, k * (th - stop.max_rad) + c * om)
        elif th < stop.min_rad:
            tau[i] = max(0.0, k * (stop.min_rad - th) - c * om)
    return tau


def forward_dynamics(params, theta, omega, tau, g_base) -> np.ndarray:
    """omega_dot = D^-1 (tau - H - G): rigid body with armature, no friction; tau = joint torques."""
    rhs = np.asarray(tau, dtype=float) - coriolis_vector(params, theta, omega) - gravity_vector(params, theta, g_base)
    return np.linalg.solve(mass_matrix(params, theta), rhs)


def inverse_dynamics(params, theta, omega, omega_dot, g_base) -> np.ndarray:
    """tau = D omega_dot + H + G."""
    return (
        mass_matrix(params, theta) @ np.asarray(omega_dot, dtype=float)
        + coriolis_vector(params, theta, omega)
        + gravity_vector(params, theta, g_base)
    )


def energy(params, theta, omega, g_base) -> tuple[float, float]:
    """(kinetic, potential) in J: K = 1/2 w^T D w (armature included), V = -sum m g^T r_cm (2.44)."""
    omega = np.asarray(omega, dtype=float)
    kinetic = 0.5 * float(omega @ mass_matrix(params, theta) @ omega)
    frames = fk_transforms(params, theta)
    g = np.asarray(g_base, dtype=float)
    potential = 0.0
    for body, t in zip(params.bodies, frames, strict=True):
        r_cm = t[:3, :3] @ body.com + t[:3, 3]
        potential -= body.mass_kg * float(g @ r_cm)
    return kinetic, potential


def rnea(params, theta, omega, omega_dot, g_base, base_rate=(0.0, 0.0, 0.0), base_acc=(0.0, 0.0, 0.0)):
    """Independent Newton-Euler inverse dynamics in frame-0 coordinates.

    Bodies are propagated from the base outwards (angular velocity / acceleration, CoM
    accelerations), forces and moments back inwards; tau_i is the moment about joint axis i.
    ``base_rate`` / ``base_acc`` are the platform's angular velocity and acceleration (frame 0,
    x y z) for a base rotating about the frame-0 origin.  Armature torques a^2 J_m omega_dot
    are added so the result is comparable with :func:`inverse_dynamics`.
    """
    frames = fk_transforms(params, theta)
    pivots = [np.zeros(3), frames[0][:3, 3], frames[1][:3, 3]]
    axes = [np.array([0.0, 0.0, 1.0]), frames[0][:3, 0], frames[1][:3, 1]]
    g = np.asarray(g_base, dtype=float)
    w = np.asarray(base_rate, dtype=float)
    dw = np.asarray(base_acc, dtype=float)
    a_pivot = np.zeros(3)  # the base turns about the origin, which does not translate
    prev_pivot = np.zeros(3)
    bodies = []
    for r in range(3):
        # pivot r is fixed in body r-1: carry its acceleration from the previous pivot
        d = pivots[r] - prev_pivot
        a_pivot = a_pivot + np.cross(dw, d) + np.cross(w, np.cross(w, d))
        z = axes[r]
        dw = dw + z * omega_dot[r] + np.cross(w, z * omega[r])
        w = w + z * omega[r]
        rot = frames[r][:3, :3]
        c = rot @ params.bodies[r].com + frames[r][:3, 3]
        rc = c - pivots[r]
        a_c = a_pivot + np.cross(dw, rc) + np.cross(w, np.cross(w, rc))
        i_world = rot @ params.bodies[r].inertia @ rot.T
        f = params.bodies[r].mass_kg * (a_c - g)
        n = i_world @ dw + np.cross(w, i_world @ w)
        bodies.append((c, f, n))
        prev_pivot = pivots[r]
    tau = np.zeros(3)
    f_out = np.zeros(3)
    m_out = np.zeros(3)  # moment about pivot r+1 carried inward
    for r in (2, 1, 0):
        c, f, n = bodies[r]
        p = pivots[r]
        moment = n + np.cross(c - p, f)
        if r < 2:
            moment = moment + m_out + np.cross(pivots[r + 1] - p, f_out)
        f_out = f_out + f
        m_out = moment
        tau[r] = axes[r] @ moment
    return tau + np.asarray(params.armature_kg_m2) * np.asarray(omega_dot, dtype=float)
