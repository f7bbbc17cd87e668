"""Compiled (numba) sensor kernel of the plant: what the IMU and the attitude references see.

It reads the state vector and parameter vector of :mod:`plant.fastmodel` (same layout) and
gives the true sensor quantities; the simulator adds noise and quantisation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.fastmodel import (
    S_GRAVITY,
    S_HIST_N,
    S_OMEGA,
    S_POS_HIST,
    S_T,
    S_THETA,
    _frames,
    _zxy,
    base_motion,
)


@njit(cache=True, fastmath=True)
def sense(P, S, dt, noise, out):
    """True sensor quantities at the present state (before noise/quantisation, added by the caller):

    out[0:3] camera-frame rates (x3, y3, z3) incl. base motion, rad/s
    out[3:6] specific force at the IMU in frame 3 (m/s^2), from the IMU path's second difference
    out[6:9] camera attitude alpha (yaw, roll, pitch) w.r.t. ground
    out[9:12] platform attitude (yaw, roll, pitch)
    """
    th = np.empty(3)
    for k in range(3):
        th[k] = S[S_THETA + k]
    t = S[S_T]
    R = np.empty((3, 3, 3))
    O = np.empty((3, 3))
    _frames(P, th, R, O)
    b = base_motion(S, t)
    e = (b[0], b[1], b[2])
    # camera angular velocity in frame 0: base + sum z_i omega_i; then into frame 3
    w0 = b[3]
    w1 = b[4]
    w2 = b[5]
    om0, om1, om2 = S[S_OMEGA], S[S_OMEGA + 1], S[S_OMEGA + 2]
    w2 += om0
    w0 += R[0, 0, 0] * om1 + R[1, 0, 1] * om2
    w1 += R[0, 1, 0] * om1 + R[1, 1, 1] * om2
    w2 += R[0, 2, 0] * om1 + R[1, 2, 1] * om2
    for i in range(3):
        out[i] = R[2, 0, i] * w0 + R[2, 1, i] * w1 + R[2, 2, i] * w2
    gr0 = np.empty((3, 3))
    _zxy(e[0], e[1], e[2], gr0)
    # gR3 = gR0 0R3
    gr3 = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            gr3[i, j] = gr0[i, 0] * R[2, 0, j] + gr0[i, 1] * R[2, 1, j] + gr0[i, 2] * R[2, 2, j]
    # acceleration of the IMU point in the ground frame (zero until the history fills)
    acc = np.zeros(3)
    if S[S_HIST_N] >= 3.0:
        for i in range(3):
            acc[i] = (S[S_POS_HIST + 6 + i] - 2.0 * S[S_POS_HIST + 3 + i] + S[S_POS_HIST + i]) / (dt * dt)
    g = S[S_GRAVITY]
    f0 = acc[0]
    f1 = acc[1]
    f2 = acc[2] - g
    for i in range(3):
        out[3 + i] = gr3[0, i] * f0 + gr3[1, i] * f1 + gr3[2, i] * f2
    out[6] = math.atan2(-gr3[0, 1], gr3[1, 1])
    out[7] = math.asin(min(1.0, max(-1.0, gr3[2, 1])))
    out[8] = math.atan2(-gr3[2, 0], gr3[2, 2])
    out[9] = e[0]
    out[10] = e[1]
    out[11] = e[2]
