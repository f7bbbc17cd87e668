"""``RowLog``: the direct link's raw telemetry and truth log, a growing float64 table of rows.

A row is written in place (by the compiled tick into a reserved slot, or by ``append``), so a
logged tick creates no Python objects; the collector reads spans of it as arrays.  Column 0
is the tick.
"""

from __future__ import annotations

import numpy as np


class RowLog:
    """Rows of ``width`` floats; ``int_cols`` are integers (the tick, duties) when read as tuples."""

    def __init__(self, width: int, int_cols: tuple[int, ...] = (0,), capacity: int = 1024) -> None:
        self.buf = np.empty((capacity, width))
        self.n = 0
        self.int_cols = int_cols

    def __len__(self) -> int:
        return self.n

    def slot(self) -> int:
        """The index of the next row, with room for it (``commit`` once it is written)."""
        if self.n == len(self.buf):
            grown = np.empty((2 * len(self.buf), self.buf.shape[1]))
            grown[:self.n] = self.buf
            self.buf = grown
        return self.n

    def commit(self) -> None:
        self.n += 1

    def append(self, values) -> None:
        i = self.slot()  # first: it may replace self.buf
        self.buf[i] = values
        self.n += 1

    def array(self, lo: int = 0) -> np.ndarray:
        """Rows ``lo`` .. the last (a view)."""
        return self.buf[lo:self.n]

    def search(self, tick: int, lo: int = 0) -> int:
        """The first row from ``lo`` on whose tick is >= ``tick`` (``bisect_left``)."""
        return lo + int(np.searchsorted(self.buf[lo:self.n, 0], tick, side="left"))

    def last_tick(self) -> int:
        return int(self.buf[self.n - 1, 0])

    def rows(self) -> list[tuple]:
        """Every row as a tuple of Python numbers (``int_cols`` as ints)."""
        out = []
        cols = self.int_cols
        for r in self.buf[:self.n].tolist():
            for c in cols:
                r[c] = int(r[c])
            out.append(tuple(r))
        return out
