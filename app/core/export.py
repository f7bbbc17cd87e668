"""Export a recorded session's decoded telemetry: one registry of formats.

Every format carries the same columns (:data:`app.core.recording.COLUMNS`, units in the
names: ``t_s``, ``tick``, ``theta_pitch_rad``, ``omega_ref_yaw_rad_s``, ``motor_roll_permille``
...) plus, where the format allows, the events (gain changes, test marks, commands and
replies) and the ``$S`` status rows.

:data:`EXPORT_FORMATS` is the one list of formats (name, file extension, writer, one-line
description): ``kardan export --to`` takes its names, the window's export menu lists
them, and the table in ``docs/log-format.md`` is :func:`format_table` (a test checks
it).  A new format is a ``writer(telem, out, meta) -> [files written]`` (here or in a
module of its own) plus one :class:`ExportFormat` entry.

UART and MAVLink sessions export alike (same columns; a MAVLink session's telemetry comes
from ``KDN_TLM``, its status from ``KDN_STS``, its events include every other MAVLink
message as pymavlink's text).

CSV numbers are written in fixed point with the telemetry's own resolution (1e-4 rad, 1
permille, 10 ms ticks) by a vectorised formatter, so a 1 h session exports in about a
second instead of the ~3 s that per-value ``%`` formatting takes.  MAVLink values (float32
on the wire) are written as the shortest decimal that reads back as the same float32.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.recording import (
    COLUMNS,
    R_COLUMNS,
    STATUS_COLUMNS,
    T_COLUMNS,
    Telemetry,
    decode_telemetry,
    open_session,
    session_protocol,
)

# decimals each column is written with in CSV (its resolution on the wire)
_DECIMALS: dict[str, int] = {"t_s": 2, "tick": 0, "t_rx_s": 6}
_DECIMALS.update({c: (0 if c.endswith("_permille") else 4) for c in (*T_COLUMNS, *R_COLUMNS)})
_FLOAT32_COLUMNS = frozenset((*T_COLUMNS, *R_COLUMNS))


def unit_of(column: str) -> str:
    """The unit a column name ends with (``rad``, ``rad/s``, ``s``, ``permille``, ``1``)."""
    if column == "tick":
        return "1"
    for suffix, unit in (("_rad_s", "rad/s"), ("_rad", "rad"), ("_permille", "permille"), ("_s", "s"),
                         ("_v", "V")):
        if column.endswith(suffix):
            return unit
    return "1"


def load_telemetry(session_path: str | os.PathLike) -> Telemetry:
    """Open a session (UART or MAVLink) and decode its telemetry.

    Raises
    ------
    ValueError
        A session of another protocol, or not a session file.
    """
    session = open_session(session_path)
    session_protocol(session)  # refuses other protocols by name
    return decode_telemetry(session)


def export_session(session_path: str | os.PathLike, fmt: str, out: str | os.PathLike) -> list[Path]:
    """Write ``session_path`` as ``fmt`` to ``out``; return the files written.

    Raises
    ------
    ValueError
        Unknown format or an unsupported session.
    OSError
        The output cannot be written.
    """
    spec = export_format(fmt)
    telem = load_telemetry(session_path)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise OSError(f"output folder {out.parent} does not exist")
    meta = {"source": str(session_path), "columns": {c: unit_of(c) for c in COLUMNS}}
    return spec.writer(telem, out, meta)


# -- CSV -------------------------------------------------------------------------------------
_POW10 = 10 ** np.arange(1, 19, dtype=np.int64)
#: rows formatted per block: keeps the character matrices in cache-sized pieces
CSV_BLOCK_ROWS = 32768


def format_fixed(values: np.ndarray, decimals: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point text of ``values`` as a right-aligned uint8 matrix padded with 0 bytes.

    Returns ``(chars[n, width], is_nan)``; NaN rows are all padding (an empty CSV field).
    Values are rounded to ``decimals`` (telemetry values are exact multiples already).
    """
    x = np.asarray(values, dtype=float)
    nan = ~np.isfinite(x)
    n = np.rint(np.where(nan, 0.0, x) * (10.0**decimals)).astype(np.int64)
    neg = n < 0
    a = np.abs(n)
    top = int(a.max()) if a.size else 0
    if top < 2**31:
        a = a.astype(np.int32)  # narrower integers: the digit loop below runs ~2x faster
    digits = max(decimals + 1, len(str(top)))
    point = 1 if decimals else 0
    width = digits + point + 1  # + sign
    chars = np.empty((x.size, width), np.uint8)
    # digit k (from the right) sits in column width-1-k, shifted left of the '.'
    rem = a.copy()
    for k in range(digits):
        col = width - 1 - k - (point if k >= decimals else 0)
        chars[:, col] = rem % 10 + ord("0")
        rem //= 10
    if point:
        chars[:, width - 1 - decimals] = ord(".")
    # significant digits of each value (at least decimals+1, for a leading "0.")
    nd = np.maximum(decimals + 1, np.searchsorted(_POW10, a, side="right") + 1)
    used = nd + point                       # characters right of the sign
    chars[np.arange(width)[None, ::-1] >= used[:, None]] = 0  # blank the leading zeros
    rows = np.nonzero(neg)[0]
    chars[rows, width - 1 - used[rows]] = ord("-")
    chars[nan] = 0
    return chars, nan


