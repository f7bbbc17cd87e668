"""The gains editor's model: what the device confirmed, what is in flight, what was refused.

One entry per :class:`protocol.types.GainKey` (12: loop x axis x direction).  The model
never talks to a device; :class:`app.core.session.Session` drives it from its worker
thread and the GUI reads it.  All methods are thread-safe.

Gain-set files are TOML, one table per key, SI units::

    [POS.PITCH.P]
    K = 40.0
    Ti_s = 0.0
    Td_s = 0.0
"""

from __future__ import annotations

import math
import threading
import tomllib
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import tomli_w

from protocol.types import TERMS, Gain, GainKey, all_gain_keys

TERM_FIELDS = {"K": "K", "Ti": "Ti_s", "Td": "Td_s"}  # term name -> Gain attribute


class GainState(StrEnum):
    UNKNOWN = "unknown"        # never read from the device
    CONFIRMED = "confirmed"    # read back from the device
    PENDING = "pending"        # sent, no answer yet
    REJECTED = "rejected"      # device said NAK (or no answer); the confirmed value stands


@dataclass(frozen=True)
class GainEntry:
    """Everything the editor shows for one key."""

    key: GainKey
    state: GainState = GainState.UNKNOWN
    confirmed: Gain | None = None     # last value read back from the device
    pending: Gain | None = None       # value in flight
    rejected: Gain | None = None      # last refused value
    reason: str = ""                  # NAK code / error text of the refusal
    flash: Gain | None = None         # what non-volatile memory holds, when known

    def term(self, term: str) -> float | None:
        """The value to display for a term: pending if in flight, else confirmed."""
        gain = self.pending if self.state is GainState.PENDING else self.confirmed
        return None if gain is None else getattr(gain, TERM_FIELDS[term])

    def differs_from_flash(self, term: str) -> bool:
        if self.confirmed is None or self.flash is None:
            return False
        a = getattr(self.confirmed, TERM_FIELDS[term])
        b = getattr(self.flash, TERM_FIELDS[term])
        return not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def with_term(gain: Gain, term: str, value: float) -> Gain:
    """A copy of ``gain`` with one term (``K``, ``Ti`` or ``Td``) replaced."""
    return replace(gain, **{TERM_FIELDS[term]: float(value)})


def mirror_key(key: GainKey) -> GainKey:
    """The same loop and axis in the other direction."""
    return GainKey(key.loop, key.axis, "N" if key.direction == "P" else "P")


class GainTable:
    """Thread-safe table of :class:`GainEntry`, with change listeners.

    Listeners get the list of changed keys, on whatever thread made the change.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries = {key: GainEntry(key) for key in all_gain_keys()}
        self._listeners: list = []
        self.same_both_directions = False

    # -- reading --------------------------------------------------------------------
    def entry(self, key: GainKey) -> GainEntry:
        with self._lock:
            return self._entries[key]

    def entries(self) -> dict[GainKey, GainEntry]:
        with self._lock:
            return dict(self._entries)

    def confirmed_set(self) -> dict[GainKey, Gain]:
        """Every confirmed gain (keys never read are left out)."""
        with self._lock:
            return {k: e.confirmed for k, e in self._entries.items() if e.confirmed is not None}

    # -- listeners ------------------------------------------------------------------
    def add_listener(self, listener) -> None:
        self._listeners.append(listener)

    def _update(self, changes: dict[GainKey, dict]) -> None:
        with self._lock:
            for key, fields in changes.items():
                self._entries[key] = replace(self._entries[key], **fields)
        for listener in list(self._listeners):
            listener(list(changes))

    # -- transitions (called by the session) ------------------------------------------
    def mark_pending(self, key: GainKey, gain: Gain) -> None:
        self._update({key: {"state": GainState.PENDING, "pending": gain, "reason": ""}})

    def confirm(self, key: GainKey, gain: Gain) -> None:
        """The device reported ``gain`` for ``key`` (read back or ACKed)."""
        self._update({key: {"state": GainState.CONFIRMED, "confirmed": gain, "pending": None,
                            "reason": ""}})

    def reject(self, key: GainKey, gain: Gain | None, reason: str) -> None:
        """The device refused ``gain``; the confirmed value stays what it was."""
        self._update({key: {"state": GainState.REJECTED, "pending": None, "rejected": gain,
                            "reason": reason}})

    def set_flash(self, gains: dict[GainKey, Gain]) -> None:
        """Record what non-volatile memory holds (after a read at power-up, a SAVE or a LOAD)."""
        self._update({key: {"flash": gain} for key, gain in gains.items()})

    def flash_from_confirmed(self) -> None:
        """After SAVE: flash now holds what the device runs."""
        self.set_flash(self.confirmed_set())

    def edit_targets(self, key: GainKey) -> list[GainKey]:
        """The keys one edit of ``key`` changes (both directions under the lock)."""
        return [key, mirror_key(key)] if self.same_both_directions else [key]


# -- gain-set files -------------------------------------------------------------------
def save_gain_set(path: str | Path, gains: dict[GainKey, Gain], meta: dict | None = None) -> None:
    """Write a gain set as TOML (tables ``LOOP.AXIS.DIR`` with ``K``, ``Ti_s``, ``Td_s``; an
    optional ``[meta]`` table of text, e.g. ``name`` and ``source``, which loading skips)."""
    Path(path).write_bytes(gain_set_toml(gains, meta).encode())


def load_gain_set(path: str | Path) -> dict[GainKey, Gain]:
    """Read a gain set written by :func:`save_gain_set`; checks every range.

    Raises
    ------
    ValueError
        One line naming the file, the key and what is wrong.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}); save the gain set as UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    out: dict[GainKey, Gain] = {}
    for loop, axes in doc.items():
        if loop == "meta":  # name, description, source: for people, not for the device
            continue
        if not isinstance(axes, dict):
            raise ValueError(f"{path}: {loop}: expected a table of axes")
        for axis, dirs in axes.items():
            if not isinstance(dirs, dict):
                raise ValueError(f"{path}: {loop}.{axis}: expected a table of directions")
            for direction, terms in dirs.items():
                name = f"{loop}.{axis}.{direction}"
                try:
                    key = GainKey(loop.upper(), axis.upper(), direction.upper())
                except ValueError:
                    raise ValueError(f"{path}: {name}: unknown gain key") from None
                if not isinstance(terms, dict):
                    raise ValueError(f"{path}: {name}: expected K, Ti_s, Td_s")
                unknown = set(terms) - {"K", "Ti_s", "Td_s"}
                if unknown:
                    raise ValueError(f"{path}: {name}: unknown term(s) {', '.join(sorted(unknown))}")
                if "K" not in terms:
                    raise ValueError(f"{path}: {name}: K is missing")
                for term, value in terms.items():
                    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                        raise ValueError(f"{path}: {name}.{term}: expected a finite number, got {value!r}")
                try:
                    gain = Gain(float(terms["K"]), float(terms.get("Ti_s", 0.0)),
                                float(terms.get("Td_s", 0.0)))
                    gain.check()
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"{path}: {name}: {exc}") from None
                out[key] = gain
    if not out:
        raise ValueError(f"{path}: holds no gains")
    return out


