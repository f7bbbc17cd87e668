"""Decoded telemetry of a session file: named columns with units, status rows, events, gaps.

:func:`decode_telemetry` hands a UART session's received frames to the vectorised batch
decoder :func:`protocol.uart.decode.decode_frames` and a MAVLink session's to
:func:`protocol.mavlink.decode.decode_frames`; both give the same columns
(:data:`COLUMNS`).  :meth:`Telemetry.gaps` finds where samples are missing (a skipped
corrupt chunk, dropped frames, telemetry switched off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.kdlog import KIND_EVENT, KIND_META, KIND_NAMES, KIND_RX, KIND_TX, Session
from protocol.types import TICK_HZ

_AX = ("yaw", "roll", "pitch")
#: decoded telemetry columns, in ``$T`` then ``$R`` field order, units in the names
T_COLUMNS: tuple[str, ...] = tuple(
    f"{q}_{a}_{u}"
    for q, u in (("theta", "rad"), ("omega", "rad_s"), ("gyro", "rad_s"), ("att", "rad"), ("motor", "permille"))
    for a in _AX
)
R_COLUMNS: tuple[str, ...] = tuple(
    f"{q}_{a}_{u}" for q, u in (("theta_ref", "rad"), ("omega_ref", "rad_s")) for a in _AX
)
COLUMNS: tuple[str, ...] = ("t_s", "tick", "t_rx_s", *T_COLUMNS, *R_COLUMNS)
STATUS_COLUMNS = ("t_s", "tick", "mode", "motors", "vbat_v", "rx_bad", "tx_drop")
PROTOCOLS = ("uart", "mavlink")


@dataclass(frozen=True)
class Gap:
    """Missing samples between two received ones: from ``t_s`` (device time of the last
    sample before) for ``duration_s`` (to the first after), ``samples_lost`` at the rate
    around it."""

    t_s: float
    duration_s: float
    samples_lost: int

    def as_json(self) -> dict:
        return {"t_s": self.t_s, "duration_s": self.duration_s, "samples_lost": self.samples_lost}


@dataclass
class Telemetry:
    """Decoded telemetry of a session: one row per ``$T`` sample, ``$R`` joined by tick.

    ``columns`` maps each name of :data:`COLUMNS` to a float64 array (``tick`` int64).
    ``t_s`` is device time (tick x 10 ms) from the first sample; ``t_rx_s`` the host's
    monotonic receive time from the session start.  Missing ``$R`` rows are NaN.
    ``status`` holds the ``$S`` sentences, ``events`` the JSON records plus commands
    and replies (``{"type": "tx"|"rx", "frame": ...}``), each with ``t_s`` on the
    device timeline, and ``bad_frames`` counts telemetry frames dropped while decoding.
    A MAVLink session fills the same columns from ``KDN_TLM``, ``status`` from
    ``KDN_STS`` and the frames of ``events`` are pymavlink's text of every other message.
    """

    columns: dict[str, np.ndarray]
    status: dict[str, np.ndarray]
    events: list[dict]
    bad_frames: int
    #: "uart" (values exact multiples of the ``$T`` resolution) or "mavlink" (float32 on the wire)
    protocol: str = "uart"

    def __len__(self) -> int:
        return int(self.columns["t_s"].size)

    def to_device_time(self, t_mono_s: np.ndarray | float) -> np.ndarray:
        """Map host monotonic seconds to ``t_s`` by the telemetry's (receive time, tick) pairs."""
        rx = self.columns["t_rx_s"] + self._t0_mono
        if rx.size == 0:
            return np.asarray(t_mono_s, float) * 0.0
        return np.interp(t_mono_s, rx, self.columns["t_s"])

    def gaps(self) -> list[Gap]:
        """Where samples are missing, judged by the tick steps around each step.

        A step of at least twice the median of the steps around it (five each side) is a
        gap, so a change of telemetry rate is not; ``samples_lost`` is the step over that
        median, less one.
        """
        tick = self.columns["tick"]
        if tick.size < 3:
            return []
        d = np.diff(tick).astype(np.int64)
        # candidates first, then the median test on those few: the median of the positive
        # steps around is at least their minimum, so a gap is a step of twice that minimum
        pos = np.concatenate([np.full(5, np.inf), np.where(d > 0, d, np.inf), np.full(5, np.inf)])
        win = np.lib.stride_tricks.sliding_window_view(pos, 5).min(axis=1)
        near = np.minimum(win[: d.size], win[6 : d.size + 6])  # the 5 steps before, the 5 after
        t = self.columns["t_s"]
        out = []
        for i in np.nonzero(d >= 2 * near)[0].tolist():
            around = np.concatenate([d[max(0, i - 5) : i], d[i + 1 : i + 6]])
            step = float(np.median(around[around > 0])) if (around > 0).any() else 0.0
            if step > 0 and d[i] >= 2 * step:
                out.append(Gap(float(t[i]), float(t[i + 1] - t[i]), int(round(d[i] / step)) - 1))
        return out

    _t0_mono: float = 0.0


