"""PID gains as MAVLink parameters: names, order, ranges.

Every loop x axis x direction x term is one REAL32 parameter named
``<LOOP>_<AXS>_<D>_<TERM>`` (11 or 12 characters, within MAVLink's 16):

* LOOP ``POS`` (position loop) or ``VEL`` (velocity loop)
* AXS ``YAW``, ``ROL``, ``PIT``
* D ``P`` (gain set used for a positive error / desired rate) or ``N`` (negative)
* TERM ``K`` (gain, 1), ``TI`` (integral time, s; 0 = no integral), ``TD`` (derivative time, s)

e.g. ``VEL_PIT_P_K`` is the velocity-loop pitch gain for positive desired rates.
Index order is ``protocol.types.all_gain_keys()`` order, terms K, TI, TD, so the set (and
every index) is fixed: the parameter set never changes after it has been read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from protocol.types import GAIN_RANGES, TERMS, Gain, GainKey, all_gain_keys

AXIS_ABBR = {"YAW": "YAW", "ROLL": "ROL", "PITCH": "PIT"}
_AXIS_FROM_ABBR = {v: k for k, v in AXIS_ABBR.items()}
TERM_ABBR = {"K": "K", "Ti": "TI", "Td": "TD"}
_TERM_FROM_ABBR = {v: k for k, v in TERM_ABBR.items()}
_TERM_UNITS = {"K": "1", "Ti": "s", "Td": "s"}
_LOOP_TEXT = {"POS": "position", "VEL": "velocity"}
_DIR_TEXT = {"P": "positive", "N": "negative"}
_TERM_TEXT = {"K": "gain K", "Ti": "integral time Ti (0 = no integral)", "Td": "derivative time Td"}

MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    """One gain parameter."""

    index: int
    name: str
    key: GainKey
    term: str          # "K", "Ti" or "Td" (protocol.types.TERMS)
    min_value: float
    max_value: float
    units: str
    description: str

    def check(self, value: float) -> None:
        """Raise ValueError if ``value`` may not be set."""
        if not math.isfinite(value) or not (self.min_value <= value <= self.max_value):
            raise ValueError(f"{self.name}={value} outside {self.min_value:g}..{self.max_value:g}")


def param_name(key: GainKey, term: str) -> str:
    """MAVLink name of one gain term, e.g. ``param_name(GainKey("VEL","PITCH","P"), "K")``."""
    return f"{key.loop}_{AXIS_ABBR[key.axis]}_{key.direction}_{TERM_ABBR[term]}"


def parse_param_name(name: str) -> tuple[GainKey, str]:
    """Inverse of :func:`param_name`; raises KeyError for a name that is not a gain."""
    parts = name.strip().upper().split("_")
    if len(parts) != 4 or parts[1] not in _AXIS_FROM_ABBR or parts[3] not in _TERM_FROM_ABBR:
        raise KeyError(name)
    try:
        key = GainKey(parts[0], _AXIS_FROM_ABBR[parts[1]], parts[2])
    except ValueError as exc:
        raise KeyError(name) from exc
    return key, _TERM_FROM_ABBR[parts[3]]


def _build() -> tuple[ParamSpec, ...]:
    specs = []
    for key in all_gain_keys():
        for term in TERMS:
            lo, hi = GAIN_RANGES[term]
            text = (f"{_LOOP_TEXT[key.loop]} loop, {key.axis.lower()}, "
                    f"{_DIR_TEXT[key.direction]} direction: {_TERM_TEXT[term]}")
            specs.append(ParamSpec(len(specs), param_name(key, term), key, term, lo, hi,
                                   _TERM_UNITS[term], text))
    return tuple(specs)


PARAMS: tuple[ParamSpec, ...] = _build()
PARAMS_BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMS}
PARAM_COUNT = len(PARAMS)


def lookup(name: str) -> ParamSpec | None:
    """Spec of a parameter name (case-insensitive), or None."""
    return PARAMS_BY_NAME.get(name.strip().upper())


def term_value(gain: Gain, term: str) -> float:
    return {"K": gain.K, "Ti": gain.Ti_s, "Td": gain.Td_s}[term]


def with_term(gain: Gain, term: str, value: float) -> Gain:
    """The gain with one term replaced."""
    field = {"K": "K", "Ti": "Ti_s", "Td": "Td_s"}[term]
    return replace(gain, **{field: float(value)})


def markdown_table() -> str:
    """The parameter table of ``docs/mavlink.md`` (kept generated so it cannot go stale)."""
    lines = ["| index | name | range | units | meaning |", "|---|---|---|---|---|"]
    for p in PARAMS:
        lines.append(f"| {p.index} | `{p.name}` | {p.min_value:g}..{p.max_value:g} | {p.units} | "
                     f"{p.description} |")
    return "\n".join(lines)
