"""The firmware's gain sets: the factory set (seed Table 3.1, retuned for a stable simulated
gimbal), the seed's two columns, and the non-volatile gain memory.

``factory_gains()`` is what a blank device runs and what ``$DEFAULTS`` restores;
``NvStore`` is the simulated flash behind ``$SAVE`` / ``$LOAD``, in memory or in a JSON file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from protocol.errors import StorageFailed
from protocol.types import AXES, DIRECTIONS, Gain, GainKey, all_gain_keys


def _vel_gains(table: dict[str, tuple[float, float]]) -> dict[GainKey, Gain]:
    out = {}
    for axis in AXES:
        for d, suffix in (("P", "pos"), ("N", "neg")):
            k, ti = table[f"{axis.lower()}_{suffix}"]
            out[GainKey("VEL", axis, d)] = Gain(k, ti, 0.0)
    return out


#: Table 3.1, hardware column (Ti in s), Td = 0
SEED_HARDWARE_VEL = {
    "yaw_pos": (1.5, 0.05), "yaw_neg": (1.5, 0.05), "roll_pos": (0.8, 0.05),
    "roll_neg": (0.4, 0.05), "pitch_pos": (0.08, 0.01), "pitch_neg": (0.07, 0.01),
}
#: Table 3.1, simulation column (the seed's Simulink gains)
SEED_SIMULATION_VEL = {
    "yaw_pos": (1.5, 0.007), "yaw_neg": (1.8, 0.008), "roll_pos": (0.8, 0.02),
    "roll_neg": (0.5, 0.02), "pitch_pos": (0.08, 0.005), "pitch_neg": (0.07, 0.005),
}
#: The factory set's velocity PI: Table 3.1 hardware column except yaw K 1.5 -> 1.0 (no
#: hunting at rest) and pitch K 0.08/0.07 -> 0.2, Ti 0.01 -> 0.05 s (no limit cycle after a
#: move), found by a grid search on the lock-step simulator (docs/test-metrics.md "Factory gains").
FACTORY_VEL = {
    **SEED_HARDWARE_VEL,
    "yaw_pos": (1.0, 0.05), "yaw_neg": (1.0, 0.05), "pitch_pos": (0.2, 0.05), "pitch_neg": (0.2, 0.05),
}
POS_GAIN_FACTORY = 40.0


def _with_pos(vel: dict[str, tuple[float, float]]) -> dict[GainKey, Gain]:
    gains = {GainKey("POS", a, d): Gain(POS_GAIN_FACTORY, 0.0, 0.0) for a in AXES for d in DIRECTIONS}
    gains.update(_vel_gains(vel))
    return dict(sorted(gains.items()))


def factory_gains() -> dict[GainKey, Gain]:
    """The factory set: :data:`FACTORY_VEL` for VEL, position K = 40 (Ti = Td = 0)."""
    return _with_pos(FACTORY_VEL)


def seed_hardware_gains() -> dict[GainKey, Gain]:
    """Table 3.1 hardware values for VEL with position K = 40 (``assets/gains/seed-hardware.toml``)."""
    return _with_pos(SEED_HARDWARE_VEL)


def seed_simulation_gains() -> dict[GainKey, Gain]:
    """Table 3.1 simulation values for VEL with position K = 40 (ERRATA section 4)."""
    return _with_pos(SEED_SIMULATION_VEL)


class NvStore:
    """The simulated non-volatile gain memory, optionally backed by a JSON file.

    ``read()`` returns the stored set or None when empty or invalid (a corrupt or
    out-of-range file is treated like an erased flash page: factory gains are used).

    Raises
    ------
    ValueError
        At construction, one line naming the file: its directory does not exist or is not
        writable, or the path is a directory (so that ``$SAVE`` could never work).
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self._data: dict[str, list[float]] | None = None
        if self.path is not None:
            self._check_path(self.path)
            if self.path.exists():
                try:
                    self._data = json.loads(self.path.read_text())
                except (OSError, ValueError):
                    self._data = None

    @staticmethod
    def _check_path(path: Path) -> None:
        parent = path.parent
        if path.is_dir():
            raise ValueError(f"non-volatile memory file {path}: is a directory")
        if not parent.is_dir():
            raise ValueError(f"non-volatile memory file {path}: directory {parent} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise ValueError(f"non-volatile memory file {path}: directory {parent} is not writable")

    def read(self) -> dict[GainKey, Gain] | None:
        data = self._data
        if not isinstance(data, dict):
            return None
        out: dict[GainKey, Gain] = {}
        try:
            for key in all_gain_keys():
                k, ti, td = (float(v) for v in data[str(key)])
                gain = Gain(k, ti, td)
                gain.check()
                out[key] = gain
        except (KeyError, TypeError, ValueError):
            return None
        return out

    def write(self, gains: dict[GainKey, Gain]) -> None:
        """Store ``gains``; raises :class:`StorageFailed` (and keeps the old contents) if the file
        cannot be written."""
        data = {str(k): [g.K, g.Ti_s, g.Td_s] for k, g in gains.items()}
        if self.path is not None:
            # write-then-rename: a crash mid-write must not leave a half-written "flash"
            tmp = self.path.with_suffix(self.path.suffix + ".tmp")
            try:
                tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
                os.replace(tmp, self.path)
            except OSError as exc:
                raise StorageFailed("SAVE", f"cannot write {self.path}: {exc.strerror or exc}") from None
        self._data = data
