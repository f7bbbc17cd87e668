"""Links chosen by one string: ``sim``, ``uart:<pyserial URL or path>``, ``mavlink:<conn>``, ``replay:<file>``.

``open_client(link)`` is the one factory the CLI, the GUI and scripts use::

    client = open_client("sim")                 # in-process simulated gimbal, lock-step
    client = open_client("sim", speed=1.0)      # ... paced by the wall clock (GUI)
    client = open_client("uart:/dev/ttyUSB0", baud=115200)
    client = open_client("uart:socket://127.0.0.1:5760")
    client = open_client("mavlink:udpin:0.0.0.0:14550")
    client = open_client("replay:session.kdn")

``sim`` pacing (docs/architecture.md "Device time and the lock-step simulator"):

* lock-step (``speed=None``): the device advances only when asked.  ``SimTransport.write``
  advances it tick by tick until every command written has been answered (``$CAL``: about
  100 ticks); ``SimTransport.advance_ticks(n)`` grants n ticks in the caller's thread.
  Same seed, same calls -> same bytes.
* real time (``speed`` a number): a ``plant.realtime.RealtimeRunner`` thread advances the
  device by wall clock x speed; ``advance_ticks`` is then not offered.

The device is ``client.transport.device`` (the GUI's simulator panel uses it).
"""

from __future__ import annotations

from pathlib import Path

from protocol.errors import LinkLost

KNOWN_LINKS = "sim, uart:<pyserial URL or device path>, mavlink:<connection>, replay:<file>"
#: lock-step: most ticks one write may take to get its reply ($CAL needs ~100)
MAX_REPLY_TICKS = 1000


class SimTransport:
    """A ``protocol.links.Transport`` on an in-process ``SimulatedGimbal``.

    Parameters
    ----------
    device
        The ``plant.device.SimulatedGimbal``.
    speed
        None for lock-step, else the real-time factor of the pacing thread.
    """

    def __init__(self, device, *, speed: float | None = None) -> None:
        self.device = device
        self.runner = None
        self._closed = False
        if speed is not None:
            from plant.realtime import RealtimeRunner

            self.runner = RealtimeRunner(device, speed).start()

    @property
    def lockstep(self) -> bool:
        """True when the device advances only on ``write``/``advance_ticks``."""
        return self.runner is None

    def produced_bytes(self) -> int:
        """Bytes ever made readable on this link (the UartClient lock-step handshake)."""
        return self.device.bytes_sent

    def write(self, data: bytes) -> None:
        """Send bytes; in lock-step, run the device until every command in them is answered."""
        if self._closed:
            raise LinkLost("sim link closed")
        device = self.device
        device.uart_write(data)
        if self.runner is None:
            for _ in range(MAX_REPLY_TICKS):
                if not device.awaiting_reply():
                    break
                device.advance_ticks(1)

    def read(self, max_bytes: int = 4096, timeout_s: float = 0.1) -> bytes:
        """Bytes from the device, waiting up to ``timeout_s`` (b"" on timeout)."""
        device = self.device
        with device.output_ready:
            if not device.output_pending and not self._closed:
                device.output_ready.wait(timeout_s)
            if self._closed:
                raise LinkLost("sim link closed")
            return device.uart_read(max_bytes)

    @property
    def advance_ticks(self):
        """Lock-step only: ``advance_ticks(n)`` runs n ticks now and returns the 32-bit tick.

        On a real-time link the attribute does not exist (``hasattr`` is False), so a
        client falls back to waiting for telemetry.
        """
        if self.runner is not None:
            raise AttributeError("advance_ticks: this sim link runs in real time")
        return self._advance_ticks

    def _advance_ticks(self, n: int) -> int:
        if self._closed:
            raise LinkLost("sim link closed")
        return self.device.advance_ticks(n)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.runner is not None:
            self.runner.stop()
        with self.device.output_ready:
            self.device.output_ready.notify_all()


def make_sim_device(*, baud: int = 921600, seed: int = 0, params_path: str | Path | None = None,
                    fixed_point: bool = False, nv_path: str | Path | None = None,
                    noise_scale: float = 1.0):
    """A ``SimulatedGimbal`` from a parameter file (the default preset if None)."""
    from plant.device import SimulatedGimbal
    from plant.params import load_params

    params = load_params(params_path)
    return SimulatedGimbal(params, seed=seed, baud=baud, fixed_point=fixed_point, nv_path=nv_path,
                           noise_scale=noise_scale)


def open_client(link: str, *, baud: int = 921600, seed: int = 0, params_path: str | Path | None = None,
                speed: float | None = None, record: bool = True, log_dir: str | Path | None = None, **kw):
    """Open a ``GimbalClient`` on a link string (see the module docstring).

    ``record`` (default True) records the session (``app.core.recording.start_recording``)
    into ``log_dir`` (default ``$KARDAN_DATA_DIR/sessions`` or the user data dir); the
    recorder is ``client.recorder`` and is closed with the client.  ``replay:`` is never
    recorded.

    ``sim`` also takes ``fixed_point``, ``nv_path`` and ``noise_scale``; ``mavlink:`` and
    ``replay:`` pass ``kw`` on to their own factories.

    Raises
    ------
    ValueError
        Unknown link scheme (the message lists the known ones), bad parameter file.
    protocol.errors.LinkError
        The port or connection cannot be opened.
    """
    link = str(link).strip()
    client = _open_client(link, baud=baud, seed=seed, params_path=params_path, speed=speed, **kw)
    if record and not link.lower().startswith("replay:"):
        meta = {}
        if link == "sim":
            from plant.params import DEFAULT_PARAMS_PATH

            meta = {"param_file": str(params_path or DEFAULT_PARAMS_PATH), "seed": seed}
        _record(client, link, log_dir, meta)
    return client


def _record(client, link: str, log_dir, meta: dict) -> None:
    """Attach a session recorder as ``client.recorder``, closed after the client."""
    from app.core.recording import start_recording

    try:
        recorder = start_recording(client, link=link, log_dir=log_dir, meta=meta)
    except BaseException:
        client.close()
        raise
    client.recorder = recorder
    close = client.close

    def close_and_stop_recording() -> None:
        try:
            close()
        finally:
            recorder.close()

    client.close = close_and_stop_recording


def _open_client(link: str, *, baud: int, seed: int, params_path, speed, **kw):
    scheme, sep, rest = link.partition(":")
    scheme = scheme.lower()
    if scheme == "sim" and not rest:
        device = make_sim_device(baud=baud, seed=seed, params_path=params_path,
                                 fixed_point=kw.pop("fixed_point", False), nv_path=kw.pop("nv_path", None),
                                 noise_scale=kw.pop("noise_scale", 1.0))
        transport = SimTransport(device, speed=speed)
        return _uart_client(transport, **kw)
    if scheme == "uart" and rest:
        from protocol.links import open_serial_transport

        return _uart_client(open_serial_transport(rest, baud), **kw)
    if scheme == "mavlink" and rest:
        from protocol.mavlink.client import open_mavlink_client

        return open_mavlink_client(rest, **kw)
    if scheme == "replay" and rest:
        from app.core.replay import open_replay_client

        return open_replay_client(rest, **kw)
    raise ValueError(f"unknown link {link!r}; known links: {KNOWN_LINKS}")


def _uart_client(transport, **kw):
    from protocol.uart.client import UartClient

    try:
        return UartClient(transport, **kw)
    except BaseException:
        transport.close()
        raise
