"""Run the ``kardan`` command in-process and capture what it prints."""

from __future__ import annotations

from app.cli import main


def run(capsys, *argv):
    """``kardan ARGV...`` -> (exit code, stdout, stderr)."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err
