"""MAVLink test helpers: free loopback ports, a capturing transport, a lock-step server."""

from __future__ import annotations

import socket
import threading

from protocol.mavlink import codec


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CaptureTransport:
    """A byte transport for the server that records what it sends; nothing arrives by itself."""

    datagrams = False  # one byte stream (protocol.mavlink.transport.ByteTransport)

    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self._closed = threading.Event()

    def write(self, data: bytes) -> None:
        self.sent.append(bytes(data))

    def read(self, timeout_s: float) -> bytes:
        self._closed.wait(timeout_s)
        return b""

    def close(self) -> None:
        self._closed.set()


class LockStep:
    """A real SimulatedGimbal advanced by hand, its server fed by hand: fully deterministic."""

    def __init__(self) -> None:
        from plant.device import SimulatedGimbal
        from plant.mavlink_device import MavlinkGimbalServer

        self.device = SimulatedGimbal(seed=1)
        self.transport = CaptureTransport()
        self.server = MavlinkGimbalServer(self.device, transport=self.transport).start()
        self.peers = {}
        self.parser = codec.MavParser()

    def peer(self, system_id: int = 245, component_id: int = 190):
        key = (system_id, component_id)
        if key not in self.peers:
            self.peers[key] = codec.new_mavlink(system_id, component_id)
        return self.peers[key]

    def send(self, msg, *, ticks: int = 1, peer=None) -> list:
        """Feed one message from a peer, run ``ticks`` ticks, return what the gimbal sent."""
        mav = peer or self.peer()
        self.transport.sent.clear()
        self.server.feed(bytes(msg.pack(mav)))
        self.device.advance_ticks(ticks)
        return self.received()

    def run(self, ticks: int) -> list:
        self.transport.sent.clear()
        self.device.advance_ticks(ticks)
        return self.received()

    def received(self) -> list:
        out = []
        for data in self.transport.sent:
            out += self.parser.feed(data)
        return out

    def close(self) -> None:
        self.server.close()
