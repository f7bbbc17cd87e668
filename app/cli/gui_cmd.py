"""``kardan gui``: the ground station window (also what ``kardan`` alone opens)."""

from __future__ import annotations

import os
import sys

from app.cli import CliError
from app.cli.mav_args import add_signing_arg, signing_key_of


def register(sub) -> None:
    """Add ``gui`` to the ``kardan`` sub-commands."""
    p = sub.add_parser("gui", help="open the ground station window (default: on the simulated gimbal)",
                       description="Open the main window: live plots, gains editor, setpoints, STOP.")
    p.add_argument("--link", default="sim",
                   help="sim (default), uart:/dev/ttyUSB0, uart:socket://host:port, mavlink:..., replay:FILE")
    p.add_argument("--baud", type=int, default=None, help="UART baud rate (default: last used, else 921600)")
    p.add_argument("--speed", type=float, default=1.0, help="simulation speed on sim (default 1.0 = real time)")
    p.add_argument("--trate", type=int, default=None, metavar="HZ",
                   help="telemetry rate to ask for (default: last used; 100 on sim, 50 otherwise)")
    p.add_argument("--log-dir", default=None, metavar="DIR",
                   help="folder of the recorded sessions (default: the data dir, $KARDAN_DATA_DIR/sessions)")
    add_signing_arg(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from app.cli.link_cmd import parse_link_arg

    link = parse_link_arg(args.link)
    if args.baud is not None and args.baud <= 0:
        raise CliError(f"--baud must be positive, got {args.baud}")
    if not 0.0 < args.speed <= 100.0:  # also refuses nan
        raise CliError(f"--speed must be in (0, 100], got {args.speed}")
    if args.trate is not None and not 0 <= args.trate <= 100:
        raise CliError(f"--trate must be 0..100 Hz, got {args.trate}")
    if (sys.platform.startswith("linux") and not os.environ.get("QT_QPA_PLATFORM")
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")):
        # Qt would abort the process without a message; say what to do instead
        raise CliError("no display: run it in a desktop session, under `xvfb-run kardan`, "
                       "or with QT_QPA_PLATFORM=offscreen")
    try:
        from app.qt.app import run as run_gui
    except ImportError as exc:
        raise CliError(f"the GUI needs PySide6 and pyqtgraph: {exc}") from None
    from protocol.mavlink.signing import set_default_signing_key

    set_default_signing_key(signing_key_of(args))  # every MAVLink link the window opens
    try:
        return run_gui(str(link), baud=args.baud, speed=args.speed, telemetry_hz=args.trate, log_dir=args.log_dir)
    finally:
        set_default_signing_key(None)
