"""Links named by one string: ``sim``, ``uart:<pyserial URL or path>``, ``mavlink:<conn>``, ``replay:<file>``.

``open_client(link)`` is the one factory the CLI, the GUI and scripts use::

    client = open_client("sim")                 # in-process simulated gimbal, lock-step
    client = open_client("sim", speed=1.0)      # ... paced by the wall clock (GUI)
    client = open_client("uart:/dev/ttyUSB0", baud=115200)
    client = open_client("uart:socket://127.0.0.1:5760")
    client = open_client("mavlink:udpin:0.0.0.0:14550")
    client = open_client("replay:session.kdn")

A link string parses into a :class:`Link` (``Link.parse("uart:/dev/ttyUSB0")``: scheme
``uart``, target ``/dev/ttyUSB0``).  What a kind of link *is* lives in one place, the
:data:`SCHEMES` registry: each :class:`LinkScheme` names the module that opens it and its
:class:`LinkTraits` (how it is paced, whether it has a UART budget, can be recorded, is a
replay, speaks MAVLink ids, is the in-process simulator).  The CLI and the GUI ask
``link.traits`` instead of comparing strings.

Adding a scheme: one module in this package with three functions,
``open_link(link, *, baud, seed, params_path, speed, **kw) -> GimbalClient``,
``check_target(target)`` (ValueError for a target it can tell is wrong before opening) and
``recording_meta(link, **options) -> dict`` (extra metadata of a recorded session), plus one
:class:`LinkScheme` entry in :data:`SCHEMES`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.links.sim import (
    LockstepSimTransport,
    RealtimeSimTransport,
    SimTransport,
    make_sim_device,
    sim_transport,
)
from protocol.client import DelegatingClient, GimbalClient

__all__ = ["SCHEMES", "Link", "LinkScheme", "LinkTraits", "LockstepSimTransport", "RealtimeSimTransport",
           "RecordingClient", "SimTransport", "known_links", "make_sim_device", "open_client", "parse_link",
           "sim_transport", "traits_of"]

#: how the device's time moves
PACING_DEVICE = "device"        # the gimbal keeps its own clock (hardware, a separate sim process)
PACING_LOCKSTEP = "lock-step"   # only when the host asks, unless opened with speed=X (wall clock x X)
PACING_PLAYBACK = "playback"    # a recording played at speed x the wall clock


@dataclass(frozen=True)
class LinkTraits:
    """What the application needs to know about a kind of link, instead of its name."""

    #: PACING_DEVICE, PACING_LOCKSTEP or PACING_PLAYBACK
    pacing: str = PACING_DEVICE
    #: telemetry shares a UART's baud / 10 bytes/s (the budget the window shows)
    uart_budget: bool = True
    #: a baud rate applies to opening it (the window's baud picker)
    baud: bool = False
    #: sessions on it are recorded (``open_client(record=True)``)
    recordable: bool = True
    #: a recorded session played back: read-only, seekable
    replay: bool = False
    #: the gimbal has MAVLink system/component ids and gimbal-manager control
    mavlink_ids: bool = False
    #: an in-process simulated gimbal whose plant can be changed (``app.core.sim_control``)
    simulator: bool = False
    #: the UART protocol is reached through a passthrough (``open_client(uart=True)``)
    uart_tunnel: bool = False

    @property
    def takes_speed(self) -> bool:
        """Opened with a ``speed`` factor (the simulator and replay; a real gimbal keeps its own time)."""
        return self.pacing != PACING_DEVICE


@dataclass(frozen=True)
class LinkScheme:
    """One entry of :data:`SCHEMES`."""

    name: str
    #: module with ``open_link`` (imported when first opened: pymavlink or the plant load only then)
    module: str
    traits: LinkTraits
    #: how it is written, for help texts and error messages
    usage: str
    #: ``scheme:TARGET`` (True) or the bare name (False, ``sim``)
    needs_target: bool = True

    def load(self):
        """The scheme's module (``open_link``, ``check_target``, ``recording_meta``)."""
        return importlib.import_module(self.module)


SCHEMES: dict[str, LinkScheme] = {s.name: s for s in (
    LinkScheme("sim", "app.core.links.sim", LinkTraits(pacing=PACING_LOCKSTEP, simulator=True), "sim",
               needs_target=False),
    LinkScheme("uart", "app.core.links.uart", LinkTraits(baud=True), "uart:<pyserial URL or device path>"),
    LinkScheme("mavlink", "app.core.links.mavlink", LinkTraits(uart_budget=False, mavlink_ids=True, uart_tunnel=True),
               "mavlink:<connection>"),
    # the batch link of ``kardan robust``: lock-step, typed telemetry, no UART text (links/direct.py)
    LinkScheme("direct", "app.core.links.direct",
               LinkTraits(pacing=PACING_LOCKSTEP, uart_budget=False, recordable=False), "direct",
               needs_target=False),
    LinkScheme("replay", "app.core.links.replay",
               LinkTraits(pacing=PACING_PLAYBACK, recordable=False, replay=True), "replay:<file>"),
)}


