"""A "3D" view of the gimbal pose: the three bodies and the camera axis as a projected
wireframe, from the newest joint angles and references (``plant.kinematics``).

Drawn with plain pyqtgraph lines: OpenGL under Xvfb is 2-5x slower (TOOLCHAIN.md).
The view refreshes at ``refresh_ms`` while the gimbal moves; a pose that moved less than
:data:`STILL_RAD` is not redrawn, and after :data:`STILL_AFTER_S` without motion the view
polls at ``IDLE_REFRESH_MS`` only, back to full rate on the first motion.  Nothing is drawn
while the view is hidden or its window minimised.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget

from plant import kinematics as kin  # the lead's kinematics: the view shows the model's geometry

BODY_COLOURS = ("#9aa4b0", "#4da6ff", "#33cc66", "#ff9933")  # base, yaw link, roll link, cradle
# above the encoder's flicker at rest (half a 0.35 deg count through the EMA), and about a
# pixel at the 12 cm links even in a large view
STILL_RAD = math.radians(0.3)
STILL_AFTER_S = 1.0
IDLE_REFRESH_MS = 500


def pose_points(params, theta) -> list[np.ndarray]:
    """Polylines (frame 0, metres): body 0 (mount post), links 1-2, the cradle, the camera axis
    (x3, 8 cm) and the camera body.

    Follows the factorisation of ``plant.kinematics``: each link runs from its joint axis
    along the offsets of its transform.
    """
    t01, t02, t03 = kin.fk_transforms(params, theta)

    def at(t, p):
        return (t @ np.array([*p, 1.0]))[:3]

    o = np.zeros(3)
    mount = np.array([0.0, 0.0, params.h1])
    base = np.array([o + [0.0, 0.0, -0.03], o])
    link1 = np.array([o, mount, at(t01, (0.0, 0.0, 0.0)), at(t01, (params.l2, 0.0, 0.0))])
    link2 = np.array([at(t01, (params.l2, 0.0, 0.0)), at(t02, (0.0, 0.0, 0.0)),
                      at(t02, (0.0, params.b2, 0.0)), at(t02, (0.0, params.b2 / 2, 0.0))])
    cradle = np.array([at(t02, (0.0, params.b2 / 2, 0.0)), at(t03, (0.0, 0.0, 0.0))])
    camera = np.array([at(t03, (0.0, 0.0, 0.0)), at(t03, (0.08, 0.0, 0.0))])
    return [base, link1, link2, cradle, camera, camera_box(t03)]


# a 5 x 4 x 3 cm camera body centred on the cradle's origin, as edges split by NaN rows
_BOX = np.array([[x, y, z] for x in (-0.02, 0.03) for y in (-0.02, 0.02) for z in (-0.015, 0.015)])
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def camera_box(t03: np.ndarray) -> np.ndarray:
    """The camera body's 12 edges in frame 0 (NaN between edges, for ``connect="finite"``)."""
    corners = (t03[:3, :3] @ _BOX.T).T + t03[:3, 3]
    rows = []
    for a, b in _EDGES:
        rows += [corners[a], corners[b], [np.nan] * 3]
    return np.array(rows)


