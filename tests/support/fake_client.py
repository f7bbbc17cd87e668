"""A fake GimbalClient for GUI and session tests: no plant, no protocol, real threads.

A reader thread emits synthetic (seeded) telemetry and reference samples on its own
thread, like a real client.  Gains live in a :class:`FakeDevice` that keeps what a
uart-v1 device would: the value as its ``$GAIN`` reply carries it, out-of-range values
refused with NAK RANGE (or clamped, for a device that clamps), so a test can tell "the
device's value" from "the value that was sent".
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from protocol.client import GimbalClient
from protocol.errors import CommandRejected, LinkLost, ReplyTimeout
from protocol.types import (
    DeviceInfo,
    Gain,
    GainKey,
    ReferenceSample,
    StatusSample,
    TelemetrySample,
    all_gain_keys,
)

FACTORY = {key: Gain(10.0 if key.loop == "POS" else 1.0, 0.0 if key.loop == "POS" else 0.05, 0.0)
           for key in all_gain_keys()}

#: uart-v1.md "Rules": 0 <= K <= 1000, 0 <= Ti <= 100 s, 0 <= Td <= 10 s (from the spec, not
#: imported from protocol.types, so a wrong range there is caught)
SPEC_RANGES = {"K": (0.0, 1000.0), "Ti": (0.0, 100.0), "Td": (0.0, 10.0)}


def reply_value(x: float) -> float:
    """What a device reads back for ``x``: uart-v1 clarification 2, decimal text without
    exponent with at least 6 significant digits (6 decimals for |x| >= 1)."""
    if x == 0.0:
        return 0.0
    decimals = max(6, 5 - math.floor(math.log10(abs(x))))
    return float(f"{x:.{decimals}f}")


class FakeDevice:
    """The gain memory of a uart-v1 device: RAM, flash and the factory set.

    ``set_gain`` stores each term as the ``$GAIN`` reply would carry it
    (:func:`reply_value`), so 33.1234567 reads back as 33.123457.  Out-of-range terms are
    refused with NAK RANGE and change nothing (the spec's rule); ``clamp=True`` makes a
    device that clamps them into range instead and ACKs, as some firmwares do.
    """

    def __init__(self, clamp: bool = False) -> None:
        self.clamp = clamp
        self.gains = dict(FACTORY)
        self.flash = dict(FACTORY)

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        terms = []
        for term, value in (("K", gain.K), ("Ti", gain.Ti_s), ("Td", gain.Td_s)):
            lo, hi = SPEC_RANGES[term]
            if not (lo <= value <= hi):
                if not self.clamp:
                    raise CommandRejected("GAIN", "RANGE", f"{term}={value} outside {lo}..{hi}")
                value = min(hi, max(lo, value))
            terms.append(reply_value(value))
        self.gains[key] = Gain(*terms)

    def get_gain(self, key: GainKey) -> Gain:
        return self.gains[key]

    def save(self) -> None:
        self.flash = dict(self.gains)

    def load(self) -> None:
        self.gains = dict(self.flash)

    def defaults(self) -> None:
        self.gains = dict(FACTORY)


class FakeClient(GimbalClient):
    """Synthetic device.

    Parameters
    ----------
    rate_hz : float
        Telemetry pairs per wall-clock second produced by the reader thread (0: none;
        drive it with :meth:`emit_ticks`).
    reply_delay_s : float
        Time every command takes (a slow device).
    seed : int
        Noise seed.
    clamp : bool
        The device clamps out-of-range gains instead of refusing them (:class:`FakeDevice`).
    """

    protocol_name = "fake"

    def __init__(self, rate_hz: float = 100.0, reply_delay_s: float = 0.0, seed: int = 0,
                 caps: dict | None = None, clamp: bool = False) -> None:
        super().__init__()
        self.device = FakeDevice(clamp=clamp)
        self.rate_hz = rate_hz
        self.reply_delay_s = reply_delay_s
        self.rng = np.random.default_rng(seed)
        self.mode = "IDLE"
        self.setpoint: tuple | None = None
        self.commands: list[tuple] = []
        self.base: dict = {}
        self.trate_hz = 50
        self.dead = False
        self.hang = False          # commands time out (a device that stopped answering)
        #: when set to an Event, every command waits for it (a device that answers when told)
        self.gate: threading.Event | None = None
        self._tick = 0
        self._caps = caps
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        if rate_hz > 0:
            self._thread = threading.Thread(target=self._run, daemon=True, name="fake-reader")
            self._thread.start()

    @property
    def gains(self) -> dict[GainKey, Gain]:
        """What the device holds in RAM (its read-back values)."""
        return self.device.gains

    @property
    def flash(self) -> dict[GainKey, Gain]:
        return self.device.flash

    # -- synthetic telemetry ---------------------------------------------------------
    def emit_ticks(self, n: int) -> None:
        """Emit ``n`` telemetry/reference pairs now, on the caller's thread."""
        for _ in range(n):
            with self._lock:
                self._tick += 1
                tick = self._tick
            t = tick * 0.01
            s = (0.3 * math.sin(2 * math.pi * 0.5 * t), 0.1 * math.sin(2 * math.pi * 0.3 * t),
                 -0.2 * math.cos(2 * math.pi * 0.7 * t))
            noise = self.rng.normal(0.0, 0.002, 3)
            theta = tuple(float(v) for v in np.add(s, noise))
            self._emit("telemetry", TelemetrySample(
                tick, theta, (0.5, -0.2, 0.1), (0.4, -0.1, 0.2), theta, (100.0, -50.0, 25.0)))
            self._emit("reference", ReferenceSample(tick, s, (0.5, -0.2, 0.1)))
            self._emit("raw", ("rx", b"$T," + b"0" * 90, time.monotonic()))
            self._emit("raw", ("rx", b"$R," + b"0" * 70, time.monotonic()))
            if tick % 100 == 0:
                self._emit("status", StatusSample(tick, self.mode, self.mode != "IDLE", 12.1, 0, 0))

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        while not self._stop.is_set() and not self.dead:
            self.emit_ticks(1)
            next_s += period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    # -- failure injection -------------------------------------------------------------
    def kill(self, reason: str = "cable pulled") -> None:
        """The link dies: the reader stops, commands raise LinkLost, listeners hear link_lost."""
        self.dead = True
        self._emit("link_lost", reason)

    # -- GimbalClient ---------------------------------------------------------------------
    def capabilities(self):
        return dict(self._caps) if self._caps is not None else super().capabilities()

    def _command(self, *record) -> None:
        if self.dead:
            raise LinkLost("fake link is gone")
        if self.reply_delay_s:
            time.sleep(self.reply_delay_s)
        if self.gate is not None and not self.gate.wait(30):
            raise ReplyTimeout(f"{record[0]}: gate never opened")
        if self.hang:
            raise ReplyTimeout(f"{record[0]}: no reply")
        self.commands.append(record)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)

    @property
    def connected(self) -> bool:
        return not self.dead and not self._stop.is_set()

    def ping(self) -> DeviceInfo:
        self._command("PING")
        return DeviceInfo(1, "fake-fw-0.1")

    def set_mode(self, mode: str) -> None:
        self._command("MODE", mode)
        self.mode = mode

    def set_setpoint(self, mode: str, values) -> None:
        self._command("SP", mode, tuple(values))
        self.mode = mode
        self.setpoint = tuple(values)

    def stop(self) -> None:
        self._command("STOP")
        self.mode = "IDLE"

    def get_gain(self, key: GainKey) -> Gain:
        self._command("GAIN?", key)
        return self.device.get_gain(key)

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        self._command("GAIN", key, gain)
        self.device.set_gain(key, gain)

    def save_gains(self) -> None:
        self._command("SAVE")
        self.device.save()

    def load_gains(self) -> None:
        self._command("LOAD")
        self.device.load()

    def default_gains(self) -> None:
        self._command("DEFAULTS")
        self.device.defaults()

    def set_telemetry_rate(self, hz: int) -> None:
        self._command("TRATE", hz)
        self.trate_hz = hz

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        self._command("SIM", axis, amplitude_rad, freq_hz)
        self.base[axis] = (amplitude_rad, freq_hz)

    @property
    def last_tick(self):
        return self._tick or None

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        self.emit_ticks(n)
        return self._tick


