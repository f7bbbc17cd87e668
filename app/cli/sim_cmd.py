"""``kardan sim``: the simulated gimbal as a standalone device on a pseudo-terminal or TCP port.

::

    kardan sim --uart pty                 # first stdout line: "uart: /dev/pts/N"
    kardan sim --uart tcp:5760            # "uart: socket://127.0.0.1:5760"
    kardan sim --baud 115200 --seed 3 --params assets/gimbal-seed-faithful.toml --speed 0.5
    kardan sim --mavlink udpin:127.0.0.1:14560   # also a MAVLink 2 gimbal ("mavlink: udpin:...")

Then drive it with any tool: ``kardan ping --link uart:/dev/pts/N``, ``picocom
/dev/pts/N`` (type ``$PING*10`` and Enter), or a test rig.  Runs in real time (x
``--speed``) until SIGINT or SIGTERM, then exits 0.

The pty is put in raw mode by this process before its name is printed (uart-v1.md
clarification 17: otherwise the terminal line discipline echoes the device's own output
back into its receiver).  ``--uart tcp:PORT`` listens on 127.0.0.1 only and serves one
client at a time (a new connection replaces the old one); ``tcp:0`` picks a free port.
Bytes the device sends while no client listens are discarded, as on a bare wire: on TCP
while nobody is connected; on the pty once more than ``PTY_UNREAD_BYTES`` lie unread in the
terminal (nobody reads), so a client that opens it late gets fresh telemetry.
"""

from __future__ import annotations

import array
import fcntl
import math
import os
import select
import signal
import socket
import sys
import termios
import threading
import tty

from app.cli import CliError

#: bytes kept for a slow or absent reader before they are thrown away
MAX_PENDING_BYTES = 64 * 1024
#: unread bytes in the pty (a client reading keeps it near 0) beyond which nobody is taken to
#: read: the pty is flushed.  3 kB is about 0.2 s of 100 Hz telemetry, 0.8 s of the default 50 Hz.
PTY_UNREAD_BYTES = 3072


def register(sub) -> None:
    """Add ``kardan sim``."""
    p = sub.add_parser("sim", help="run the simulated gimbal as a device on a pty or TCP port")
    p.add_argument("--uart", default="pty", metavar="pty|tcp:PORT",
                   help="pty (default: a new pseudo-terminal) or tcp:PORT (listen on 127.0.0.1)")
    p.add_argument("--baud", type=int, default=921600, help="emulated UART baud rate (default 921600)")
    p.add_argument("--params", metavar="FILE", help="gimbal parameter file (default: the built-in preset)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    p.add_argument("--speed", type=float, default=1.0, help="device seconds per wall-clock second (default 1)")
    p.add_argument("--fixed-point", action="store_true", help="run the controller arithmetic in IQ24")
    p.add_argument("--nv", metavar="FILE", help="file holding the simulated flash ($SAVE / $LOAD)")
    p.add_argument("--no-truth", dest="truth", action="store_false",
                   help="do not send the simulator-only $TRUTH sentence with each telemetry sample "
                        "(docs/protocol-uart.md); the host can also send $SIM,TRUTH,0")
    p.add_argument("--mavlink", metavar="CONN", action="append", default=[],
                   help="also serve the gimbal over MAVLink 2 on a pymavlink connection string, e.g. "
                        "udpin:127.0.0.1:14560 or udpout:127.0.0.1:14550 (repeatable; docs/mavlink.md)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key file for every --mavlink link (32 bytes, raw or 64 hex digits): "
                        "frames are signed, unsigned or wrongly signed ones dropped")
    # More links sharing the same device go here (see attach_links).
    p.set_defaults(func=cmd_sim)


class _Port:
    """A byte port between the device and one OS-level endpoint, served by one thread."""

    kind = "uart"  # the label of its stdout line

    def __init__(self, device) -> None:
        self.device = device
        self._pending = bytearray()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"kardan-sim-{type(self).__name__}", daemon=True)
        device.add_tick_hook(self._after_tick)

    def _after_tick(self, device) -> None:
        # runs on the pacing thread inside the device lock: only a cheap wake-up here
        if device.output_pending:
            try:
                os.write(self._wake_w, b"x")
            except BlockingIOError:
                pass

    def _take_output(self) -> None:
        try:
            os.read(self._wake_r, 4096)
        except BlockingIOError:
            pass
        data = self.device.uart_read()
        if data:
            self._pending += data
            if len(self._pending) > MAX_PENDING_BYTES:
                self._discard()

    def _discard(self) -> None:
        self._pending.clear()

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self.device.remove_tick_hook(self._after_tick)
        self._thread.join(1.0)
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class PtyPort(_Port):
    """The device on a new pseudo-terminal; ``name`` is the path a client opens."""

    def __init__(self, device) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # before anyone opens it (clarification 17)
        attrs = termios.tcgetattr(self.slave)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        os.set_blocking(self.master, False)
        self.name = os.ttyname(self.slave)
        super().__init__(device)

    def _discard(self) -> None:
        # nobody reads: also drop what is stuck in the tty queue, so a late client gets fresh bytes
        self._pending.clear()
        termios.tcflush(self.slave, termios.TCIFLUSH)

    def unread_bytes(self) -> int:
        """Bytes written to the pty that no client has read yet (what the terminal holds)."""
        count = array.array("i", [0])
        fcntl.ioctl(self.slave, termios.FIONREAD, count)
        return count[0]

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._pending and self.unread_bytes() >= PTY_UNREAD_BYTES:
                self._discard()
            wr = [self.master] if self._pending else []
            r, w, _ = select.select([self.master, self._wake_r], wr, [], 0.1)
            if self._wake_r in r:
                self._take_output()
            if self.master in r:
                try:
                    data = os.read(self.master, 4096)
                except (BlockingIOError, OSError):
                    data = b""
                if data:
                    self.device.uart_write(data)
            if w and self._pending:
                try:
                    n = os.write(self.master, self._pending)
                    del self._pending[:n]
                except BlockingIOError:
                    pass
                except OSError:
                    self._pending.clear()

    def close(self) -> None:
        super().close()
        for fd in (self.master, self.slave):
            os.close(fd)


