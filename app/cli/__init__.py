"""``kardan`` command line.  Each command group lives in its own module with a
``register(subparsers)`` function that adds its sub-commands and sets ``func`` on them.

Errors end as one line on stderr and a non-zero exit code, never a traceback:
:class:`CliError` (exit 2 unless given), ``protocol.errors`` exceptions, OSError.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Order is the order in ``kardan --help``.
COMMAND_MODULES = ("gui_cmd", "sim_cmd", "link_cmd", "gains_cmd", "test_cmd", "export_cmd", "replay_cmd",
                   "analyse_cmd", "robust_cmd", "plant_cmd", "tune_cmd", "identify_cmd", "loop_cmd")


class CliError(Exception):
    """A user-facing error: printed as one line, exit code ``code``."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def build_parser() -> argparse.ArgumentParser:
    from app import __version__

    parser = argparse.ArgumentParser(
        prog="kardan",
        description="Kardan: ground station and tuning suite for three-axis camera gimbals.",
    )
    parser.add_argument("--version", action="version", version=f"kardan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"app.cli.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from protocol.errors import CommandRejected, LinkError, ProtocolError, ReplyTimeout

    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if not argv:
        argv = ["gui"]  # no arguments: the main window on the built-in simulated gimbal
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except BrokenPipeError:
        # the reader went away (`kardan ... | head`): not an error; keep exit-time flushes quiet
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except CliError as exc:
        print(f"kardan: error: {exc}", file=sys.stderr)
        return exc.code
    except (CommandRejected, ReplyTimeout, LinkError, ProtocolError, OSError, ValueError) as exc:
        print(f"kardan: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(result or 0)