def session_protocol(session: Session, *, strict: bool = True) -> str:
    """``"uart"`` or ``"mavlink"``: the metadata's ``protocol``, or (metadata lost, written by
    a test double, ``strict=False``) told by the first received frame's first byte: a
    MAVLink start marker, else UART.

    Raises
    ------
    ValueError
        ``strict`` and the metadata names another protocol.
    """
    proto = session.meta.get("protocol")
    if proto in PROTOCOLS:
        return proto
    if strict and proto not in (None, "?"):
        raise ValueError(f"{session.path}: {proto} sessions are not supported (only {', '.join(PROTOCOLS)})")
    rx = np.nonzero((session.kind == KIND_RX) & (session.length > 0))[0]
    if rx.size and int(session.buf[session.offset[rx[0]]]) in (0xFD, 0xFE):
        return "mavlink"
    return "uart"


def _telemetry(tick: np.ndarray, t_rx_s: np.ndarray, values: np.ndarray, bad: int, protocol: str,
               t0_mono: float, tick0: int | None = None) -> Telemetry:
    """Columns from unwrapped ticks, receive times and the 21 values (both protocols)."""
    if tick0 is None:
        tick0 = int(tick[0]) if tick.size else 0
    cols: dict[str, np.ndarray] = {"t_s": (tick - tick0) / TICK_HZ, "tick": tick, "t_rx_s": t_rx_s - t0_mono}
    for j, name in enumerate((*T_COLUMNS, *R_COLUMNS)):
        cols[name] = values[:, j]
    telem = Telemetry(cols, {}, [], bad, protocol=protocol)
    telem._t0_mono = t0_mono
    return telem


def decode_telemetry(session: Session) -> Telemetry:
    """Decode every ``$T``/``$R``/``$S`` frame of a UART session, vectorised; a MAVLink
    session goes through :func:`protocol.mavlink.decode.decode_frames` instead.

    Checksums and field counts are verified; frames that fail are counted in
    ``bad_frames`` and left out, as the live decoder drops them.

    A session whose metadata names neither is decoded as what its frames look like.
    """
    if session_protocol(session, strict=False) == "mavlink":
        return _decode_mavlink(session)
    from protocol.uart.decode import TRUTH_COLUMNS, FrameIndex, decode_frames

    rx = np.nonzero(session.kind == KIND_RX)[0]
    index = FrameIndex(session.raw, session.offset[rx], session.length[rx], session.t_s[rx])
    dec = decode_frames(index)
    t0_mono = float(session.t_s[0]) if len(session) else 0.0
    telem = _telemetry(dec.tick, dec.t_rx_s, dec.values, dec.bad_frames, "uart", t0_mono)
    if np.isfinite(dec.truth).any():  # the simulator's $TRUTH, beside COLUMNS (docs/log-format.md)
        telem.columns.update(zip(TRUTH_COLUMNS, dec.truth.T, strict=True))
    telem.status = _status_columns(dec.status, telem, from_tick=False)
    telem.events = _collect_events(session, telem, rx[dec.other])
    return telem


