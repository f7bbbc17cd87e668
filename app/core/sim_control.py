"""``SimControl``: the knobs of the in-process simulated gimbal that no real gimbal has.

The GUI's Simulator panel (and scripts) change the simulated plant through this one facade
instead of reaching into the device::

    sim = SimControl.of(client)          # LinkError unless the client runs on ``sim``
    sim.set_base_motion("PITCH", 0.1, 2.0)
    sim.set_payload(0.4)                 # kg, a point mass on the cradle (replaces the last one)
    sim.set_preset("assets/gimbal-seed-faithful.toml", payload_kg=0.4)
    sim.set_noise(0.0)                   # clean sensors
    sim.set_speed(4.0)                   # real-time links only

Base motion goes through the protocol (``$SIM,BASE`` via ``client.sim_base``), as a test
script would send it, so that it is in the session recording.  The other knobs act on the
device under its lock (``plant.device.SimulatedGimbal.lock``): a real-time runner ticks it
on its own thread.  Every method may be called from any thread but one at a time (the GUI
calls them on the session worker).
"""

from __future__ import annotations

from pathlib import Path

from app.core.links.sim import SimTransport
from protocol.errors import LinkError


class SimControl:
    """Facade over a ``SimulatedGimbal`` reached by ``client`` (see the module docstring)."""

    def __init__(self, client, transport: SimTransport) -> None:
        self.client = client
        self._transport = transport
        self._device = transport.device

    @classmethod
    def of(cls, client) -> SimControl:
        """The simulator behind ``client``, or LinkError when it is not the in-process ``sim``."""
        transport = client.transport
        if not isinstance(transport, SimTransport):
            raise LinkError("not an in-process simulated gimbal (the sim link)")
        return cls(client, transport)

    # -- through the protocol ----------------------------------------------------------------
    def set_base_motion(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        """Sinusoidal base motion about one base axis (0 amplitude stops it)."""
        self.client.sim_base(axis, amplitude_rad, freq_hz)

    # -- on the device -----------------------------------------------------------------------
    @property
    def params(self):
        """The plant's present ``GimbalParams`` (with its payload, if any)."""
        with self._device.lock:
            return self._device.sim.params

    def set_payload(self, mass_kg: float) -> None:
        """A point mass on the cradle at its origin; replaces any payload (0: none)."""
        with self._device.lock:
            sim = self._device.sim
            sim.set_params(sim.params.with_payload(float(mass_kg)))

    def set_preset(self, path: str | Path, *, payload_kg: float = 0.0) -> None:
        """Swap the physical parameters for a parameter file's (the firmware keeps its gains).

        Raises ``plant.params.ParamsError`` (a ValueError naming the file and key).
        """
        from plant.params import load_params

        params = load_params(path).with_payload(float(payload_kg))  # read before taking the lock
        with self._device.lock:
            self._device.sim.set_params(params)

    def set_noise(self, scale: float) -> None:
        """Multiply every sensor noise standard deviation (0: clean sensors; ValueError if < 0)."""
        with self._device.lock:
            self._device.sim.noise_scale = float(scale)

    @property
    def speed(self) -> float | None:
        """Device seconds per wall-clock second, or None on a lock-step link."""
        runner = self._transport.runner
        return None if runner is None else runner.speed

    def set_speed(self, speed: float) -> None:
        """Pace a real-time link at ``speed`` x the wall clock (LinkError on a lock-step one)."""
        runner = self._transport.runner
        if runner is None:
            raise LinkError("this simulator is lock-step, not paced by the wall clock")
        runner.speed = float(speed)
