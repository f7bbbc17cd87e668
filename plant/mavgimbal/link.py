"""The server's side of the wire: peers, one parser each, sending to whom, signing.

A *peer* is where frames come from: one UDP source address, or the whole line of a serial
port, TCP stream or test transport.  Policies (also in ``docs/mavlink.md``):

* **one parser per peer**: a UDP peer's torn or junk frame only ever delays that peer's
  own frames, never another peer's;
* **expiry**: a UDP peer that has sent no valid frame for :data:`PEER_TIMEOUT_TICKS`
  (5 s of device time) is forgotten with its parser and its ids; at most :data:`MAX_PEERS`
  are remembered, datagrams from further new addresses are dropped and counted;
* **streaming**: periodic messages go only to peers that *asked* (sent anything addressed
  to the gimbal besides a HEARTBEAT: a command, a request, a parameter message, a setpoint)
  and to the *configured* peer (the ``udpout`` destination, or the line of a serial / TCP
  link), which is never forgotten.  A peer that only sends HEARTBEATs gets heartbeats;
  replies (ACK, PARAM_VALUE, STATUSTEXT, requested messages) go to the peer that asked;
* **a controller's ids belong to its address**: while a peer holds gimbal-manager control,
  a frame with its (sysid, compid) from another address is dropped and counted
  (:attr:`PeerLink.spoofed`) until the controller has been silent long enough to be
  forgotten;
* **signing**: with a key, every frame sent is signed and unsigned, wrongly signed or
  replayed frames are dropped before they reach a peer (:attr:`PeerLink.bad_signatures`).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass, field

from protocol.errors import LinkError
from protocol.mavlink import codec
from protocol.mavlink.signing import setup_signing

from .constants import MAX_INBOX, MAX_PEERS, PEER_TIMEOUT_TICKS

log = logging.getLogger(__name__)

#: the address of the single peer of a non-datagram transport (serial, TCP, tests)
LINE = ("line", 0)


@dataclass(eq=False)
class Peer:
    """One source of frames (see the module docstring)."""

    addr: tuple
    parser: codec.MavParser
    heard_tick: int
    configured: bool = False        # never forgotten, always streamed to
    streaming: bool = False         # asked for the gimbal's streams
    greeted: set = field(default_factory=set)  # ids already answered with a heartbeat

    @property
    def streams(self) -> bool:
        return self.configured or self.streaming


class PeerLink:
    """Transport, peers and the codec of one server link; thread-safe where it must be.

    The reader thread (:meth:`run_reader`) parses datagrams into ``inbox`` as ``(peer,
    message)``; everything else runs on the device thread.
    """

    def __init__(self, transport, system_id: int, component_id: int, *, signing_key: bytes | None = None,
                 tick=lambda: 0) -> None:
        self.transport = transport
        self.datagrams = bool(transport.datagrams)  # ByteTransport / DatagramTransport contract
        self.signed = signing_key is not None
        self._tick = tick
        self.tx = codec.new_mavlink(system_id, component_id)
        self._decoder = codec.new_mavlink(0, 0)  # shared by every peer's parser: one signing state
        if signing_key is not None:
            setup_signing(self.tx, signing_key)
            setup_signing(self._decoder, signing_key)
        self._tx_lock = threading.Lock()
        self._peers_lock = threading.Lock()
        self.peers: dict[tuple, Peer] = {}
        self._owners: dict[tuple[int, int], Peer] = {}  # controller ids -> the peer they came from
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        #: called (reader thread) after a message of one of ``prompt_types`` was queued
        self.on_prompt_input = None
        self.prompt_types: frozenset[str] = frozenset()
        dest = transport.destination if self.datagrams else LINE
        if dest is not None:
            self.peers[dest] = Peer(dest, self._new_parser(), tick(), configured=True)
        # counters
        self.tx_messages = 0
        self.ignored_messages = 0
        self.spoofed = 0
        self.dropped_peers = 0       # datagrams from new addresses while MAX_PEERS were known
        self._gone_bad_frames = 0    # of forgotten peers
        self._gone_bad_signatures = 0

    def _new_parser(self) -> codec.MavParser:
        return codec.MavParser(self._decoder)

    # -- receiving (reader thread) -----------------------------------------------------------
    def run_reader(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                if self.datagrams:
                    for data, addr in self.transport.read_datagrams(0.05):
                        self.feed(data, addr)
                else:
                    data = self.transport.read(0.05)
                    if data:
                        self.feed(data)
            except LinkError as exc:
                if not stop.is_set():
                    log.warning("MAVLink server link failed: %s", exc)
                return

    def feed(self, data: bytes, addr: tuple = LINE) -> None:
        """Bytes from ``addr``; their messages are queued for the next tick."""
        with self._peers_lock:
            peer = self.peers.get(addr)
            new = peer is None
            if new:
                if len(self.peers) >= MAX_PEERS:
                    self.dropped_peers += 1
                    return
                peer = Peer(addr, self._new_parser(), self._tick())
        msgs = peer.parser.feed(data)
        if new:
            if not msgs:  # junk from a new address costs nothing beyond its count
                self._gone_bad_frames += peer.parser.bad_frames
                self._gone_bad_signatures += peer.parser.bad_signatures
                return
            with self._peers_lock:
                peer = self.peers.setdefault(addr, peer)
        prompt = False
        for msg in msgs:
            if self.inbox.qsize() >= MAX_INBOX:  # device paused or a flood: drop, never grow
                self.ignored_messages += 1
                continue
            self.inbox.put((peer, msg))
            prompt = prompt or msg.get_type() in self.prompt_types
        if prompt and self.on_prompt_input is not None:
            self.on_prompt_input()

    @property
    def bad_frames(self) -> int:
        with self._peers_lock:
            return self._gone_bad_frames + sum(p.parser.bad_frames for p in self.peers.values())

    @property
    def bad_signatures(self) -> int:
        with self._peers_lock:
            return self._gone_bad_signatures + sum(p.parser.bad_signatures for p in self.peers.values())

    # -- peers (device thread) ----------------------------------------------------------------
    def admit(self, peer: Peer, sender: tuple[int, int], tick: int, *, controller: bool = False) -> Peer | None:
        """A valid frame from ``peer`` with ids ``sender``: the peer it counts for, or None.

        None when ``sender`` are the ids of a controller (``controller``) that a live peer at
        another address already uses (a spoofer), or when no room is left to remember a peer
        forgotten since its datagram arrived.
        """
        with self._peers_lock:
            current = self.peers.get(peer.addr)
            if current is None:  # forgotten between its datagram and this tick
                if len(self.peers) >= MAX_PEERS:
                    self.dropped_peers += 1
                    return None
                self.peers[peer.addr] = peer
            else:
                peer = current
        if controller:
            owner = self._owners.get(sender)
            if owner is not None and owner is not peer and self._alive(owner, tick):
                self.spoofed += 1
                return None
            self._owners[sender] = peer
        peer.heard_tick = tick
        return peer

    def keep_owners(self, controllers) -> None:
        """Forget the address binding of ids that no longer hold control."""
        for ids in [i for i in self._owners if i not in controllers]:
            del self._owners[ids]

    def _alive(self, peer: Peer, tick: int) -> bool:
        if self.peers.get(peer.addr) is not peer:
            return False
        return peer.configured or tick - peer.heard_tick <= PEER_TIMEOUT_TICKS

    def addresses(self) -> list[tuple]:
        """The addresses of the peers known now (a snapshot)."""
        with self._peers_lock:
            return list(self.peers)

    def expire(self, tick: int) -> None:
        """Forget the peers silent for longer than :data:`PEER_TIMEOUT_TICKS`."""
        with self._peers_lock:
            gone = [p for p in self.peers.values() if not self._alive(p, tick)]
            for peer in gone:
                del self.peers[peer.addr]
                self._gone_bad_frames += peer.parser.bad_frames
                self._gone_bad_signatures += peer.parser.bad_signatures
        for ids in [i for i, p in self._owners.items() if p in gone]:
            del self._owners[ids]

    # -- sending (device thread) ---------------------------------------------------------------
    def _pack(self, msg) -> bytes:
        with self._tx_lock:
            self.tx_messages += 1
            return bytes(msg.pack(self.tx))

    def _write(self, buf: bytes, targets) -> None:
        try:
            if not self.datagrams:
                self.transport.write(buf)
                return
            for peer in targets:
                self.transport.send_to(buf, peer.addr)
        except LinkError as exc:  # a GCS going away must not stop the gimbal
            log.debug("MAVLink send failed: %s", exc)

    def _snapshot(self, want) -> list[Peer]:
        with self._peers_lock:
            return [p for p in self.peers.values() if want(p)]

    def send_streams(self, msg, also: Peer | None = None) -> None:
        """To every peer that streams (and to ``also``, the peer a reply is for)."""
        targets = self._snapshot(lambda p: p.streams or p is also)
        if also is not None and also not in targets:
            targets.append(also)
        self._write(self._pack(msg), targets)

    def send_all(self, msg) -> None:
        """To every peer heard (heartbeats)."""
        self._write(self._pack(msg), self._snapshot(lambda p: True))

    def reply(self, msg, peer: Peer | None) -> None:
        """To the one peer that asked (``None``: as a stream)."""
        if peer is None:
            self.send_streams(msg)
        else:
            self._write(self._pack(msg), [peer])

    def close(self) -> None:
        self.transport.close()
