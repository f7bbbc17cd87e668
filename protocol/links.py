"""Byte transports under the protocol clients.

A :class:`Transport` moves bytes and nothing else::

    write(data: bytes) -> None               raises LinkLost when the link is gone
    read(max_bytes, timeout_s) -> bytes      b"" on timeout; LinkLost when the link is gone
    close() -> None                          idempotent; a blocked read() returns soon after

A :class:`LockstepTransport` (the in-process simulator without a pacing thread) also has
``advance_ticks(n) -> int`` and ``produced_bytes() -> int``.

URL format of :func:`open_serial_transport` (anything ``serial.serial_for_url`` takes):

* a device path: ``/dev/ttyUSB0``, ``/dev/pts/5``, ``COM3``;
* ``socket://127.0.0.1:5760`` (raw TCP), ``loop://`` (echoes what it is sent),
  ``spy://...`` (hex dump, for debugging).

``baud`` matters only on real UARTs: a pseudo-terminal or a socket ignores it (see
``../shared/TOOLCHAIN.md``), so bandwidth limits there are the device's to emulate.

:func:`pipe_pair` gives two in-process transports joined back to back (tests, fakes).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Protocol, runtime_checkable

from protocol.errors import LinkError, LinkLost

__all__ = ["LockstepTransport", "PipeTransport", "SerialTransport", "Transport", "open_serial_transport",
           "pipe_pair"]


@runtime_checkable
class Transport(Protocol):
    """What a protocol client needs from a link (see the module docstring)."""

    def write(self, data: bytes) -> None: ...

    def read(self, max_bytes: int, timeout_s: float) -> bytes: ...

    def close(self) -> None: ...


@runtime_checkable
class LockstepTransport(Transport, Protocol):
    """A :class:`Transport` on a device that advances only when asked (the in-process simulator).

    ``isinstance(transport, LockstepTransport)`` is how a client tells lock-step from wall-clock
    pacing; a transport paced by the wall clock simply does not implement these two methods.
    """

    def advance_ticks(self, n: int) -> int:
        """Run ``n`` control ticks now and queue their output for ``read``; return the device's 32-bit tick."""
        ...

    def produced_bytes(self) -> int:
        """Total bytes ever made readable on this transport (the client's drain handshake)."""
        ...


#: pyserial port modules whose ``in_waiting`` is 1 when anything waits, not a byte count
_READINESS_ONLY_MODULES = frozenset({"serial.urlhandler.protocol_socket"})


class SerialTransport:
    """A :class:`Transport` over a pyserial port object (from ``serial_for_url``).

    Read and write may be called from different threads (pyserial allows one reader and
    one writer).  Errors of a vanished port (pty closed, cable pulled, socket reset)
    become :class:`LinkLost`; a write that cannot finish within ``write_timeout_s``
    becomes :class:`LinkError`.

    ``read`` returns everything that has arrived (up to ``max_bytes``) in one call, waiting
    only for the first byte.  On a serial device or pty ``in_waiting`` counts the bytes
    waiting; pyserial's ``socket://`` port only says whether one is there
    (``in_waiting_counts=False``, found from the port's type when None), so there the rest
    is read with a zero timeout after the first byte instead of byte by byte.
    """

    def __init__(self, port, name: str, *, write_timeout_s: float = 2.0,
                 in_waiting_counts: bool | None = None) -> None:
        self._port = port
        self.name = name
        self._closed = False
        self._timeout_s: float | None = None
        self._write_lock = threading.Lock()
        if in_waiting_counts is None:
            in_waiting_counts = type(port).__module__ not in _READINESS_ONLY_MODULES
        self._in_waiting_counts = in_waiting_counts
        try:
            port.write_timeout = write_timeout_s
        except Exception:  # not every URL handler has it; writes then block as pyserial does
            pass

    def __repr__(self) -> str:
        return f"SerialTransport({self.name!r})"

    @property
    def closed(self) -> bool:
        return self._closed

    def _lost(self, what: str, exc: BaseException) -> LinkLost:
        return LinkLost(f"link {self.name} lost on {what}: {exc}".replace("\n", " "))

    def write(self, data: bytes) -> None:
        import serial

        if self._closed:
            raise LinkLost(f"link {self.name} is closed")
        try:
            with self._write_lock:
                self._port.write(data)
        except serial.SerialTimeoutException as exc:
            raise LinkError(f"write to {self.name} timed out ({exc})") from None
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial's posix port after a close from another thread.
            raise self._lost("write", exc) from None

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        import serial

        if self._closed:
            raise LinkLost(f"link {self.name} is closed")
        port = self._port
        try:
            if not self._in_waiting_counts:
                return self._read_socket(max_bytes, timeout_s)
            if timeout_s != self._timeout_s:  # reconfiguring a real UART is a syscall: only on change
                port.timeout = timeout_s
                self._timeout_s = timeout_s
            waiting = port.in_waiting
            if waiting:
                return port.read(min(waiting, max_bytes))
            data = port.read(1)  # blocks up to timeout_s for the first byte
            if data and max_bytes > 1:
                more = port.in_waiting
                if more:
                    data += port.read(min(more, max_bytes - 1))
            return data
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            if self._closed:
                return b""
            raise self._lost("read", exc) from None

    def _read_socket(self, max_bytes: int, timeout_s: float) -> bytes:
        """The first byte within ``timeout_s``, then what else is there (zero timeout: one recv)."""
        port = self._port
        port.timeout = timeout_s  # free on a socket: pyserial ignores port settings there
        data = port.read(1)
        if data and max_bytes > 1:
            port.timeout = 0
            data += port.read(max_bytes - 1)
        return data

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            cancel = getattr(self._port, "cancel_read", None)
            if cancel is not None:
                cancel()  # wakes a reader blocked in select() on posix ports
        except Exception:
            pass
        try:
            self._port.close()
        except Exception:
            pass


