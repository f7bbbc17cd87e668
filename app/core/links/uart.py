"""``uart:<pyserial URL or device path>``: a real (or emulated) gimbal on a serial line."""

from __future__ import annotations


def uart_client(transport, **client_kw):
    """A ``UartClient`` owning ``transport`` (closed again if the client cannot start)."""
    from protocol.uart.client import UartClient

    try:
        return UartClient(transport, **client_kw)
    except BaseException:
        transport.close()
        raise


def open_link(link, *, baud: int = 921600, speed=None, seed=None, params_path=None, **client_kw):
    """Open ``link.target`` with ``protocol.links.open_serial_transport`` (8N1, ``baud``)."""
    from protocol.links import open_serial_transport

    return uart_client(open_serial_transport(link.target, baud), **client_kw)


def check_target(target: str) -> None:
    """Nothing to check before opening: the opener names what is wrong."""


def recording_meta(link, **options) -> dict:
    """No extra session metadata."""
    return {}
