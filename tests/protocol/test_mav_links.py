"""Other link directions and carriers: a gimbal sending (udpout) to a listening Kardan, two
gimbals on one link, and MAVLink over a pseudo-terminal (serial)."""

from __future__ import annotations

import os
import select
import threading
import time

import pytest

from plant.mavlink_device import MavlinkGimbalServer
from protocol.errors import LinkLost
from protocol.mavlink.client import MavlinkClient, open_mavlink_client
from protocol.types import GainKey

pytestmark = pytest.mark.timeout(60)


def test_gimbal_udpout_to_listening_kardan(live_gimbal, udp_port):
    _port, device, _server = live_gimbal
    # Kardan listens (udpin) first; the gimbal sends to it, like QGroundControl on 14550
    listen = f"udpin:127.0.0.1:{udp_port}"
    from protocol.mavlink import codec

    transport = codec.MavTransport(listen)
    client = MavlinkClient(transport)
    srv = MavlinkGimbalServer(device, f"udpout:127.0.0.1:{udp_port}", system_id=3).start()
    try:
        assert client.wait_for_gimbal(5.0) == (3, 154)
        info = client.discover()
        assert (info.system_id, info.component_id) == (3, 154)
        client.take_control()
        assert srv.primary == (245, 190)
        client.wait_ticks(20)
        assert client.last_tick is not None
    finally:
        client.close()
        srv.close()


def test_two_gimbals_on_one_link_pick_by_system_id(live_gimbal, udp_port):
    _port, device, _server = live_gimbal
    from protocol.mavlink import codec

    a = MavlinkGimbalServer(device, f"udpout:127.0.0.1:{udp_port}", system_id=4).start()
    b = MavlinkGimbalServer(device, f"udpout:127.0.0.1:{udp_port}", system_id=5).start()
    client = MavlinkClient(codec.MavTransport(f"udpin:127.0.0.1:{udp_port}"), target_system=5)
    try:
        client.discover()
        assert client.device_info.system_id == 5
        client.take_control()
        assert b.primary == (245, 190) and a.primary == (0, 0)  # the other gimbal saw nothing for it
    finally:
        client.close()
        a.close()
        b.close()


class _FdTransport:
    """The far end of a pty as a client transport (what a USB-serial adapter would be)."""

    datagrams = False

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.closed = False

    def write(self, data: bytes) -> None:
        if self.closed:
            raise LinkLost("closed")
        os.write(self.fd, data)

    def read(self, timeout_s: float) -> bytes:
        if self.closed:
            raise LinkLost("closed")
        r, _, _ = select.select([self.fd], [], [], timeout_s)
        if not r:
            return b""
        try:
            return os.read(self.fd, 4096)
        except OSError:
            return b""

    def close(self) -> None:
        self.closed = True


def test_mavlink_over_a_pty(live_gimbal):
    import tty

    _port, device, _server = live_gimbal
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline: bytes as on a wire
    tty.setraw(master)
    name = os.ttyname(slave)
    srv = MavlinkGimbalServer(device, name, system_id=6).start()
    client = MavlinkClient(_FdTransport(master))
    try:
        info = client.discover(5.0)
        assert (info.system_id, info.component_id) == (6, 154)
        client.take_control()
        t0 = time.monotonic()
        client.wait_ticks(30)
        assert time.monotonic() - t0 < 5
        assert client.get_param("VEL_YAW_P_K") == device.firmware.get_gain(GainKey("VEL", "YAW", "P")).K
    finally:
        client.close()
        srv.close()
        os.close(master)
        os.close(slave)


def test_bad_connection_strings_are_one_line_errors(udp_port):
    from protocol.errors import LinkError

    for bad in ("", "session.tlog", "udpin:127.0.0.1:99999", "udpin:nohost", "/dev/no-such-serial"):
        with pytest.raises(LinkError) as info:
            open_mavlink_client(bad, discovery_timeout_s=0.2)
        assert "\n" not in str(info.value)


def test_unread_pty_never_blocks_the_gimbal():
    """Nobody reads the serial line: the control loop must run on, dropping output."""
    import tty

    from plant.device import SimulatedGimbal
    from protocol.mavlink import codec

    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    device = SimulatedGimbal(seed=4)
    srv = MavlinkGimbalServer(device, os.ttyname(slave)).start()
    try:
        # ~100 kB of streams: far more than a pty buffers.  A blocking write would hang for good;
        # the bound only has to be far above the time the ticks take on a loaded machine
        runner = threading.Thread(target=device.advance_ticks, args=(1500,), daemon=True)
        runner.start()
        runner.join(120)
        assert not runner.is_alive(), "the control loop blocked on the unread line"
        assert srv.link.transport.dropped_bytes > 0
        parser = codec.MavParser()
        got = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(m.get_type() == "HEARTBEAT" for m in got):
            device.advance_ticks(20)
            r, _, _ = select.select([master], [], [], 0.05)
            if r:
                got += parser.feed(os.read(master, 65536))
        assert any(m.get_type() == "HEARTBEAT" for m in got)  # the line recovers once read
    finally:
        srv.close()
        os.close(master)
        os.close(slave)


def test_serial_connection_string_with_baud():
    import tty

    from protocol.mavlink import codec

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        t = codec.MavTransport(f"{os.ttyname(slave)},57600")
        assert t.baud == 57600 and t._raw_fd is not None
        t.write(b"\xfd\x00")
        assert os.read(master, 16) == b"\xfd\x00"
        t.close()
    finally:
        os.close(master)
        os.close(slave)
