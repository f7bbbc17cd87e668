"""``direct``: the simulated gimbal in lock-step, in process, without UART text on the telemetry path.

The batch link of ``kardan robust``: one :class:`DirectClient` owns one
:class:`DirectGimbal` (a ``plant.device.SimulatedGimbal`` whose tick has no byte port).
Per tick it does what ``SimulatedGimbal.advance_ticks`` does (physics, the command
answered after the physics, the firmware's tick, telemetry by the ``$TRATE`` schedule,
``$S`` once a second, ``$TRUTH`` while ``truth_enabled``) but hands the telemetry over as
typed samples.  The samples carry
exactly the values the UART would: angles and rates are rounded to the wire's LSBs the
way ``protocol.uart.telemetry`` encodes them and scaled back the way it decodes them, so
a test gives the same metrics on ``direct`` as on ``sim`` (``tests/app/core/test_robust.py``
checks this).

Commands are rare (a few per test), so they keep the firmware's one command grammar: the
typed command is encoded, framed and handed to the firmware's typed handlers
(``plant.fw_uart.FirmwareUart.handle``) in the tick after it is sent, as on ``sim``; the
reply is decoded with ``protocol.uart.messages.decode_reply``.  NAKs raise
``CommandRejected`` as on every client.

The batch path (``kardan robust``, ``TestEngine`` on this link) does not build a sample
object per tick either: ``DirectClient.series_collector()`` gives a
:class:`DirectCollector`, which ``TestEngine`` attaches instead of its listener; while one
is attached the device writes each telemetry tick's raw values as a row of a float64
table (``app.core.links.rowlog.RowLog``), and the collector rounds a span of them to the
wire's LSBs in one vectorised pass when a test asks for its
:class:`~app.core.experiments.Series` (the same floats as the per-sample path, checked by
``tests/app/core/test_robust.py``).  Typed samples are still built and handed to
listeners while any other listener is attached.

The float firmware runs its compiled tick (``plant.fastfw.FastFirmware``: sensor read,
firmware, duty write and the log rows in one numba call a tick, bit for bit the Python
tick); IQ24, and float with ``KARDAN_FASTFW=0``, run the reference ``plant.firmware``.

No thread, no wall clock: everything runs in the caller's thread.  Nothing is recorded
(traits: not recordable, no UART budget).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from app.core.links.rowlog import RowLog
from plant import fastmodel as fm
from plant.device import SimulatedGimbal
from plant.fastfw import FastFirmware, make_firmware, sense_tick
from plant.fastfw_kernel import I_TICK
from protocol.client import GimbalClient
from protocol.errors import CommandRejected, LinkLost, ReplyTimeout, Unsupported
from protocol.types import (
    MODES,
    SETPOINT_MODES,
    TICK_HZ,
    DeviceInfo,
    Gain,
    GainKey,
    ReferenceSample,
    StatusSample,
    TelemetrySample,
    TruthSample,
    sim_base_in_range,
)
from protocol.uart import messages as msg
from protocol.uart.codec import ANGLE_LSB_RAD, DUTY_SAT_PERMILLE, RATE_LSB_RAD_S, RATE_SAT_LSB, VOLTAGE_LSB_V
from protocol.uart.framing import FrameDecoder

#: most ticks a command may take to be answered ($CAL: about 100)
MAX_REPLY_TICKS = 1000

_PI = math.pi
_TAU = 2.0 * math.pi
_PER_ANGLE = 1.0 / ANGLE_LSB_RAD
_PER_RATE = 1.0 / RATE_LSB_RAD_S


def _duties(values) -> tuple[float, ...]:
    s = DUTY_SAT_PERMILLE
    return tuple([float(v if -s <= (v := round(x)) <= s else (s if v > 0 else -s)) for x in values])


# -- the raw log of the batch path: one tuple per telemetry tick --------------------------------
#: columns of a telemetry row: tick, then the angles (joint, attitude, joint reference), the
#: rates (joint, gyro, joint rate reference), the three motor duties
_ROW_ANGLES = slice(1, 10)
_ROW_RATES = slice(10, 19)
_ROW_DUTIES = slice(19, 22)
#: a truth row: tick, angles (joint, camera, base), joint rates
_TRUTH_ANGLES = slice(1, 10)
_TRUTH_RATES = slice(10, 13)


def _wire_angles(x: np.ndarray) -> np.ndarray:
    """Angles as the wire carries them: wrapped to [-pi, pi), rounded to the LSB (vectorised
    form of the per-sample rounding below: the same IEEE operations, +0.0 for a zero count)."""
    return (np.rint((np.remainder(x + _PI, _TAU) - _PI) * _PER_ANGLE) + 0.0) * ANGLE_LSB_RAD


def _wire_rates(x: np.ndarray) -> np.ndarray:
    """Rates as the wire carries them: rounded to the LSB, saturated."""
    return (np.clip(np.rint(x * _PER_RATE), -RATE_SAT_LSB, RATE_SAT_LSB) + 0.0) * RATE_LSB_RAD_S


def _wire_duties(x: np.ndarray) -> np.ndarray:
    """Motor duties as the wire carries them: whole permille, saturated."""
    return np.clip(np.rint(x), -DUTY_SAT_PERMILLE, DUTY_SAT_PERMILLE) + 0.0


class DirectCollector:
    """The ``TestEngine`` collector of the direct link (``DirectClient.series_collector()``).

    Attached with ``client.add_listener(collector)`` (as ``TestEngine`` does with its own
    collector): from then on the device logs every telemetry tick's raw values, and
    :meth:`series` turns the logged span into a ``Series`` equal to the one the per-sample
    collector builds from the typed samples of the same ticks.
    """

    def __init__(self, device: DirectGimbal) -> None:
        self.device = device
        self._start = 0
        self._truth_start = 0
        self.attached = False

    def __call__(self, event: str, payload) -> None:  # a listener by shape; fed through the device's log
        return None

    def _attach(self) -> None:
        if not self.attached:
            d = self.device
            self._start, self._truth_start = len(d.tlog), len(d.rlog)
            self.attached = True
            d.collectors += 1

    def _detach(self) -> None:
        if self.attached:
            self.attached = False
            self.device.collectors -= 1

    def series(self, tick_from: int | None = None):
        """Telemetry logged since attaching, from ``tick_from`` on (see ``_Collector.series``)."""
        from app.core.experiments import Series

        d = self.device
        rows, truth_rows = d.tlog, d.rlog
        lo, tlo = self._start, self._truth_start
        if tick_from is not None:
            lo = rows.search(tick_from, lo)
            tlo = truth_rows.search(tick_from, tlo)
        raw = rows.array(lo)
        ticks = raw[:, 0].astype(np.int64)
        a = _wire_angles(raw[:, _ROW_ANGLES])
        r = _wire_rates(raw[:, _ROW_RATES])
        duty = _wire_duties(raw[:, _ROW_DUTIES])
        truth = None
        if tlo < len(truth_rows):
            traw = truth_rows.array(tlo)
            tt = np.column_stack([_wire_angles(traw[:, _TRUTH_ANGLES]), _wire_rates(traw[:, _TRUTH_RATES])])
            # the sample order: joint angles, joint rates, camera, base; NaN on ticks without truth
            tt = tt[:, [0, 1, 2, 9, 10, 11, 3, 4, 5, 6, 7, 8]]
            truth = np.full((ticks.size, 12), math.nan)
            pos = np.searchsorted(ticks, traw[:, 0].astype(np.int64))
            ok = (pos < ticks.size) & (ticks[np.minimum(pos, ticks.size - 1)] == traw[:, 0])
            truth[pos[ok]] = tt[ok]
        return Series(ticks, a[:, 0:3], r[:, 0:3], r[:, 3:6], a[:, 3:6], a[:, 6:9], r[:, 6:9], duty, truth)

    def latest(self) -> TelemetrySample | None:
        """The newest telemetry sample logged since attaching."""
        rows = self.device.tlog
        if len(rows) <= self._start:
            return None
        raw = rows.array(len(rows) - 1)[0]
        a = _wire_angles(raw[_ROW_ANGLES]).tolist()
        r = _wire_rates(raw[_ROW_RATES]).tolist()
        duty = _wire_duties(raw[_ROW_DUTIES]).tolist()
        return TelemetrySample(rows.last_tick(), tuple(a[0:3]), tuple(r[0:3]), tuple(r[3:6]), tuple(a[3:6]),
                               tuple(duty))


def _status(fw, tick: int) -> StatusSample:
    """The once-a-second status sample of the firmware ``fw`` (the fields ``$S`` carries)."""
    return StatusSample(tick, fw.mode, fw.motors_on, round(fw.vbat_mv / 1000.0 / VOLTAGE_LSB_V) * VOLTAGE_LSB_V,
                        fw.rx_bad & 0xFFFFFFFF, fw.tx_drop & 0xFFFFFFFF)


class DirectGimbal(SimulatedGimbal):
    """A ``SimulatedGimbal`` whose tick hands typed telemetry to ``sink`` instead of UART bytes.

    ``sink(event, sample)`` gets ``("telemetry", TelemetrySample)``, ``("reference",
    ReferenceSample)``, ``("truth", TruthSample)`` (while ``truth_enabled``, as on ``sim``) and
    ``("status", StatusSample)``; the first three only while ``emit_samples`` is set (some
    listener wants them).  While ``collectors`` > 0 each telemetry tick is also appended raw
    to ``telemetry_log`` (and ``truth_log``) for :class:`DirectCollector`.
    ``submit(frame)`` queues one command frame for the next tick; its reply frames are
    collected in ``replies``.
    """

    def __init__(self, params=None, *, sink=None, **kw) -> None:
        super().__init__(params, **kw)
        self.sink = sink or (lambda event, sample: None)
        self.replies: list[bytes] = []
        self.emit_samples = True
        self.collectors = 0
        #: the raw log of :class:`DirectCollector`: a telemetry row per telemetry tick (tick,
        #: 18 floats, 3 duties) and a truth row (tick, joint angles, camera, base, joint rates)
        self.tlog = RowLog(22, (0, 19, 20, 21))
        self.rlog = RowLog(13)

    @property
    def telemetry_log(self) -> list[tuple]:
        """The telemetry rows as tuples (tick, 18 floats, 3 duties)."""
        return self.tlog.rows()

    @property
    def truth_log(self) -> list[tuple]:
        """The truth rows as tuples (tick, joint angles, camera, base attitude, joint rates)."""
        return self.rlog.rows()

    def submit(self, frame) -> None:
        (self._stops if frame.type == "STOP" else self._inbox).append(frame)

    def _queue(self, frame: bytes) -> None:  # the replies of _answer_commands / _answer_stops
        self.replies.append(frame)

    _make_firmware = staticmethod(make_firmware)

    def advance_ticks(self, n: int = 1) -> int:
        if isinstance(self.firmware, FastFirmware):
            return self._advance_compiled(n)
        fw, uart, sim, sink = self.firmware, self.uart, self.sim, self.sink
        steps = self.steps_per_tick
        emit, log = self.emit_samples, self.collectors > 0
        enc, imu = fw.enc, fw.imu
        e0, e1, e2 = enc
        stops, inbox, outbox = self._stops, self._inbox, uart.outbox
        telemetry_log, truth_log = self.tlog, self.rlog
        step_and_read, tick_fw, set_duty = sim.step_and_read, fw.tick, sim.set_duty_permille
        alpha, rate = imu.alpha_rad, imu.rate_rad_s  # updated in place by the estimator
        for _ in range(n):
            if stops or inbox:
                sim.step(steps)
                while self._stops:
                    reply = uart.handle(self._stops.popleft())
                    if reply is not None:
                        self.replies.append(reply)
                if self._inbox:
                    self._answer_commands()
                reading = sim.read_sensors()
            else:  # no command this tick: physics and the sensor read in one call
                reading = step_and_read(steps)
            set_duty(tick_fw(reading))
            self.ticks += 1
            if outbox:
                self.replies.extend(outbox)
                outbox.clear()
            tick = fw.tick_count
            hz = fw.trate_hz
            if hz and not tick % (TICK_HZ // hz):
                if log:
                    if fw.fixed_point:
                        telemetry_log.append((
                            tick, e0.theta_rad, e1.theta_rad, e2.theta_rad, *alpha, *fw.theta_ref_rad,
                            e0.omega_rad_s, e1.omega_rad_s, e2.omega_rad_s, *rate, *fw.omega_ref_rad_s,
                            *fw.motor_permille))
                    else:
                        telemetry_log.append((
                            tick, e0.theta, e1.theta, e2.theta, *alpha, *fw.theta_ref_rad,
                            e0.omega, e1.omega, e2.omega, *rate, *fw.omega_ref_rad_s, *fw.motor_permille))
                    if self.truth_enabled:
                        camera, base = sim.true_attitudes_rad()
                        theta, omega = sim.joint_state_lists()
                        truth_log.append((tick, *theta, *camera, *base, *omega))
                if emit:
                    self._telemetry(tick)
            if tick % TICK_HZ == 0:
                sink("status", _status(fw, tick))
        return fw.tick_count

    def _advance_compiled(self, n: int) -> int:
        """``advance_ticks`` with the compiled float firmware (``plant.fastfw``), bit for bit
        the loop above.  While the ticks run the firmware's state is in its arrays; it is
        copied to its objects (``pull``) before anything else may look at it or change it (a
        command, a ``$CAL`` callback, a listener) and when the call returns, and back
        (``push``) before the next compiled tick.  The status sample with ``emit_samples`` off
        goes to the sink without a copy (its fields are not the tick's; ``DirectClient``'s sink
        then has no listener to look further)."""
        fw, uart, sim, sink = self.firmware, self.uart, self.sim, self.sink
        steps = self.steps_per_tick
        emit, log = self.emit_samples, self.collectors > 0
        F, I = fw.F, fw.I
        pull, push = fw.pull, fw.push
        stops, inbox, outbox = self._stops, self._inbox, uart.outbox
        tlog, rlog = self.tlog, self.rlog
        noise_row, simulate = sim.noise_row, fm.simulate
        ahead = False  # the arrays hold ticks the objects do not (pull before a look)
        stale = True   # the objects may hold changes the arrays do not (push before a tick)
        try:
            for _ in range(n):
                simulate(sim._P, sim._S, steps, sim.dt_s, sim.friction)
                if stops or inbox:
                    if ahead:
                        pull()
                        ahead = False
                    while stops:
                        reply = uart.handle(stops.popleft())
                        if reply is not None:
                            self.replies.append(reply)
                    if inbox:
                        self._answer_commands()
                    stale = True
                if stale:
                    push()
                    stale = False
                hz = fw.trate_hz
                due = hz and not ((I.item(I_TICK) + 1) & 0xFFFFFFFF) % (TICK_HZ // hz)
                ti = tlog.slot() if due and log else -1  # the kernel writes the tick's rows
                ri = rlog.slot() if due and log and self.truth_enabled else -1
                ahead = True
                if sense_tick(sim._P, sim._S, sim._SP, sim.dt_s, noise_row(), F, I, sim._pwm_max, tlog.buf, ti,
                              rlog.buf, ri):
                    pull()
                    ahead = False
                    fw.run_cal_callbacks()
                    stale = True
                self.ticks += 1
                if outbox:
                    self.replies.extend(outbox)
                    outbox.clear()
                tick = I.item(I_TICK)
                if due:
                    if ti >= 0:
                        tlog.commit()
                    if ri >= 0:
                        rlog.commit()
                    if emit:
                        if ahead:
                            pull()
                            ahead = False
                        self._telemetry(tick)
                        stale = True
                if tick % TICK_HZ == 0:
                    if emit:
                        if ahead:
                            pull()
                            ahead = False
                        stale = True
                    sink("status", _status(fw, tick))
        finally:
            if ahead:
                pull()
        return fw.tick_count

    def _telemetry(self, tick: int) -> None:
        fw = self.firmware
        e0, e1, e2 = fw.enc
        if fw.fixed_point:
            th = (e0.theta_rad, e1.theta_rad, e2.theta_rad)
            om = (e0.omega_rad_s, e1.omega_rad_s, e2.omega_rad_s)
        else:
            th = (e0.theta, e1.theta, e2.theta)
            om = (e0.omega, e1.omega, e2.omega)
        imu = fw.imu
        # one pass over the 24 values, as protocol.uart.telemetry.encode_telemetry_pair does
        pi, tau, k, lsb = _PI, _TAU, _PER_ANGLE, ANGLE_LSB_RAD
        a = [round(((x + pi) % tau - pi) * k) * lsb for x in (*th, *imu.alpha_rad, *fw.theta_ref_rad)]
        kr, sat, rl = _PER_RATE, RATE_SAT_LSB, RATE_LSB_RAD_S
        r = [(v if -sat <= (v := round(x * kr)) <= sat else (sat if v > 0 else -sat)) * rl
             for x in (*om, *imu.rate_rad_s, *fw.omega_ref_rad_s)]
        sink = self.sink
        sink("telemetry", TelemetrySample(tick, (a[0], a[1], a[2]), (r[0], r[1], r[2]), (r[3], r[4], r[5]),
                                          (a[3], a[4], a[5]), _duties(fw.motor_permille)))
        sink("reference", ReferenceSample(tick, (a[6], a[7], a[8]), (r[6], r[7], r[8])))
        if self.truth_enabled:  # the simulator's $TRUTH of the same tick, as the sim link sends it
            sim = self.sim
            camera, base = sim.true_attitudes_rad()
            theta, omega = sim.joint_state_lists()
            t = [round(((x + pi) % tau - pi) * k) * lsb for x in (*theta, *camera, *base)]
            w = [(v if -sat <= (v := round(x * kr)) <= sat else (sat if v > 0 else -sat)) * rl for x in omega]
            sink("truth", TruthSample(tick, (t[0], t[1], t[2]), (w[0], w[1], w[2]), (t[3], t[4], t[5]),
                                      (t[6], t[7], t[8])))


class DirectClient(GimbalClient):
    """A lock-step ``GimbalClient`` on a :class:`DirectGimbal` in the caller's thread."""

    protocol_name = "direct"

    def __init__(self, params=None, *, seed: int = 0, noise_scale: float = 1.0, fixed_point: bool = False) -> None:
        super().__init__()
        self.device = DirectGimbal(params, sink=self._emit_sample, seed=seed, noise_scale=noise_scale,
                                   fixed_point=fixed_point)
        self.name = "direct"
        self._last_tick: int | None = None
        self._open = True
        self._decoder = FrameDecoder()
        self.last_status: StatusSample | None = None
        self.device.emit_samples = False  # no listener yet

    def series_collector(self) -> DirectCollector:
        """A collector for ``TestEngine`` that reads the device's raw log (no sample objects)."""
        return DirectCollector(self.device)

    def add_listener(self, listener) -> None:
        if isinstance(listener, DirectCollector) and listener.device is self.device:
            listener._attach()
            return
        super().add_listener(listener)
        self.device.emit_samples = True

    def remove_listener(self, listener) -> None:
        if isinstance(listener, DirectCollector) and listener.device is self.device:
            listener._detach()
            return
        super().remove_listener(listener)
        self.device.emit_samples = bool(self._listeners)

    def _emit_sample(self, event: str, sample) -> None:
        self._last_tick = sample.tick
        if event == "status":
            self.last_status = sample
        for listener in self._listeners:  # listeners change only between waits (same thread)
            listener(event, sample)

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def lockstep(self) -> bool:
        return True

    @property
    def connected(self) -> bool:
        return self._open

    def close(self) -> None:
        self._open = False

    @property
    def last_tick(self) -> int | None:
        return self._last_tick

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        if n < 0:
            raise ValueError("n must be >= 0")
        self._check_open()
        self._last_tick = self.device.advance_ticks(n)
        return self._last_tick

    def _check_open(self) -> None:
        if not self._open:
            raise LinkLost("direct link closed")

    # -- commands: the firmware's one grammar, answered in the next tick ------------------------
    def _request(self, command: msg.Command, want: type):
        self._check_open()
        device = self.device
        (frame,) = self._decoder.feed(command.encode())
        device.submit(frame)
        for _ in range(MAX_REPLY_TICKS):
            self._last_tick = device.advance_ticks(1)
            if device.replies:
                break
        else:
            raise ReplyTimeout(f"no reply to ${command.TYPE} within {MAX_REPLY_TICKS} ticks")
        replies, device.replies = device.replies, []
        reply = msg.decode_reply(self._decoder.feed(replies[0])[0])
        if isinstance(reply, msg.Nak):
            raise (Unsupported(reply.command) if reply.code == "UNSUPPORTED"
                   else CommandRejected(reply.command, reply.code))
        if not isinstance(reply, want):
            raise ReplyTimeout(f"${command.TYPE}: unexpected reply {type(reply).__name__}")
        return reply

    def ping(self) -> DeviceInfo:
        pong = self._request(msg.Ping(), msg.Pong)
        return DeviceInfo(pong.protocol_version, pong.firmware_id)

    def set_mode(self, mode: str) -> None:
        mode = mode.upper()
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}: one of {', '.join(MODES)}")
        self._request(msg.Mode(mode), msg.Ack)

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        mode = mode.upper()
        if mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint mode {mode!r}: one of {', '.join(SETPOINT_MODES)}")
        vals = tuple(float(v) for v in values)
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"a setpoint needs 3 finite values (yaw, roll, pitch), got {values!r}")
        self._request(msg.Setpoint(mode, vals), msg.Ack)

    def stop(self) -> None:
        self._request(msg.Stop(), msg.Ack)

    def get_gain(self, key: GainKey) -> Gain:
        return self._request(msg.GainQuery(key), msg.GainReply).gain

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        try:
            gain.check()
        except ValueError as exc:
            raise ValueError(f"gain {key}: {exc}; not sent") from None
        self._request(msg.GainSet(key, gain), msg.Ack)
        self._emit("gain", (key, gain))

    def save_gains(self) -> None:
        self._request(msg.Save(), msg.Ack)

    def load_gains(self) -> None:
        self._request(msg.Load(), msg.Ack)

    def default_gains(self) -> None:
        self._request(msg.Defaults(), msg.Ack)

    def set_telemetry_rate(self, hz: int) -> None:
        if int(hz) != hz or not 0 <= hz <= 100:
            raise ValueError(f"telemetry rate {hz!r}: an integer 0..100 Hz")
        self._request(msg.TRate(int(hz)), msg.Ack)

    def calibrate(self) -> None:
        self._request(msg.Cal(), msg.Ack)

    def get_limits(self, axis: str) -> tuple[float, float]:
        reply = self._request(msg.LimQuery(axis.upper()), msg.LimReply)
        return (reply.min_rad, reply.max_rad)

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        if not sim_base_in_range(amplitude_rad, freq_hz):
            raise ValueError("base motion: amplitude 0..1 rad and frequency 0 < hz <= 10")
        self._request(msg.SimBase(axis.upper(), float(amplitude_rad), float(freq_hz)), msg.Ack)


def open_link(link, *, seed: int = 0, params_path=None, params=None, noise_scale: float = 1.0,
              fixed_point: bool = False, **_ignored) -> DirectClient:
    """A :class:`DirectClient` on a fresh simulated gimbal: ``params`` (a ``GimbalParams``) or
    the parameter file ``params_path`` (the default preset if both are None)."""
    if params is None:
        from plant.params import load_params

        params = load_params(params_path)
    return DirectClient(params, seed=seed, noise_scale=noise_scale, fixed_point=fixed_point)


def recording_meta(link, **_ignored) -> dict:
    return {}


def check_target(target: str) -> None:
    """``direct`` takes no target."""
