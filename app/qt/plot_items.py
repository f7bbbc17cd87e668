"""The plot panel's graphics items: a lean curve that paints one cached polyline with the
bounds it was told, an axis that keeps its bounding rect while its geometry holds, and
legend entries that come and go with their curve."""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QRectF
from PySide6.QtGui import QPainter
from PySide6.QtWidgets import QGraphicsItem


class Curve(pg.PlotCurveItem):
    """A bare curve given its data with their bounds and its pixel size (the panel has all
    three from the decimation and the view), so neither setting data nor the scene's
    bounding-rect queries make a pass over the arrays or map pixels through the view."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self._bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
        self._pad = (0.0, 0.0)
        self._rect: QRectF | None = None
        self._poly = None
        self._poly_buf = None

    def set_curve(self, x: np.ndarray, y: np.ndarray, y_lo: float, y_hi: float, pad: tuple[float, float]) -> None:
        """New data (float arrays of one length; ``y_lo``/``y_hi`` their finite min and max, or
        NaN) and the size of 2 px in data units, for the bounding rect."""
        ok = x.size and math.isfinite(y_lo) and math.isfinite(y_hi)
        self._bounds = ((float(x[0]), float(x[-1])), (y_lo, y_hi)) if ok else None
        self._pad = pad
        # what PlotCurveItem.updateData does for plain 1-D float data, without its option parsing
        # and without telling the view box (its auto-range is off: the panel scales Y itself)
        self.xData, self.yData = x, y
        self.invalidateBounds()
        self.prepareGeometryChange()
        self.path = self.fillPath = self._fillPathList = self._mouseShape = None
        self._lineSegmentsRendered = False
        self._poly = None
        self.update()

    def paint(self, p, opt, widget) -> None:
        """One polyline, 1 px, not antialiased (PlotCurveItem's own paint for data with gaps)."""
        x = self.xData
        if self._bounds is None or x is None or len(x) == 0:
            super().paint(p, opt, widget)
            return
        if self._poly is None:
            n = len(x)
            if self._poly_buf is None or len(self._poly_buf[0]) != n:  # reused while the length holds
                poly = pg.functions.create_qpolygonf(n)
                self._poly_buf = (poly, pg.functions.ndarray_from_qpolygonf(poly))
            poly, xy = self._poly_buf
            xy[:, 0] = x
            xy[:, 1] = self.yData
            self._poly = poly
        p.setRenderHint(QPainter.RenderHint.Antialiasing, False)
        p.setPen(self.opts["pen"])
        p.drawPolyline(self._poly)

    @property
    def pad(self) -> tuple[float, float]:
        return self._pad

    def set_pad(self, pad: tuple[float, float]) -> None:
        if pad != self._pad:
            self.prepareGeometryChange()
            self._pad = pad
            self._rect = None

    def invalidateBounds(self) -> None:  # noqa: N802 (pyqtgraph's name)
        super().invalidateBounds()
        self._rect = None

    def dataBounds(self, ax, frac=1.0, orthoRange=None):  # noqa: N802, N803 (pyqtgraph's names)
        if self._bounds is not None and frac >= 1.0 and orthoRange is None:
            return self._bounds[ax]
        return super().dataBounds(ax, frac, orthoRange)

    def boundingRect(self) -> QRectF:  # noqa: N802 (Qt's name)
        if self._bounds is None:
            return super().boundingRect()
        if self._rect is None:
            (x0, x1), (y0, y1) = self._bounds
            px, py = self._pad
            self._rect = QRectF(x0 - px, y0 - py, x1 - x0 + 2 * px, y1 - y0 + 2 * py)
        return self._rect


class Axis(pg.AxisItem):
    """An axis whose bounding rect (its own area, and the view under it for the grid lines) is
    kept while neither geometry changes: the scene asks for it several times per paint."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._br_key: tuple | None = None
        self._br = QRectF()

    def boundingRect(self) -> QRectF:  # noqa: N802 (Qt's name)
        view = self.linkedView()
        key = (self.geometry(), None if view is None else view.geometry(), self.grid)
        if key != self._br_key:
            self._br = super().boundingRect()
            self._br_key = key
        return self._br


def list_in_legend(legend: pg.LegendItem, curve, label: str, listed: bool) -> None:
    """Add ``curve`` to ``legend`` (its entry blitted from a cache, as the panel's other
    entries) or remove it; nothing when it is already so."""
    present = any(sample.item is curve for sample, _ in legend.items)
    if listed and not present:
        legend.addItem(curve, label)
        for item in legend.items[-1]:
            item.setCacheMode(QGraphicsItem.CacheMode.DeviceCoordinateCache)
    elif present and not listed:
        legend.removeItem(curve)
