"""PID gains as MAVLink parameters, and the flash (MAV_CMD_PREFLIGHT_STORAGE).

Reading is open to every peer.  Writing (PARAM_SET) and storage follow gimbal-manager
control: while a peer holds primary control, a PARAM_SET from anyone but the primary or
secondary controller is answered with the unchanged value (plus a ``KDN REJECT`` STATUSTEXT)
and a storage command with ``MAV_RESULT_DENIED``.  A flash save or load that fails answers
``MAV_RESULT_FAILED``.
"""

from __future__ import annotations

import math

from protocol.errors import CommandRejected
from protocol.mavlink import codec, params

from .constants import DENIED, FAILED, PARAMS_PER_TICK, Reject


class Parameters:
    """The 36 gain parameters of one server (device thread only)."""

    def __init__(self, server) -> None:
        self.server = server
        self.dev = server.dev
        self._queue: list[tuple[int, object]] = []  # (index, peer or None = every streaming peer)

    def _value(self, spec: params.ParamSpec) -> float:
        return params.term_value(self.dev.get_gain(spec.key), spec.term)

    def send_param(self, spec: params.ParamSpec, *, only=None, also=None) -> None:
        msg = self.server.link.tx.param_value_encode(
            spec.name.encode("ascii"), codec.f32(self._value(spec)), params.MAV_PARAM_TYPE_REAL32,
            params.PARAM_COUNT, spec.index)
        if only is not None:
            self.server.link.reply(msg, only)
        else:
            self.server.link.send_streams(msg, also)

    def queue_all(self, peer) -> None:
        """Every PARAM_VALUE, paced: to ``peer`` (None: to every streaming peer)."""
        queued = set(self._queue)
        self._queue += [(p.index, peer) for p in params.PARAMS if (p.index, peer) not in queued]

    def on_tick(self) -> None:
        for _ in range(min(PARAMS_PER_TICK, len(self._queue))):
            index, peer = self._queue.pop(0)
            if peer is None or self.server.link.peers.get(peer.addr) is peer:  # forgotten peers: skip
                self.send_param(params.PARAMS[index], only=peer)

    # -- messages ---------------------------------------------------------------------------
    def on_request_list(self, msg, sender, peer) -> None:
        self.queue_all(peer)

    def on_request_read(self, msg, sender, peer) -> None:
        if msg.param_index >= 0:
            if msg.param_index >= params.PARAM_COUNT:
                return
            spec = params.PARAMS[msg.param_index]
        else:
            spec = params.lookup(codec.param_id_str(msg.param_id))
            if spec is None:
                return  # unknown name: no answer, as autopilots do
        self.send_param(spec, only=peer)

    def on_set(self, msg, sender, peer) -> None:
        spec = params.lookup(codec.param_id_str(msg.param_id))
        if spec is None:
            return
        manager = self.server.manager
        if not manager.in_control(sender):
            # Gimbal Protocol v2 control: answer the unchanged value, to the sender only
            self.server.note(f"KDN REJECT {sender[0]}/{sender[1]} {spec.name} no control", peer)
            self.send_param(spec, only=peer)
            return
        # float32 on the wire: 0.08 arrives as 0.0799999982; keep what the sender typed
        value = codec.decimal_f32(float(msg.param_value))
        try:
            spec.check(value)
            gain = self.dev.get_gain(spec.key)
            self.dev.set_gain(spec.key, params.with_term(gain, spec.term, value))
        except (ValueError, CommandRejected) as exc:
            # spec: answer with the (unchanged) current value; say why for humans
            self.server.note(f"KDN REJECT {sender[0]}/{sender[1]} {spec.name} {getattr(exc, 'code', 'RANGE')}",
                             peer)
        self.send_param(spec, also=peer)  # every GCS sees the value now held

    # -- flash ---------------------------------------------------------------------------------
    def cmd_storage(self, p, sender, peer) -> None:
        action = int(p[0]) if math.isfinite(p[0]) else -1
        if action not in (0, 1, 2):
            raise Reject(DENIED, "storage action")
        self.server.manager.require_control(sender)
        try:
            (self.dev.load, self.dev.save, self.dev.defaults)[action]()
        except CommandRejected as exc:
            if exc.code == "BUSY":
                raise
            raise Reject(FAILED, f"flash {exc.code}") from exc
        except OSError as exc:  # the simulated flash file cannot be written or read
            raise Reject(FAILED, f"flash: {exc.strerror or exc}"[:24]) from exc
        if action != 1:
            self.queue_all(None)  # values changed: tell every GCS
