"""Signals of a recorded session on one uniform time grid, per axis, for the analyses.

A session is read through the public reader of :mod:`app.core.recording`
(``open_session`` + ``decode_telemetry``), which decodes UART (``$T``/``$R``) and MAVLink
(``KDN_TLM``) sessions into the same columns.  Rows are placed on the device tick grid
(10 ms per tick, or the telemetry period if the rate was lower); a missing sample (a
dropped frame) is filled by linear interpolation and counted in ``filled``, so the
spectra and the deconvolution see evenly spaced samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.types import TICK_S

AXES = ("yaw", "roll", "pitch")
#: encoder counts per joint revolution (10-bit, seed (3.6)); joint peak-to-peak is given in counts
ENCODER_COUNTS_PER_REV = 1024
#: "at rest": the reference has not changed for at least this long
REST_AFTER_S = 1.0
#: a reference change smaller than this is not a change (1 telemetry LSB is 1e-4)
REF_TOLERANCE = 2e-4

# quantities per axis: name in the analysis -> (decoded column prefix, unit suffix)
QUANTITIES = {
    "theta": ("theta", "rad"),
    "omega": ("omega", "rad_s"),
    "gyro": ("gyro", "rad_s"),
    "att": ("att", "rad"),
    "duty": ("motor", "permille"),
    "theta_ref": ("theta_ref", "rad"),
    "omega_ref": ("omega_ref", "rad_s"),
}


class AnalysisError(ValueError):
    """The session (or the chosen span) cannot be analysed; the message says why."""


@dataclass
class SessionSignals:
    """Uniformly sampled signals of a session (or a span of it).

    ``t_s`` is device time from the session's first sample; ``data[q]`` is an (n, 3)
    array (yaw, roll, pitch) for each quantity of :data:`QUANTITIES` (SI units, duty in
    permille; the references NaN where none was recorded).  ``fs_hz`` is the sample
    rate, ``filled`` the number of samples interpolated over gaps.
    """

    t_s: np.ndarray
    data: dict[str, np.ndarray]
    fs_hz: float
    protocol: str = "uart"
    path: str = ""
    filled: int = 0
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) + 1.0 / self.fs_hz if len(self) else 0.0

    def axis(self, quantity: str, axis: str) -> np.ndarray:
        return self.data[quantity][:, AXES.index(axis)]

    def span(self, t_from_s: float | None, t_to_s: float | None) -> SessionSignals:
        """The samples with ``t_from_s <= t_s <= t_to_s`` (None: open end)."""
        lo = -math.inf if t_from_s is None else t_from_s
        hi = math.inf if t_to_s is None else t_to_s
        sel = (self.t_s >= lo - 1e-9) & (self.t_s <= hi + 1e-9)
        return SessionSignals(self.t_s[sel], {k: v[sel] for k, v in self.data.items()}, self.fs_hz,
                              self.protocol, self.path, self.filled, list(self.warnings))

    @property
    def commanded_attitude(self) -> bool:
        """True for a MAVLink session with attitude setpoints (``att_cmd`` in ``data``)."""
        return "att_cmd" in self.data and bool(np.isfinite(self.data["att_cmd"]).any())

    def reference_pair(self, loop: str) -> tuple[str, str]:
        """``(reference, response)`` quantities of a loop: ``pos`` is theta_ref -> theta, or on a
        MAVLink session with attitude setpoints the commanded -> the estimated camera attitude;
        ``vel`` is omega_ref -> omega."""
        if loop == "vel":
            return "omega_ref", "omega"
        return ("att_cmd", "att") if self.commanded_attitude else ("theta_ref", "theta")

    def rest_mask(self, axis: str, rest_after_s: float = REST_AFTER_S) -> np.ndarray:
        """True where ``axis``'s position reference (:meth:`reference_pair`) has not changed for
        ``rest_after_s``.  Samples without a reference are never at rest.
        """
        return rest_mask(self.axis(self.reference_pair("pos")[0], axis), self.fs_hz, rest_after_s)


def rest_mask(ref: np.ndarray, fs_hz: float, rest_after_s: float = REST_AFTER_S) -> np.ndarray:
    """True at samples whose reference equals every reference of the ``rest_after_s`` before."""
    ref = np.asarray(ref, float)
    n = ref.size
    if n == 0:
        return np.zeros(0, bool)
    changed = np.ones(n, bool)  # sample k differs from k-1 (the first sample counts as a change)
    changed[1:] = ~(np.abs(np.diff(ref)) <= REF_TOLERANCE)  # NaN counts as a change
    changed |= ~np.isfinite(ref)
    last_change = np.maximum.accumulate(np.where(changed, np.arange(n), 0))
    need = int(round(rest_after_s * fs_hz))
    return (np.arange(n) - last_change >= need) & np.isfinite(ref)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the True runs of a boolean array (stop exclusive)."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def session_path(path: str | Path) -> Path:
    """The ``.kdlog`` of a session given as its ``.kdlog`` or as the MAVLink ``.tlog`` beside it."""
    from app.core.recording import SESSION_SUFFIX, TLOG_SUFFIX

    path = Path(path)
    if path.suffix == TLOG_SUFFIX:
        kd = path.with_suffix(SESSION_SUFFIX)
        if not kd.is_file():
            raise AnalysisError(f"{path}: a .tlog is analysed through its session {kd.name}, which is missing")
        return kd
    return path


def load_signals(path: str | Path) -> SessionSignals:
    """Open, decode and regrid a session (UART or MAVLink).

    Raises
    ------
    AnalysisError
        No telemetry in the session.
    app.core.recording.SessionFormatError, OSError
        Not a session file / unreadable.
    """
    from app.core.recording import decode_telemetry, open_session

    path = session_path(path)
    session = open_session(path)
    return from_session(session, decode_telemetry(session))


def from_session(session, telem) -> SessionSignals:
    """Regrid an opened session's decoded telemetry; a MAVLink session also gets ``att_cmd``."""
    sig = from_columns(telem.columns, protocol=telem.protocol, path=str(session.path))
    sig.warnings = list(session.warnings) + sig.warnings
    if telem.protocol == "mavlink":
        t_cmd, alpha = commanded_attitudes(session, telem)
        if t_cmd.size:
            t0 = float(telem.columns["t_s"][0]) if len(telem) else 0.0
            t_cmd, alpha = _snap_to_reference(t_cmd - t0, alpha, sig)
            at = np.searchsorted(t_cmd, sig.t_s + 1e-9, side="right") - 1
            cmd = np.where((at >= 0)[:, None], alpha[np.clip(at, 0, None)], np.nan)
            sig.data["att_cmd"] = cmd
    return sig


