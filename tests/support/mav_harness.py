"""A :class:`~protocol.mavlink.client.MavlinkClient` and the simulated gimbal's MAVLink server
in lock step: one thread, no sockets, no wall clock.

The client's bytes go straight into the server (``MavlinkGimbalServer.feed``); the
server's bytes wait in a pipe that the client reads.  The client's reader thread is not
started: the harness makes its passes itself (``ClientReceiver._read_step``), once per
simulated tick, and the client's clock is the device's (ticks x 10 ms).  Whenever the
client waits for a reply (``ClientReceiver._pause``) the harness advances the simulated
gimbal by one tick, so "0.5 s without an ACK" means exactly 50 ticks.

    h = MavHarness()                 # gimbal 1/154, client 245/190
    h.client.discover()              # heartbeats, REQUEST_MESSAGE 283 and 280
    h.client.take_control()
    h.client.set_setpoint("ATT", (0.1, 0.0, -0.2))
    h.run(100)                       # 1 s of device time, the client reading along
    h.sent_of("GIMBAL_MANAGER_SET_ATTITUDE")  # what the client put on the wire

Faults: ``h.mute_gimbal`` (the gimbal's bytes are dropped), ``h.mute_client`` (the
client's bytes never reach the gimbal), ``h.fail_reads`` / ``h.fail_writes`` (the
transport raises ``LinkLost``); ``h.inject(msg)`` hands the client a frame as if the
gimbal (or ``src``) had sent it, ``h.inject_bytes(b)`` raw bytes; ``h.responder`` answers
chosen client messages in the gimbal's place (replies the simulated gimbal never gives).
"""

from __future__ import annotations

import threading

from protocol.errors import LinkLost
from protocol.mavlink import codec
from protocol.mavlink.client import MavlinkClient
from protocol.mavlink.signing import setup_signing

GIMBAL = (1, 154)
GCS = (245, 190)


class _NoThread:
    """Stands in for the client's reader thread: the harness reads for it."""

    def start(self) -> None:
        pass

    def join(self, timeout: float | None = None) -> None:
        pass

    def is_alive(self) -> bool:
        return False


class _GimbalEnd:
    """The server's transport: what it writes waits for the client; it never reads."""

    datagrams = False

    def __init__(self, harness: MavHarness) -> None:
        self._h = harness
        self._closed = threading.Event()

    def write(self, data: bytes) -> None:
        if not self._h.mute_gimbal:
            self._h._to_client += data

    def read(self, timeout_s: float) -> bytes:  # the server's reader thread idles here
        self._closed.wait(timeout_s)
        return b""

    def close(self) -> None:
        self._closed.set()


class _ClientEnd:
    """The client's transport: writes are fed to the server at once, reads drain the pipe."""

    datagrams = False

    def __init__(self, harness: MavHarness) -> None:
        self._h = harness
        self.closed = False
        self.writes: list[bytes] = []

    def write(self, data: bytes) -> None:
        h = self._h
        if self.closed:
            raise LinkLost("pipe closed")
        if h.fail_writes:
            raise LinkLost("pipe write failed")
        self.writes.append(bytes(data))
        msgs = h._sent_parser.feed(bytes(data))
        h._sent += msgs
        answered = False
        if h.responder is not None:
            for msg in msgs:
                replies = h.responder(msg)
                if replies is not None:
                    answered = True
                    for reply in replies:
                        h.inject(reply)
        if not h.mute_client and not answered:
            h.server.feed(bytes(data))

    def read(self, timeout_s: float) -> bytes:
        h = self._h
        if self.closed:
            raise LinkLost("pipe closed")
        if h.fail_reads:
            raise LinkLost("pipe read failed")
        data = bytes(h._to_client)
        h._to_client.clear()
        return data

    def close(self) -> None:
        self.closed = True


class LockStepClient(MavlinkClient):
    """A MavlinkClient whose clock is the simulated gimbal's and whose waits advance it."""

    def __init__(self, harness: MavHarness, transport, **kwargs) -> None:
        self._harness = harness
        super().__init__(transport, **kwargs)

    def _init_receiver(self, transport, signing_key) -> None:
        super()._init_receiver(transport, signing_key)
        self._reader = _NoThread()

    def _clock(self) -> float:
        return self._harness.now()

    def _pause(self, left_s: float) -> None:
        self._harness.step()


