"""Typed errors of the protocol layer.  Each subclasses a builtin so callers can catch broadly."""

from __future__ import annotations


class ProtocolError(ValueError):
    """Bytes that do not form a valid message."""


class FrameError(ProtocolError):
    """A frame that breaks the grammar (length, TYPE, field characters)."""


class LinkError(OSError):
    """The transport failed (port gone, socket closed, cable pulled)."""


class LinkLost(LinkError):
    """The link was lost after it had been up."""


class ReplyTimeout(TimeoutError):
    """A command got no reply within the timeout, after every retry."""


class CommandRejected(Exception):
    """The device answered NAK (UART) or a non-ACCEPTED COMMAND_ACK (MAVLink).

    ``code`` is a :class:`protocol.types.NakCode` value string (``RANGE``, ``FIELDS`` ...).
    """

    def __init__(self, command: str, code: str, detail: str = "") -> None:
        self.command = command
        self.code = code
        self.detail = detail
        super().__init__(f"{command} rejected: {code}" + (f" ({detail})" if detail else ""))


class StorageFailed(CommandRejected):
    """The device could not write its non-volatile memory (``$SAVE``); the UART answer is
    ``NAK,SAVE,UNSUPPORTED``.  ``detail`` names the file and the OS reason."""

    def __init__(self, command: str, detail: str = "") -> None:
        super().__init__(command, "UNSUPPORTED", detail)


class Unsupported(CommandRejected):
    """The protocol or device cannot do this at all (e.g. joint setpoints over MAVLink)."""

    def __init__(self, command: str, detail: str = "") -> None:
        super().__init__(command, "UNSUPPORTED", detail)
