"""The receiving half of :class:`protocol.mavlink.client.MavlinkClient`: its reader thread,
what each message from the gimbal updates, and waiting for it.

The reader parses with one :class:`~protocol.mavlink.codec.MavParser` per UDP source
address (sharing one decoder, hence one signing state), keeps the newest ACKs, parameter
values, refusals and manager status, and emits ``telemetry`` / ``reference`` / ``status``
/ ``control`` / ``raw`` / ``bad_frame`` / ``link_lost`` events.
"""

from __future__ import annotations

import logging
import threading
import time

from protocol.errors import LinkError, LinkLost, ReplyTimeout
from protocol.mavlink import codec, params
from protocol.mavlink.codec import mav2
from protocol.mavlink.signing import setup_signing
from protocol.mavlink.transport import MavTransport
from protocol.types import MODES, DeviceInfo, Gain, ReferenceSample, StatusSample, TelemetrySample, TruthSample

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
MAX_SOURCES = 16  # UDP source addresses with a parser of their own; more share one


class ClientReceiver:
    """Reader thread and received state of a MAVLink client (a mix-in of ``MavlinkClient``).

    Test seams (``tests/support/mav_harness.py`` drives a client in lock step with a
    simulated gimbal through them): ``_clock`` (seconds, monotonic), :meth:`_read_step` (one
    pass of the reader thread) and :meth:`_pause` (how :meth:`_wait` waits for news).
    """

    #: the time source of heartbeat timeouts, reply deadlines and ``raw`` event stamps
    _clock = time.monotonic

    def _init_receiver(self, transport, signing_key: bytes | None) -> None:
        self._transport = transport
        # per-address parsers on Kardan's own UDP transport; any other carrier is one stream
        self._datagrams = isinstance(transport, MavTransport) and transport.datagrams
        self._tx = codec.new_mavlink(self.system_id, self.component_id)
        self._decoder = codec.new_mavlink(0, 0)
        self.signed = signing_key is not None
        if signing_key is not None:
            setup_signing(self._tx, signing_key, link_id=1)
            setup_signing(self._decoder, signing_key)
        self._tx_lock = threading.Lock()
        self._parser = codec.MavParser(self._decoder)
        self._parsers: dict = {}  # UDP source address -> its parser
        self._cond = threading.Condition()
        self._closed = False
        self._lost = False
        self._last_heartbeat_mono: float | None = None
        self._last_tick: int | None = None
        self._tlm_mono: float | None = None  # when the last KDN_TLM arrived
        self._acks: list = []
        self._params: dict[str, float] = {}
        self._param_seen: dict[str, int] = {}  # name -> arrival counter, to spot fresh replies
        self._param_counter = 0
        self._rejects: list[tuple[int, str]] = []  # (arrival counter, text)
        self._reject_counter = 0
        self._msgs: dict[str, object] = {}
        #: message type -> callbacks given every such message from the gimbal (reader thread)
        self._message_hooks: dict[str, list] = {}
        self._control: tuple[tuple[int, int], tuple[int, int]] | None = None
        self.device_info: DeviceInfo | None = None
        self.attitude_status = None  # newest GIMBAL_DEVICE_ATTITUDE_STATUS
        self._next_heartbeat = 0.0  # when the reader sends our next HEARTBEAT (``_clock`` time)
        self._reader = threading.Thread(target=self._read_loop, name="mavlink-client-rx", daemon=True)

    @property
    def bad_signatures(self) -> int:
        """Frames dropped for a missing, wrong or replayed signature (with a signing key)."""
        return self._parser.bad_signatures + sum(p.bad_signatures for p in self._parsers.values())

    def _parser_for(self, addr) -> codec.MavParser:
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= MAX_SOURCES:
                return self._parser
            parser = self._parsers[addr] = codec.MavParser(self._decoder)
        return parser

    def _receive(self, timeout_s: float) -> list[tuple[codec.MavParser, bytes]]:
        if self._datagrams:
            return [(self._parser_for(addr), data) for data, addr in self._transport.read_datagrams(timeout_s)]
        data = self._transport.read(timeout_s)
        return [(self._parser, data)] if data else []

    # -- plumbing ---------------------------------------------------------------------------
    def _send(self, msg) -> None:
        with self._tx_lock:
            buf = bytes(msg.pack(self._tx))
        self._transport.write(buf)
        self._emit("raw", ("tx", buf, self._clock()))

    def _send_heartbeat(self) -> None:
        self._send(self._tx.heartbeat_encode(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mav2.MAV_STATE_ACTIVE))

    def _read_loop(self) -> None:
        while not self._closed and self._read_step(0.05):
            pass

    def _read_step(self, timeout_s: float) -> bool:
        """One pass of the reader: our heartbeat when due, read (up to ``timeout_s``), handle,
        check the gimbal's heartbeat; False once the link has failed."""
        now = self._clock()
        try:
            if now >= self._next_heartbeat:
                self._send_heartbeat()  # also tells a udpin gimbal where we are
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            chunks = self._receive(timeout_s)
        except LinkError as exc:
            if not self._closed:
                self._link_lost(f"MAVLink link failed: {exc}")
            return False
        for parser, data in chunks:
            bad_before = parser.bad_frames + parser.bad_signatures
            msgs = parser.feed(data)
            bad = parser.bad_frames + parser.bad_signatures - bad_before
            if bad:
                self._emit("bad_frame", f"{bad} bad MAVLink frame(s)")
            for msg in msgs:
                try:
                    self._on_message(msg)
                except Exception:  # a strange message must not kill the reader
                    log.exception("MAVLink message %s", msg.get_type())
        hb = self._last_heartbeat_mono
        if hb is not None and not self._lost and self._clock() - hb > self.heartbeat_timeout_s:
            self._link_lost(f"no heartbeat from the gimbal for {self.heartbeat_timeout_s:g} s")
        return True

    def _link_lost(self, reason: str) -> None:
        with self._cond:
            if self._lost:
                return
            self._lost = True
            self._cond.notify_all()
        self._emit("link_lost", reason)

    def _is_gimbal(self, msg) -> bool:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        return src == (self.target_system, self.target_component)

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT" and not self._target_locked:
            # discovery: the first gimbal heard that fits the ids given (if any)
            if (src != (self.system_id, self.component_id)
                    and self.target_system in (None, src[0]) and self.target_component in (None, src[1])
                    and (msg.type == mav2.MAV_TYPE_GIMBAL or self.target_component is not None)):
                with self._cond:
                    self.target_system, self.target_component = src
                    self._target_locked = True
                    self._cond.notify_all()
        if not self._is_gimbal(msg):
            return  # other vehicles, other components, ourselves: not our gimbal
        self._emit("raw", ("rx", bytes(msg.get_msgbuf()), self._clock()))
        for hook in self._message_hooks.get(kind, ()):
            hook(msg)
        if kind == "HEARTBEAT":
            with self._cond:
                self._last_heartbeat_mono = self._clock()
                if self._lost:
                    self._lost = False  # it came back: link_lost may fire again later
                self._cond.notify_all()
        elif kind == "DEBUG_FLOAT_ARRAY":
            self._on_array(msg)
        elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            self.attitude_status = msg
            # device time from here only while KDN_TLM is off: it is sent first within a
            # tick, so counting it would end wait_ticks before that tick's telemetry
            seen = self._tlm_mono
            if seen is None or self._clock() - seen > 1.0:
                self._set_tick(msg.time_boot_ms // 10)
        elif kind == "GIMBAL_MANAGER_STATUS":
            self._on_manager_status(msg)
        elif kind == "COMMAND_ACK":
            tgt = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
            if tgt in ((0, 0), (self.system_id, self.component_id)):
                with self._cond:
                    self._acks.append(msg)
                    del self._acks[:-50]  # unclaimed ACKs must not pile up
                    self._cond.notify_all()
        elif kind == "PARAM_VALUE":
            self._on_param_value(msg)
        elif kind == "STATUSTEXT":
            text = _text(msg.text)
            if text.startswith(f"KDN REJECT {self.system_id}/{self.component_id} "):
                with self._cond:
                    self._reject_counter += 1
                    self._rejects.append((self._reject_counter, text))
                    del self._rejects[:-20]
                    self._cond.notify_all()
        with self._cond:
            self._msgs[kind] = msg
            self._cond.notify_all()

    def _set_tick(self, tick: int) -> None:
        with self._cond:
            if self._last_tick is None or tick > self._last_tick:
                self._last_tick = tick
            self._cond.notify_all()

    def _on_array(self, msg) -> None:
        name = msg.name.decode("ascii", "replace") if isinstance(msg.name, bytes | bytearray) else str(msg.name)
        name = name.split("\x00", 1)[0]
        tick = int(msg.time_usec // codec.TICK_US)
        d = list(msg.data)
        if name == codec.TLM_ARRAY_NAME and msg.array_id == codec.TLM_ARRAY_ID:
            tlm = TelemetrySample(tick, tuple(d[0:3]), tuple(d[3:6]), tuple(d[6:9]), tuple(d[9:12]),
                                  tuple(d[12:15]))
            ref = ReferenceSample(tick, tuple(d[15:18]), tuple(d[18:21]))
            self._emit("telemetry", tlm)
            self._emit("reference", ref)
            self._tlm_mono = self._clock()
            self._set_tick(tick)
        elif name == codec.TRUTH_ARRAY_NAME and msg.array_id == codec.TRUTH_ARRAY_ID:
            # simulated gimbal only: the true state behind the KDN_TLM of the same tick
            self._emit("truth", TruthSample(tick, tuple(d[0:3]), tuple(d[3:6]), tuple(d[6:9]), tuple(d[9:12])))
        elif name == codec.STATUS_ARRAY_NAME and msg.array_id == codec.STATUS_ARRAY_ID:
            mode_i = int(d[0])
            mode = MODES[mode_i] if 0 <= mode_i < len(MODES) else "?"
            self._emit("status", StatusSample(tick, mode, bool(d[1]), float(d[2]), int(d[3]), int(d[4])))

    def _on_manager_status(self, msg) -> None:
        control = ((msg.primary_control_sysid, msg.primary_control_compid),
                   (msg.secondary_control_sysid, msg.secondary_control_compid))
        with self._cond:
            changed = control != self._control
            self._control = control
        if changed:
            self._emit("control", self.control_text())

    def control_text(self) -> str:
        """Who has control, as free text (the ``control`` event)."""
        if self._control is None:
            return "unknown"
        me = (self.system_id, self.component_id)

        def who(ids: tuple[int, int]) -> str:
            if ids == (0, 0):
                return "nobody"
            return f"{ids[0]}/{ids[1]}" + (" (this Kardan)" if ids == me else "")

        primary, secondary = self._control
        text = f"primary: {who(primary)}"
        if secondary != (0, 0):
            text += f", secondary: {who(secondary)}"
        return text

    @property
    def in_control(self) -> bool | None:
        """True if this client has primary or secondary control; None before any status."""
        if self._control is None:
            return None
        me = (self.system_id, self.component_id)
        return me in self._control

    @property
    def control_ids(self):
        """((primary sysid, compid), (secondary sysid, compid)) from the newest status."""
        return self._control

    def _on_param_value(self, msg) -> None:
        name = codec.param_id_str(msg.param_id)
        value = codec.decimal_f32(float(msg.param_value))
        with self._cond:
            self._param_counter += 1
            self._params[name] = value
            self._param_seen[name] = self._param_counter
            self._cond.notify_all()
        try:
            key, _term = params.parse_param_name(name)
        except KeyError:
            return
        names = [params.param_name(key, t) for t in ("K", "Ti", "Td")]
        if all(n in self._params for n in names):
            self._emit("gain", (key, Gain(*(self._params[n] for n in names))))

    # -- waiting -----------------------------------------------------------------------------------
    def _wait(self, predicate, timeout_s: float):
        deadline = self._clock() + timeout_s
        with self._cond:
            while True:
                result = predicate()
                if result:
                    return result
                if self._closed:
                    raise LinkLost("client closed")
                left = deadline - self._clock()
                if left <= 0:
                    return None
                self._pause(left)

    def _pause(self, left_s: float) -> None:
        """Wait (``_cond`` held) until news may have arrived, at most ``left_s``."""
        self._cond.wait(left_s)

    def wait_for_gimbal(self, timeout_s: float = 5.0) -> tuple[int, int]:
        """Block until a gimbal heartbeat has been heard; return its (sysid, compid)."""
        ok = self._wait(lambda: self._last_heartbeat_mono is not None, timeout_s)
        if not ok:
            raise ReplyTimeout(f"no MAVLink gimbal heartbeat within {timeout_s:g} s")
        return (self.target_system, self.target_component)


def _text(value) -> str:
    if isinstance(value, bytes | bytearray):
        value = bytes(value).decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0].strip()
