"""Offline decoding of recorded MAVLink frames (sessions, tlogs) into telemetry arrays.

The session recorder stores the client's ``raw`` events: whole MAVLink frames, each with
its direction and monotonic receive time.  :func:`decode_frames` turns such records into
the same columns the UART decoder produces, so export and replay can treat a MAVLink
session like a UART one:

* ``values[:, 0:15]`` are the ``$T`` columns (theta, omega, gyro, attitude, motor; each
  yaw, roll, pitch) and ``values[:, 15:21]`` the ``$R`` columns (theta_ref, omega_ref),
  SI units, from ``DEBUG_FLOAT_ARRAY`` ``KDN_TLM`` (see ``docs/mavlink.md``);
* ``truth[:, 0:12]``: the simulated gimbal's true state (``KDN_TRU``, codec.TRUTH_FIELDS
  order: joint angles, joint rates, camera attitude, base attitude), one row per telemetry
  row, NaN where no truth came with that tick (as the UART decoder's ``truth``); its frames
  are also listed as text, like every frame but KDN_TLM / KDN_STS;
* ``status`` rows from ``KDN_STS``;
* every other frame as one line of text, for the event list.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from protocol.mavlink import codec
from protocol.types import MODES

N_VALUES = len(codec.TLM_FIELDS)  # 21
N_TRUTH = len(codec.TRUTH_FIELDS)  # 12


@dataclass
class DecodedFrames:
    """What :func:`decode_frames` found; arrays are in record order."""

    tick: np.ndarray                     # int64 control tick (time_usec / 10 ms)
    t_rx_s: np.ndarray                   # the record's time (host monotonic s)
    values: np.ndarray                   # (n, 21) float64, codec.TLM_FIELDS order
    status: list[tuple[float, int, str, bool, float, int, int]] = field(default_factory=list)
    #: (t, tick, mode, motors_on, vbat_v, rx_bad, tx_drop)
    messages: list[tuple[float, str, str]] = field(default_factory=list)
    #: (t, "rx"/"tx", text) of every frame that is not KDN_TLM / KDN_STS
    bad_frames: int = 0
    #: (n, 12) float64 true state of each telemetry row's tick (NaN: none), codec.TRUTH_FIELDS order
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, N_TRUTH)))


def _name(msg) -> str:
    raw = msg.name
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def decode_frames(records: Iterable[tuple[float, str, bytes]], *, text_messages: bool = True
                  ) -> DecodedFrames:
    """Decode ``(t_s, direction, frame)`` records ("rx" or "tx").

    Frames that do not decode (bad CRC, unknown ids, torn) are counted in ``bad_frames``
    and skipped; a record may hold one or more whole frames.
    """
    parsers = {"rx": codec.MavParser(), "tx": codec.MavParser()}
    ticks: list[int] = []
    times: list[float] = []
    rows: list[list[float]] = []
    truth: dict[int, list[float]] = {}
    out = DecodedFrames(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, N_VALUES)))
    for t_s, direction, frame in records:
        parser = parsers.get(direction)
        if parser is None:
            continue
        for msg in parser.feed(frame):
            kind = msg.get_type()
            if kind == "DEBUG_FLOAT_ARRAY" and direction == "rx":
                name = _name(msg)
                if name == codec.TLM_ARRAY_NAME and msg.array_id == codec.TLM_ARRAY_ID:
                    ticks.append(int(msg.time_usec // codec.TICK_US))
                    times.append(float(t_s))
                    rows.append(list(msg.data[:N_VALUES]))
                    continue
                if name == codec.TRUTH_ARRAY_NAME and msg.array_id == codec.TRUTH_ARRAY_ID:
                    truth[int(msg.time_usec // codec.TICK_US)] = list(msg.data[:N_TRUTH])  # and its text
                if name == codec.STATUS_ARRAY_NAME and msg.array_id == codec.STATUS_ARRAY_ID:
                    d = msg.data
                    mode = MODES[int(d[0])] if 0 <= int(d[0]) < len(MODES) else "?"
                    out.status.append((float(t_s), int(msg.time_usec // codec.TICK_US), mode, bool(d[1]),
                                       float(d[2]), int(d[3]), int(d[4])))
                    continue
            if text_messages:
                out.messages.append((float(t_s), direction, str(msg)))
    out.bad_frames = sum(p.bad_frames for p in parsers.values())
    if rows:
        out.tick = np.array(ticks, np.int64)
        out.t_rx_s = np.array(times, float)
        out.values = np.array(rows, float)
        out.truth = np.full((len(rows), N_TRUTH), np.nan)
        for i, tick in enumerate(ticks):
            if tick in truth:
                out.truth[i] = truth[tick]
    return out