class FakeOpener:
    """``Session(opener=...)`` that makes a new FakeClient per connect and keeps them.

    ``fail_attempts``: 1-based attempt numbers that raise OSError (a busy port).
    """

    def __init__(self, fail_attempts=(), **client_kwargs) -> None:
        self.clients: list[FakeClient] = []
        self.attempts = 0
        self.fail_attempts = set(fail_attempts)
        self.client_kwargs = {"rate_hz": 0, **client_kwargs}

    def __call__(self) -> FakeClient:
        self.attempts += 1
        if self.attempts in self.fail_attempts:
            raise OSError("port busy")
        self.clients.append(FakeClient(**self.client_kwargs))
        return self.clients[-1]


class ControlFakeClient(FakeClient):
    """A FakeClient that, like a MAVLink client, has gimbal ids and a gimbal-manager control holder."""

    protocol_name = "fake-mavlink"

    def __init__(self, *args, ids=(1, 154), control="primary: 245/190 (this Kardan)", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.ids = ids
        self._control_text = control
        self.in_control = True

    def ping(self) -> DeviceInfo:
        self._command("PING")
        return DeviceInfo(2, "fake-mavlink-gimbal", *self.ids)

    def control_text(self) -> str:
        return self._control_text

    def take_control(self) -> None:
        self._command("CONFIGURE")
        self._control_text, self.in_control = "primary: 245/190 (this Kardan)", True
        self._emit("control", self._control_text)

    def hand_over(self, text: str, in_control: bool) -> None:
        """Control changes hands: emitted on a thread of its own, as a reader thread would."""
        def run():
            self._control_text, self.in_control = text, in_control
            self._emit("control", text)
        t = threading.Thread(target=run, name="fake-control")
        t.start()
        t.join()
