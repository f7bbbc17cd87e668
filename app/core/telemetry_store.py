"""Bounded telemetry buffers behind the live plots, and their min/max decimation.

The client's reader thread appends (under a lock, a few microseconds a sample); the GUI
pulls copies of a time window on its own timer.  Nothing here knows about Qt.

Time is device time: ``t_s = tick / 100`` (the control loop runs at 100 Hz), so a plot
of a replay or a sped-up simulation is on the gimbal's clock, not the wall clock.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from protocol.types import AXES, TICK_S, ReferenceSample, TelemetrySample, TruthSample

# Column names carry their SI unit; order is the order of the fields in $T / $R.
TELEMETRY_CHANNELS: tuple[str, ...] = tuple(
    f"{quantity}.{axis}"
    for quantity in ("theta_rad", "omega_rad_s", "gyro_rad_s", "attitude_rad", "motor_permille")
    for axis in AXES
)
REFERENCE_CHANNELS: tuple[str, ...] = tuple(
    f"{quantity}.{axis}" for quantity in ("theta_ref_rad", "omega_ref_rad_s") for axis in AXES
)
# the simulator's truth (UART $TRUTH, MAVLink KDN_TRU), in protocol.types.TruthSample order;
# "true_attitude" is the camera's, the twin of the estimate "attitude_rad"
TRUTH_CHANNELS: tuple[str, ...] = tuple(
    f"{quantity}.{axis}"
    for quantity in ("true_theta_rad", "true_omega_rad_s", "true_attitude_rad", "true_base_attitude_rad")
    for axis in AXES
)
#: a truth sample at most this far (s of device time) from the newest telemetry: the link delivers truth
TRUTH_FRESH_S = 1.0


BLOCK = 16          # rows per block of the min/max summary
RAW_BIN_LIMIT = 32  # decimate from raw rows up to this many rows per bin, from blocks above


class RingBuffer:
    """Fixed-capacity rows of ``(t_s, value[0..n_cols-1])``, oldest overwritten first.

    Besides the rows it keeps a min/max per block of :data:`BLOCK` rows, updated on
    append, so :meth:`decimated` over an hour of data reads 1/16 of it: the plot of a long
    window costs about what a short one does.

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
        # storage: whole blocks, one spare so the oldest kept block is always complete
        self._size = (-(-self.capacity // BLOCK) + 1) * BLOCK
        self._n_blocks = self._size // BLOCK
        self._t = np.zeros(self._size)
        self._v = np.zeros((self.n_cols, self._size))
        self._bmin = np.zeros((self.n_cols, self._n_blocks))
        self._bmax = np.zeros((self.n_cols, self._n_blocks))
        self._total = 0     # rows written since the last clear; row i lives at i % _size
        self._lock = threading.Lock()

    @property
    def _count(self) -> int:
        return min(self._total, self.capacity)

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        with self._lock:
            self._total = 0

    def append(self, t_s: float, values) -> None:
        """Append one row; a time earlier than the newest one starts the buffer afresh."""
        row = np.asarray(values, dtype=float)
        with self._lock:
            i = self._total
            if i and t_s < self._t[(i - 1) % self._size]:
                # device restarted (tick counter back to 0): old rows would fold the time axis
                i = 0
            k = i % self._size
            self._t[k] = t_s
            self._v[:, k] = row
            b = (i // BLOCK) % self._n_blocks
            if i % BLOCK == 0:
                self._bmin[:, b] = row
                self._bmax[:, b] = row
            else:
                np.minimum(self._bmin[:, b], row, out=self._bmin[:, b])
                np.maximum(self._bmax[:, b], row, out=self._bmax[:, b])
            self._total = i + 1

    def extend(self, t_s: np.ndarray, values: np.ndarray) -> None:
        """Append many rows at once (``values`` shaped ``(n_cols, n)``); for benches and replays."""
        t_s = np.asarray(t_s, dtype=float)
        values = np.asarray(values, dtype=float).reshape(self.n_cols, -1)
        if t_s.size > self.capacity:
            t_s, values = t_s[-self.capacity:], values[:, -self.capacity:]
        if t_s.size == 0:
            return
        with self._lock:
            i0 = self._total
            idx = (i0 + np.arange(t_s.size)) % self._size
            self._t[idx] = t_s
            self._v[:, idx] = values
            self._total = i0 + t_s.size
            self._rebuild_blocks(i0 // BLOCK, (self._total - 1) // BLOCK + 1)

    def _rebuild_blocks(self, j0: int, j1: int) -> None:
        """Recompute the summaries of blocks j0..j1-1 from the rows (lock held)."""
        first = max(j0 * BLOCK, self._total - self._size)
        rows = np.arange(first, self._total)
        data = self._v[:, rows % self._size]
        starts = np.arange(j0, j1) * BLOCK - first
        starts[0] = 0
        cols = np.arange(j0, j1) % self._n_blocks
        self._bmin[:, cols] = np.minimum.reduceat(data, starts, axis=1)
        self._bmax[:, cols] = np.maximum.reduceat(data, starts, axis=1)

    def last_t(self) -> float | None:
        with self._lock:
            return float(self._t[(self._total - 1) % self._size]) if self._total else None

    def _search(self, t_s: float | None, side: str, default: int) -> int:
        """Absolute row index of ``t_s`` in time order (lock held), without concatenating."""
        if t_s is None:
            return default
        oldest = self._total - self._count
        a = oldest % self._size
        n_first = min(self._count, self._size - a)  # rows from a to the end of the array
        first = self._t[a:a + n_first]
        if n_first and (n_first == self._count or t_s <= first[-1]):
            return oldest + int(np.searchsorted(first, t_s, side))
        rest = self._t[:self._count - n_first]
        return oldest + n_first + int(np.searchsorted(rest, t_s, side))

    def _range(self, t_start_s, t_end_s) -> tuple[int, int]:
        lo = self._search(t_start_s, "left", self._total - self._count)
        hi = self._search(t_end_s, "right", self._total)
        return lo, max(lo, hi)

    def _rows(self, lo: int, hi: int):
        a, b = lo % self._size, (hi - 1) % self._size + 1 if hi > lo else lo % self._size
        if hi - lo <= 0:
            return np.zeros(0), np.zeros((self.n_cols, 0))
        if a < b:
            return self._t[a:b].copy(), self._v[:, a:b].copy()
        idx = np.arange(lo, hi) % self._size
        return self._t[idx], self._v[:, idx]

    def window(self, t_start_s: float | None = None, t_end_s: float | None = None):
        """Copies of the rows with ``t_start_s <= t <= t_end_s``, oldest first.

        Returns
        -------
        t_s : ndarray, shape (n,)
        values : ndarray, shape (n_cols, n)
        """
        with self._lock:
            return self._rows(*self._range(t_start_s, t_end_s))

    def decimated(self, t_start_s: float | None, t_end_s: float | None, n_bins: int):
        """Like :func:`minmax_decimate` of :meth:`window`, but reading block summaries
        when the window holds more than ``RAW_BIN_LIMIT`` rows per bin."""
        with self._lock:
            lo, hi = self._range(t_start_s, t_end_s)
            if hi - lo <= RAW_BIN_LIMIT * n_bins:
                t, v = self._rows(lo, hi)
                use_raw = True
            else:
                use_raw = False
                jb0, jb1 = -(-lo // BLOCK), hi // BLOCK   # whole blocks inside [lo, hi)
                # whole blocks are at most two slices of the ring: copies, not fancy indexing
                a0, n_blk = jb0 % self._n_blocks, jb1 - jb0
                parts = ([slice(a0, a0 + n_blk)] if a0 + n_blk <= self._n_blocks
                         else [slice(a0, self._n_blocks), slice(0, a0 + n_blk - self._n_blocks)])
                t_blocks = self._t.reshape(self._n_blocks, BLOCK)
                bmin = np.concatenate([self._bmin[:, p] for p in parts], axis=1)
                bmax = np.concatenate([self._bmax[:, p] for p in parts], axis=1)
                t_first = np.concatenate([t_blocks[p, 0] for p in parts])
                t_last = np.concatenate([t_blocks[p, -1] for p in parts])
                head = self._rows(lo, jb0 * BLOCK)
                tail = self._rows(jb1 * BLOCK, hi)
        if use_raw:
            return minmax_decimate(t, v, n_bins)
        n_blk = bmin.shape[1]
        per = -(-n_blk // n_bins)   # ceil: the leftover is then shorter than one bin
        n_bins = n_blk // per
        used = per * n_bins
        skip = n_blk - used  # the oldest leftover blocks join the head
        v_min = bmin[:, skip:].reshape(self.n_cols, n_bins, per).min(axis=2)
        v_max = bmax[:, skip:].reshape(self.n_cols, n_bins, per).max(axis=2)
        t_out = np.empty(2 * n_bins)
        t_out[0::2] = t_first[skip:].reshape(n_bins, per)[:, 0]
        t_out[1::2] = t_last[skip:].reshape(n_bins, per)[:, -1]
        v_out = np.empty((self.n_cols, 2 * n_bins))
        _interleave(v_out, v_min, v_max)
        pieces_t, pieces_v = [], []
        head_t, head_v = head
        if skip:
            head_v = np.concatenate((head_v, bmin[:, :skip], bmax[:, :skip]), axis=1)
            head_t = np.concatenate((head_t, t_first[:skip], t_last[:skip]))
        for pt, pv in ((head_t, head_v), (t_out, v_out), tail):
            if pt.size == 0:
                continue
            if pv is v_out:
                pieces_t.append(pt)
                pieces_v.append(pv)
            else:  # a short run: one min/max pair
                pieces_t.append(np.array([pt.min(), pt.max()]))
                pieces_v.append(np.stack((pv.min(axis=1), pv.max(axis=1)), axis=1))
        return np.concatenate(pieces_t), np.concatenate(pieces_v, axis=1)


def _no_truth() -> np.ndarray:
    return np.zeros((len(TRUTH_CHANNELS), 0))


@dataclass
class Snapshot:
    """Copies of one time window of the streams (SI units, columns as named); the truth
    stream is empty unless the link is the simulator sending it."""

    t_s: np.ndarray
    telemetry: np.ndarray          # (len(TELEMETRY_CHANNELS), n)
    t_ref_s: np.ndarray
    reference: np.ndarray          # (len(REFERENCE_CHANNELS), m)
    t_truth_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth: np.ndarray = field(default_factory=_no_truth)   # (len(TRUTH_CHANNELS), k)

    def channel(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_s, values)`` of one channel by name."""
        if name in TELEMETRY_CHANNELS:
            return self.t_s, self.telemetry[TELEMETRY_CHANNELS.index(name)]
        if name in TRUTH_CHANNELS:
            return self.t_truth_s, self.truth[TRUTH_CHANNELS.index(name)]
        return self.t_ref_s, self.reference[REFERENCE_CHANNELS.index(name)]

    def between(self, t_start_s: float, t_end_s: float) -> Snapshot:
        """The part of this snapshot with ``t_start_s <= t < t_end_s`` (views, not copies)."""
        parts = []
        for t, v in ((self.t_s, self.telemetry), (self.t_ref_s, self.reference), (self.t_truth_s, self.truth)):
            a, b = np.searchsorted(t, [t_start_s, t_end_s])
            parts += [t[a:b], v[:, a:b]]
        return Snapshot(*parts)


class TelemetryStore:
    """Telemetry (``$T``), reference (``$R``) and simulator truth (``$TRUTH``) history,
    bounded, thread-safe.

    The truth stream stays empty on a real device (it never sends truth); nothing reads it
    unless a truth trace is shown.

    Use :meth:`on_client_event` as a :class:`protocol.client.GimbalClient` listener.

    Parameters
    ----------
    capacity : int
        Samples kept per stream (default 10 min at 100 Hz).
    """

    def __init__(self, capacity: int = 60_000) -> None:
        self.telemetry = RingBuffer(len(TELEMETRY_CHANNELS), capacity)
        self.reference = RingBuffer(len(REFERENCE_CHANNELS), capacity)
        self.truth = RingBuffer(len(TRUTH_CHANNELS), capacity)

    def clear(self) -> None:
        self.telemetry.clear()
        self.reference.clear()
        self.truth.clear()

    def append_telemetry(self, sample: TelemetrySample) -> None:
        row = (*sample.theta_rad, *sample.omega_rad_s, *sample.gyro_rad_s,
               *sample.attitude_rad, *sample.motor_permille)
        self.telemetry.append(sample.tick * TICK_S, row)

    def append_reference(self, sample: ReferenceSample) -> None:
        self.reference.append(sample.tick * TICK_S, (*sample.theta_ref_rad, *sample.omega_ref_rad_s))

    def append_truth(self, sample: TruthSample) -> None:
        self.truth.append(sample.tick * TICK_S, (*sample.theta_rad, *sample.omega_rad_s,
                                                 *sample.camera_attitude_rad, *sample.base_attitude_rad))

    def on_client_event(self, event: str, payload) -> None:
        """Client listener: keeps ``telemetry``, ``reference`` and ``truth``, ignores the rest."""
        if event == "telemetry":
            self.append_telemetry(payload)
        elif event == "reference":
            self.append_reference(payload)
        elif event == "truth":
            self.append_truth(payload)

    def has_truth(self) -> bool:
        """Whether the link delivers truth: the newest truth sample is within
        :data:`TRUTH_FRESH_S` of the newest telemetry (so stale truth of an earlier ``sim``
        connection does not count on the hardware link that followed)."""
        t_tel, t_truth = self.telemetry.last_t(), self.truth.last_t()
        return t_tel is not None and t_truth is not None and abs(t_tel - t_truth) <= TRUTH_FRESH_S

    def last_t(self) -> float | None:
        """Newest telemetry time (s of device time), or None when empty."""
        return self.telemetry.last_t()

    def decimated(self, t_start_s: float, t_end_s: float, n_bins: int):
        """Min/max-decimated window of both streams: ``(t, telemetry, t_ref, reference)``."""
        t, v = self.telemetry.decimated(t_start_s, t_end_s, n_bins)
        tr, vr = self.reference.decimated(t_start_s, t_end_s, n_bins)
        return t, v, tr, vr

    def decimated_truth(self, t_start_s: float, t_end_s: float, n_bins: int):
        """Min/max-decimated window of the truth stream: ``(t, truth)``; read only for shown
        truth traces, so a hidden one costs nothing."""
        return self.truth.decimated(t_start_s, t_end_s, n_bins)

    def snapshot(self, t_start_s: float | None = None, t_end_s: float | None = None) -> Snapshot:
        t, v = self.telemetry.window(t_start_s, t_end_s)
        tr, vr = self.reference.window(t_start_s, t_end_s)
        tt, vt = self.truth.window(t_start_s, t_end_s)
        return Snapshot(t, v, tr, vr, tt, vt)


def _interleave(out: np.ndarray, v_min: np.ndarray, v_max: np.ndarray) -> None:
    """Bin i as (min, max) for even i, (max, min) for odd i: the joining segment between
    bins then stays short, which halves the pixels a dense (noisy) curve paints."""
    out[:, 0::4], out[:, 1::4] = v_min[:, 0::2], v_max[:, 0::2]
    out[:, 2::4], out[:, 3::4] = v_max[:, 1::2], v_min[:, 1::2]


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
    per_bin = -(-n // n_bins)  # ceil: the leftover is then shorter than one bin
    n_bins = n // per_bin
    used = per_bin * n_bins
    # bins end at the newest sample so the curve always reaches "now"; the oldest
    # leftover samples form one short first bin
    v_main = values[:, n - used:].reshape(values.shape[0], n_bins, per_bin)
    t_main = t_s[n - used:].reshape(n_bins, per_bin)
    v_min = v_main.min(axis=2)
    v_max = v_main.max(axis=2)
    v_out = np.empty((values.shape[0], 2 * n_bins))
    _interleave(v_out, v_min, v_max)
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

    Reference columns are matched by tick and left empty where no ``$R`` had that tick;
    the simulator's truth columns (``true_theta_yaw_rad`` ...) follow the same way when the
    snapshot holds any truth, and are left out otherwise.
    Returns the number of rows written.
    """
    n = snap.t_s.size
    streams = [(REFERENCE_CHANNELS, snap.t_ref_s, snap.reference)]
    if snap.t_truth_s.size:
        streams.append((TRUTH_CHANNELS, snap.t_truth_s, snap.truth))
    header = ["t_s", *(_csv_name(c) for c in TELEMETRY_CHANNELS)]
    columns = [snap.t_s[None, :], snap.telemetry]
    for channels, t_other, other in streams:
        header += [_csv_name(c) for c in channels]
        columns.append(_by_tick(snap.t_s, t_other, other))
    table = np.vstack(columns).T
    with open(path, "w", encoding="ascii", newline="") as fh:
        fh.write(",".join(header) + "\n")
        for row in table:
            fh.write(",".join("" if np.isnan(v) else f"{v:.6g}" for v in row) + "\n")
    return n


def _by_tick(t_s: np.ndarray, t_other_s: np.ndarray, other: np.ndarray) -> np.ndarray:
    """The rows of ``other`` at the times ``t_s`` (same tick), NaN where it has none."""
    out = np.full((other.shape[0], t_s.size), np.nan)
    if t_other_s.size and t_s.size:
        idx = np.clip(np.searchsorted(t_other_s, t_s), 0, t_other_s.size - 1)
        hit = np.isclose(t_other_s[idx], t_s, rtol=0.0, atol=TICK_S / 4)
        out[:, hit] = other[:, idx[hit]]
    return out


def _csv_name(channel: str) -> str:
    # "theta_rad.YAW" -> "theta_yaw_rad": unit last, as everywhere else in the project
    quantity, axis = channel.split(".")
    for unit in ("rad_s", "rad", "permille"):
        if quantity.endswith("_" + unit):
            return f"{quantity[: -len(unit) - 1]}_{axis.lower()}_{unit}"
    return f"{quantity}_{axis.lower()}"
