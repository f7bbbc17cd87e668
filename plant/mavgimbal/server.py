"""The simulated gimbal as a standard MAVLink 2 gimbal: gimbal device and gimbal manager.

``MavlinkGimbalServer(device, conn_str)`` binds a :class:`plant.device.SimulatedGimbal` to a
pymavlink connection string (``udpin:127.0.0.1:14560``, ``udpout:127.0.0.1:14550``, a
serial device or pty).  What it implements, and how MAVLink maps onto the firmware, is in
``docs/mavlink.md``; the short version:

* one component (sysid 1, compid 154, ``MAV_TYPE_GIMBAL``) that is both gimbal device and
  its own gimbal manager; ``gimbal_device_id`` = 1 everywhere (spec 3.4 item 5);
* attitude setpoints -> firmware ``ATT`` (camera attitude alpha, Z-X-Y), rate setpoints ->
  ``RATE`` (camera-frame rates), ``RETRACT`` -> ``stop()`` (motors off);
* PID gains as 36 REAL32 parameters (``protocol.mavlink.params``), flash via
  ``MAV_CMD_PREFLIGHT_STORAGE``; extra telemetry as ``DEBUG_FLOAT_ARRAY`` ``KDN_TLM``.

The server composes its parts: :class:`~plant.mavgimbal.link.PeerLink` (transport, peers,
signing), :class:`~plant.mavgimbal.manager.GimbalManager` (control, setpoints),
:class:`~plant.mavgimbal.parameters.Parameters` (gains, flash) and
:class:`~plant.mavgimbal.streams.Streams` (periodic and requested messages).

Threading: a reader thread only parses bytes and queues messages.  Everything that touches
the firmware runs in the device's per-tick hook, on the device's own thread, so no lock is
needed around the firmware and replies and streams are stamped with device time.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable

from protocol.errors import CommandRejected
from protocol.mavlink import codec
from protocol.mavlink.codec import mav2

from .adapter import DeviceAdapter
from .constants import (
    ACCEPTED,
    CMD_ARM_DISARM,
    CMD_CALIBRATION,
    CMD_CONFIGURE,
    CMD_GET_INTERVAL,
    CMD_MOUNT_CONFIGURE,
    CMD_MOUNT_CONTROL,
    CMD_PITCHYAW,
    CMD_REQUEST_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_SET_INTERVAL,
    CMD_STORAGE,
    DENIED,
    FAILED,
    MAX_PER_TICK,
    MSG_HEARTBEAT,
    TEMP_REJECTED,
    UNSUPPORTED,
    Reject,
)
from .link import PeerLink
from .manager import GimbalManager
from .parameters import Parameters
from .streams import Streams
from .tunnel import UartTunnel

log = logging.getLogger(__name__)


class MavlinkGimbalServer:
    """Serve one simulated gimbal on one MAVLink connection.

    Parameters
    ----------
    device
        A :class:`plant.device.SimulatedGimbal` (or a :class:`DeviceAdapter`) that is being
        advanced by someone (real time); the server runs inside its tick hook.
    conn_str
        pymavlink connection string.  ``udpin:`` answers the peers it hears (see
        ``docs/mavlink.md``, "Peers").
    system_id, component_id
        Our MAVLink address (component 154 = MAV_COMP_ID_GIMBAL).
    transport
        Optional ready transport instead of ``conn_str`` (a
        :class:`protocol.mavlink.transport.ByteTransport`, or a ``DatagramTransport`` whose
        peers are told apart by address); used by tests.
    signing_key
        32-byte MAVLink 2 signing secret: sign every frame, drop unsigned or badly signed ones.
    """

    #: label of the stdout line ``kardan sim`` prints for each link
    kind = "mavlink"

    def __init__(self, device, conn_str: str | None = None, *, system_id: int = 1,
                 component_id: int = codec.MAV_COMP_ID_GIMBAL, transport=None,
                 signing_key: bytes | None = None) -> None:
        if not (1 <= system_id <= 254) or not (1 <= component_id <= 255) or component_id <= 6:
            raise ValueError(f"bad MAVLink ids {system_id}/{component_id}")
        self.dev = device if isinstance(device, DeviceAdapter) else DeviceAdapter(device)
        self.system_id = system_id
        self.component_id = component_id
        self.conn_str = conn_str
        self.tick = 0
        transport = transport if transport is not None else codec.MavTransport(conn_str or "")
        self.link = PeerLink(transport, system_id, component_id, signing_key=signing_key, tick=lambda: self.tick)
        self.manager = GimbalManager(self)
        self.params = Parameters(self)
        self.streams = Streams(self)
        self.tunnel = UartTunnel(self)  # the UART protocol over SERIAL_CONTROL
        # passthrough bytes are UART commands: paced as promptly as the device's own UART
        self.link.prompt_types = frozenset(("SERIAL_CONTROL",))
        self.link.on_prompt_input = self.dev.poke
        self.after_ack: Callable[[], None] | None = None  # what a command sends once ACKed
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._started = False
        self.rx_messages = 0
        self._handlers: dict[str, Callable] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "GIMBAL_MANAGER_SET_ATTITUDE": self.manager.on_set_attitude,
            "GIMBAL_MANAGER_SET_PITCHYAW": self.manager.on_set_pitchyaw,
            "GIMBAL_MANAGER_SET_MANUAL_CONTROL": self.manager.on_manual_control,
            "MOUNT_CONTROL": self.manager.on_mount_control,
            "MOUNT_CONFIGURE": self.manager.on_mount_configure,
            "PARAM_REQUEST_LIST": self.params.on_request_list,
            "PARAM_REQUEST_READ": self.params.on_request_read,
            "PARAM_SET": self.params.on_set,
            "SERIAL_CONTROL": self.tunnel.on_serial_control,
        }
        self._commands: dict[int, Callable] = {
            CMD_CONFIGURE: self.manager.cmd_configure,
            CMD_PITCHYAW: self.manager.cmd_pitchyaw,
            CMD_MOUNT_CONTROL: self.manager.cmd_mount_control,
            CMD_MOUNT_CONFIGURE: self.manager.cmd_mount_configure,
            CMD_ARM_DISARM: self.manager.cmd_arm_disarm,
            CMD_REQUEST_MESSAGE: self.streams.cmd_request_message,
            CMD_REQUEST_CAPABILITIES: self.streams.cmd_request_capabilities,
            CMD_SET_INTERVAL: self.streams.cmd_set_interval,
            CMD_GET_INTERVAL: self.streams.cmd_get_interval,
            CMD_STORAGE: self.params.cmd_storage,
            CMD_CALIBRATION: self._cmd_calibrate,
        }

    # -- state shown to tests, the CLI and the window ---------------------------------------
    @property
    def name(self) -> str:
        return self.conn_str or "(transport)"

    @property
    def primary(self) -> tuple[int, int]:
        return self.manager.primary

    @property
    def secondary(self) -> tuple[int, int]:
        return self.manager.secondary

    @property
    def signed(self) -> bool:
        return self.link.signed

    @property
    def bad_frames(self) -> int:
        return self.link.bad_frames

    @property
    def bad_signatures(self) -> int:
        """Frames dropped because they were unsigned, wrongly signed or replayed (with a key)."""
        return self.link.bad_signatures

    @property
    def spoofed_messages(self) -> int:
        """Frames dropped because another live peer already uses their (sysid, compid)."""
        return self.link.spoofed

    @property
    def ignored_messages(self) -> int:
        return self.link.ignored_messages

    @property
    def tx_messages(self) -> int:
        return self.link.tx_messages

    @property
    def peers(self) -> list:
        """Addresses of the peers known now (a snapshot)."""
        return self.link.addresses()

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> MavlinkGimbalServer:
        """Start the reader thread and hook into the device's ticks."""
        if self._started:
            return self
        self._started = True
        self._reader = threading.Thread(target=self.link.run_reader, args=(self._stop,),
                                        name="mavlink-gimbal-rx", daemon=True)
        self._reader.start()
        self.dev.add_tick_hook(self.on_tick)
        self.dev.add_pending_input(self._tunnel_input_waits)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._started:
            self.dev.remove_tick_hook(self.on_tick)
            self.dev.remove_pending_input(self._tunnel_input_waits)
        if self._reader is not None:
            self._reader.join(timeout=1.0)
        self.link.close()

    def _tunnel_input_waits(self) -> bool:
        # (under the device lock, any thread: cheap and lock-free)
        return bool(self.tunnel.sessions) and not self.link.inbox.empty()

    def __enter__(self) -> MavlinkGimbalServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def feed(self, data: bytes, addr: tuple | None = None) -> None:
        """Bytes received (from UDP address ``addr``); their messages are handled at the next tick."""
        if addr is None:
            self.link.feed(data)
        else:
            self.link.feed(data, addr)

    # -- sending ---------------------------------------------------------------------------
    def _ack(self, command: int, result: int, sender: tuple[int, int], peer) -> None:
        self.link.reply(self.link.tx.command_ack_encode(command, result, 0, 0, sender[0], sender[1]), peer)

    def note(self, text: str, peer=None, severity: int = mav2.MAV_SEVERITY_WARNING) -> None:
        """STATUSTEXT (50 characters at most) to ``peer``, or to every streaming peer."""
        self.link.reply(self.link.tx.statustext_encode(severity, text[:50].encode("ascii", "replace")), peer)

    # -- the tick hook (device thread) -------------------------------------------------------
    def on_tick(self, _device=None) -> None:
        """Device tick hook: handle queued messages, then send what is due at this tick."""
        self.tick = self.dev.tick()
        inbox = self.link.inbox
        for _ in range(MAX_PER_TICK):  # bounded: a flood cannot stall the control loop
            try:
                peer, msg = inbox.get_nowait()
            except queue.Empty:
                break
            try:
                self.handle(msg, peer)
            except Exception:  # one bad message must never kill the device thread
                log.exception("MAVLink message %s failed", msg.get_type())
        try:
            if self.tick % 10 == 0:
                self.link.expire(self.tick)
            self.manager.follow_update()
            self.streams.on_tick(self.tick)
            self.params.on_tick()
            self.tunnel.on_tick(self.tick)
        except Exception:
            log.exception("MAVLink streams failed")

    # -- dispatch -----------------------------------------------------------------------------
    def handle(self, msg, peer=None) -> None:
        """Handle one received message from ``peer`` (device thread)."""
        self.rx_messages += 1
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if sender == (self.system_id, self.component_id):
            self.link.ignored_messages += 1  # our own frames echoed back (serial loops, broadcast)
            return
        if peer is not None:
            controllers = (self.manager.primary, self.manager.secondary)
            peer = self.link.admit(peer, sender, self.tick, controller=sender in controllers)
            if peer is None:
                return  # a controller's ids from another address: a spoofer
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if (ts is not None and ts not in (0, self.system_id)) or (tc is not None and tc not in (0, self.component_id)):
            self.link.ignored_messages += 1
            return
        kind = msg.get_type()
        if peer is not None and kind != "HEARTBEAT":
            peer.streaming = True  # it speaks to the gimbal: it wants the gimbal's streams
        handler = self._handlers.get(kind)
        if handler is None:
            self.link.ignored_messages += 1
            return
        handler(msg, sender, peer)

    def _on_heartbeat(self, msg, sender, peer) -> None:
        # Answer a peer the first time its ids are heard: a udpin gimbal's earlier
        # heartbeats never reached it.
        if peer is not None and sender not in peer.greeted:
            peer.greeted.add(sender)
            self.streams.send_message(MSG_HEARTBEAT, only=peer)

    def _on_command(self, msg, sender, peer) -> None:
        self.after_ack = None
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            # COMMAND_INT: p5/p6 are the ints x/y, p7 the float z (pitfall 9)
            p += [float(msg.x), float(msg.y), msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        command = msg.command
        handler = self._commands.get(command)
        if handler is None:
            self._ack(command, UNSUPPORTED, sender, peer)
            return
        try:
            result = handler(p, sender, peer)
        except Reject as rej:
            if rej.why:
                self.note(f"KDN REJECT {sender[0]}/{sender[1]} {command} {rej.why}", peer)
            self._ack(command, rej.result, sender, peer)
            return
        except CommandRejected as exc:
            self.note(f"KDN REJECT {sender[0]}/{sender[1]} {command} {exc.code}", peer)
            self._ack(command, DENIED if exc.code != "BUSY" else TEMP_REJECTED, sender, peer)
            return
        except Exception:  # a command is always answered, even when it broke something
            log.exception("MAVLink command %s failed", command)
            self._ack(command, FAILED, sender, peer)
            return
        self._ack(command, ACCEPTED if result is None else result, sender, peer)
        if command == CMD_CONFIGURE:
            self._bind_controllers(sender, peer)
        after, self.after_ack = self.after_ack, None
        if after is not None:
            after()

    def _bind_controllers(self, sender: tuple[int, int], peer) -> None:
        """After a CONFIGURE: a new controller's ids belong to the address it spoke from."""
        controllers = (self.manager.primary, self.manager.secondary)
        self.link.keep_owners(controllers)
        if peer is not None and sender in controllers:
            self.link.admit(peer, sender, self.tick, controller=True)

    def _cmd_calibrate(self, p, sender, peer):
        # only the gyro (param1 = 1) can be calibrated; the final ACK comes when it is done
        vals = [0.0 if not math.isfinite(v) else v for v in p]
        if vals[0] != 1 or any(vals[1:]):
            raise Reject(DENIED, "gyro only (param1=1)")
        self.manager.require_control(sender)
        self.dev.calibrate(lambda: self._ack(CMD_CALIBRATION, ACCEPTED, sender, peer))
        return mav2.MAV_RESULT_IN_PROGRESS
