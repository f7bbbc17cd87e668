"""``kardan export SESSION --to FORMAT [-o OUT]``: decoded telemetry with units.

The formats are :data:`app.core.export.EXPORT_FORMATS` (csv, mat, h5, mcap).  UART and
MAVLink sessions alike (the same column names).  CSV writes ``OUT`` plus
``OUT.events.csv`` and ``OUT.status.csv`` side files; the other formats hold everything in
one file.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

from app.cli import CliError


def register(sub) -> None:
    from app.core.export import EXPORT_FORMATS

    names = [f.name for f in EXPORT_FORMATS]
    p = sub.add_parser("export", help=f"export a recorded session to {', '.join(names[:-1])} or {names[-1]}",
                       description=textwrap.fill(
                           "Decoded telemetry of a UART or MAVLink session as named columns with units "
                           "(t_s, theta_pitch_rad ...), plus events and gain changes where the format allows.", 88),
                       epilog="formats:\n" + "\n".join(
                           textwrap.fill(f.description.replace("`", ""), 88, initial_indent=f"  {f.name:6}",
                                         subsequent_indent=" " * 8) for f in EXPORT_FORMATS),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session file (.kdlog)")
    p.add_argument("--to", required=True, type=str.lower, choices=names, help="format")
    p.add_argument("-o", "--output", default=None, help="output file (default: the session name + extension)")
    p.set_defaults(func=run)


def run(args) -> int:
    from app.core.export import export_format, export_session
    from app.core.recording import SessionFormatError, open_session

    src = Path(args.session)
    if not src.is_file():
        raise CliError(f"{src}: no such session file")
    out = Path(args.output) if args.output else src.with_suffix(export_format(args.to).extension)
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