def _decode_mavlink(session: Session) -> Telemetry:
    """The MAVLink twin of the UART path: ``KDN_TLM`` -> columns, ``KDN_STS`` -> status."""
    from protocol.mavlink.decode import decode_frames

    dec = decode_frames((t, KIND_NAMES[kind], payload) for t, kind, payload in session.frames())
    t0_mono = float(session.t_s[0]) if len(session) else 0.0
    tick0 = int(dec.tick[0]) if dec.tick.size else int(dec.status[0][1]) if dec.status else 0
    telem = _telemetry(dec.tick, dec.t_rx_s, dec.values, dec.bad_frames, "mavlink", t0_mono, tick0)
    # device time straight from each status frame's own tick (time_usec)
    telem.status = _status_columns(dec.status, telem, from_tick=True, tick0=tick0)
    # JSON records and every other frame, merged in time order (both lists are in file order)
    sel = np.nonzero((session.kind == KIND_META) | (session.kind == KIND_EVENT))[0].tolist()
    timed = [(float(session.t_s[i]), session.record_json(i)) for i in sel]
    timed += [(t, {"type": direction, "frame": text}) for t, direction, text in dec.messages]
    timed.sort(key=lambda item: item[0])
    _place_events(telem, timed)
    return telem


def _status_columns(rows: list[tuple], telem: Telemetry, *, from_tick: bool, tick0: int = 0
                    ) -> dict[str, np.ndarray]:
    """Status rows ``(t_mono, tick, mode, motors_on, vbat_v, rx_bad, tx_drop)`` as columns;
    ``t_s`` from each row's tick (MAVLink) or its receive time (UART)."""
    if not rows:
        return {n: np.zeros(0) for n in STATUS_COLUMNS}
    tick = np.array([r[1] for r in rows], np.int64)
    t_s = (tick - tick0) / TICK_HZ if from_tick else telem.to_device_time(np.array([r[0] for r in rows]))
    out = {"t_s": t_s, "tick": tick, "mode": np.array([r[2] for r in rows]),
           "motors": np.array([int(r[3]) for r in rows])}
    for k, name in enumerate(STATUS_COLUMNS[4:], start=4):
        out[name] = np.array([r[k] for r in rows])
    return out


def _place_events(telem: Telemetry, timed: list[tuple[float, dict]]) -> None:
    """Append ``(t_mono, event)`` pairs to ``telem.events`` with device ``t_s`` and ``t_mono_s``."""
    times = telem.to_device_time(np.array([t for t, _ in timed])) if timed else np.zeros(0)
    for (t, obj), t_dev in zip(timed, times.tolist(), strict=True):
        obj["t_s"] = float(t_dev)
        obj["t_mono_s"] = float(t - telem._t0_mono)
        telem.events.append(obj)


def _collect_events(session: Session, telem: Telemetry, replies: np.ndarray) -> list[dict]:
    """JSON records, commands sent and the received frames ``replies``, in file order."""
    sel = np.nonzero(np.isin(session.kind, (KIND_META, KIND_EVENT, KIND_TX)))[0]
    sel = np.union1d(sel, replies[session.length[replies] > 0])
    timed = []
    for i in sel.tolist():
        kind = int(session.kind[i])
        if kind in (KIND_META, KIND_EVENT):
            obj = session.record_json(i)
        else:
            obj = {"type": KIND_NAMES[kind], "frame": session.payload(i).decode("ascii", "replace").rstrip("\r\n")}
        timed.append((float(session.t_s[i]), obj))
    _place_events(telem, timed)
    return telem.events
