"""UART protocol v1: pure codec, split-safe framing, typed messages and the client.

``from protocol.uart import FrameDecoder, Frame, encode_frame`` is the short path to the
pieces a device or a tool needs; :mod:`protocol.uart.messages` has every message type.
``protocol.uart.UartClient`` is imported on first use (the device side never needs it).
"""

from protocol.uart.codec import LINE_END, MAX_FRAME_BYTES, checksum, encode_frame, format_number, parse_number
from protocol.uart.framing import Frame, FrameDecoder

__all__ = [
    "LINE_END",
    "MAX_FRAME_BYTES",
    "Frame",
    "FrameDecoder",
    "UartClient",
    "checksum",
    "encode_frame",
    "format_number",
    "parse_number",
]


def __getattr__(name: str):
    if name == "UartClient":
        from protocol.uart.client import UartClient

        return UartClient
    raise AttributeError(f"module 'protocol.uart' has no attribute {name!r}")
