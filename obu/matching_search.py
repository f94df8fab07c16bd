"""Geometric search of the map matcher (pure, no I/O): a polyline projection from a guess, verified, and boxes
bucketed on a grid. Frame: the road database's local metric frame (x east, y north, metres); headings in radians
counter-clockwise from +x; ``s_m`` arc length along a line, offsets left +.
"""

from __future__ import annotations

import math

import numpy as np

from road_db.geometry import Polyline
from road_db.index import RoadIndex

__all__ = ["BoxGrid", "refine", "segment_boxes"]


def segment_boxes(index: RoadIndex, margin_m: float) -> np.ndarray:
    """``(n, 4)``: ``xmin, ymin, xmax, ymax`` of every centreline segment grown by its section's lane extent and
    ``margin_m``: a point outside them all is farther than that from every segment."""
    rows = []
    for sid in index.section_ids:
        sec = index.section(sid)
        grow = max(abs(la.centre_offset_m) + la.width_m / 2.0 for la in sec.lanes) + margin_m
        for (xa, ya), (xb, yb) in zip(sec.centreline, sec.centreline[1:], strict=False):
            rows.append((min(xa, xb) - grow, min(ya, yb) - grow, max(xa, xb) + grow, max(ya, yb) + grow))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def refine(line: Polyline, x_m: float, y_m: float, s_guess: float) -> tuple[float, float, float]:
    """Project onto a polyline from a guess (Newton), verified; the exact vectorised projection if it did not
    converge (a guess far from the point on a curved line). ``(s_m, offset_m, heading at s_m)``."""
    s_m, off, along, th = line.refine_full(x_m, y_m, s_guess)
    inside = 0.0 <= s_m <= line.length_m
    if (abs(along) > 1e-3 and inside) or abs(off) > 50.0:
        s_m, off = line.project_point(x_m, y_m)
        return s_m, off, line.heading_at(s_m)
    return s_m, off, th


class BoxGrid:
    """Axis-aligned boxes ``(n, 4)``: ``xmin, ymin, xmax, ymax`` (metres), bucketed on a uniform grid so that the
    boxes containing a point are found without testing them all."""

    __slots__ = ("_boxes", "_cell_m", "_cells", "_ox", "_oy")

    def __init__(self, boxes: np.ndarray, cell_m: float = 50.0) -> None:
        self._boxes: list[tuple[float, float, float, float]] = [tuple(b) for b in boxes.tolist()]
        self._cell_m = cell_m
        self._ox = float(boxes[:, 0].min()) if len(boxes) else 0.0
        self._oy = float(boxes[:, 1].min()) if len(boxes) else 0.0
        cells: dict[tuple[int, int], list[int]] = {}
        # the cells of each box's corners: floor((v - origin) / cell), as _cell computes it for a point
        ix = np.floor((boxes[:, [0, 2]] - self._ox) / cell_m).astype(np.int64).tolist()
        iy = np.floor((boxes[:, [1, 3]] - self._oy) / cell_m).astype(np.int64).tolist()
        for k, ((ix0, ix1), (iy0, iy1)) in enumerate(zip(ix, iy, strict=True)):
            for cx in range(ix0, ix1 + 1):
                for cy in range(iy0, iy1 + 1):
                    cells.setdefault((cx, cy), []).append(k)
        self._cells = cells

    def _cell(self, v: float, origin: float) -> int:
        return math.floor((v - origin) / self._cell_m)

    def containing(self, x_m: float, y_m: float) -> list[int]:
        """Indices (ascending) of the boxes that contain the point (edges included)."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return [k for k, (x0, y0, x1, y1) in enumerate(self._boxes) if x0 <= x_m <= x1 and y0 <= y_m <= y1]
        ks = self._cells.get((self._cell(x_m, self._ox), self._cell(y_m, self._oy)), ())
        boxes = self._boxes
        return [k for k in ks if boxes[k][0] <= x_m <= boxes[k][2] and boxes[k][1] <= y_m <= boxes[k][3]]
