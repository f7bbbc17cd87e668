"""Kinematics of the yaw-roll-pitch gimbal, seed (2.11)-(2.38) with the ERRATA fixes.

Conventions (ERRATA section 1): joint vector theta = (yaw theta1 about z0, roll theta2 about
x1, pitch theta3 about y2); z points down; the transforms factor as

    0T1 = Trans(0,0,h1)  Rz(theta1) Trans(-l1,0,0)
    1T2 = Trans(l2,0,0)  Rx(theta2) Trans(0,-b2/2,0)
    2T3 = Trans(0,b2/2,0) Ry(theta3) Trans(0,0,h3)

Attitudes alpha = (yaw, roll, pitch) use the same intrinsic Z-X'-Y'' order as 0R3 (2.24).
Camera-frame rates Phi are ordered (yaw, roll, pitch) = about (z3, x3, y3), as in (2.37).
Functions take and return numpy arrays, except the scalar forms of the Z-X-Y rotation
(:func:`rot_zxy`, :func:`ik_zxy`: row-major 9-tuples of floats, for the firmware's tick);
angles in rad.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_M_S2 = 9.81


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(rotation: np.ndarray, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def link_transforms(params, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three 4x4 link transforms 0T1 (2.14), 1T2 (2.17), 2T3 (2.20)."""
    th1, th2, th3 = (float(v) for v in theta)
    l1, l2, h1, h3, b2 = params.l1, params.l2, params.h1, params.h3, params.b2
    r1, r2, r3 = rot_z(th1), rot_x(th2), rot_y(th3)
    t01 = homogeneous(r1, np.array([0.0, 0.0, h1]) + r1 @ np.array([-l1, 0.0, 0.0]))
    t12 = homogeneous(r2, np.array([l2, 0.0, 0.0]) + r2 @ np.array([0.0, -b2 / 2, 0.0]))
    t23 = homogeneous(r3, np.array([0.0, b2 / 2, 0.0]) + r3 @ np.array([0.0, 0.0, h3]))
    return t01, t12, t23


