"""``kardan export SESSION --to csv|mat|h5|mcap [-o OUT]``: decoded telemetry with units.

UART and MAVLink sessions alike (the same column names).  CSV writes ``OUT`` plus
``OUT.events.csv`` and ``OUT.status.csv`` side files; the other formats hold everything in
one file (see ``app/core/export.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from app.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("export", help="export a recorded session to csv, mat, h5 or mcap",
                       description="Decoded telemetry of a UART or MAVLink session as named columns with units "
                                   "(t_s, theta_pitch_rad ...), plus events and gain changes where the format "
                                   "allows.")
    p.add_argument("session", help="session file (.kdlog)")
    p.add_argument("--to", required=True, type=str.lower, choices=("csv", "mat", "h5", "mcap"), help="format")
    p.add_argument("-o", "--output", default=None, help="output file (default: the session name + extension)")
    p.set_defaults(func=run)


def run(args) -> int:
    from app.core.export import export_session
    from app.core.recording import SessionFormatError, open_session

    src = Path(args.session)
    if not src.is_file():
        raise CliError(f"{src}: no such session file")
    out = Path(args.output) if args.output else src.with_suffix("." + args.to)
    if out.resolve() == src.resolve():
        raise CliError(f"{out}: would overwrite the session itself")
    try:
        for warning in open_session(src).warnings:  # a torn tail is exported, and said so
            print(f"kardan: warning: {src}: {warning}", file=sys.stderr)
        files = export_session(src, args.to, out)
    except SessionFormatError as exc:
        raise CliError(str(exc)) from None
    for f in files:
        print(f)
    return 0