def known_links() -> str:
    """``sim, uart:<...>, ...``: every scheme as it is written."""
    return ", ".join(s.usage for s in SCHEMES.values())


@dataclass(frozen=True)
class Link:
    """A parsed link string: ``scheme:target``, plus the ``options`` it is opened with.

    ``options`` are ``(name, value)`` pairs (``baud``, ``seed``, ``speed`` ...) that
    ``open_client`` passes to the scheme's opener; they are not part of the string
    (``str(link)`` is the link string again).
    """

    scheme: str
    target: str = ""
    options: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def parse(cls, text: str | Link) -> Link:
        """``"uart:/dev/ttyUSB0"`` -> ``Link("uart", "/dev/ttyUSB0")``.

        Raises
        ------
        ValueError
            Unknown scheme (the message lists the known ones), a missing or unexpected
            target, or a target the scheme refuses (e.g. a MAVLink port beyond 65535).
        """
        if isinstance(text, Link):
            return text
        text = str(text).strip()
        name, sep, target = text.partition(":")
        scheme = SCHEMES.get(name.lower())
        if scheme is None:
            raise ValueError(f"unknown link {text!r}; known links: {known_links()}")
        target = target.strip()
        if scheme.needs_target and not target:
            raise ValueError(f"link {text!r} needs a target: {scheme.usage}")
        if not scheme.needs_target and sep:
            raise ValueError(f"link {text!r}: {scheme.name} takes no target (write just {scheme.usage!r})")
        if scheme.needs_target:
            scheme.load().check_target(target)
        return cls(scheme.name, target)

    def __str__(self) -> str:
        return f"{self.scheme}:{self.target}" if self.target else self.scheme

    @property
    def traits(self) -> LinkTraits:
        return SCHEMES[self.scheme].traits

    def option(self, name: str, default: Any = None) -> Any:
        return dict(self.options).get(name, default)

    def with_options(self, **options: Any) -> Link:
        """The same link with these options set (others kept)."""
        merged = dict(self.options)
        merged.update(options)
        return Link(self.scheme, self.target, tuple(sorted(merged.items())))


def parse_link(text: str | Link) -> Link:
    """:meth:`Link.parse` (ValueError naming the link and the known schemes)."""
    return Link.parse(text)


def traits_of(text: str | Link) -> LinkTraits | None:
    """The traits of a link string, or None while it is not a valid link (a half-typed one)."""
    try:
        return Link.parse(text).traits
    except ValueError:
        return None


class RecordingClient(DelegatingClient):
    """A client whose session is being recorded: ``recorder`` is closed after the client."""

    def __init__(self, inner: GimbalClient, recorder) -> None:
        super().__init__(inner)
        self.recorder = recorder

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            self.recorder.close()


def open_client(link: str | Link, *, baud: int = 921600, seed: int = 0, params_path: str | Path | None = None,
                speed: float | None = None, record: bool = True, log_dir: str | Path | None = None,
                uart: bool = False, **kw):
    """Open a ``GimbalClient`` on a link string or :class:`Link` (see the module docstring).

    ``record`` (default True) records the session (``app.core.recording.start_recording``)
    into ``log_dir`` (default ``$KARDAN_DATA_DIR/sessions`` or the user data dir) on links
    whose traits say it can be recorded (not ``replay:``): the client is then a
    :class:`RecordingClient`, its recorder ``client.recorder``, closed with the client.

    ``speed`` paces the simulator (None: lock-step) and a replay (None: real time).
    ``uart=True`` asks for the UART protocol (joint-space and open-loop modes, the tuner's
    experiments): ``sim:`` and ``uart:`` speak it anyway; on ``mavlink:`` it runs through the
    gimbal's SERIAL_CONTROL passthrough (``protocol.mavlink.tunnel``; NoTunnel, a LinkError,
    when the gimbal offers none).
    ``sim`` also takes ``fixed_point``, ``nv_path`` and ``noise_scale``; ``mavlink:`` and
    ``replay:`` pass ``kw`` on to their own factories.

    Raises
    ------
    ValueError
        Unknown link scheme (the message lists the known ones), bad target, bad parameter file.
    protocol.errors.LinkError
        The port or connection cannot be opened.
    """
    link = Link.parse(link).with_options(baud=baud, seed=seed, params_path=params_path, speed=speed)
    module = SCHEMES[link.scheme].load()
    options = dict(link.options)
    if uart and link.traits.uart_tunnel:
        kw["uart"] = True
    client = module.open_link(link, **options, **kw)
    if not (record and link.traits.recordable):
        return client
    meta = module.recording_meta(link, **options)
    from app.core.recording import start_recording

    try:
        recorder = start_recording(client, link=str(link), log_dir=log_dir, meta=meta)
    except BaseException:
        client.close()
        raise
    return RecordingClient(client, recorder)