def project(points: np.ndarray, azimuth_rad: float = math.radians(35),
            elevation_rad: float = math.radians(25)) -> np.ndarray:
    """Orthographic view of frame-0 points (z down) onto screen (x right, y up)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    ca, sa = math.cos(azimuth_rad), math.sin(azimuth_rad)
    right = y * ca - x * sa
    depth = x * ca + y * sa
    up = -z * math.cos(elevation_rad) + depth * math.sin(elevation_rad)
    return np.column_stack((right, up))


class PoseView(QWidget):
    """Pose of the gimbal from a TelemetryStore, refreshed at ``refresh_ms``."""

    def __init__(self, store, params=None, refresh_ms: int = 100, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        if params is None:
            from plant.params import load_params

            params = load_params()
        self.store = store
        self.params = params
        self.theta_rad = np.zeros(3)
        self.refresh_ms = int(refresh_ms)
        self.draws = 0  # poses drawn (for tests and the bench)
        self._drawn: tuple[np.ndarray, np.ndarray | None] | None = None
        self._still_s = 0.0
        self.plot = pg.PlotWidget()
        self.plot.setBackground("#101418")
        self.plot.setAspectLocked(True)
        self.plot.hideAxis("left")
        self.plot.hideAxis("bottom")
        self.plot.setMouseEnabled(False, False)
        self.plot.setMenuEnabled(False)
        # frame the pose at rest, with room for the links to swing
        rest = project(np.vstack(pose_points(params, np.zeros(3))[:-1]))
        centre = 0.5 * (rest.min(axis=0) + rest.max(axis=0))
        half = 0.75 * float(np.ptp(rest, axis=0).max()) + 0.02
        self.plot.setRange(xRange=(centre[0] - half, centre[0] + half),
                           yRange=(centre[1] - half, centre[1] + half), padding=0)
        names = ("mount", "yaw link", "roll link", "cradle", "camera axis", "camera")
        colours = (*BODY_COLOURS, "#ff4060", "#ff4060")
        widths = (3, 3, 3, 3, 2, 1)
        self.ghosts = [self.plot.plot(pen=pg.mkPen("#505860", width=1), connect="finite") for _ in names]
        self.lines = [self.plot.plot(pen=pg.mkPen(c, width=w), name=n, connect="finite")
                      for n, c, w in zip(names, colours, widths, strict=True)]
        self.label = QLabel("")
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.plot, 1)
        layout.addWidget(self.label)
        self.set_pose(np.zeros(3), None)
        self._timer = QTimer(self)
        self._timer.timeout.connect(self.refresh)
        if refresh_ms > 0:
            self._timer.start(refresh_ms)

    def refresh(self) -> None:
        if not self.isVisible() or self.window().isMinimized():
            return  # a hidden tab or a minimised window costs nothing
        t = self.store.last_t()
        if t is None:
            return
        snap = self.store.snapshot(t - 0.05, t)
        if snap.t_s.size == 0:
            return
        theta = snap.telemetry[0:3, -1]
        ref = snap.reference[0:3, -1] if snap.t_ref_s.size else None
        if self._moved(theta, ref):
            self._still_s = 0.0
            self._set_rate(self.refresh_ms)
            self.set_pose(theta, ref)
        else:
            self._still_s += self._timer.interval() / 1000.0
            if self._still_s >= STILL_AFTER_S:
                self._set_rate(max(self.refresh_ms, IDLE_REFRESH_MS))

    def _moved(self, theta, ref) -> bool:
        """Whether the pose (or its reference ghost) differs from the one drawn by STILL_RAD or more."""
        if self._drawn is None:
            return True
        d_theta, d_ref = self._drawn
        if not np.all(np.abs(np.asarray(theta) - d_theta) < STILL_RAD):
            return True
        if (ref is None) != (d_ref is None):
            return True
        return ref is not None and not np.all(np.abs(np.asarray(ref) - d_ref) < STILL_RAD)

    def _set_rate(self, ms: int) -> None:
        if self._timer.isActive() and self._timer.interval() != ms:
            self._timer.setInterval(ms)

    def set_pose(self, theta_rad, theta_ref_rad=None) -> None:
        """Draw the pose of ``theta_rad`` (and a grey ghost at the reference, if given)."""
        self.theta_rad = np.asarray(theta_rad, dtype=float)
        for line, pts in zip(self.lines, pose_points(self.params, self.theta_rad), strict=True):
            xy = project(pts)
            line.setData(xy[:, 0], xy[:, 1])
        if theta_ref_rad is not None:
            for ghost, pts in zip(self.ghosts, pose_points(self.params, theta_ref_rad), strict=True):
                xy = project(pts)
                ghost.setData(xy[:, 0], xy[:, 1])
        self._drawn = (self.theta_rad.copy(),
                       None if theta_ref_rad is None else np.asarray(theta_ref_rad, dtype=float).copy())
        self.draws += 1
        deg = np.degrees(self.theta_rad)
        self.label.setText(f"yaw {deg[0]:+.1f}°  roll {deg[1]:+.1f}°  pitch {deg[2]:+.1f}°"
                           + ("   (grey: reference)" if theta_ref_rad is not None else ""))
