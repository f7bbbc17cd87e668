"""``sim``: the in-process simulated gimbal (``plant.device.SimulatedGimbal``) behind a UartClient.

Pacing (docs/architecture.md "Device time and the lock-step simulator"):

* lock-step (opened without ``speed``): :class:`LockstepSimTransport`, a
  ``protocol.links.LockstepTransport``.  The device advances only when asked: ``write``
  advances it tick by tick until every command written has been answered (``$CAL``: about
  100 ticks); ``advance_ticks(n)`` grants n ticks in the caller's thread.  Same seed, same
  calls -> same bytes.
* real time (``speed`` a number): :class:`RealtimeSimTransport`; a
  ``plant.realtime.RealtimeRunner`` thread advances the device by wall clock x speed (at
  rest in 20 ms batches; a command written wakes it, so replies are not held back).

The device is ``transport.device``; :class:`app.core.sim_control.SimControl` is the one way
the application changes the simulated plant.
"""

from __future__ import annotations

from pathlib import Path

from protocol.errors import LinkLost

#: lock-step: most ticks one write may take to get its reply ($CAL needs ~100)
MAX_REPLY_TICKS = 1000


class SimTransport:
    """A ``protocol.links.Transport`` on the UART of an in-process ``SimulatedGimbal`` (both pacings)."""

    runner = None  # the pacing thread (real time only)

    def __init__(self, device) -> None:
        self.device = device
        self.name = "sim"
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise LinkLost("sim link closed")

    def write(self, data: bytes) -> None:
        """Send bytes to the device's UART."""
        self._check_open()
        self.device.uart_write(data)

    def read(self, max_bytes: int = 4096, timeout_s: float = 0.1) -> bytes:
        """Bytes from the device, waiting up to ``timeout_s`` (b"" on timeout)."""
        device = self.device
        with device.output_ready:
            if not device.output_pending and not self._closed:
                device.output_ready.wait(timeout_s)
            self._check_open()
            return device.uart_read(max_bytes)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.device.output_ready:
            self.device.output_ready.notify_all()


class LockstepSimTransport(SimTransport):
    """A ``protocol.links.LockstepTransport`` on a ``SimulatedGimbal``: time moves only when asked."""

    def write(self, data: bytes) -> None:
        """Send bytes, then run the device until every command in them is answered."""
        super().write(data)
        device = self.device
        for _ in range(MAX_REPLY_TICKS):
            if not device.awaiting_reply():
                break
            device.advance_ticks(1)

    def advance_ticks(self, n: int) -> int:
        """Run ``n`` ticks now; return the device's 32-bit tick."""
        self._check_open()
        return self.device.advance_ticks(n)

    def produced_bytes(self) -> int:
        """Bytes ever made readable on this link (the UartClient lock-step handshake)."""
        return self.device.bytes_sent


class RealtimeSimTransport(SimTransport):
    """A ``protocol.links.Transport`` on a ``SimulatedGimbal`` paced by wall clock x ``speed``."""

    def __init__(self, device, speed: float) -> None:
        from plant.realtime import RealtimeRunner

        super().__init__(device)
        self.runner = RealtimeRunner(device, speed).start()

    def close(self) -> None:
        if not self._closed:
            self.runner.stop()
        super().close()


def sim_transport(device, *, speed: float | None = None) -> LockstepSimTransport | RealtimeSimTransport:
    """Lock-step when ``speed`` is None, else paced by the wall clock x ``speed``."""
    return LockstepSimTransport(device) if speed is None else RealtimeSimTransport(device, speed)


def make_sim_device(*, baud: int = 921600, seed: int = 0, params_path: str | Path | None = None,
                    fixed_point: bool = False, nv_path: str | Path | None = None,
                    noise_scale: float = 1.0):
    """A ``SimulatedGimbal`` from a parameter file (the default preset if None)."""
    from plant.device import SimulatedGimbal
    from plant.params import load_params

    params = load_params(params_path)
    return SimulatedGimbal(params, seed=seed, baud=baud, fixed_point=fixed_point, nv_path=nv_path,
                           noise_scale=noise_scale)


def open_link(link, *, baud: int = 921600, seed: int = 0, params_path=None, speed: float | None = None,
              fixed_point: bool = False, nv_path=None, noise_scale: float = 1.0, **client_kw):
    """A ``UartClient`` on a fresh simulated gimbal (``client_kw`` go to the client)."""
    from app.core.links.uart import uart_client

    device = make_sim_device(baud=baud, seed=seed, params_path=params_path, fixed_point=fixed_point,
                             nv_path=nv_path, noise_scale=noise_scale)
    return uart_client(sim_transport(device, speed=speed), **client_kw)


def recording_meta(link, *, seed: int = 0, params_path=None, **_ignored) -> dict:
    """What a session recorded on ``sim`` needs to be re-run: the parameter file and the seed."""
    from plant.params import DEFAULT_PARAMS_PATH

    return {"param_file": str(params_path or DEFAULT_PARAMS_PATH), "seed": seed}


def check_target(target: str) -> None:
    """Nothing to check before opening: the opener names what is wrong."""
