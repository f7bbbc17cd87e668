"""The one client interface the app's core talks to, whatever protocol is underneath.

Threading: a client owns a reader thread.  Listeners are plain callables called **on that
thread** (never on the caller's); they must be quick and must not call back into the
client synchronously.  GUI code re-emits them as queued Qt signals (``app/qt/bridge.py``).

Events delivered to listeners, as ``(event_name, payload)``:

=================  ==================================================================
``telemetry``      :class:`protocol.types.TelemetrySample`
``reference``      :class:`protocol.types.ReferenceSample`
``status``         :class:`protocol.types.StatusSample`
``truth``          :class:`protocol.types.TruthSample` (simulator only: the true state of a
                   telemetry tick; a real device never sends it)
``raw``            ``(direction, data: bytes, t_mono_s: float)``; direction ``"rx"``/``"tx"``,
                   one whole frame each (for the recorder)
``bad_frame``      ``reason: str`` (a dropped frame on receive)
``gain``           ``(GainKey, Gain)`` confirmed by the device (read back or ACKed)
``link_lost``      ``reason: str``; fired once when an up link dies unintentionally
``control``        ``str`` who has control (MAVLink gimbal manager), free text
=================  ==================================================================
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

from protocol.types import DeviceInfo, Gain, GainKey

Listener = Callable[[str, Any], None]

# Capability names a client may offer; the GUI greys out what a client lacks and shows why.
CAPABILITIES = ("JPOS", "JVEL", "ATT", "RATE", "DUTY", "GAINS", "FLASH", "CAL", "LIMITS", "TRATE", "SIM")


class GimbalClient(ABC):
    """Abstract gimbal client.  Angles in rad, rates in rad/s, vectors (yaw, roll, pitch)."""

    #: human-readable protocol name, e.g. "uart" or "mavlink"
    protocol_name: str = "?"
    #: the device's identity once known (MAVLink clients learn it while connecting)
    device_info: DeviceInfo | None = None
    #: this client holds gimbal-manager control; None where the link has no such thing
    in_control: bool | None = None
    #: the byte link under the client (a ``protocol.links.Transport``), where it has one
    transport: Any = None

    def __init__(self) -> None:
        self._listeners: list[Listener] = []
        self._listeners_lock = threading.Lock()

    # -- events -----------------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        with self._listeners_lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        with self._listeners_lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def _emit(self, event: str, payload: Any) -> None:
        with self._listeners_lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(event, payload)
            except Exception:  # a broken listener must not kill the reader thread
                import logging

                logging.getLogger(__name__).exception("listener failed on %s", event)

    # -- capabilities -------------------------------------------------------------------
    def capabilities(self) -> dict[str, str | None]:
        """Map capability name -> None when supported, or the reason it is not."""
        return {name: None for name in CAPABILITIES}

    def stats(self) -> dict[str, int]:
        """Link counters (``rx_bytes``, ``rx_bad``, ``retries``, ``timeouts`` ...); empty if none are kept."""
        return {}

    def control_text(self) -> str | None:
        """Who has gimbal-manager control, as text; None where the link has no such thing (UART)."""
        return None

    @property
    def lockstep(self) -> bool:
        """True when the device advances only when this client asks (``wait_ticks`` grants ticks)."""
        return False

    # -- lifecycle ------------------------------------------------------------------------
    @abstractmethod
    def close(self) -> None: ...

    @property
    @abstractmethod
    def connected(self) -> bool: ...

    # -- commands (all block until the reply; raise CommandRejected / ReplyTimeout) -------
    @abstractmethod
    def ping(self) -> DeviceInfo: ...

    @abstractmethod
    def set_mode(self, mode: str) -> None: ...

    @abstractmethod
    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        """SI values: JPOS rad, JVEL rad/s, ATT rad, RATE rad/s, DUTY permille."""

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def get_gain(self, key: GainKey) -> Gain: ...

    @abstractmethod
    def set_gain(self, key: GainKey, gain: Gain) -> None: ...

    def get_all_gains(self) -> dict[GainKey, Gain]:
        from protocol.types import all_gain_keys

        return {key: self.get_gain(key) for key in all_gain_keys()}

    @abstractmethod
    def save_gains(self) -> None: ...

    @abstractmethod
    def load_gains(self) -> None: ...

    @abstractmethod
    def default_gains(self) -> None: ...

    @abstractmethod
    def set_telemetry_rate(self, hz: int) -> None: ...

    def calibrate(self) -> None:
        from protocol.errors import Unsupported

        raise Unsupported("CAL", f"not available over {self.protocol_name}")

    def get_limits(self, axis: str) -> tuple[float, float]:
        from protocol.errors import Unsupported

        raise Unsupported("LIM?", f"not available over {self.protocol_name}")

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        """Simulator only: sinusoidal base motion about one base axis (``$SIM,BASE``)."""
        from protocol.errors import Unsupported

        raise Unsupported("SIM", "simulator only")

    # -- device time -----------------------------------------------------------------------
    @property
    @abstractmethod
    def last_tick(self) -> int | None:
        """Newest control-loop tick seen in telemetry (100 Hz, unwrapped), or None."""

    @abstractmethod
    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        """Block until the device has advanced ``n`` ticks past ``last_tick``; return the tick.

        On the lock-step simulator this *grants* the ticks (the simulation runs only when
        asked); on hardware it waits for telemetry.  Raises ReplyTimeout / LinkLost.
        """


class DelegatingClient(GimbalClient):
    """A :class:`GimbalClient` that forwards everything to ``inner`` (base of client wrappers).

    Listeners are the inner client's (its reader thread emits the events); attributes that
    only some clients have (``transport``, ``take_control`` ...) are looked up on ``inner``.
    """

    def __init__(self, inner: GimbalClient) -> None:
        super().__init__()
        self.inner = inner

    def __getattr__(self, name: str) -> Any:
        if name == "inner":  # not set yet (during unpickling / a failed __init__)
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def protocol_name(self) -> str:  # type: ignore[override]
        return self.inner.protocol_name

    @property
    def device_info(self) -> DeviceInfo | None:  # type: ignore[override]
        return self.inner.device_info

    @property
    def in_control(self) -> bool | None:  # type: ignore[override]
        return self.inner.in_control

    @property
    def transport(self) -> Any:  # type: ignore[override]
        return self.inner.transport

    def add_listener(self, listener: Listener) -> None:
        self.inner.add_listener(listener)

    def remove_listener(self, listener: Listener) -> None:
        self.inner.remove_listener(listener)

    def capabilities(self) -> dict[str, str | None]:
        return self.inner.capabilities()

    def stats(self) -> dict[str, int]:
        return self.inner.stats()

    def control_text(self) -> str | None:
        return self.inner.control_text()

    @property
    def lockstep(self) -> bool:
        return self.inner.lockstep

    def close(self) -> None:
        self.inner.close()

    @property
    def connected(self) -> bool:
        return self.inner.connected

    def ping(self) -> DeviceInfo:
        return self.inner.ping()

    def set_mode(self, mode: str) -> None:
        self.inner.set_mode(mode)

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        self.inner.set_setpoint(mode, values)

    def stop(self) -> None:
        self.inner.stop()

    def get_gain(self, key: GainKey) -> Gain:
        return self.inner.get_gain(key)

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        self.inner.set_gain(key, gain)

    def get_all_gains(self) -> dict[GainKey, Gain]:
        return self.inner.get_all_gains()

    def save_gains(self) -> None:
        self.inner.save_gains()

    def load_gains(self) -> None:
        self.inner.load_gains()

    def default_gains(self) -> None:
        self.inner.default_gains()

    def set_telemetry_rate(self, hz: int) -> None:
        self.inner.set_telemetry_rate(hz)

    def calibrate(self) -> None:
        self.inner.calibrate()

    def get_limits(self, axis: str) -> tuple[float, float]:
        return self.inner.get_limits(axis)

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        self.inner.sim_base(axis, amplitude_rad, freq_hz)

    @property
    def last_tick(self) -> int | None:
        return self.inner.last_tick

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        return self.inner.wait_ticks(n, timeout_s)
