"""``SimulatedGimbal``: the simulator, the firmware and a UART byte port with a real baud budget.

One control tick (10 ms of device time) is, in this order:

1. ``before`` hooks (e.g. a MAVLink server feeding its commands);
2. 10 physics steps of 1 ms (``Simulator.step``) with the duty of the previous tick;
3. a received ``$STOP`` is answered first, whatever else is queued, and its ``ACK`` goes to
   the front of the transmit buffer (behind the frame being sent); then the other received
   commands are answered in order, as many as the receive policy allows (below); replies go
   into the transmit buffer and are never dropped;
4. sensors are sampled and the firmware ticks; its duty goes to the motors;
5. telemetry due this tick is queued: ``$T``+``$R`` as one pair, then (simulator extension,
   ``truth_enabled``) ``$TRUTH`` with the true state of the same tick, ``$S`` once a second.
   A sentence that does not fit into the free space of the 512-byte transmit buffer is
   dropped whole and counted in ``tx_drop`` (the control loop never waits on the link);
6. the UART drains ``baud / 10 * 0.01`` bytes from the buffer (8N1: 921.6 B per tick at
   921600 baud, 115.2 at 115200) into what ``uart_read()`` returns;
7. ``after`` hooks (a MAVLink server sending its telemetry).

Receive policy (a host flooding valid commands must not starve telemetry): the receive
queue holds ``RX_QUEUE_FRAMES`` commands, and a command arriving when it is full is dropped
and counted in ``rx_bad``.  Per tick the device answers one command, then more only while
the transmit buffer holds less than half a tick's UART budget, at most
``MAX_COMMANDS_PER_TICK``.  ``$STOP`` has its own small queue and is never held back.

There is no wall clock here: ``advance_ticks(n)`` runs as fast as the CPU allows.
``plant.realtime.RealtimeRunner`` paces it by wall clock.  Every public method takes
``self.lock`` (re-entrant), so a UART thread, a MAVLink thread and the pacing thread can
share one device; hooks run inside the lock.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path

from plant.firmware import Firmware, NvStore
from plant.fw_uart import FirmwareUart
from protocol.types import TICK_HZ, TICK_S
from protocol.uart.framing import FrameDecoder
from protocol.uart.messages import encode_truth

#: the firmware's UART transmit ring buffer (bytes): room for two $T/$R pairs and replies
TX_BUFFER_BYTES = 512
#: received commands waiting for their tick; more are dropped (counted in ``rx_bad``)
RX_QUEUE_FRAMES = 64
#: received ``$STOP`` frames waiting (one acts; a flood of them must not grow memory)
STOP_QUEUE_FRAMES = 4
#: commands answered per tick at most (the first always; see the module docstring)
MAX_COMMANDS_PER_TICK = 16

TickHook = Callable[["SimulatedGimbal"], None]


class SimulatedGimbal:
    """A complete simulated gimbal behind a UART byte port.

    Parameters
    ----------
    params
        ``plant.params.GimbalParams`` (``load_params()`` default preset if None).
    seed
        Sensor-noise seed; the same seed and the same command bytes at the same ticks
        give the same bytes out.
    baud
        Emulated UART rate; 8N1 carries baud/10 bytes a second.
    physics_dt_s
        Physics step; must divide 10 ms.
    fixed_point
        Controller arithmetic in IQ24 (``plant.firmware.Firmware``).
    nv_path
        File backing the simulated non-volatile gain memory (None: in memory only).
    noise_scale
        Sensor noise multiplier passed to the simulator.
    simulator
        An existing simulator object (tests); built from ``params`` when None.
    tick0
        Initial 32-bit tick counter value.
    truth
        Send the simulator-only ``$TRUTH`` sentence (the true joint angles and rates, camera
        and base attitude) with each telemetry sample; ``$SIM,TRUTH,0|1`` switches it at run
        time (attribute ``truth_enabled``).  A real device never sends it.
    """

    def __init__(self, params=None, *, seed: int = 0, baud: int = 921600, physics_dt_s: float = 1e-3,
                 fixed_point: bool = False, nv_path: str | Path | None = None, noise_scale: float = 1.0,
                 simulator=None, tick0: int = 0, tx_buffer_bytes: int = TX_BUFFER_BYTES,
                 truth: bool = True) -> None:
        if simulator is None:
            from plant.params import load_params
            from plant.simulator import Simulator

            params = params if params is not None else load_params()
            simulator = Simulator(params, dt_s=physics_dt_s, seed=seed, noise_scale=noise_scale)
        self.params = params
        self.sim = simulator
        steps = TICK_S / physics_dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"physics_dt_s={physics_dt_s} does not divide the 10 ms control tick")
        self.steps_per_tick = round(steps)
        self.lock = threading.RLock()
        #: notified (under ``lock``) whenever ``uart_read`` has new bytes
        self.output_ready = threading.Condition(self.lock)
        self.firmware = self._make_firmware(params, fixed_point=fixed_point, nv_store=NvStore(nv_path), sim=self,
                                            tick0=tick0)
        #: the firmware's UART command layer and telemetry encoder
        self.uart = FirmwareUart(self.firmware)
        self.decoder = FrameDecoder(accept_bare_cr=True)  # a terminal's Enter sends a lone \r
        self._inbox: deque = deque()
        self._stops: deque = deque()
        #: commands dropped because the receive queue was full (part of ``rx_bad``)
        self.rx_overflow = 0
        # the transmit buffer: whole frames; the first may be partly sent already
        self._txq: deque[bytes] = deque()
        self._tx_bytes = 0
        self._tx_head_sent = 0
        self._out = bytearray()
        self.tx_buffer_bytes = tx_buffer_bytes
        self.baud = baud
        self._credit = 0.0
        self._base_amp: dict[str, float] = {}
        self._before: list[TickHook] = []
        self._after: list[TickHook] = []
        #: send ``$TRUTH`` with each telemetry sample (simulator extension)
        self.truth_enabled = bool(truth)
        #: control ticks run since power-up (not wrapped)
        self.ticks = 0
        self.bytes_sent = 0
        #: called after ``uart_write`` queued a command (the pacing thread's ``poke``)
        self.input_hook: Callable[[], None] | None = None
        #: more "a command waits" predicates (another command port, e.g. the MAVLink UART
        #: passthrough): while one is true the pacing thread runs every tick on time
        self.pending_input: list[Callable[[], bool]] = []

    @staticmethod
    def _make_firmware(params, **kw) -> Firmware:
        """The firmware this device runs: the reference ``Firmware`` (the batch link's device
        runs the compiled float tick, ``plant.fastfw``)."""
        return Firmware.from_params(params, **kw)

    # -- configuration --------------------------------------------------------------------
    @property
    def baud(self) -> int:
        return self._baud

    @baud.setter
    def baud(self, value: int) -> None:
        if value <= 0:
            raise ValueError("baud must be positive")
        self._baud = int(value)
        self._budget = value / 10.0 * TICK_S  # bytes per tick, 8N1

    @property
    def t_s(self) -> float:
        """Device time since power-up (ticks x 10 ms)."""
        return self.ticks * TICK_S

    def add_tick_hook(self, hook: TickHook, *, before: bool = False) -> None:
        """Call ``hook(device)`` on every tick, before the physics or after the telemetry."""
        with self.lock:
            (self._before if before else self._after).append(hook)

    def remove_tick_hook(self, hook: TickHook) -> None:
        with self.lock:
            for hooks in (self._before, self._after):
                if hook in hooks:
                    hooks.remove(hook)

    # -- the simulator back end the firmware's $SIM uses ----------------------------------------
    def set_base_motion(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        with self.lock:
            self.sim.set_base_motion(axis, amplitude_rad, freq_hz)
            self._base_amp[axis] = amplitude_rad

    def base_moving(self) -> bool:
        """True while the platform moves (after amp 0 it runs on to its next zero crossing)."""
        active = getattr(self.sim, "base_motion_active", None)
        if active is not None:
            return bool(active())
        return any(a > 0.0 for a in self._base_amp.values())

    # -- UART byte port -----------------------------------------------------------------------
    def uart_write(self, data: bytes) -> None:
        """Bytes from the host; frames are answered at the next tick (module docstring)."""
        with self.lock:
            inbox, stops = self._inbox, self._stops
            for frame in self.decoder.feed(bytes(data)):
                queue, room = (stops, STOP_QUEUE_FRAMES) if frame.type == "STOP" else (inbox, RX_QUEUE_FRAMES)
                if len(queue) < room:
                    queue.append(frame)
                else:
                    self.rx_overflow += 1
            self.firmware.rx_bad = self.decoder.dropped_total + self.rx_overflow
        if self.input_hook is not None and (inbox or stops):
            self.input_hook()

    def uart_read(self, max_bytes: int | None = None) -> bytes:
        """Bytes the UART has transmitted so far and nobody has read yet."""
        with self.lock:
            if max_bytes is None or max_bytes >= len(self._out):
                data = bytes(self._out)
                self._out.clear()
            else:
                data = bytes(self._out[:max_bytes])
                del self._out[:max_bytes]
            return data

    @property
    def output_pending(self) -> int:
        """Bytes waiting in ``uart_read``."""
        return len(self._out)

    def awaiting_reply(self) -> bool:
        """True while a received command is unanswered (queued, or a ``$CAL`` running)."""
        with self.lock:
            return (bool(self._inbox) or bool(self._stops) or self.firmware.calibrating
                    or any(pending() for pending in self.pending_input))

    # -- time ---------------------------------------------------------------------------------
    def advance_ticks(self, n: int = 1) -> int:
        """Run ``n`` control ticks; returns the firmware's (32-bit) tick counter."""
        fw = self.firmware
        uart = self.uart
        sim = self.sim
        steps = self.steps_per_tick
        txq = self._txq
        for _ in range(n):
            with self.lock:
                if self._before:
                    for hook in self._before:
                        hook(self)
                sim.step(steps)
                if self._stops:
                    self._answer_stops()
                if self._inbox:
                    self._answer_commands()
                duty = fw.tick(sim.read_sensors())
                sim.set_duty_permille(duty)
                self.ticks += 1
                if uart.outbox:
                    for reply in uart.outbox:
                        self._queue(reply)
                    uart.outbox.clear()
                room = self.tx_buffer_bytes - self._tx_bytes + self._tx_head_sent
                pair = uart.telemetry_pair()
                if pair is not None:
                    t, r = pair
                    if len(t) + len(r) <= room:
                        txq.append(t)
                        txq.append(r)
                        self._tx_bytes += len(t) + len(r)
                        room -= len(t) + len(r)
                        if self.truth_enabled:
                            room -= self._queue_truth(room)
                    else:
                        fw.tx_drop += 2
                if fw.tick_count % TICK_HZ == 0:
                    status = uart.encode_s()
                    if len(status) <= room:
                        self._queue(status)
                    else:
                        fw.tx_drop += 1
                if self._tx_bytes:
                    self._drain()
                if self._after:
                    for hook in self._after:
                        hook(self)
        return fw.tick_count

    def _queue_truth(self, room: int) -> int:
        """Queue ``$TRUTH`` of this tick if it fits in ``room``; return the bytes queued."""
        sim = self.sim
        camera, base = sim.true_attitudes_rad()
        theta, omega = sim.joint_state_lists()
        frame = encode_truth(self.firmware.tick_count, theta, omega, camera, base)
        if len(frame) > room:
            self.firmware.tx_drop += 1
            return 0
        self._queue(frame)
        return len(frame)

    def _queue(self, frame: bytes) -> None:
        self._txq.append(frame)
        self._tx_bytes += len(frame)

    def _answer_stops(self) -> None:
        """``$STOP`` first: it acts now, and its ACK jumps every frame not yet started."""
        while self._stops:
            reply = self.uart.handle(self._stops.popleft())
            if reply is not None:
                self._txq.insert(1 if self._tx_head_sent else 0, reply)
                self._tx_bytes += len(reply)

    def _answer_commands(self) -> None:
        """The receive policy: one command, then more while the transmit buffer has room."""
        inbox, handle, queue = self._inbox, self.uart.handle, self._queue
        half_budget = self._budget / 2.0
        for handled in range(MAX_COMMANDS_PER_TICK):
            if not inbox or (handled and self._tx_bytes >= half_budget):
                break
            reply = handle(inbox.popleft())
            if reply is not None:
                queue(reply)

    def _drain(self) -> None:
        """The UART sends up to this tick's byte budget from the transmit buffer."""
        txq, out = self._txq, self._out
        credit = self._credit + self._budget
        pending = self._tx_bytes - self._tx_head_sent
        if credit >= pending:  # the usual case at 921600 baud: all of it goes out
            k = pending
            if self._tx_head_sent:
                out += txq.popleft()[self._tx_head_sent:]
            out += b"".join(txq)
            txq.clear()
            self._tx_bytes = self._tx_head_sent = 0
            self._credit = 0.0  # an idle UART cannot bank time
        else:
            k = left = int(credit)
            while left:
                head = txq[0]
                rest = len(head) - self._tx_head_sent
                if rest <= left:
                    out += head[self._tx_head_sent:]
                    txq.popleft()
                    self._tx_bytes -= len(head)
                    self._tx_head_sent = 0
                    left -= rest
                else:
                    out += head[self._tx_head_sent:self._tx_head_sent + left]
                    self._tx_head_sent += left
                    left = 0
            self._credit = credit - k
        if k:
            self.bytes_sent += k
            self.output_ready.notify_all()
