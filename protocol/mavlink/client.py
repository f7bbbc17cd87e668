"""Kardan as a MAVLink ground station: :class:`MavlinkClient`, a :class:`GimbalClient`.

``open_mavlink_client("udpin:0.0.0.0:14550")`` opens the link, discovers the gimbal
(heartbeat with ``MAV_TYPE_GIMBAL``, then GIMBAL_DEVICE_INFORMATION and
GIMBAL_MANAGER_INFORMATION on request), takes gimbal-manager control and returns the
client.  How each ``GimbalClient`` call maps onto MAVLink is in ``docs/mavlink.md``:

==================  =====================================================================
``set_setpoint``    ATT: GIMBAL_MANAGER_SET_ATTITUDE (q, earth frame); RATE: the same with
                    q = NaN and camera-frame rates.  Both are confirmed by a following
                    REQUEST_MESSAGE(GIMBAL_MANAGER_STATUS) whose ACK proves the setpoint
                    was handled; a refusal arrives as STATUSTEXT ``KDN REJECT <us> ...``
``stop``            DO_GIMBAL_MANAGER_PITCHYAW with GIMBAL_MANAGER_FLAGS_RETRACT (motors off)
``set_mode``        IDLE = stop; ATT = COMPONENT_ARM_DISARM(1) (hold where it points);
                    RATE = zero rates
gains               PARAM_REQUEST_READ / PARAM_SET per term (``VEL_PIT_P_K`` ...)
save/load/defaults  MAV_CMD_PREFLIGHT_STORAGE param1 = 1 / 0 / 2
telemetry rate      MAV_CMD_SET_MESSAGE_INTERVAL for DEBUG_FLOAT_ARRAY (KDN_TLM)
==================  =====================================================================

Commands are sent one at a time and retried (3 times, 0.5 s each) like MAVSDK does.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence

from protocol.client import CAPABILITIES, GimbalClient
from protocol.errors import CommandRejected, LinkError, LinkLost, ReplyTimeout, Unsupported
from protocol.mavlink import codec, params
from protocol.mavlink.client_rx import ClientReceiver, _text
from protocol.mavlink.codec import NAN, mav2
from protocol.mavlink.signing import default_signing_key
from protocol.types import (
    AXES,
    DeviceInfo,
    Gain,
    GainKey,
    all_gain_keys,
)

log = logging.getLogger(__name__)

REPLY_TIMEOUT_S = 0.5
RETRIES = 3

_RESULT_CODES = {
    mav2.MAV_RESULT_DENIED: "DENIED",
    mav2.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mav2.MAV_RESULT_FAILED: "FAILED",
    mav2.MAV_RESULT_TEMPORARILY_REJECTED: "BUSY",
    mav2.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
}

_NOT_OVER_MAVLINK = "not part of the MAVLink gimbal protocol (joint-space and open-loop modes are UART only)"
UNSUPPORTED_REASONS: dict[str, str] = {
    "JPOS": _NOT_OVER_MAVLINK,
    "JVEL": _NOT_OVER_MAVLINK,
    "DUTY": _NOT_OVER_MAVLINK,
    "SIM": "simulator base motion is UART only",
}


class MavlinkClient(ClientReceiver, GimbalClient):
    """A gimbal reached over MAVLink 2 (gimbal protocol v2 plus Kardan's params/telemetry).

    Parameters
    ----------
    transport
        Byte transport (:class:`protocol.mavlink.codec.MavTransport`).
    system_id, component_id
        Our own ids (default 245/190, a GCS).  Two clients on one link need different ids.
    target_system, target_component
        Accept only this gimbal; None = the first one heard.
    heartbeat_timeout_s
        ``link_lost`` fires when the gimbal's heartbeat has been missing this long.
    listeners
        Added before the reader thread starts, so they see every frame from the first
        (a ``.tlog`` writer: our first HEARTBEAT and the gimbal's answer to it).
    """

    protocol_name = "mavlink"

    def __init__(self, transport, *, system_id: int = 245, component_id: int = 190,
                 target_system: int | None = None, target_component: int | None = None,
                 heartbeat_timeout_s: float = 3.0, signing_key: bytes | None = None,
                 listeners: Sequence = ()) -> None:
        super().__init__()
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self._target_locked = target_system is not None and target_component is not None
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._cmd_lock = threading.Lock()  # one command in flight, as over UART
        self._owned: list = []  # tlog writers closed with the client
        #: give gimbal-manager control back on close (set by open_mavlink_client)
        self.release_on_close = False
        self._init_receiver(transport, signing_key)
        self._device_information = None   # GIMBAL_DEVICE_INFORMATION, once read
        self._manager_information = None  # GIMBAL_MANAGER_INFORMATION (None for a plain device)
        for listener in listeners:
            self.add_listener(listener)
        self._reader.start()

    def add_message_hook(self, kind: str, hook) -> None:
        """Call ``hook(msg)`` with every message of type ``kind`` from the gimbal (reader thread)."""
        self._message_hooks.setdefault(kind, []).append(hook)

    def send_message(self, msg) -> None:
        """Send one message built with :attr:`encoder` (signed when the link is)."""
        self._send(msg)

    @property
    def encoder(self):
        """The pymavlink encoder of our own ids (its ``*_encode`` methods build messages)."""
        return self._tx

    def _require_target(self) -> tuple[int, int]:
        if not self._target_locked:
            self.wait_for_gimbal()
        return (self.target_system, self.target_component)

    def command(self, command: int, *p: float, use_int: bool = False, name: str | None = None,
                timeout_s: float = REPLY_TIMEOUT_S, retries: int = RETRIES,
                progress_timeout_s: float = 3.0) -> int:
        """Send COMMAND_LONG (or COMMAND_INT) and wait for its ACK; return the MAV_RESULT.

        Raises
        ------
        CommandRejected
            Any result but ACCEPTED (code DENIED / UNSUPPORTED / FAILED / BUSY).
        ReplyTimeout
            No ACK after every retry.
        """
        ts, tc = self._require_target()
        pv = list(p) + [0.0] * (7 - len(p))
        label = name or str(command)
        with self._cmd_lock:
            for attempt in range(retries + 1):
                with self._cond:
                    self._acks.clear()
                    reject_mark = self._reject_counter
                if use_int:
                    msg = self._tx.command_int_encode(ts, tc, 0, command, 0, 0, pv[0], pv[1], pv[2], pv[3],
                                                      int(pv[4]), int(pv[5]), float(pv[6]))
                else:
                    msg = self._tx.command_long_encode(ts, tc, command, min(attempt, 255), *pv)
                self._send(msg)
                ack = self._wait(lambda: next((a for a in self._acks if a.command == command), None),
                                 timeout_s)
                if ack is None:
                    continue
                if ack.result == mav2.MAV_RESULT_IN_PROGRESS:
                    # long command (CAL): the final ACK follows, do not resend
                    def final():
                        return next((a for a in self._acks if a.command == command
                                     and a.result != mav2.MAV_RESULT_IN_PROGRESS), None)
                    ack = self._wait(final, progress_timeout_s)
                    if ack is None:
                        raise ReplyTimeout(f"{label}: started but no final COMMAND_ACK "
                                           f"within {progress_timeout_s:g} s")
                if ack.result == mav2.MAV_RESULT_ACCEPTED:
                    return ack.result
                why = self._reject_text(reject_mark)
                if ack.result == mav2.MAV_RESULT_UNSUPPORTED:
                    raise Unsupported(label, why or "the gimbal does not support it")
                raise CommandRejected(label, _RESULT_CODES.get(ack.result, str(ack.result)), why)
        raise ReplyTimeout(f"{label}: no COMMAND_ACK from {ts}/{tc} after {retries + 1} tries")

    def _reject_text(self, mark: int) -> str:
        with self._cond:
            texts = [t for n, t in self._rejects if n > mark]
        return texts[-1].split(" ", 3)[-1] if texts else ""

    def request_message(self, msg_type: str, msg_id: int, timeout_s: float = 1.0):
        """REQUEST_MESSAGE and wait for that message (a fresh one) from the gimbal."""
        with self._cond:
            self._msgs.pop(msg_type, None)
        self.command(mav2.MAV_CMD_REQUEST_MESSAGE, msg_id, name=f"REQUEST_MESSAGE {msg_type}")
        msg = self._wait(lambda: self._msgs.get(msg_type), timeout_s)
        if msg is None:
            raise ReplyTimeout(f"{msg_type} did not arrive after it was requested")
        return msg

    # -- lifecycle ----------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        if self.release_on_close and self.in_control and not self._lost:
            self._release_now()
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        self._reader.join(timeout=1.0)
        self._transport.close()
        for writer in self._owned:
            writer.close()

    @property
    def connected(self) -> bool:
        return not self._closed and not self._lost and self._last_heartbeat_mono is not None

    def capabilities(self) -> dict[str, str | None]:
        return {name: UNSUPPORTED_REASONS.get(name) for name in CAPABILITIES}

    # -- discovery and control ------------------------------------------------------------------------
    def discover(self, timeout_s: float = 5.0) -> DeviceInfo:
        """Wait for the gimbal's heartbeat, then read its device and manager information."""
        sysid, compid = self.wait_for_gimbal(timeout_s)
        info = self.request_message("GIMBAL_DEVICE_INFORMATION", 283)
        self._device_information = info
        try:
            self._manager_information = self.request_message("GIMBAL_MANAGER_INFORMATION", 280)
        except (ReplyTimeout, CommandRejected):
            self._manager_information = None  # optional for a plain gimbal device
        vendor = _text(info.vendor_name)
        model = _text(info.model_name)
        custom = _text(info.custom_name)
        v = info.firmware_version
        fw = f"{vendor} {model} {v & 0xFF}.{(v >> 8) & 0xFF}.{(v >> 16) & 0xFF}" + (f" ({custom})" if custom else "")
        self.device_info = DeviceInfo(2, fw.strip(), sysid, compid)
        return self.device_info

    def take_control(self) -> None:
        """Become the primary controller (DO_GIMBAL_MANAGER_CONFIGURE -2/-2)."""
        self.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, 0, 0, self._device_id(),
                     name="CONFIGURE")
        self._refresh_control()

    def release_control(self) -> None:
        """Give primary control back if we have it (-3/-3)."""
        self.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, -1, -1, 0, 0, self._device_id(),
                     name="CONFIGURE")
        self._refresh_control()

    def _release_now(self) -> None:
        """Give control back without waiting for the ACK (closing: the gimbal must not keep a
        controller that is gone, whose ids it would refuse from the next client's address)."""
        try:
            ts, tc = self.target_system, self.target_component
            self._send(self._tx.command_long_encode(ts, tc, mav2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 0,
                                                    -3, -3, -1, -1, 0, 0, self._device_id()))
        except LinkError:
            pass

    def _refresh_control(self) -> None:
        msg = self.request_message("GIMBAL_MANAGER_STATUS", 281)
        self._on_manager_status(msg)

    def _device_id(self) -> int:
        info = self._manager_information
        return int(info.gimbal_device_id) if info is not None else 0

    # -- GimbalClient commands ------------------------------------------------------------------------
    def ping(self) -> DeviceInfo:
        return self.discover() if self.device_info is None else self._ping_again()

    def _ping_again(self) -> DeviceInfo:
        self.request_message("GIMBAL_DEVICE_INFORMATION", 283)
        return self.device_info

    def set_mode(self, mode: str) -> None:
        mode = mode.upper()
        if mode == "IDLE":
            self.stop()
        elif mode == "ATT":
            self.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1, name="MODE ATT")
        elif mode == "RATE":
            self.set_setpoint("RATE", (0.0, 0.0, 0.0))
        elif mode in UNSUPPORTED_REASONS:
            raise Unsupported(f"MODE {mode}", UNSUPPORTED_REASONS[mode])
        else:
            raise ValueError(f"unknown mode {mode!r}")

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        mode = mode.upper()
        if mode in ("JPOS", "JVEL", "DUTY"):
            raise Unsupported(f"SP {mode}", UNSUPPORTED_REASONS[mode])
        if mode not in ("ATT", "RATE"):
            raise ValueError(f"unknown setpoint mode {mode!r}")
        vals = [float(v) for v in values]
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{mode} setpoint needs 3 finite values (yaw, roll, pitch), got {list(values)}")
        ts, tc = self._require_target()
        flags = codec.FLAG_ROLL_LOCK | codec.FLAG_PITCH_LOCK
        if mode == "ATT":
            # the UART ATT setpoint is relative to the ground: earth frame, yaw lock
            q = codec.quat_from_alpha(vals)
            flags |= codec.FLAG_YAW_LOCK | codec.FLAG_YAW_IN_EARTH_FRAME
            msg = self._tx.gimbal_manager_set_attitude_encode(ts, tc, flags, self._device_id(), list(q),
                                                              NAN, NAN, NAN)
        else:
            yaw_rate, roll_rate, pitch_rate = vals
            flags |= codec.FLAG_YAW_IN_VEHICLE_FRAME
            msg = self._tx.gimbal_manager_set_attitude_encode(ts, tc, flags, self._device_id(), [NAN] * 4,
                                                              roll_rate, pitch_rate, yaw_rate)
        if self._control is not None and self._control[0] != (0, 0) and self.in_control is False:
            raise CommandRejected(f"SP {mode}", "DENIED", f"not in control ({self.control_text()})")
        with self._cond:
            mark = self._reject_counter
        self._send(msg)
        # The ACK of a later command proves the stream message was handled (the gimbal
        # processes in order); a refusal came as STATUSTEXT before it.
        status = self.request_message("GIMBAL_MANAGER_STATUS", 281)
        self._on_manager_status(status)
        why = self._reject_text(mark)
        if why:
            code = "RANGE" if "RANGE" in why else "DENIED"
            raise CommandRejected(f"SP {mode}", code, why)

    def calibrate(self) -> None:
        """Gyro bias calibration: MAV_CMD_PREFLIGHT_CALIBRATION param1 = 1 (IN_PROGRESS, then ACCEPTED)."""
        self.command(mav2.MAV_CMD_PREFLIGHT_CALIBRATION, 1, name="CAL")

    def stop(self) -> None:
        self.command(mav2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, NAN, NAN, NAN, NAN, codec.FLAG_RETRACT, 0,
                     self._device_id(), name="STOP")

    # -- gains as parameters ---------------------------------------------------------------------------
    def get_param(self, name: str, timeout_s: float = REPLY_TIMEOUT_S) -> float:
        """Read one parameter by name (retried)."""
        ts, tc = self._require_target()
        for _ in range(RETRIES + 1):
            with self._cond:
                mark = self._param_counter
            self._send(self._tx.param_request_read_encode(ts, tc, name.encode("ascii"), -1))
            got = self._wait(lambda m=mark: self._param_seen.get(name, 0) > m, timeout_s)
            if got:
                return self._params[name]
        raise ReplyTimeout(f"no PARAM_VALUE for {name}")

    def set_param(self, name: str, value: float, timeout_s: float = REPLY_TIMEOUT_S) -> float:
        """PARAM_SET and wait for the PARAM_VALUE; return the value the gimbal now holds.

        Raises
        ------
        CommandRejected
            ``RANGE`` when the gimbal answered with a different (its unchanged) value.
        """
        ts, tc = self._require_target()
        want = codec.decimal_f32(codec.f32(float(value)))
        for _ in range(RETRIES + 1):
            with self._cond:
                mark = self._param_counter
                reject_mark = self._reject_counter
            self._send(self._tx.param_set_encode(ts, tc, name.encode("ascii"), want,
                                                 params.MAV_PARAM_TYPE_REAL32))
            got = self._wait(lambda m=mark: self._param_seen.get(name, 0) > m, timeout_s)
            if got:
                held = self._params[name]
                if held != want and not (math.isnan(held) and math.isnan(want)):
                    why = self._reject_text(reject_mark)
                    code = "DENIED" if "no control" in why else "RANGE"
                    raise CommandRejected(f"PARAM_SET {name}", code, f"{value!r} refused, still {held:g}"
                                          + (f" ({why})" if code == "DENIED" else ""))
                return held
        raise ReplyTimeout(f"no PARAM_VALUE for {name} after PARAM_SET")

    def get_gain(self, key: GainKey) -> Gain:
        values = [self.get_param(params.param_name(key, t)) for t in ("K", "Ti", "Td")]
        return Gain(*values)

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        for term, value in (("K", gain.K), ("Ti", gain.Ti_s), ("Td", gain.Td_s)):
            name = params.param_name(key, term)
            if self._params.get(name) == codec.decimal_f32(codec.f32(value)):
                continue  # already there: a PARAM_SET would only add traffic
            self.set_param(name, value)

    def request_all_params(self, timeout_s: float = 3.0) -> dict[str, float]:
        """PARAM_REQUEST_LIST, then re-request any missing index (spec 2.3)."""
        ts, tc = self._require_target()
        self._send(self._tx.param_request_list_encode(ts, tc))
        names = [p.name for p in params.PARAMS]
        self._wait(lambda: all(n in self._params for n in names), timeout_s)
        for n in names:
            if n not in self._params:
                self.get_param(n)
        return {n: self._params[n] for n in names}

    def get_all_gains(self) -> dict[GainKey, Gain]:
        """All 12 sets with one PARAM_REQUEST_LIST (0.2 s) instead of 36 reads."""
        values = self.request_all_params()
        out = {}
        for key in all_gain_keys():
            out[key] = Gain(*(values[params.param_name(key, t)] for t in ("K", "Ti", "Td")))
        return out

    def save_gains(self) -> None:
        self.command(mav2.MAV_CMD_PREFLIGHT_STORAGE, 1, name="SAVE")

    def load_gains(self) -> None:
        self.command(mav2.MAV_CMD_PREFLIGHT_STORAGE, 0, name="LOAD")

    def default_gains(self) -> None:
        self.command(mav2.MAV_CMD_PREFLIGHT_STORAGE, 2, name="DEFAULTS")

    def set_telemetry_rate(self, hz: int) -> None:
        if not isinstance(hz, int) or not 0 <= hz <= 100:
            raise ValueError(f"telemetry rate must be an integer 0..100 Hz, got {hz!r}")
        interval_us = -1 if hz == 0 else int(round(1e6 / hz))
        self.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 350, interval_us, name="TRATE")

    def get_limits(self, axis: str) -> tuple[float, float]:
        axis = axis.upper()
        if axis not in AXES:
            raise ValueError(f"unknown axis {axis!r}")
        info = self._device_information
        if info is None:
            info = self._device_information = self.request_message("GIMBAL_DEVICE_INFORMATION", 283)
        name = axis.lower()
        return (float(getattr(info, f"{name}_min")), float(getattr(info, f"{name}_max")))

    # -- device time --------------------------------------------------------------------------------------
    @property
    def last_tick(self) -> int | None:
        return self._last_tick

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        if self._last_tick is None:
            if not self._wait(lambda: self._last_tick is not None, timeout_s):
                raise ReplyTimeout("no telemetry from the gimbal")
        target = self._last_tick + int(n)

        def reached():
            if self._lost:
                raise LinkLost("gimbal heartbeat lost")
            return self._last_tick is not None and self._last_tick >= target

        if not self._wait(reached, timeout_s):
            raise ReplyTimeout(f"device time did not advance {n} ticks within {timeout_s:g} s")
        return self._last_tick