def fk_transforms(params, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames 1, 2, 3 in frame 0: 0T1, 0T2, 0T3 (2.21)-(2.23)."""
    t01, t12, t23 = link_transforms(params, theta)
    t02 = t01 @ t12
    return t01, t02, t02 @ t23


def joint_pivots(params, theta) -> np.ndarray:
    """A point on each joint axis in frame 0 (rows): origin 0, origin 1, origin 2."""
    t01, t02, _ = fk_transforms(params, theta)
    return np.array([[0.0, 0.0, 0.0], t01[:3, 3], t02[:3, 3]])


# -- the Z-X-Y rotation (the joint chain's order and the attitude's Euler order) --------------
def _zxy_entries(ca, sa, cb, sb, cc, sc) -> tuple:
    """The nine entries (row-major) of Rz(a) Rx(b) Ry(c) from the cosines and sines; floats or arrays."""
    return (
        ca * cc - sa * sb * sc, -sa * cb, ca * sc + sa * sb * cc,
        sa * cc + ca * sb * sc, ca * cb, sa * sc - ca * sb * cc,
        -cb * sc, sb, cb * cc,
    )


def rot_zxy(a: float, b: float, c: float) -> tuple[float, ...]:
    """Rz(a) Rx(b) Ry(c) as a row-major 9-tuple of floats (the firmware's scalar form, no numpy)."""
    return _zxy_entries(math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c))


def ik_zxy(r: tuple[float, ...]) -> tuple[float, float, float]:
    """Inverse of :func:`rot_zxy` on a row-major 9-tuple: (2.30) with the (2.29) fix."""
    s2 = r[7]
    s2 = 1.0 if s2 > 1.0 else -1.0 if s2 < -1.0 else s2
    return math.atan2(-r[1], r[4]), math.asin(s2), math.atan2(-r[6], r[8])


def rotation_zxy(angles_rad) -> np.ndarray:
    """``Rz(a1) Rx(a2) Ry(a3)`` for (yaw, roll, pitch) of shape (..., 3) -> (..., 3, 3).

    This is both 0R3(theta) (2.22) and gR3(alpha) (2.24): the gimbal's joint order is the
    attitude's Euler order.
    """
    a = np.asarray(angles_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    m = np.stack(np.broadcast_arrays(*_zxy_entries(c[..., 0], s[..., 0], c[..., 1], s[..., 1], c[..., 2], s[..., 2])),
                 -1)
    return m.reshape(a.shape[:-1] + (3, 3))


def camera_rotation(theta) -> np.ndarray:
    """0R3 = Rz(theta1) Rx(theta2) Ry(theta3) (2.22)."""
    return rotation_zxy(theta)


def attitude_rotation(alpha) -> np.ndarray:
    """gR3 = Rz(alpha1) Rx(alpha2) Ry(alpha3) (2.24): yaw, roll, pitch of a frame w.r.t. ground."""
    return rotation_zxy(alpha)


def euler_zxy_from_rotation(r) -> np.ndarray:
    """Inverse of :func:`rotation_zxy` (2.30): (yaw, roll, pitch), shape (..., 3, 3) -> (..., 3).

    theta1 = atan2(-r12, r22), theta2 = asin(r32), theta3 = atan2(-r31, r33)
    (with the (2.29) fix: the (3,3) entry is r33).  Valid for cos(roll) > 0.
    """
    r = np.asarray(r, dtype=float)
    return np.stack([np.arctan2(-r[..., 0, 1], r[..., 1, 1]), np.arcsin(np.clip(r[..., 2, 1], -1.0, 1.0)),
                     np.arctan2(-r[..., 2, 0], r[..., 2, 2])], -1)


def inverse_kinematics(r03: np.ndarray) -> np.ndarray:
    """Joint angles from a camera rotation 0R3 (2.30)."""
    return euler_zxy_from_rotation(r03)


def joint_target_from_attitude(theta, alpha, alpha_des) -> np.ndarray:
    """New joint angles that bring the camera from attitude alpha to alpha_des (seed 2.2.2).

    Uses the exact camera-frame error 3Re = gR3(alpha)^T gR3(alpha_des) (not the Euler
    difference of (2.25)), then 0R3(theta_new) = 0R3(theta) 3Re (2.28) and IK (2.30).
    """
    r_err = attitude_rotation(alpha).T @ attitude_rotation(alpha_des)
    return inverse_kinematics(camera_rotation(theta) @ r_err)


def base_attitude_from_imu(attitude_rad, theta_rad) -> np.ndarray:
    """Base (body 0) attitude from the camera attitude and the joints: gR0 = gR3(alpha) 0R3(theta)^T.

    The camera's attitude in the ground frame times the inverse of the joint chain gives the
    platform's, so hardware needs no second IMU.  ``attitude_rad`` and ``theta_rad`` are
    (yaw, roll, pitch) of shape (3,) or (n, 3); the result has the same shape, in rad.
    """
    g_r3 = rotation_zxy(attitude_rad)
    o_r3 = rotation_zxy(theta_rad)
    return euler_zxy_from_rotation(g_r3 @ np.swapaxes(o_r3, -1, -2))


def camera_jacobian(theta) -> np.ndarray:
    """J of (2.37): camera-frame rates (yaw z3, roll x3, pitch y3) = J @ joint rates."""
    _, th2, th3 = (float(v) for v in theta)
    c2, s2, c3, s3 = math.cos(th2), math.sin(th2), math.cos(th3), math.sin(th3)
    return np.array([[c2 * c3, s3, 0.0], [-c2 * s3, c3, 0.0], [s2, 0.0, 1.0]])


def camera_jacobian_inv(theta) -> np.ndarray:
    """J^-1 of (2.37); singular at roll = +/-90 deg (det J = cos theta2)."""
    _, th2, th3 = (float(v) for v in theta)
    c2, c3, s3 = math.cos(th2), math.cos(th3), math.sin(th3)
    t2 = math.tan(th2)
    return np.array([[c3 / c2, -s3 / c2, 0.0], [s3, c3, 0.0], [-c3 * t2, s3 * t2, 1.0]])


def joint_rates_from_camera_rates(theta, phi) -> np.ndarray:
    """Omega = J^-1 [phi_yaw, phi_roll, phi_pitch] ((2.38) with the ordering fix)."""
    return camera_jacobian_inv(theta) @ np.asarray(phi, dtype=float)


def joint_axes_base(theta) -> np.ndarray:
    """A = [0z1 0z2 0z3]: the joint axes in frame 0 as columns (x, y, z rows)."""
    th1, th2, _ = (float(v) for v in theta)
    c1, s1, c2, s2 = math.cos(th1), math.sin(th1), math.cos(th2), math.sin(th2)
    return np.array([[0.0, c1, -s1 * c2], [0.0, s1, c1 * c2], [1.0, 0.0, s2]])


def joint_rates_from_base_rate(theta, base_rate_xyz) -> np.ndarray:
    """Exact A^-1 Phi0: the joint rates equivalent to a base angular velocity Phi0 (frame 0, x y z).

    The camera stays still in inertial space when the joints turn at minus this.  (3.2) is
    the projection A^T, equal to A^-1 only at theta2 = 0.
    """
    th1, th2, _ = (float(v) for v in theta)
    c1, s1, c2 = math.cos(th1), math.sin(th1), math.cos(th2)
    t2 = math.tan(th2)
    a_inv = np.array([[s1 * t2, -c1 * t2, 1.0], [c1, s1, 0.0], [-s1 / c2, c1 / c2, 0.0]])
    return a_inv @ np.asarray(base_rate_xyz, dtype=float)


def body_rate_from_euler_rates(euler, euler_rates) -> np.ndarray:
    """Angular velocity (x, y, z in the rotated frame) of a frame with Z-X-Y Euler angles."""
    j = camera_jacobian(euler)  # rows (z, x, y)
    w_zxy = j @ np.asarray(euler_rates, dtype=float)
    return np.array([w_zxy[1], w_zxy[2], w_zxy[0]])


def gravity_base_from_attitude(theta, alpha, g: float = GRAVITY_M_S2) -> np.ndarray:
    """(2.55): 0g = 0R3 gR3^T (0, 0, g), gravity acceleration in frame 0 (z down)."""
    return camera_rotation(theta) @ attitude_rotation(alpha).T @ np.array([0.0, 0.0, g])


def gravity_base_from_base_attitude(base_alpha, g: float = GRAVITY_M_S2) -> np.ndarray:
    """Gravity in frame 0 from the platform attitude gR0: 0g = gR0^T (0, 0, g)."""
    return attitude_rotation(base_alpha).T @ np.array([0.0, 0.0, g])


def camera_position(params, theta) -> np.ndarray:
    """0d3 (2.23): the camera / IMU point in frame 0."""
    return fk_transforms(params, theta)[2][:3, 3]


def wrap_angle(a):
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