#: a commanded attitude change is placed on the joint reference's jump within this (s)
SNAP_S = 0.3
#: smallest commanded change (rad, summed over the axes) that is looked for in the reference
SNAP_MIN_RAD = math.radians(0.5)


def _snap_to_reference(t_cmd: np.ndarray, alpha: np.ndarray, sig: SessionSignals):
    """Keep the setpoints that change the attitude and time each by the gimbal's own record.

    A setpoint's device time comes from the host clock (when it was sent) mapped through the
    telemetry's receive times, which network and scheduling delays smear by several ticks.
    The tick the gimbal acted on it is where its joint reference (``KDN_TLM``) jumps: a
    change of the commanded attitude is moved to the largest jump of the reference within
    :data:`SNAP_S` when that jump is at least half the commanded change.
    """
    prev = np.vstack([np.full((1, 3), np.nan), alpha[:-1]])
    same = np.all((alpha == prev) | (np.isnan(alpha) & np.isnan(prev)), axis=1)
    t_cmd, alpha, prev = t_cmd[~same], alpha[~same], prev[~same]
    ref = sig.data["theta_ref"]
    jump = np.nan_to_num(np.abs(np.diff(ref, axis=0, prepend=ref[:1])).sum(axis=1))
    change = np.nan_to_num(np.abs(alpha - prev)).sum(axis=1)
    t_out = t_cmd.copy()
    for i in np.nonzero(change >= SNAP_MIN_RAD)[0].tolist():
        lo, hi = np.searchsorted(sig.t_s, [t_cmd[i] - SNAP_S, t_cmd[i] + SNAP_S])
        if hi > lo:
            k = lo + int(np.argmax(jump[lo:hi]))
            if jump[k] >= 0.5 * change[i]:
                t_out[i] = sig.t_s[k] - 0.5 / sig.fs_hz  # in force from sample k on
    order = np.argsort(t_out, kind="stable")
    return t_out[order], alpha[order]


