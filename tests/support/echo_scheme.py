"""A link scheme written as a newcomer would add one: this module plus one ``SCHEMES`` entry.

``echo:NAME`` opens a UartClient on a scripted device that answers ``$PING`` with firmware NAME.
"""

from __future__ import annotations

import threading

from protocol.links import pipe_pair
from protocol.uart import FrameDecoder
from protocol.uart import messages as m


def check_target(target: str) -> None:
    if not target.isidentifier():
        raise ValueError(f"link echo:{target}: the name must be an identifier")


def open_link(link, *, baud=None, seed=None, params_path=None, speed=None, **client_kw):
    from app.core.links.uart import uart_client

    host, dev = pipe_pair()

    def device():
        decoder = FrameDecoder()
        while True:
            try:
                data = dev.read(4096, 0.05)
            except Exception:
                return
            for frame in decoder.feed(data):
                if frame.type == "PING":
                    dev.write(m.encode_pong(link.target))

    threading.Thread(target=device, daemon=True).start()
    return uart_client(host, **client_kw)


def recording_meta(link, **options) -> dict:
    return {"echo": link.target}