class MavHarness:
    """The simulated gimbal (its MAVLink server) and a lock-step client on one byte pipe.

    Parameters
    ----------
    client_key, gimbal_key
        Signing keys of the client and the gimbal (None: unsigned); ``key`` sets both.
    gimbal_ids
        The server's (sysid, compid).
    **client_kwargs
        Passed to :class:`MavlinkClient` (``system_id``, ``target_system``,
        ``heartbeat_timeout_s``, ...).
    """

    def __init__(self, *, key: bytes | None = None, client_key: bytes | None = None,
                 gimbal_key: bytes | None = None, gimbal_ids: tuple[int, int] = GIMBAL, seed: int = 1,
                 device=None, **client_kwargs) -> None:
        from plant.device import SimulatedGimbal
        from plant.mavlink_device import MavlinkGimbalServer

        client_key = client_key if client_key is not None else key
        gimbal_key = gimbal_key if gimbal_key is not None else key
        self.mute_gimbal = False
        self.mute_client = False
        self.fail_reads = False
        self.fail_writes = False
        #: ``responder(msg)`` sees every message the client sends: None lets the gimbal have
        #: it, a list of messages answers it instead (injected as from the gimbal)
        self.responder = None
        self._to_client = bytearray()
        self._sent: list = []
        self._sent_parser = codec.MavParser()
        if client_key is not None:  # the harness reads the client's signed frames too
            self._sent_parser = codec.MavParser(_signed(codec.new_mavlink(0, 0), client_key))
        self._injectors: dict = {}
        self._inject_key = gimbal_key
        self.device = device if device is not None else SimulatedGimbal(seed=seed)
        self.server = MavlinkGimbalServer(self.device, system_id=gimbal_ids[0], component_id=gimbal_ids[1],
                                          transport=_GimbalEnd(self), signing_key=gimbal_key).start()
        self.pipe = _ClientEnd(self)
        self.client = LockStepClient(self, self.pipe, signing_key=client_key, **client_kwargs)
        self.events: list[tuple[str, object]] = []
        self.client.add_listener(lambda event, payload: self.events.append((event, payload)))

    # -- time ------------------------------------------------------------------------------
    def now(self) -> float:
        """Device time in seconds (the client's clock)."""
        return self.device.ticks * 0.01

    def step(self) -> None:
        """One tick of the gimbal, then one pass of the client's reader."""
        self.device.advance_ticks(1)
        self.client._read_step(0.0)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.step()

    def run_until(self, predicate, max_ticks: int = 500) -> int:
        """Step until ``predicate()`` holds; the ticks it took (AssertionError after ``max_ticks``)."""
        for n in range(max_ticks + 1):
            if predicate():
                return n
            self.step()
        raise AssertionError(f"not reached within {max_ticks} ticks")

    # -- what went over the wire -----------------------------------------------------------
    def sent(self) -> list:
        """Every message the client sent so far (parsed back), oldest first."""
        return list(self._sent)

    def sent_of(self, kind: str) -> list:
        return [m for m in self._sent if m.get_type() == kind]

    def clear_sent(self) -> None:
        self._sent.clear()

    def events_of(self, kind: str) -> list:
        return [p for e, p in self.events if e == kind]

    # -- faults and forged frames ----------------------------------------------------------
    def inject(self, msg, src: tuple[int, int] = GIMBAL, *, link_id: int = 7) -> bytes:
        """Queue ``msg`` for the client as sent by ``src`` (signed with the gimbal's key, if any,
        on its own link id so that its timestamps do not race the server's)."""
        mav = self._injectors.get(src)
        if mav is None:
            mav = self._injectors[src] = codec.new_mavlink(*src)
            if self._inject_key is not None:
                _signed(mav, self._inject_key, link_id)
        data = bytes(msg.pack(mav))
        self._to_client += data
        return data

    def inject_bytes(self, data: bytes) -> None:
        self._to_client += data

    def encoder(self, src: tuple[int, int] = GIMBAL):
        """A pymavlink encoder whose ``*_encode`` methods build messages for :meth:`inject`."""
        return codec.new_mavlink(*src)

    def close(self) -> None:
        self.client.close()
        self.server.close()


def _signed(mav, key: bytes, link_id: int = 0):
    setup_signing(mav, key, link_id=link_id)
    return mav


def connected(**kwargs) -> MavHarness:
    """A harness whose client has discovered the gimbal and taken control."""
    h = MavHarness(**kwargs)
    h.client.discover()
    h.client.take_control()
    return h
