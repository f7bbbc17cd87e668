"""The firmware's UART side: typed commands in, reply and telemetry frames out (uart-v1.md).

:class:`FirmwareUart` wraps a :class:`plant.firmware.Firmware`.  Each received frame is
parsed with the protocol's one grammar (:func:`protocol.uart.messages.decode_command`), and
the typed command goes to its handler through a dict keyed by command class; replies and
``$T``/``$R``/``$S`` are built with the ``protocol.uart.messages`` encoders.  The handlers call
the firmware's Python API, which raises :class:`protocol.errors.CommandRejected` where the
UART answers NAK.

Order of the checks for one frame (the first that applies is the answer):

1. a TYPE that is not a command: ``NAK,<TYPE>,UNKNOWN``;
2. calibration running and the command is neither ``PING`` nor ``STOP``: ``BUSY``;
3. ``$SIM`` on a device without simulator: ``UNSUPPORTED``;
4. the grammar (``decode_command``): ``FIELDS`` / ``RANGE``;
5. the firmware (modes, joint limits, calibration rules, the flash): its NAK code.

No command can stop the control loop: an exception other than a NAK inside a handler is
logged, counted in ``errors`` and answered ``NAK,<TYPE>,UNSUPPORTED``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from protocol.errors import CommandRejected
from protocol.types import TICK_HZ, NakCode
from protocol.uart import messages as msg
from protocol.uart.framing import Frame

log = logging.getLogger(__name__)

U32 = 0xFFFFFFFF
#: commands answered while a ``$CAL`` runs (clarification 1)
_ALLOWED_DURING_CAL = frozenset(("PING", "STOP"))


class FirmwareUart:
    """The UART command layer and telemetry encoder of one firmware.

    Attributes
    ----------
    outbox
        Deferred reply frames (``ACK,CAL`` when the calibration ends); the device sends them
        after the tick.
    errors
        Handler exceptions turned into ``NAK,...,UNSUPPORTED`` since power-up.
    """

    def __init__(self, firmware) -> None:
        self.fw = firmware
        self.outbox: list[bytes] = []
        self.errors = 0
        self._dispatch: dict[type[msg.Command], Callable[[Any], bytes | None]] = {
            msg.Ping: self._ping, msg.Mode: self._mode, msg.Setpoint: self._setpoint, msg.GainSet: self._gain,
            msg.GainQuery: self._gain_query, msg.LimQuery: self._lim_query, msg.TRate: self._trate,
            msg.Cal: self._cal, msg.Save: self._save, msg.Load: self._load, msg.Defaults: self._defaults,
            msg.Stop: self._stop, msg.SimBase: self._sim_base, msg.SimTruth: self._sim_truth,
        }

    # -- commands ---------------------------------------------------------------------------
    def handle(self, frame: Frame) -> bytes | None:
        """The reply frame to one received frame; None when it is deferred (``$CAL``)."""
        t = frame.type
        try:
            if t in msg.COMMAND_TYPES:
                if self.fw.calibrating and t not in _ALLOWED_DURING_CAL:
                    raise CommandRejected(t, NakCode.BUSY.value, "calibration running")
                if t == "SIM" and self.fw.sim is None:
                    raise CommandRejected(t, NakCode.UNSUPPORTED.value, "not a simulator")
            command = msg.decode_command(frame)
            return self._dispatch[type(command)](command)
        except CommandRejected as exc:
            return msg.encode_rejection(exc)
        except Exception:  # a bug in a handler must not stop the control loop
            self.errors += 1
            log.exception("command %r failed", frame.raw)
            return msg.encode_nak(t, NakCode.UNSUPPORTED)

    def _ping(self, c: msg.Ping) -> bytes:
        return msg.encode_pong(self.fw.firmware_id)

    def _mode(self, c: msg.Mode) -> bytes:
        self.fw.set_mode(c.mode)
        return msg.encode_ack(c.TYPE)

    def _setpoint(self, c: msg.Setpoint) -> bytes:
        self.fw.set_setpoint(c.mode, c.values)
        return msg.encode_ack(c.TYPE)

    def _gain(self, c: msg.GainSet) -> bytes:
        self.fw.set_gain(c.key, c.gain)
        return msg.encode_ack(c.TYPE)

    def _gain_query(self, c: msg.GainQuery) -> bytes:
        return msg.encode_gain_reply(c.key, self.fw.get_gain(c.key))

    def _lim_query(self, c: msg.LimQuery) -> bytes:
        lo, hi = self.fw.get_limits(c.axis)
        return msg.encode_lim_reply(c.axis, lo, hi)

    def _trate(self, c: msg.TRate) -> bytes:
        self.fw.set_telemetry_rate(c.hz)
        return msg.encode_ack(c.TYPE)

    def _cal(self, c: msg.Cal) -> None:
        self.fw.calibrate(lambda: self.outbox.append(msg.encode_ack(c.TYPE)))
        return None

    def _save(self, c: msg.Save) -> bytes:
        self.fw.save_gains()
        return msg.encode_ack(c.TYPE)

    def _load(self, c: msg.Load) -> bytes:
        self.fw.load_gains()
        return msg.encode_ack(c.TYPE)

    def _defaults(self, c: msg.Defaults) -> bytes:
        self.fw.default_gains()
        return msg.encode_ack(c.TYPE)

    def _stop(self, c: msg.Stop) -> bytes:
        self.fw.stop()
        return msg.encode_ack(c.TYPE)

    def _sim_base(self, c: msg.SimBase) -> bytes:
        self.fw.sim_base(c.axis, c.amplitude_rad, c.freq_hz)
        return msg.encode_ack(c.TYPE)

    def _sim_truth(self, c: msg.SimTruth) -> bytes:
        self.fw.sim.truth_enabled = c.enabled  # checked above: a simulator is there
        return msg.encode_ack(c.TYPE)

    # -- telemetry --------------------------------------------------------------------------
    def telemetry_pair(self) -> tuple[bytes, bytes] | None:
        """``$T`` and ``$R`` of this tick when the ``$TRATE`` schedule sends them, else None."""
        fw = self.fw
        hz = fw.trate_hz
        if hz == 0 or fw.tick_count % (TICK_HZ // hz):
            return None
        e0, e1, e2 = fw.enc
        if fw.fixed_point:
            th = (e0.theta_rad, e1.theta_rad, e2.theta_rad)
            om = (e0.omega_rad_s, e1.omega_rad_s, e2.omega_rad_s)
        else:  # the float channels hold rad and rad/s: no property calls on the hot path
            th = (e0.theta, e1.theta, e2.theta)
            om = (e0.omega, e1.omega, e2.omega)
        imu = fw.imu
        return msg.encode_telemetry_pair(fw.tick_count, th, om, imu.rate_rad_s, imu.alpha_rad, fw.motor_permille,
                                         fw.theta_ref_rad, fw.omega_ref_rad_s)

    def encode_s(self) -> bytes:
        """``$S``: mode, motors, battery and the 32-bit receive/transmit drop counters."""
        fw = self.fw
        return msg.encode_status(fw.tick_count, fw.mode, fw.motors_on, fw.vbat_mv / 1000.0, fw.rx_bad & U32,
                                 fw.tx_drop & U32)


__all__ = ["FirmwareUart"]
