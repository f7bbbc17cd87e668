"""Bounded telemetry buffers behind the live plots, and their min/max decimation.

The client's reader thread appends (under a lock, a few microseconds a sample); the GUI
pulls copies of a time window on its own timer.  Nothing here knows about Qt.

Time is device time: ``t_s = tick / 100`` (the control loop runs at 100 Hz), so a plot
of a replay or a sped-up simulation is on the gimbal's clock, not the wall clock.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from protocol.types import AXES, ReferenceSample, TelemetrySample

TICK_S = 0.01  # one control-loop tick (100 Hz)

# Column names carry their SI unit; order is the order of the fields in $T / $R.
TELEMETRY_CHANNELS: tuple[str, ...] = tuple(
    f"{quantity}.{axis}"
    for quantity in ("theta_rad", "omega_rad_s", "gyro_rad_s", "attitude_rad", "motor_permille")
    for axis in AXES
)
REFERENCE_CHANNELS: tuple[str, ...] = tuple(
    f"{quantity}.{axis}" for quantity in ("theta_ref_rad", "omega_ref_rad_s") for axis in AXES
)


class RingBuffer:
    """Fixed-capacity rows of ``(t_s, value[0..n_cols-1])``, oldest overwritten first.

    Parameters
    ----------
    n_cols : int
        Values per row.
    capacity : int
        Rows kept; older rows are dropped.
    """

    def __init__(self, n_cols: int, capacity: int) -> None:
        if capacity < 2:
            raise ValueError("capacity must be at least 2")
        self.capacity = int(capacity)
        self.n_cols = int(n_cols)
        self._t = np.zeros(self.capacity)
        self._v = np.zeros((self.n_cols, self.capacity))
        self._head = 0      # next row to write
        self._count = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        with self._lock:
            self._head = 0
            self._count = 0

    def append(self, t_s: float, values) -> None:
        """Append one row; a time earlier than the newest one starts the buffer afresh."""
        with self._lock:
            if self._count and t_s < self._t[(self._head - 1) % self.capacity]:
                # device restarted (tick counter back to 0): old rows would fold the time axis
                self._head = 0
                self._count = 0
            self._t[self._head] = t_s
            self._v[:, self._head] = values
            self._head = (self._head + 1) % self.capacity
            self._count = min(self._count + 1, self.capacity)

    def extend(self, t_s: np.ndarray, values: np.ndarray) -> None:
        """Append many rows at once (``values`` shaped ``(n_cols, n)``); for benches and replays."""
        t_s = np.asarray(t_s, dtype=float)
        values = np.asarray(values, dtype=float).reshape(self.n_cols, -1)
        if t_s.size > self.capacity:
            t_s, values = t_s[-self.capacity:], values[:, -self.capacity:]
        with self._lock:
            n = t_s.size
            idx = (self._head + np.arange(n)) % self.capacity
            self._t[idx] = t_s
            self._v[:, idx] = values
            self._head = (self._head + n) % self.capacity
            self._count = min(self._count + n, self.capacity)

    def last_t(self) -> float | None:
        with self._lock:
            return float(self._t[(self._head - 1) % self.capacity]) if self._count else None

    def window(self, t_start_s: float | None = None, t_end_s: float | None = None):
        """Copies of the rows with ``t_start_s <= t <= t_end_s``, oldest first.

        Returns
        -------
        t_s : ndarray, shape (n,)
        values : ndarray, shape (n_cols, n)
        """
        with self._lock:
            n = self._count
            start = (self._head - n) % self.capacity
            if start + n <= self.capacity:
                t = self._t[start:start + n]
                lo = 0 if t_start_s is None else int(np.searchsorted(t, t_start_s, "left"))
                hi = n if t_end_s is None else int(np.searchsorted(t, t_end_s, "right"))
                return t[lo:hi].copy(), self._v[:, start + lo:start + hi].copy()
            # wrapped: search both halves without concatenating the whole buffer
            t = np.concatenate((self._t[start:], self._t[:self._head]))
            lo = 0 if t_start_s is None else int(np.searchsorted(t, t_start_s, "left"))
            hi = n if t_end_s is None else int(np.searchsorted(t, t_end_s, "right"))
            idx = (start + np.arange(lo, hi)) % self.capacity
            return t[lo:hi].copy(), self._v[:, idx]


@dataclass
class Snapshot:
    """Copies of one time window of both streams (SI units, columns as named)."""

    t_s: np.ndarray
    telemetry: np.ndarray          # (len(TELEMETRY_CHANNELS), n)
    t_ref_s: np.ndarray
    reference: np.ndarray          # (len(REFERENCE_CHANNELS), m)

    def channel(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_s, values)`` of one channel by name."""
        if name in TELEMETRY_CHANNELS:
            return self.t_s, self.telemetry[TELEMETRY_CHANNELS.index(name)]
        return self.t_ref_s, self.reference[REFERENCE_CHANNELS.index(name)]