def open_mavlink_client(conn_str: str, *, system_id: int = 245, component_id: int = 190,
                        target_system: int | None = None, target_component: int | None = None,
                        take_control: bool = True, discovery_timeout_s: float = 10.0,
                        heartbeat_timeout_s: float = 3.0, baud: int = 115200,
                        tlog_path: str | None = None, signing_key: bytes | None = None,
                        **_ignored) -> MavlinkClient:
    """Open ``conn_str`` (pymavlink syntax), discover the gimbal and (by default) take control.

    ``tlog_path`` also writes every frame both ways as a ``.tlog``; ``signing_key`` (32 bytes,
    :func:`protocol.mavlink.signing.load_signing_key`) signs every frame sent and accepts only
    frames signed with the same key.  Unknown keywords (e.g.
    the UART ``baud`` of a generic ``open_client``) are accepted and ignored.

    Raises
    ------
    LinkError
        The connection string cannot be opened.
    ReplyTimeout
        No gimbal answered within ``discovery_timeout_s``.
    """
    if signing_key is None:
        signing_key = default_signing_key()
    transport = codec.MavTransport(conn_str, baud=baud)
    writer = None
    try:
        writer = codec.TlogWriter(tlog_path) if tlog_path else None
        client = MavlinkClient(transport, system_id=system_id, component_id=component_id,
                               target_system=target_system, target_component=target_component,
                               heartbeat_timeout_s=heartbeat_timeout_s, signing_key=signing_key,
                               listeners=[writer] if writer else [])
    except BaseException:
        transport.close()
        if writer is not None:
            writer.close()
        raise
    if writer is not None:
        client._owned.append(writer)
    try:
        client.discover(discovery_timeout_s)
        if take_control:
            client.take_control()
            client.release_on_close = True
        else:
            client._refresh_control()
    except BaseException:
        client.close()
        raise
    return client