def format_float32(values: np.ndarray) -> np.ndarray:
    """The shortest decimal that reads back as the same float32, as a uint8 matrix padded
    with 0 bytes (NaN: all padding, an empty CSV field), like :func:`format_fixed`."""
    x = np.asarray(values, dtype=np.float32)
    chars = x.astype("S16").view(np.uint8).reshape(x.size, 16)
    chars[np.isnan(x)] = 0
    return chars


def csv_text(telem: Telemetry, columns: tuple[str, ...] = COLUMNS) -> bytes:
    """The CSV body (header row and one row per sample) as bytes.

    UART telemetry is written in fixed point at the wire's resolution; MAVLink telemetry
    (float32 on the wire) as the shortest decimal of each float32, so either reads back
    to exactly the values the live client decoded.
    """
    float32 = telem.protocol == "mavlink"
    n = len(telem)
    out = [(",".join(columns) + "\n").encode()]
    for lo in range(0, n, CSV_BLOCK_ROWS):
        hi = min(n, lo + CSV_BLOCK_ROWS)
        blocks = []
        for i, name in enumerate(columns):
            if float32 and name in _FLOAT32_COLUMNS:
                chars = format_float32(telem.columns[name][lo:hi])
            else:
                chars, _ = format_fixed(telem.columns[name][lo:hi], _DECIMALS.get(name, 6))
            blocks.append(chars)
            blocks.append(np.full((hi - lo, 1), ord("\n") if i == len(columns) - 1 else ord(","), np.uint8))
        mat = np.hstack(blocks)
        out.append(mat[mat != 0].tobytes())
    return b"".join(out)