class TelemetryStore:
    """Telemetry (``$T``) and reference (``$R``) history, bounded, thread-safe.

    Use :meth:`on_client_event` as a :class:`protocol.client.GimbalClient` listener.

    Parameters
    ----------
    capacity : int
        Samples kept per stream (default 10 min at 100 Hz).
    """

    def __init__(self, capacity: int = 60_000) -> None:
        self.telemetry = RingBuffer(len(TELEMETRY_CHANNELS), capacity)
        self.reference = RingBuffer(len(REFERENCE_CHANNELS), capacity)

    def clear(self) -> None:
        self.telemetry.clear()
        self.reference.clear()

    def append_telemetry(self, sample: TelemetrySample) -> None:
        row = (*sample.theta_rad, *sample.omega_rad_s, *sample.gyro_rad_s,
               *sample.attitude_rad, *sample.motor_permille)
        self.telemetry.append(sample.tick * TICK_S, row)

    def append_reference(self, sample: ReferenceSample) -> None:
        self.reference.append(sample.tick * TICK_S, (*sample.theta_ref_rad, *sample.omega_ref_rad_s))

    def on_client_event(self, event: str, payload) -> None:
        """Client listener: keeps ``telemetry`` and ``reference``, ignores the rest."""
        if event == "telemetry":
            self.append_telemetry(payload)
        elif event == "reference":
            self.append_reference(payload)

    def last_t(self) -> float | None:
        """Newest telemetry time (s of device time), or None when empty."""
        return self.telemetry.last_t()

    def snapshot(self, t_start_s: float | None = None, t_end_s: float | None = None) -> Snapshot:
        t, v = self.telemetry.window(t_start_s, t_end_s)
        tr, vr = self.reference.window(t_start_s, t_end_s)
        return Snapshot(t, v, tr, vr)


def minmax_decimate(t_s: np.ndarray, values: np.ndarray, n_bins: int):
    """Reduce every row of ``values`` to a min and a max per time bin, all rows in one pass.

    Peaks survive (unlike stride subsampling), and the cost is one vectorised reduction
    over all curves instead of one downsampling call per curve.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
    values : ndarray, shape (rows, n)
    n_bins : int
        Bins wanted; the output has ``2 * n_bins`` points per row (fewer when n is small).

    Returns
    -------
    t_out : ndarray, shape (m,)
    v_out : ndarray, shape (rows, m)
        Unchanged when ``n <= 2 * n_bins``.
    """
    n = t_s.size
    if n <= 2 * n_bins or n_bins < 1:
        return t_s, values
    per_bin = n // n_bins
    used = per_bin * n_bins
    # bins end at the newest sample so the curve always reaches "now"; the oldest
    # leftover samples form one short first bin
    v_main = values[:, n - used:].reshape(values.shape[0], n_bins, per_bin)
    t_main = t_s[n - used:].reshape(n_bins, per_bin)
    v_min = v_main.min(axis=2)
    v_max = v_main.max(axis=2)
    v_out = np.empty((values.shape[0], 2 * n_bins))
    v_out[:, 0::2] = v_min
    v_out[:, 1::2] = v_max
    t_out = np.empty(2 * n_bins)
    t_out[0::2] = t_main[:, 0]
    t_out[1::2] = t_main[:, -1]
    if n > used:
        head_t, head_v = t_s[: n - used], values[:, : n - used]
        t_out = np.concatenate((head_t[[0, -1]], t_out))
        v_out = np.concatenate((np.stack((head_v.min(axis=1), head_v.max(axis=1)), axis=1), v_out), axis=1)
    return t_out, v_out


def write_csv(path, snap: Snapshot) -> int:
    """Write a snapshot as CSV, one row per telemetry sample, SI units in the header.

    Reference columns are matched by tick and left empty where no ``$R`` had that tick.
    Returns the number of rows written.
    """
    n = snap.t_s.size
    ref = np.full((len(REFERENCE_CHANNELS), n), np.nan)
    if snap.t_ref_s.size and n:
        idx = np.clip(np.searchsorted(snap.t_ref_s, snap.t_s), 0, snap.t_ref_s.size - 1)
        hit = np.isclose(snap.t_ref_s[idx], snap.t_s, rtol=0.0, atol=TICK_S / 4)
        ref[:, hit] = snap.reference[:, idx[hit]]
    header = ["t_s", *(_csv_name(c) for c in TELEMETRY_CHANNELS), *(_csv_name(c) for c in REFERENCE_CHANNELS)]
    table = np.vstack((snap.t_s[None, :], snap.telemetry, ref)).T
    with open(path, "w", encoding="ascii", newline="") as fh:
        fh.write(",".join(header) + "\n")
        for row in table:
            fh.write(",".join("" if np.isnan(v) else f"{v:.6g}" for v in row) + "\n")
    return n


def _csv_name(channel: str) -> str:
    # "theta_rad.YAW" -> "theta_yaw_rad": unit last, as everywhere else in the project
    quantity, axis = channel.split(".")
    for unit in ("rad_s", "rad", "permille"):
        if quantity.endswith("_" + unit):
            return f"{quantity[: -len(unit) - 1]}_{axis.lower()}_{unit}"
    return f"{quantity}_{axis.lower()}"