def open_serial_transport(url_or_path: str, baud: int = 921600) -> SerialTransport:
    """Open a pyserial URL or device path as a :class:`Transport` (8N1, ``baud``).

    Raises
    ------
    LinkError
        One line naming the port: missing device, permission denied, refused socket,
        unknown URL scheme, bad baud rate.
    """
    import serial

    if not url_or_path:
        raise LinkError("no serial port given (e.g. /dev/ttyUSB0, socket://127.0.0.1:5760, loop://)")
    try:
        # no timeouts here: SerialTransport sets the write timeout and each read's timeout itself
        port = serial.serial_for_url(url_or_path, baudrate=int(baud))
    except (serial.SerialException, OSError, ValueError) as exc:
        import os

        errno_ = getattr(exc, "errno", None)
        # pyserial repeats the port and errno in its message; the OS reason alone reads better.
        reason = os.strerror(errno_) if isinstance(errno_, int) else str(exc).replace("\n", " ")
        raise LinkError(f"cannot open {url_or_path}: {reason}") from None
    return SerialTransport(port, url_or_path)


class PipeTransport:
    """One end of an in-process byte pipe (:func:`pipe_pair`).  Thread-safe, unbounded.

    Closing either end makes the other end's reads and writes raise :class:`LinkLost`
    (once its buffered bytes are read), like a pty whose other side went away.
    """

    def __init__(self, name: str = "pipe") -> None:
        self.name = name
        self._buf: collections.deque[bytes] = collections.deque()
        self._cond = threading.Condition()
        self._peer: PipeTransport | None = None
        self._closed = False
        self.bytes_written = 0

    @property
    def closed(self) -> bool:
        """This end was closed (its reads then return b"" at once)."""
        return self._closed

    def _deliver(self, data: bytes) -> None:
        with self._cond:
            self._buf.append(data)
            self._cond.notify_all()

    def write(self, data: bytes) -> None:
        peer = self._peer
        if self._closed or peer is None or peer._closed:
            raise LinkLost(f"{self.name}: the other end is closed")
        self.bytes_written += len(data)
        peer._deliver(bytes(data))

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._buf:
                if self._closed:
                    return b""
                if self._peer is None or self._peer._closed:
                    raise LinkLost(f"{self.name}: the other end is closed")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return b""
                self._cond.wait(remaining)
            data = b"".join(self._buf)
            self._buf.clear()
            if len(data) > max_bytes:
                self._buf.append(data[max_bytes:])
                data = data[:max_bytes]
            return data

    def pending_bytes(self) -> int:
        with self._cond:
            return sum(len(b) for b in self._buf)

    def close(self) -> None:
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        peer = self._peer
        if peer is not None:
            with peer._cond:
                peer._cond.notify_all()


def pipe_pair(names: tuple[str, str] = ("host", "device")) -> tuple[PipeTransport, PipeTransport]:
    """Two :class:`PipeTransport` ends: what one writes, the other reads."""
    a, b = PipeTransport(names[0]), PipeTransport(names[1])
    a._peer, b._peer = b, a
    return a, b