class TcpPort(_Port):
    """The device on a TCP port of 127.0.0.1; one client at a time."""

    def __init__(self, device, port: int) -> None:
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind(("127.0.0.1", port))
        except OSError as exc:
            self.server.close()
            raise CliError(f"cannot listen on 127.0.0.1:{port}: {exc.strerror}") from None
        self.server.listen(1)
        self.server.setblocking(False)
        self.port = self.server.getsockname()[1]
        self.name = f"socket://127.0.0.1:{self.port}"
        self.conn: socket.socket | None = None
        super().__init__(device)

    def _drop_client(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        self._pending.clear()

    def _run(self) -> None:
        while not self._stop.is_set():
            rd = [self.server, self._wake_r] + ([self.conn] if self.conn else [])
            wr = [self.conn] if self.conn and self._pending else []
            r, w, _ = select.select(rd, wr, [], 0.1)
            if self.server in r:
                try:
                    conn, _ = self.server.accept()
                except OSError:
                    conn = None
                if conn is not None:
                    self._drop_client()
                    conn.setblocking(False)
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.conn = conn
            if self._wake_r in r:
                self._take_output()
                if self.conn is None:
                    self._pending.clear()
            if self.conn is not None and self.conn in r:
                try:
                    data = self.conn.recv(4096)
                except BlockingIOError:
                    data = None
                except OSError:
                    data = b""
                if data == b"":
                    self._drop_client()
                elif data:
                    self.device.uart_write(data)
            if self.conn is not None and w and self._pending:
                try:
                    n = self.conn.send(self._pending)
                    del self._pending[:n]
                except BlockingIOError:
                    pass
                except OSError:
                    self._drop_client()

    def close(self) -> None:
        super().close()
        self._drop_client()
        self.server.close()


def open_uart_port(spec: str, device) -> _Port:
    """``pty`` or ``tcp:PORT`` -> a started-later port bound to ``device``."""
    spec = spec.strip().lower()
    if spec == "pty":
        return PtyPort(device)
    if spec.startswith("tcp:"):
        try:
            port = int(spec[4:])
        except ValueError:
            port = -1
        if not 0 <= port <= 65535:
            raise CliError(f"bad --uart {spec!r}: tcp:PORT needs a port 0..65535")
        return TcpPort(device, port)
    raise CliError(f"bad --uart {spec!r}: use pty or tcp:PORT")


def attach_links(args, device) -> list:
    """Every host link of this device, UART first; more (``--mavlink CONN``) append here.

    Each link has ``kind`` and ``name`` (printed as ``"<kind>: <name>"``, one line each, the
    UART's first), ``start()`` and ``close()``; all of them share ``device`` (per-tick
    hooks, ``device.lock``).
    """
    mavlinks = []
    conns = getattr(args, "mavlink", None) or []
    key = None
    if getattr(args, "signing_key", None):
        from app.cli.mav_args import signing_key_of

        if not conns:
            raise CliError("--signing-key needs a --mavlink link")
        key = signing_key_of(args, link="mavlink:")
    for conn in conns:
        from plant.mavlink_device import MavlinkGimbalServer, open_to_network_warning

        warning = open_to_network_warning(conn, key)
        if warning:
            print(f"kardan sim: {warning}", file=sys.stderr, flush=True)
        try:
            mavlinks.append(MavlinkGimbalServer(device, conn, signing_key=key))  # bound now, served on start()
        except (OSError, ValueError) as exc:
            for link in mavlinks:
                link.close()
            raise CliError(f"bad --mavlink {conn!r}: {exc}") from None
    try:
        uart = open_uart_port(args.uart, device)
    except BaseException:
        for link in mavlinks:
            link.close()
        raise
    return [uart, *mavlinks]


def cmd_sim(args) -> int:
    from app.core.links import make_sim_device
    from plant.realtime import RealtimeRunner

    if not (math.isfinite(args.speed) and args.speed > 0):
        raise CliError(f"--speed must be a finite number > 0, got {args.speed}")
    if args.baud <= 0:
        raise CliError(f"--baud must be > 0, got {args.baud}")
    if args.nv is not None:
        from plant.fw_gains import NvStore

        try:
            NvStore(args.nv)  # a $SAVE must be able to write there
        except ValueError as exc:
            raise CliError(f"bad --nv {args.nv}: {exc}") from None
    device = make_sim_device(baud=args.baud, seed=args.seed, params_path=args.params,
                             fixed_point=args.fixed_point, nv_path=args.nv)
    device.truth_enabled = args.truth
    links = attach_links(args, device)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    runner = RealtimeRunner(device, args.speed, on_error=lambda exc: stop.set())
    try:
        for link in links:
            link.start()
        for link in links:
            print(f"{link.kind}: {link.name}", flush=True)
        print(f"kardan sim: firmware {device.firmware.firmware_id}, {args.baud} baud, seed {args.seed}, "
              f"speed {args.speed:g}x, params {args.params or 'built-in'}; Ctrl-C to stop", flush=True)
        runner.start()
        while not stop.wait(0.2):
            pass
    finally:
        runner.stop()
        for link in links:
            link.close()
        for s, handler in old.items():
            signal.signal(s, handler)
    if runner.error is not None:
        print(f"kardan: error: simulation stopped: {runner.error}", file=sys.stderr)
        return 1
    return 0
