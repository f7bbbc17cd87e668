"""Compiled (numba) kernels of the plant: the same model as :mod:`plant.dynamics`, fast.

The simulator's hot loop lives here: rigid-body dynamics (D from body Jacobians, H + G and
base-motion terms from a Newton-Euler pass), quasi-static DC motors through the gears,
direction-dependent Coulomb + viscous friction with coupled stiction, mechanical end stops,
and fixed-step RK4; the sensor model is in :mod:`plant.fastsense`.  The numpy reference in :mod:`plant.dynamics` is the
specification; the tests check that these kernels agree with it to round-off.

Everything is scalar or works in preallocated buffers: a numpy call per step costs more than
the whole step (TOOLCHAIN.md: plain numpy ~1x real time, numba several hundred x).

Parameter vector ``P`` (float64), built by :func:`pack_params`:
  0-4   l1 l2 h1 h3 b2
  5-43  per body r (13 each): mass, com(3), inertia about CoM (9, row-major)
  44-46 armature (yaw, roll, pitch)
  47-58 friction per axis: tau_f_pos, tau_f_neg, mu_pos, mu_neg
  59-63 Kt, Ke, R, L, gear efficiency
  64-66 gear ratios
  67    V_batt
  68-79 end stops per axis: min_rad, max_rad, stiffness (N m/rad), damping (N m s/rad)
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

N_PARAMS = 80

# State vector ``S`` (float64):
S_THETA = 0      # 0-2 joint angles (rad)
S_OMEGA = 3      # 3-5 joint rates (rad/s)
S_T = 6          # time (s)
S_CURRENT = 7    # 7-9 motor currents (A)
S_DUTY = 10      # 10-12 PWM command (permille of V_batt)
S_BASE_AMP = 13  # 13-15 base sine amplitude (rad) per axis yaw, roll, pitch
S_BASE_FREQ = 16  # 16-18 base sine frequency (Hz)
S_BASE_T0 = 19   # 19-21 time the sine started (phase 0)
S_BASE_STOP = 22  # 22-24 time a stop was asked; the axis ramps down over one period (0: not stopping)
S_POS_HIST = 25  # 25-33 IMU point in the ground frame at t-2dt, t-dt, t (for the accelerometer)
S_HIST_N = 34    # how many history entries are valid (0..3)
S_KINEMATIC = 35  # 1.0: base motion kinematic only (seed imusim): no inertial coupling
S_GRAVITY = 36   # gravity magnitude (m/s^2)
S_STUCK = 37     # 37-39 1.0 where a joint is held by stiction
N_STATE = 40

WORK_ROWS = 30  # rows of the (WORK_ROWS, 3) scratch buffer the kernels share (see dyn_terms)


def pack_params(params) -> np.ndarray:
    """Flatten :class:`plant.params.GimbalParams` into the kernel parameter vector."""
    p = np.zeros(N_PARAMS)
    p[0:5] = [params.l1, params.l2, params.h1, params.h3, params.b2]
    for r, body in enumerate(params.bodies):
        base = 5 + 13 * r
        p[base] = body.mass_kg
        p[base + 1:base + 4] = body.com
        p[base + 4:base + 13] = body.inertia.reshape(9)
    p[44:47] = params.armature_kg_m2
    for a, f in enumerate(params.friction):
        p[47 + 4 * a:51 + 4 * a] = [f.tau_f_pos, f.tau_f_neg, f.mu_pos, f.mu_neg]
    m = params.motor
    p[59:64] = [m.Kt, m.Ke, m.R, m.L, m.gear_efficiency]
    p[64:67] = m.gear_ratio
    p[67] = params.V_batt
    for a, stop in enumerate(params.end_stops):
        p[68 + 4 * a:72 + 4 * a] = [stop.min_rad, stop.max_rad, stop.stiffness_nm_rad, stop.damping_nm_s_rad]
    return p


@njit(cache=True, fastmath=True, inline="always")
def _frames(P, th, R, O):
    """Rotations R[r] (3x3) and origins O[r] of frames 1..3 in frame 0 (r = 0..2)."""
    c1, s1 = math.cos(th[0]), math.sin(th[0])
    c2, s2 = math.cos(th[1]), math.sin(th[1])
    c3, s3 = math.cos(th[2]), math.sin(th[2])
    l1, l2, h1, h3, b2 = P[0], P[1], P[2], P[3], P[4]
    # R1 = Rz
    R[0, 0, 0] = c1
    R[0, 0, 1] = -s1
    R[0, 0, 2] = 0.0
    R[0, 1, 0] = s1
    R[0, 1, 1] = c1
    R[0, 1, 2] = 0.0
    R[0, 2, 0] = 0.0
    R[0, 2, 1] = 0.0
    R[0, 2, 2] = 1.0
    # R2 = Rz Rx
    R[1, 0, 0] = c1
    R[1, 0, 1] = -s1 * c2
    R[1, 0, 2] = s1 * s2
    R[1, 1, 0] = s1
    R[1, 1, 1] = c1 * c2
    R[1, 1, 2] = -c1 * s2
    R[1, 2, 0] = 0.0
    R[1, 2, 1] = s2
    R[1, 2, 2] = c2
    # R3 = R2 Ry
    for i in range(3):
        a0 = R[1, i, 0]
        a2 = R[1, i, 2]
        R[2, i, 0] = a0 * c3 - a2 * s3
        R[2, i, 1] = R[1, i, 1]
        R[2, i, 2] = a0 * s3 + a2 * c3
    O[0, 0] = -l1 * c1
    O[0, 1] = -l1 * s1
    O[0, 2] = h1
    for i in range(3):
        O[1, i] = O[0, i] + l2 * R[0, i, 0] - 0.5 * b2 * R[1, i, 1]
        O[2, i] = O[1, i] + 0.5 * b2 * R[1, i, 1] + h3 * R[2, i, 2]


@njit(cache=True, fastmath=True, inline="always")
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, fastmath=True)
def dyn_terms(P, th, om, bw0, bw1, bw2, ba0, ba1, ba2, g00, g01, g02, D, h, W, R, O, IW):
    """D (with armature) and h = H + G + base-motion terms at (th, om).

    ``bw*``/``ba*``: base angular velocity / acceleration in frame 0; ``g0*`` gravity in frame 0.
    ``W`` (WORK_ROWS, 3), ``R``, ``IW`` (3, 3, 3) and ``O`` (3, 3) are scratch.  Results go into D and h.
    """
    _frames(P, th, R, O)
    # rows of W: 0-2 axes z_r, 3-5 pivots q_r, 6-8 CoM c_r, 9-11 body angular velocity, ...
    for i in range(3):
        W[0, i] = 0.0
        W[3, i] = 0.0
    W[0, 2] = 1.0
    for i in range(3):
        W[1, i] = R[0, i, 0]
        W[2, i] = R[1, i, 1]
        W[4, i] = O[0, i]
        W[5, i] = O[1, i]
    for r in range(3):
        base = 5 + 13 * r
        for i in range(3):
            W[6 + r, i] = O[r, i] + R[r, i, 0] * P[base + 1] + R[r, i, 1] * P[base + 2] + R[r, i, 2] * P[base + 3]
        # I_world = R I R^T (symmetric: the upper triangle, mirrored)
        for i in range(3):
            for j in range(i, 3):
                acc = 0.0
                for k in range(3):
                    rik = R[r, i, k]
                    if rik != 0.0:
                        for m in range(3):
                            acc += rik * P[base + 4 + 3 * k + m] * R[r, j, m]
                IW[r, i, j] = acc
                IW[r, j, i] = acc
    # mass matrix from body Jacobians
    for i in range(3):
        for j in range(3):
            D[i, j] = 0.0
    for r in range(3):
        m = P[5 + 13 * r]
        # Jv columns (i <= r): z_i x (c_r - q_i) -> rows 12+i of W
        for i in range(r + 1):
            jx, jy, jz = _cross(W[i, 0], W[i, 1], W[i, 2],
                                W[6 + r, 0] - W[3 + i, 0], W[6 + r, 1] - W[3 + i, 1], W[6 + r, 2] - W[3 + i, 2])
            W[12 + i, 0] = jx
            W[12 + i, 1] = jy
            W[12 + i, 2] = jz
        for i in range(r + 1):
            # I z_i
            iz0 = IW[r, 0, 0] * W[i, 0] + IW[r, 0, 1] * W[i, 1] + IW[r, 0, 2] * W[i, 2]
            iz1 = IW[r, 1, 0] * W[i, 0] + IW[r, 1, 1] * W[i, 1] + IW[r, 1, 2] * W[i, 2]
            iz2 = IW[r, 2, 0] * W[i, 0] + IW[r, 2, 1] * W[i, 1] + IW[r, 2, 2] * W[i, 2]
            for j in range(i, r + 1):
                v = m * (W[12 + i, 0] * W[12 + j, 0] + W[12 + i, 1] * W[12 + j, 1] + W[12 + i, 2] * W[12 + j, 2])
                v += W[j, 0] * iz0 + W[j, 1] * iz1 + W[j, 2] * iz2
                D[i, j] += v
    for i in range(3):
        for j in range(i):
            D[i, j] = D[j, i]
        D[i, i] += P[44 + i]
    # Newton-Euler with omega_dot = 0: h = H + G + base terms
    wx, wy, wz = bw0, bw1, bw2
    ax, ay, az = ba0, ba1, ba2
    apx, apy, apz = 0.0, 0.0, 0.0
    ppx, ppy, ppz = 0.0, 0.0, 0.0
    for r in range(3):
        dx, dy, dz = W[3 + r, 0] - ppx, W[3 + r, 1] - ppy, W[3 + r, 2] - ppz
        t0, t1, t2 = _cross(ax, ay, az, dx, dy, dz)
        u0, u1, u2 = _cross(wx, wy, wz, dx, dy, dz)
        v0, v1, v2 = _cross(wx, wy, wz, u0, u1, u2)
        apx += t0 + v0
        apy += t1 + v1
        apz += t2 + v2
        zx, zy, zz = W[r, 0] * om[r], W[r, 1] * om[r], W[r, 2] * om[r]
        c0, c1_, c2_ = _cross(wx, wy, wz, zx, zy, zz)
        ax += c0
        ay += c1_
        az += c2_
        wx += zx
        wy += zy
        wz += zz
        rx, ry, rz = W[6 + r, 0] - W[3 + r, 0], W[6 + r, 1] - W[3 + r, 1], W[6 + r, 2] - W[3 + r, 2]
        t0, t1, t2 = _cross(ax, ay, az, rx, ry, rz)
        u0, u1, u2 = _cross(wx, wy, wz, rx, ry, rz)
        v0, v1, v2 = _cross(wx, wy, wz, u0, u1, u2)
        m = P[5 + 13 * r]
        W[20 + r, 0] = m * (apx + t0 + v0 - g00)  # force on body r
        W[20 + r, 1] = m * (apy + t1 + v1 - g01)
        W[20 + r, 2] = m * (apz + t2 + v2 - g02)
        iw0 = IW[r, 0, 0] * wx + IW[r, 0, 1] * wy + IW[r, 0, 2] * wz
        iw1 = IW[r, 1, 0] * wx + IW[r, 1, 1] * wy + IW[r, 1, 2] * wz
        iw2 = IW[r, 2, 0] * wx + IW[r, 2, 1] * wy + IW[r, 2, 2] * wz
        ia0 = IW[r, 0, 0] * ax + IW[r, 0, 1] * ay + IW[r, 0, 2] * az
        ia1 = IW[r, 1, 0] * ax + IW[r, 1, 1] * ay + IW[r, 1, 2] * az
        ia2 = IW[r, 2, 0] * ax + IW[r, 2, 1] * ay + IW[r, 2, 2] * az
        n0, n1, n2 = _cross(wx, wy, wz, iw0, iw1, iw2)
        W[23 + r, 0] = ia0 + n0  # moment about CoM
        W[23 + r, 1] = ia1 + n1
        W[23 + r, 2] = ia2 + n2
        ppx, ppy, ppz = W[3 + r, 0], W[3 + r, 1], W[3 + r, 2]
    fx, fy, fz = 0.0, 0.0, 0.0
    mx, my, mz = 0.0, 0.0, 0.0
    for r in range(2, -1, -1):
        px, py, pz = W[3 + r, 0], W[3 + r, 1], W[3 + r, 2]
        cx, cy, cz = W[6 + r, 0] - px, W[6 + r, 1] - py, W[6 + r, 2] - pz
        k0, k1, k2 = _cross(cx, cy, cz, W[20 + r, 0], W[20 + r, 1], W[20 + r, 2])
        tx = W[23 + r, 0] + k0
        ty = W[23 + r, 1] + k1
        tz = W[23 + r, 2] + k2
        if r < 2:
            qx, qy, qz = W[4 + r, 0] - px, W[4 + r, 1] - py, W[4 + r, 2] - pz
            k0, k1, k2 = _cross(qx, qy, qz, fx, fy, fz)
            tx += mx + k0
            ty += my + k1
            tz += mz + k2
        fx += W[20 + r, 0]
        fy += W[20 + r, 1]
        fz += W[20 + r, 2]
        mx, my, mz = tx, ty, tz
        h[r] = W[r, 0] * tx + W[r, 1] * ty + W[r, 2] * tz


@njit(cache=True, fastmath=True, inline="always")
def solve3_masked(D, rhs, free, out):
    """Solve D x = rhs for the free joints with x = 0 on the others (3x3, Cramer)."""
    f0, f1, f2 = free[0], free[1], free[2]
    a00 = D[0, 0] if f0 else 1.0
    a11 = D[1, 1] if f1 else 1.0
    a22 = D[2, 2] if f2 else 1.0
    a01 = D[0, 1] if (f0 and f1) else 0.0
    a02 = D[0, 2] if (f0 and f2) else 0.0
    a12 = D[1, 2] if (f1 and f2) else 0.0
    b0 = rhs[0] if f0 else 0.0
    b1 = rhs[1] if f1 else 0.0
    b2 = rhs[2] if f2 else 0.0
    # D is symmetric: a10 = a01 etc.
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    out[0] = inv * (c00 * b0 + c01 * b1 + c02 * b2)
    out[1] = inv * (c01 * b0 + c11 * b1 + c12 * b2)
    out[2] = inv * (c02 * b0 + c12 * b1 + c22 * b2)


@njit(cache=True, fastmath=True, inline="always")
def base_motion(S, t):
    """Platform at time t: Euler angles e (yaw, roll, pitch), body rate w and acceleration dw
    (frame 0, x y z), and gravity g in frame 0, as a flat 12-tuple (e, w, dw, g).

    Each axis is A env(t) sin(2 pi f (t - t0)): phase 0 at the start, with a raised-cosine
    envelope over the first period (and over one period after a stop request), because a
    real platform cannot jump in rate and a rate step would kick the bodies impulsively.
    """
    e0 = e1 = e2 = 0.0
    d0 = d1 = d2 = 0.0
    dd0 = dd1 = dd2 = 0.0
    for k in range(3):
        amp = S[S_BASE_AMP + k]
        if amp == 0.0:
            continue
        f = S[S_BASE_FREQ + k]
        wf = 2.0 * math.pi * f
        tau = t - S[S_BASE_T0 + k]
        ph = wf * tau
        sp, cp = math.sin(ph), math.cos(ph)
        # envelope u (ramp up) times v (ramp down), each over one period
        k_r = math.pi * f
        u, du, ddu = 1.0, 0.0, 0.0
        if tau < 1.0 / f:
            x = k_r * tau
            u, du, ddu = 0.5 * (1.0 - math.cos(x)), 0.5 * k_r * math.sin(x), 0.5 * k_r * k_r * math.cos(x)
        v, dv, ddv = 1.0, 0.0, 0.0
        t_stop = S[S_BASE_STOP + k]
        if t_stop > 0.0:
            sig = t - t_stop
            if sig >= 1.0 / f:
                continue
            if sig > 0.0:
                x = k_r * sig
                v, dv, ddv = 0.5 * (1.0 + math.cos(x)), -0.5 * k_r * math.sin(x), -0.5 * k_r * k_r * math.cos(x)
        env = u * v
        denv = du * v + u * dv
        ddenv = ddu * v + 2.0 * du * dv + u * ddv
        e = amp * env * sp
        de = amp * (denv * sp + env * wf * cp)
        dde = amp * (ddenv * sp + 2.0 * denv * wf * cp - env * wf * wf * sp)
        if k == 0:
            e0, d0, dd0 = e, de, dde
        elif k == 1:
            e1, d1, dd1 = e, de, dde
        else:
            e2, d2, dd2 = e, de, dde
    c2, s2 = math.cos(e1), math.sin(e1)
    c3, s3 = math.cos(e2), math.sin(e2)
    # body rate of a Z-X-Y Euler frame, expressed in that frame (x, y, z), and its derivative
    w0 = -s3 * c2 * d0 + c3 * d1
    w1 = s2 * d0 + d2
    w2 = c3 * c2 * d0 + s3 * d1
    a0 = -s3 * c2 * dd0 + c3 * dd1 + (-c3 * c2 * d2 + s3 * s2 * d1) * d0 - s3 * d2 * d1
    a1 = s2 * dd0 + dd2 + c2 * d1 * d0
    a2 = c3 * c2 * dd0 + s3 * dd1 + (-s3 * c2 * d2 - c3 * s2 * d1) * d0 + c3 * d2 * d1
    # gravity in frame 0: gR0^T (0, 0, g); third row of gR0 = (-c2 s3, s2, c2 c3)
    g = S[S_GRAVITY]
    return (e0, e1, e2, w0, w1, w2, a0, a1, a2, -c2 * s3 * g, s2 * g, c2 * c3 * g)


@njit(cache=True, fastmath=True, inline="always")
def _motor_torque(P, S, om, k):
    """Joint torque of motor k, quasi-static current (L/R << dt): i = (u - Ke a w) / R."""
    a = P[64 + k]
    u = S[S_DUTY + k] * 1e-3 * P[67]
    i = (u - P[60] * a * om[k]) / P[61]
    return P[59] * a * P[63] * i


@njit(cache=True, fastmath=True, inline="always")
def _stop_torque(P, th, om, k):
    """End-stop contact torque on joint k: spring + damper beyond a stop, never pulling (0 inside)."""
    lo, hi, stiff = P[68 + 4 * k], P[69 + 4 * k], P[70 + 4 * k]
    x = th[k]
    if x > hi:
        push = stiff * (x - hi) + P[71 + 4 * k] * om[k]
        return -push if push > 0.0 else 0.0
    if x < lo:
        push = stiff * (lo - x) - P[71 + 4 * k] * om[k]
        return push if push > 0.0 else 0.0
    return 0.0


@njit(cache=True, fastmath=True, inline="always")
def _joint_torque(P, S, th, om, k):
    """Applied torque on joint k besides friction: motor plus end stop."""
    return _motor_torque(P, S, om, k) + _stop_torque(P, th, om, k)


@njit(cache=True, fastmath=True)
def _accel(P, S, th, om, t, free, fsign, out, D, h, W, R, O, IW, rhs, friction_on):
    """omega_dot for the free joints (stuck ones 0) at (th, om, t); friction sign fixed per step."""
    b = base_motion(S, t)
    if S[S_KINEMATIC] != 0.0:
        dyn_terms(P, th, om, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, b[9], b[10], b[11], D, h, W, R, O, IW)
    else:
        dyn_terms(P, th, om, b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10], b[11], D, h, W, R, O, IW)
    for k in range(3):
        tau = _joint_torque(P, S, th, om, k) - h[k]
        if friction_on and free[k]:
            s = fsign[k]
            if s > 0:
                tau -= P[47 + 4 * k] + P[49 + 4 * k] * om[k]
            elif s < 0:
                tau += P[48 + 4 * k] - P[50 + 4 * k] * om[k]
        rhs[k] = tau
    solve3_masked(D, rhs, free, out)


@njit(cache=True, fastmath=True)
def _stiction(P, S, th, om, t, free, fsign, D, h, W, R, O, IW, rhs):
    """Coupled stiction (ERRATA, Algorithm 2.1 reading): decide which joints at rest stay held.

    A joint with omega == 0 stays held while the torque needed to hold it (with the other
    held joints held and the free ones accelerating) is within its tau_f for the direction
    the net torque pushes; otherwise it breaks away, with Coulomb friction of that direction.
    """
    for k in range(3):
        if om[k] != 0.0:
            free[k] = True
            fsign[k] = 1.0 if om[k] > 0.0 else -1.0
        else:
            free[k] = False
            fsign[k] = 0.0
    n_held = 0
    for k in range(3):
        if not free[k]:
            n_held += 1
    acc = W[26]
    valid = False
    for _ in range(n_held):
        _accel(P, S, th, om, t, free, fsign, acc, D, h, W, R, O, IW, rhs, True)
        worst = -1
        worst_ratio = 1.0
        worst_sign = 0.0
        for k in range(3):
            if free[k]:
                continue
            # torque the joint would need from friction to stay at rest
            need = h[k] - _joint_torque(P, S, th, om, k)
            for j in range(3):
                need += D[k, j] * acc[j]
            drive = -need  # what pushes the joint, friction aside
            lim = P[47 + 4 * k] if drive > 0.0 else P[48 + 4 * k]
            if lim <= 0.0:
                ratio = math.inf if drive != 0.0 else 0.0
            else:
                ratio = abs(drive) / lim
            if ratio > worst_ratio:
                worst_ratio = ratio
                worst = k
                worst_sign = 1.0 if drive > 0.0 else -1.0
        if worst < 0:
            valid = True  # acc is omega_dot for the final held set: the caller reuses it
            break
        free[worst] = True
        fsign[worst] = worst_sign
    for k in range(3):
        S[S_STUCK + k] = 0.0 if free[k] else 1.0
    return valid


@njit(cache=True, fastmath=True)
def imu_position_ground(P, S, th, t, out, R, O):
    """IMU point (frame-3 origin) in the ground frame: gR0 0d3."""
    _frames(P, th, R, O)
    b = base_motion(S, t)
    c1, s1 = math.cos(b[0]), math.sin(b[0])
    c2, s2 = math.cos(b[1]), math.sin(b[1])
    c3, s3 = math.cos(b[2]), math.sin(b[2])
    x, y, z = O[2, 0], O[2, 1], O[2, 2]
    out[0] = (c1 * c3 - s1 * s2 * s3) * x - s1 * c2 * y + (c1 * s3 + s1 * s2 * c3) * z
    out[1] = (s1 * c3 + c1 * s2 * s3) * x + c1 * c2 * y + (s1 * s3 - c1 * s2 * c3) * z
    out[2] = -c2 * s3 * x + s2 * y + c2 * c3 * z


@njit(cache=True, fastmath=True)
def _zxy(a1, a2, a3, out):
    """Rz(a1) Rx(a2) Ry(a3)."""
    c1, s1 = math.cos(a1), math.sin(a1)
    c2, s2 = math.cos(a2), math.sin(a2)
    c3, s3 = math.cos(a3), math.sin(a3)
    out[0, 0] = c1 * c3 - s1 * s2 * s3
    out[0, 1] = -s1 * c2
    out[0, 2] = c1 * s3 + s1 * s2 * c3
    out[1, 0] = s1 * c3 + c1 * s2 * s3
    out[1, 1] = c1 * c2
    out[1, 2] = s1 * s3 - c1 * s2 * c3
    out[2, 0] = -c2 * s3
    out[2, 1] = s2
    out[2, 2] = c2 * c3


@njit(cache=True, fastmath=True)
def simulate(P, S, n, dt, friction_on):
    """Advance the state S by n RK4 steps of dt with the duty in S held."""
    D = np.empty((3, 3))
    h = np.empty(3)
    W = np.empty((WORK_ROWS, 3))
    R = np.empty((3, 3, 3))
    O = np.empty((3, 3))
    IW = np.empty((3, 3, 3))
    rhs = np.empty(3)
    free = np.empty(3, dtype=np.bool_)
    fsign = np.empty(3)
    th = np.empty(3)
    om = np.empty(3)
    th2 = np.empty(3)
    om2 = np.empty(3)
    k1 = np.empty(3)
    k2 = np.empty(3)
    k3 = np.empty(3)
    k4 = np.empty(3)
    pos = np.empty(3)
    for _ in range(n):
        t = S[S_T]
        for k in range(3):
            th[k] = S[S_THETA + k]
            om[k] = S[S_OMEGA + k]
        have_k1 = False
        if friction_on:
            have_k1 = _stiction(P, S, th, om, t, free, fsign, D, h, W, R, O, IW, rhs)
        else:
            for k in range(3):
                free[k] = True
                fsign[k] = 0.0
        if friction_on and not (free[0] or free[1] or free[2]):
            # every joint held by stiction: nothing moves this step
            for k in range(3):
                S[S_OMEGA + k] = 0.0
            S[S_T] = t + dt
            _finish_base_stop(S, t + dt)
            _push_imu_history(P, S, th, t + dt, pos, R, O)
            continue
        # RK4 on (theta, omega); frictionless joints use fsign = 0 and mu only if friction_on
        if have_k1:
            for k in range(3):
                k1[k] = W[26, k]
        else:
            _accel(P, S, th, om, t, free, fsign, k1, D, h, W, R, O, IW, rhs, friction_on)
        for k in range(3):
            th2[k] = th[k] + 0.5 * dt * om[k]
            om2[k] = om[k] + 0.5 * dt * k1[k]
        _accel(P, S, th2, om2, t + 0.5 * dt, free, fsign, k2, D, h, W, R, O, IW, rhs, friction_on)
        for k in range(3):
            th2[k] = th[k] + 0.5 * dt * (om[k] + 0.5 * dt * k1[k])
            om2[k] = om[k] + 0.5 * dt * k2[k]
        _accel(P, S, th2, om2, t + 0.5 * dt, free, fsign, k3, D, h, W, R, O, IW, rhs, friction_on)
        for k in range(3):
            th2[k] = th[k] + dt * (om[k] + 0.5 * dt * k2[k])
            om2[k] = om[k] + dt * k3[k]
        _accel(P, S, th2, om2, t + dt, free, fsign, k4, D, h, W, R, O, IW, rhs, friction_on)
        for k in range(3):
            # second-order form of RK4 for theta'' = f: theta uses k1..k3
            new_th = th[k] + dt * om[k] + dt * dt / 6.0 * (k1[k] + k2[k] + k3[k])
            new_om = om[k] + dt / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
            if friction_on and free[k] and fsign[k] != 0.0 and new_om * fsign[k] < 0.0:
                # crossed zero: the joint stopped inside the step; put it where it stopped
                # (linear rate over the step) and let stiction decide from there
                frac = om[k] / (om[k] - new_om) if om[k] != new_om else 0.0
                new_th = th[k] + 0.5 * om[k] * frac * dt
                new_om = 0.0
            if not free[k]:
                new_om = 0.0
                new_th = th[k]
            S[S_THETA + k] = new_th
            S[S_OMEGA + k] = new_om
        S[S_T] = t + dt
        _finish_base_stop(S, t + dt)
        for k in range(3):
            th[k] = S[S_THETA + k]
        _push_imu_history(P, S, th, t + dt, pos, R, O)


@njit(cache=True, fastmath=True)
def _push_imu_history(P, S, th, t, pos, R, O):
    """Record the IMU point for the accelerometer's second difference."""
    imu_position_ground(P, S, th, t, pos, R, O)
    for k in range(6):
        S[S_POS_HIST + k] = S[S_POS_HIST + 3 + k]
    for k in range(3):
        S[S_POS_HIST + 6 + k] = pos[k]
    if S[S_HIST_N] < 3.0:
        S[S_HIST_N] += 1.0


@njit(cache=True, fastmath=True)
def _finish_base_stop(S, t):
    """An axis told to stop has ramped down over one period: clear it."""
    for k in range(3):
        t_stop = S[S_BASE_STOP + k]
        if t_stop > 0.0 and S[S_BASE_FREQ + k] > 0.0 and t >= t_stop + 1.0 / S[S_BASE_FREQ + k]:
            S[S_BASE_AMP + k] = 0.0
            S[S_BASE_STOP + k] = 0.0