def diff_gain_sets(a: dict[GainKey, Gain], b: dict[GainKey, Gain],
                   rel_tol: float = 1e-9) -> list[tuple[GainKey, str, float | None, float | None]]:
    """Terms that differ between two sets: ``(key, term, value_in_a, value_in_b)``.

    A key present in only one set shows ``None`` on the other side for each term.
    """
    rows = []
    for key in sorted(set(a) | set(b)):
        for term in TERMS:
            va = None if key not in a else getattr(a[key], TERM_FIELDS[term])
            vb = None if key not in b else getattr(b[key], TERM_FIELDS[term])
            if va is None or vb is None or not math.isclose(va, vb, rel_tol=rel_tol, abs_tol=1e-12):
                rows.append((key, term, va, vb))
    return rows


def gain_set_toml(gains: dict[GainKey, Gain], meta: dict | None = None) -> str:
    """The text :func:`save_gain_set` writes."""
    doc: dict = {"meta": dict(meta)} if meta else {}
    for key in sorted(gains):
        g = gains[key]
        doc.setdefault(key.loop, {}).setdefault(key.axis, {})[key.direction] = {
            "K": float(g.K), "Ti_s": float(g.Ti_s), "Td_s": float(g.Td_s)}
    return tomli_w.dumps(doc)


def same_gain(a: Gain, b: Gain, rel_tol: float = 1e-6) -> bool:
    """Equal within the wire's rounding (numbers travel as decimal text)."""
    return all(math.isclose(x, y, rel_tol=rel_tol, abs_tol=1e-9)
               for x, y in ((a.K, b.K), (a.Ti_s, b.Ti_s), (a.Td_s, b.Td_s)))


def apply_and_confirm(client, gains: dict[GainKey, Gain]) -> dict[GainKey, Gain]:
    """Write ``gains`` to the device's RAM key by key and read each back.

    Returns the read-back set.  Raises ValueError naming the first key whose read-back
    differs from what was sent (a NAK raises the client's own error).
    """
    back: dict[GainKey, Gain] = {}
    for key in sorted(gains):
        client.set_gain(key, gains[key])
        got = client.get_gain(key)
        if not same_gain(got, gains[key]):
            raise ValueError(f"{key}: the device reads back K={got.K:g} Ti={got.Ti_s:g} Td={got.Td_s:g}, "
                             f"not the K={gains[key].K:g} Ti={gains[key].Ti_s:g} Td={gains[key].Td_s:g} sent")
        back[key] = got
    return back
