"""``mavlink:<pymavlink connection>``: a MAVLink Gimbal Protocol v2 gimbal (``udpin:``, ``udpout:``,
``tcp:``, ``tcpin:``, a serial device ``/dev/ttyUSB0[,BAUD]``)."""

from __future__ import annotations

_NET_KINDS = ("udp", "udpin", "udpout", "udpbcast", "tcp", "tcpin")


def check_target(target: str) -> None:
    """A network connection string names a host and a port 0..65535 (ValueError naming it)."""
    kind, sep, rest = target.partition(":")
    if not sep or kind.lower() not in _NET_KINDS:
        return  # a serial device or something pymavlink judges itself
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"link mavlink:{target}: {kind} needs HOST:PORT")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"link mavlink:{target}: port {port!r} is not 0..65535")


def open_link(link, *, baud=None, speed=None, seed=None, params_path=None, uart: bool = False, **kw):
    """``protocol.mavlink.client.open_mavlink_client`` on ``link.target`` (``kw``: its options).

    ``uart=True``: a ``UartClient`` through the gimbal's SERIAL_CONTROL passthrough instead
    (``protocol.mavlink.tunnel.open_uart_tunnel_client``; the tuner's JPOS/JVEL/DUTY modes).
    """
    if uart:
        from protocol.mavlink.tunnel import open_uart_tunnel_client

        return open_uart_tunnel_client(link.target, **kw)
    from protocol.mavlink.client import open_mavlink_client

    return open_mavlink_client(link.target, **kw)


def recording_meta(link, **options) -> dict:
    """No extra session metadata."""
    return {}
