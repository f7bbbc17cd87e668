"""What a robustness sweep varies, and how the cases are drawn.

Each quantity in :data:`VARIABLES` has a name (the ``NAME`` of ``--vary NAME=LO:HI:N``), a
unit, its nominal value and a function that applies a value to a :class:`CaseSetup` (the
plant parameters, the sensor-noise scale and the test specs of one case).  A case is a
``dict`` name -> value; :func:`build_case` turns it into the setup, always starting from
the base params.

Sampling: :func:`grid_cases` takes every combination of ``LO:HI:N`` (``N`` evenly spaced
values, ends included; ``N = 1`` is ``LO``); :func:`lhs_cases` draws a seeded Latin
hypercube of ``samples`` cases over ``[LO, HI]`` of every variable (``N`` ignored).
Integer quantities (``encoder_bits``) are rounded.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from app.core.testkinds import TestSpec

AXES3 = ("yaw", "roll", "pitch")
#: the payload's shape when the base params carry none: a uniform box of a small cinema
#: camera with lens, edges along x3, y3, z3 (m); its inertia follows the varied mass
DEFAULT_PAYLOAD_BOX_M = (0.12, 0.08, 0.08)


@dataclass
class CaseSetup:
    """The ingredients of one case before its simulated gimbal is built."""

    params: Any                      # plant.params.GimbalParams
    specs: list[TestSpec]
    noise_scale: float = 1.0
    payload_kg: float = 0.0
    payload_com_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    payload_box_m: tuple[float, float, float] | None = DEFAULT_PAYLOAD_BOX_M
    payload_inertia_kg_m2: Any = None


@dataclass(frozen=True)
class Variable:
    name: str
    unit: str
    nominal: float
    help: str
    apply: Callable[[CaseSetup, float], None]
    integer: bool = False
    lo: float = -math.inf
    hi: float = math.inf


def _scale_friction(term: str, axes: tuple[int, ...]):
    def apply(c: CaseSetup, v: float) -> None:
        fr = list(c.params.friction)
        for i in axes:
            f = fr[i]
            fr[i] = (replace(f, tau_f_pos=f.tau_f_pos * v, tau_f_neg=f.tau_f_neg * v) if term == "coulomb"
                     else replace(f, mu_pos=f.mu_pos * v, mu_neg=f.mu_neg * v))
        c.params = replace(c.params, friction=tuple(fr))
    return apply


def _payload_mass(c: CaseSetup, v: float) -> None:
    c.payload_kg = v


def _payload_com(i: int):
    def apply(c: CaseSetup, v: float) -> None:
        c.payload_com_m[i] = v
    return apply


def _vbat(c: CaseSetup, v: float) -> None:
    c.params = replace(c.params, V_batt=v)


def _armature(c: CaseSetup, v: float) -> None:
    c.params = replace(c.params, armature_kg_m2=tuple(a * v for a in c.params.armature_kg_m2))


def _noise(c: CaseSetup, v: float) -> None:
    c.noise_scale = v


def _encoder_bits(c: CaseSetup, v: float) -> None:
    c.params = replace(c.params, sensors=replace(c.params.sensors, encoder_bits=int(round(v))))


def _gyro_bias(c: CaseSetup, v: float) -> None:
    c.params = replace(c.params, sensors=replace(c.params.sensors, gyro_roll_bias=v, gyro_pitch_bias=v))


def _base_scale(attr: str):
    """Scale the base sine of every stabilise / sweep test (amplitude or frequency)."""
    def apply(c: CaseSetup, v: float) -> None:
        out = []
        for s in c.specs:
            if s.kind not in ("stabilise", "sweep"):
                out.append(s)
                continue
            d = s.as_dict()
            if attr == "amplitude":
                d["amplitude_rad"] = s.amplitude_rad * v
            else:
                d["freq_hz"] = s.freq_hz * v
                d["freqs_hz"] = [f * v for f in s.freqs_hz]
            out.append(TestSpec.from_dict(d))
        c.specs = out
    return apply


def _variables() -> dict[str, Variable]:
    vs = [
        Variable("payload_kg", "kg", 0.0, "camera payload mass on the cradle (GimbalParams.with_payload)",
                 _payload_mass, lo=0.0),
        *(Variable(f"payload_com_{a}_m", "m", 0.0, f"payload CoM offset along {a}3 (frame 3)", _payload_com(i))
          for i, a in enumerate("xyz")),
        Variable("vbat_v", "V", math.nan, "supply voltage (motor drive and $S)", _vbat, lo=1.0, hi=60.0),
        Variable("friction_coulomb_scale", "x", 1.0, "Coulomb friction of all axes x this", _scale_friction(
            "coulomb", (0, 1, 2)), lo=0.0),
        Variable("friction_viscous_scale", "x", 1.0, "viscous friction of all axes x this", _scale_friction(
            "viscous", (0, 1, 2)), lo=0.0),
        *(Variable(f"friction_{t}_scale_{a}", "x", 1.0, f"{t} friction of the {a} joint x this",
                   _scale_friction(t, (i,)), lo=0.0)
          for t in ("coulomb", "viscous") for i, a in enumerate(AXES3)),
        Variable("armature_scale", "x", 1.0, "rotor armature inertia of every joint x this", _armature, lo=0.0),
        Variable("noise_scale", "x", 1.0, "every sensor noise standard deviation x this", _noise, lo=0.0),
        Variable("encoder_bits", "bit", math.nan, "joint encoder resolution", _encoder_bits, integer=True,
                 lo=4, hi=24),
        Variable("gyro_bias_rad_s", "rad/s", math.nan, "gyro bias of the roll and pitch axes", _gyro_bias),
        Variable("base_amp_scale", "x", 1.0, "base-motion amplitude of every stabilise/sweep test x this",
                 _base_scale("amplitude"), lo=0.0),
        Variable("base_freq_scale", "x", 1.0, "base-motion frequency of every stabilise/sweep test x this",
                 _base_scale("frequency"), lo=1e-3),
    ]
    return {v.name: v for v in vs}


#: every quantity ``--vary`` accepts
VARIABLES: dict[str, Variable] = _variables()


@dataclass(frozen=True)
class Vary:
    """One ``--vary NAME=LO:HI:N``."""

    name: str
    lo: float
    hi: float
    n: int
    n_given: bool = True  # False: ``NAME=LO:HI`` (only Latin hypercube sampling may leave N out)

    def values(self) -> list[float]:
        vals = [self.lo] if self.n == 1 else np.linspace(self.lo, self.hi, self.n).tolist()
        # 12 significant digits: the decimal levels meant (0.3, not linspace's 0.30000000000000004)
        return [round(v) if VARIABLES[self.name].integer else float(f"{v:.12g}") for v in vals]


_VARY_RE = re.compile(r"^\s*([a-z_0-9]+)\s*=\s*([^:]+):([^:]+)(?::(\d+))?\s*$")


def parse_vary(text: str) -> Vary:
    """``"payload_kg=0:0.5:6"`` -> :class:`Vary`; ValueError (one line, what is wrong) otherwise.
    ``N`` may be left out for Latin hypercube sampling (it is then 2)."""
    m = _VARY_RE.match(text)
    if m is None:
        raise ValueError(f"--vary {text!r}: expected NAME=LO:HI:N, e.g. payload_kg=0:0.5:6")
    name, lo_s, hi_s, n_s = m.groups()
    if name not in VARIABLES:
        raise ValueError(f"--vary {text!r}: unknown quantity {name!r}; known: {', '.join(VARIABLES)}")
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise ValueError(f"--vary {text!r}: LO and HI must be numbers") from None
    n = int(n_s) if n_s is not None else 2
    var = VARIABLES[name]
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"--vary {text!r}: need finite LO <= HI")
    if lo < var.lo or hi > var.hi:
        raise ValueError(f"--vary {text!r}: {name} must stay within {var.lo:g}..{var.hi:g} {var.unit}")
    if not 1 <= n <= 1000:
        raise ValueError(f"--vary {text!r}: N must be 1..1000")
    return Vary(name, lo, hi, n, n_given=n_s is not None)


def grid_cases(varies: list[Vary]) -> list[dict[str, float]]:
    """Every combination of the values of ``varies`` (the first varies slowest)."""
    cases: list[dict[str, float]] = [{}]
    for v in varies:
        cases = [{**c, v.name: x} for c in cases for x in v.values()]
    return cases


def lhs_cases(varies: list[Vary], samples: int, seed: int) -> list[dict[str, float]]:
    """A Latin hypercube of ``samples`` cases: each variable's range cut into ``samples``
    equal strata, one point drawn in each, the strata shuffled per variable (seeded)."""
    if samples < 1:
        raise ValueError("--samples must be >= 1")
    rng = np.random.default_rng(seed)
    cols = {}
    for v in varies:
        u = (rng.permutation(samples) + rng.random(samples)) / samples
        x = v.lo + u * (v.hi - v.lo)
        cols[v.name] = [round(float(a)) if VARIABLES[v.name].integer else float(a) for a in x]
    return [{name: cols[name][i] for name in cols} for i in range(samples)]


def build_case(base_params, specs: list[TestSpec], case: dict[str, float]) -> CaseSetup:
    """The setup of one case: ``base_params`` and ``specs`` with every value of ``case`` applied
    (payload last, through ``GimbalParams.with_payload``, seed (2.59)-(2.63)): the base params'
    payload with its inertia scaled to the varied mass, or a uniform box of
    :data:`DEFAULT_PAYLOAD_BOX_M` when the base has none)."""
    setup = CaseSetup(base_params.without_payload(), list(specs))
    if base_params.payload is not None:
        setup.payload_kg = float(base_params.payload["mass_kg"])
        setup.payload_com_m = list(base_params.payload["com_m"])
        setup.payload_box_m = None
        setup.payload_inertia_kg_m2 = base_params.payload["inertia_kg_m2"]
    for name, value in case.items():
        VARIABLES[name].apply(setup, value)
    if setup.payload_kg != 0.0:  # with_payload refuses a negative mass
        inertia = setup.payload_inertia_kg_m2
        if inertia is not None and base_params.payload is not None and base_params.payload["mass_kg"] > 0:
            inertia = [[x * setup.payload_kg / base_params.payload["mass_kg"] for x in row] for row in inertia]
        setup.params = setup.params.with_payload(setup.payload_kg, tuple(setup.payload_com_m),
                                                 box_m=setup.payload_box_m if inertia is None else None,
                                                 inertia_kg_m2=inertia)
    return setup