#: MAVLink setpoint messages whose quaternion is a commanded camera attitude
ATTITUDE_SETPOINTS = ("GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_DEVICE_SET_ATTITUDE")


def commanded_attitudes(session, telem) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, alpha[n, 3])`` of every attitude setpoint the session sent (device time; rad yaw,
    roll, pitch).  A setpoint without a quaternion (rates only) is NaN: no attitude held."""
    from app.core.recording import KIND_TX
    from protocol.mavlink import codec

    parser = codec.MavParser()
    times, rows = [], []
    for t, _kind, payload in session.frames((KIND_TX,)):
        for msg in parser.feed(payload):
            if msg.get_type() not in ATTITUDE_SETPOINTS:
                continue
            q = [float(v) for v in msg.q]
            ok = all(math.isfinite(v) for v in q) and any(q)
            rows.append(codec.alpha_from_matrix(codec.matrix_from_quat(q)) if ok else (math.nan,) * 3)
            times.append(t)
    if not times:
        return np.zeros(0), np.zeros((0, 3))
    return np.asarray(telem.to_device_time(np.array(times)), float), np.array(rows, float)


def from_columns(columns: dict[str, np.ndarray], *, protocol: str = "uart", path: str = "") -> SessionSignals:
    """Regrid decoded telemetry columns (:data:`app.core.recording.COLUMNS` names)."""
    tick = np.asarray(columns["tick"], np.int64)
    if tick.size < 2:
        raise AnalysisError(f"{path or 'session'}: fewer than 2 telemetry samples; nothing to analyse")
    order = np.argsort(tick, kind="stable")
    tick = tick[order]
    keep = np.concatenate([[True], np.diff(tick) > 0])  # a repeated tick keeps its first sample
    order, tick = order[keep], tick[keep]
    step = int(np.median(np.diff(tick)))  # ticks per telemetry sample (1 at 100 Hz)
    grid = np.arange(tick[0], tick[-1] + 1, step)
    warnings = []
    on_grid = (tick - tick[0]) % step == 0
    if not on_grid.all():
        warnings.append(f"{int((~on_grid).sum())} samples off the {step}-tick telemetry grid were interpolated")
    data = {}
    for q, (prefix, unit) in QUANTITIES.items():
        cols = []
        for a in AXES:
            v = np.asarray(columns[f"{prefix}_{a}_{unit}"], float)[order]
            ok = np.isfinite(v)
            if ok.sum() >= 2:
                g = np.interp(grid, tick[ok], v[ok])
                # no reference before the first / after the last recorded one
                g[(grid < tick[ok][0]) | (grid > tick[ok][-1])] = np.nan
            else:
                g = np.full(grid.size, np.nan)
            cols.append(g)
        data[q] = np.column_stack(cols)
    filled = int(grid.size - np.isin(grid, tick).sum())
    if filled:
        warnings.append(f"{filled} missing telemetry samples filled by interpolation")
    t = (grid - grid[0]) * TICK_S
    return SessionSignals(t, data, 1.0 / (step * TICK_S), protocol, path, filled, warnings)