def write_csv(telem: Telemetry, out: Path, meta: dict) -> list[Path]:
    out.write_bytes(csv_text(telem))
    events_path = out.with_name(out.stem + ".events.csv")
    import csv

    with open(events_path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "t_mono_s", "type", "json"])
        for ev in telem.events:
            rest = {k: v for k, v in ev.items() if k not in ("t_s", "t_mono_s", "type")}
            w.writerow([f"{ev['t_s']:.3f}", f"{ev['t_mono_s']:.6f}", ev.get("type", ""), json.dumps(rest)])
    status_path = out.with_name(out.stem + ".status.csv")
    with open(status_path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        names = list(STATUS_COLUMNS)
        w.writerow(names)
        for row in zip(*(telem.status[k].tolist() for k in names), strict=True):
            w.writerow(row)
    return [out, events_path, status_path]


def read_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read an exported CSV back into columns (empty fields are NaN)."""
    with open(path, encoding="ascii") as f:
        header = f.readline().strip().split(",")
        body = f.read()
    if not body.strip():
        return {c: np.zeros(0) for c in header}
    data = np.genfromtxt(io.StringIO(body), delimiter=",", dtype=float, ndmin=2)
    return {c: data[:, i] for i, c in enumerate(header)}


# -- MAT -------------------------------------------------------------------------------------
def write_mat(telem: Telemetry, out: Path, meta: dict) -> list[Path]:
    import scipy.io

    status = {k: (v.astype("U") if v.dtype.kind in "OU" else v) for k, v in telem.status.items()}
    events = np.array([json.dumps(e) for e in telem.events] or [""], dtype=object)
    scipy.io.savemat(
        out,
        {
            "telemetry": {c: telem.columns[c].astype(float) for c in COLUMNS},
            "status": status,
            "events_json": events,
            "meta_json": json.dumps(meta),
        },
        do_compression=True,
        oned_as="column",
    )
    return [out]


# -- HDF5 ------------------------------------------------------------------------------------
def write_h5(telem: Telemetry, out: Path, meta: dict) -> list[Path]:
    import h5py

    with h5py.File(out, "w") as f:
        f.attrs["meta_json"] = json.dumps(meta)
        g = f.create_group("telemetry")
        for c in COLUMNS:
            ds = g.create_dataset(c, data=telem.columns[c], compression="gzip", compression_opts=1)
            ds.attrs["unit"] = unit_of(c)
        s = f.create_group("status")
        for k, v in telem.status.items():
            data = v.astype("S") if v.dtype.kind in "OU" else v
            s.create_dataset(k, data=data)
        str_t = h5py.string_dtype("utf-8")
        f.create_dataset("events", data=np.array([json.dumps(e) for e in telem.events], dtype=object), dtype=str_t)
    return [out]


# -- MCAP ------------------------------------------------------------------------------------
def _schema(properties: dict[str, str]) -> bytes:
    return json.dumps(
        {"type": "object", "properties": {k: {"type": t} for k, t in properties.items()}}
    ).encode()


def write_mcap(telem: Telemetry, out: Path, meta: dict) -> list[Path]:
    from mcap.writer import Writer

    ns = 1_000_000_000
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="kardan")
        tel_schema = w.register_schema(
            name="kardan.Telemetry", encoding="jsonschema",
            data=_schema({c: ("integer" if c == "tick" else "number") for c in COLUMNS}),
        )
        tel_ch = w.register_channel(topic="/kardan/telemetry", message_encoding="json", schema_id=tel_schema)
        st_schema = w.register_schema(
            name="kardan.Status", encoding="jsonschema",
            data=_schema({"t_s": "number", "tick": "integer", "mode": "string", "motors": "integer",
                          "vbat_v": "number", "rx_bad": "integer", "tx_drop": "integer"}),
        )
        st_ch = w.register_channel(topic="/kardan/status", message_encoding="json", schema_id=st_schema)
        ev_schema = w.register_schema(
            name="kardan.Event", encoding="jsonschema",
            data=json.dumps({"type": "object", "properties": {"type": {"type": "string"},
                                                               "t_s": {"type": "number"}}}).encode(),
        )
        ev_ch = w.register_channel(topic="/kardan/events", message_encoding="json", schema_id=ev_schema)
        cols = [telem.columns[c].tolist() for c in COLUMNS]
        names = list(COLUMNS)
        for i, row in enumerate(zip(*cols, strict=True)):
            msg = {k: (None if v != v else v) for k, v in zip(names, row, strict=True)}  # NaN -> null
            t_ns = int(round(row[0] * ns))
            w.add_message(tel_ch, log_time=t_ns, publish_time=t_ns, data=json.dumps(msg).encode(), sequence=i)
        status_names = list(telem.status)
        for row in zip(*(telem.status[k].tolist() for k in status_names), strict=True):
            msg = dict(zip(status_names, row, strict=True))
            t_ns = max(0, int(round(msg["t_s"] * ns)))
            w.add_message(st_ch, log_time=t_ns, publish_time=t_ns, data=json.dumps(msg).encode())
        for ev in telem.events:
            t_ns = max(0, int(round(ev["t_s"] * ns)))
            w.add_message(ev_ch, log_time=t_ns, publish_time=t_ns, data=json.dumps(ev).encode())
        w.add_metadata("kardan", {"meta_json": json.dumps(meta)})
        w.finish()
    return [out]


def read_mcap_telemetry(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``/kardan/telemetry`` of an exported MCAP back into columns (checks the export)."""
    from mcap.reader import make_reader

    rows = []
    with open(path, "rb") as f:
        for _sch, _chan, message in make_reader(f).iter_messages(topics=["/kardan/telemetry"]):
            rows.append(json.loads(message.data))
    if not rows:
        return {c: np.zeros(0) for c in COLUMNS}
    return {c: np.array([np.nan if r[c] is None else r[c] for r in rows], float) for c in rows[0]}


# -- the registry ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ExportFormat:
    """One export format: ``name`` (``kardan export --to NAME``), ``extension`` (with the dot),
    ``writer(telem, out, meta) -> [files written]`` and a one-line ``description`` (CLI help,
    menu tooltip, docs table)."""

    name: str
    extension: str
    writer: Callable[[Telemetry, Path, dict], list[Path]]
    description: str


#: every export format, in menu order
EXPORT_FORMATS: tuple[ExportFormat, ...] = (
    ExportFormat("csv", ".csv", write_csv,
                 "one plain header row then numbers (PlotJuggler, spreadsheets); events in `OUT.events.csv`, "
                 "status in `OUT.status.csv` (side files, same stem)"),
    ExportFormat("mat", ".mat", write_mat,
                 "MATLAB v5 (`scipy.io.savemat`): struct `telemetry` (a field per column), `status`, `events_json` "
                 "(char rows), `meta_json`; `scipy.io.loadmat` / Octave `load`"),
    ExportFormat("h5", ".h5", write_h5,
                 "HDF5: groups `telemetry` and `status` (a dataset per column, `unit` attribute), dataset `events` "
                 "(JSON strings), file attribute `meta_json`"),
    ExportFormat("mcap", ".mcap", write_mcap,
                 "MCAP with JSON-schema channels `/kardan/telemetry`, `/kardan/status`, `/kardan/events`; "
                 "log time = device time (Foxglove, PlotJuggler)"),
)
#: the format names, in registry order
FORMATS: tuple[str, ...] = tuple(f.name for f in EXPORT_FORMATS)


def export_format(name: str) -> ExportFormat:
    """The registry entry of ``name`` (case-insensitive).

    Raises
    ------
    ValueError
        No such format (the message lists the known ones).
    """
    for spec in EXPORT_FORMATS:
        if spec.name == str(name).lower():
            return spec
    raise ValueError(f"unknown export format {name!r}; choose one of {', '.join(FORMATS)}")


def format_table() -> str:
    """The Markdown table of :data:`EXPORT_FORMATS` (as ``docs/log-format.md`` shows it)."""
    rows = ["| `--to` | file | what is in it |", "|---|---|---|"]
    rows += [f"| `{f.name}` | `OUT{f.extension}` | {f.description} |" for f in EXPORT_FORMATS]
    return "\n".join(rows) + "\n"
