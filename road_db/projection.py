"""Point projection of :class:`road_db.index.RoadIndex`: the global segment arrays, their grid, and the best-section
search behind :meth:`road_db.index.RoadIndex.project` (pure: no I/O, no clocks).

Frames and units: points are in the database's local metric frame (x east, y north, metres; headings in radians
counter-clockwise from +x). A projection gives ``s_m``, the arc length along a section's reference line from its first
point, and ``offset_m``, the signed lateral distance from it (positive to the left), both in metres.

Search: every section's reference line is cut into its segments, concatenated in database order into global arrays.
A uniform grid of ``_GRID_CELL_M`` cells lists, per cell, the segments that a point of the cell within
``_GRID_NEAR_M`` of some section's lanes can project onto (a long segment only in the cells along it, and one too
long even for that in a short list checked for every point); a point whose best grid candidate is farther than that
falls back to all segments. Each candidate section is scored by :func:`_lane_cost` plus a heading penalty.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from road_db.geometry import FloatArray
from road_db.section_entry import S_TOL_M, SectionEntry, lane_in

#: Heading penalty of :meth:`road_db.index.RoadIndex.project`: ``HEADING_PENALTY_M * (1 - cos Δheading) / 2`` metres.
HEADING_PENALTY_M = 5.0
_GRID_CELL_M = 20.0
_GRID_NEAR_M = 5.0
_GRID_BOX_CELLS = 1024  # a segment whose buffered box spans more cells is gridded along its corridor only
_GRID_MAX_CELLS = 1 << 17  # a segment whose corridor spans more cells is not gridded: checked for every point
_BOUND_SLACK_M = 1e-6  # rounding allowance of Projector.best's cost lower bound (metres; the rounding is ~1e-12)

#: A candidate: ``(cost, geometric cost, entry, s guess)`` (metres, metres, section, metres along it).
_Candidate = tuple[float, float, SectionEntry, float]


@dataclass(frozen=True, slots=True)
class Projection:
    """A point projected onto a section: ``s_m`` along it, ``offset_m`` from the reference line (left +).

    ``lane_id`` is the lane whose band contains the offset at ``s_m`` (None if off the lanes, e.g. inside an
    intersection or on the shoulder); ``distance_m`` is the distance from the point to the reference line point.
    """

    section_id: str
    s_m: float
    offset_m: float
    lane_id: str | None
    distance_m: float


def _lane_cost(entry: SectionEntry, s_m: float, offset_m: float) -> float:
    """Distance (metres) from a point at ``(s, offset)`` to the section's drivable lanes."""
    length = entry.line.length_m
    over = -s_m if s_m < 0.0 else (s_m - length if s_m > length else 0.0)
    s_c = min(max(s_m, 0.0), length)
    bands = [b for b in entry.bands if b.start_s_m - S_TOL_M <= s_c <= b.end_s_m + S_TOL_M] or entry.bands
    lateral = min(0.0 if b.lo_m <= offset_m <= b.hi_m else min(abs(offset_m - b.lo_m), abs(offset_m - b.hi_m))
                  for b in bands)
    return math.hypot(over, lateral)


def _corridor_cells(a: FloatArray, b: FloatArray, r: float, origin: tuple[float, float],
                    max_cells: int) -> list[tuple[int, int]] | None:
    """The cells that may hold a point within ``r`` of segment ``a``-``b``, walked along its major axis (a
    superset of its capsule, a subset of its buffered box); None if that would be more than ``~max_cells``."""
    major = 0 if abs(b[0] - a[0]) >= abs(b[1] - a[1]) else 1
    minor = 1 - major
    o_maj, o_min = origin[major], origin[minor]
    m_lo, m_hi = min(a[major], b[major]), max(a[major], b[major])
    c0 = math.floor((m_lo - r - o_maj) / _GRID_CELL_M)
    c1 = math.floor((m_hi + r - o_maj) / _GRID_CELL_M)
    if (c1 - c0 + 1) * (3.0 + 4.0 * r / _GRID_CELL_M) > max_cells:
        return None
    slope = (b[minor] - a[minor]) / (b[major] - a[major])
    col = np.arange(c0, c1 + 1)
    # segment points whose major coordinate is within r of the column (a point within r of the segment is
    # within r of such a point on both axes): their minor range, buffered by r, bounds the column's cells
    s_lo = np.maximum(o_maj + col * _GRID_CELL_M - r, m_lo)
    s_hi = np.minimum(o_maj + (col + 1) * _GRID_CELL_M + r, m_hi)
    v_lo = a[minor] + (s_lo - a[major]) * slope
    v_hi = a[minor] + (s_hi - a[major]) * slope
    slack = r + 1e-6 * (1.0 + abs(a[minor]) + abs(b[minor]))  # rounding allowance
    r0 = np.floor((np.minimum(v_lo, v_hi) - slack - o_min) / _GRID_CELL_M).astype(int)
    r1 = np.floor((np.maximum(v_lo, v_hi) + slack - o_min) / _GRID_CELL_M).astype(int)
    out: list[tuple[int, int]] = []
    for c, lo_c, hi_c in zip(col.tolist(), r0.tolist(), r1.tolist(), strict=True):
        out.extend(((c, v) if major == 0 else (v, c)) for v in range(lo_c, hi_c + 1))
    return out


def _build_grid(a: FloatArray, u: FloatArray, seg_len: FloatArray, sec_of: np.ndarray,
                entries: Sequence[SectionEntry]) -> tuple[tuple[float, float], dict[tuple[int, int], np.ndarray],
                                                          np.ndarray]:
    """Uniform grid: cell -> global indices of segments within ``extent + _GRID_NEAR_M`` of the cell, and the
    segments too long to grid in about ``_GRID_MAX_CELLS`` cells (candidates everywhere).

    A segment whose buffered box spans at most ``_GRID_BOX_CELLS`` cells is listed in all of them; a longer one
    only in the cells of its corridor (:func:`_corridor_cells`), or, if even that is too many, in none.
    """
    b = a + u * seg_len[:, None]
    # A point within _GRID_NEAR_M of a section's lanes (overshoot beyond its ends included) is within
    # extent + _GRID_NEAR_M of the segment it projects onto: buffer each segment's box by that much.
    buf = np.array([entries[k].extent_m for k in sec_of]) + _GRID_NEAR_M
    lo = np.minimum(a, b) - buf[:, None]
    hi = np.maximum(a, b) + buf[:, None]
    origin = (float(lo[:, 0].min()), float(lo[:, 1].min()))
    cells: dict[tuple[int, int], list[int]] = {}
    ix0 = np.floor((lo[:, 0] - origin[0]) / _GRID_CELL_M).astype(int)
    iy0 = np.floor((lo[:, 1] - origin[1]) / _GRID_CELL_M).astype(int)
    ix1 = np.floor((hi[:, 0] - origin[0]) / _GRID_CELL_M).astype(int)
    iy1 = np.floor((hi[:, 1] - origin[1]) / _GRID_CELL_M).astype(int)
    n_box = (ix1 - ix0 + 1).astype(float) * (iy1 - iy0 + 1).astype(float)
    always: list[int] = []
    for g in range(len(a)):
        if n_box[g] <= _GRID_BOX_CELLS:
            for ix in range(ix0[g], ix1[g] + 1):
                for iy in range(iy0[g], iy1[g] + 1):
                    cells.setdefault((ix, iy), []).append(g)
            continue
        corridor = _corridor_cells(a[g], b[g], float(buf[g]), origin, _GRID_MAX_CELLS)
        if corridor is None:
            always.append(g)
            continue
        for key in corridor:
            cells.setdefault(key, []).append(g)
    grid = {}
    for key, idx in cells.items():
        arr = np.array(sorted(idx), dtype=np.intp)
        arr.setflags(write=False)
        grid[key] = arr
    always_arr = np.array(always, dtype=np.intp)
    always_arr.setflags(write=False)
    return origin, grid, always_arr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Projector:
    """The segments of every section (database order) and their grid; immutable, build with :meth:`build`."""

    entries: tuple[SectionEntry, ...]  # database order; a segment's section index points here
    seg_range: Mapping[str, tuple[int, int]]  # section id -> (first global segment index, one past the last)
    # global segment arrays: start point, unit direction, clamp range of the along-segment coordinate, start s
    seg_a: FloatArray
    seg_u: FloatArray
    seg_lo: FloatArray
    seg_hi: FloatArray
    seg_s: FloatArray
    seg_sec: np.ndarray
    grid_origin: tuple[float, float]
    grid: Mapping[tuple[int, int], np.ndarray]
    grid_always: np.ndarray  # segments in no grid cell (too long to grid): candidates in every cell
    sec_extent: FloatArray  # per section (database order): extent_m

    @classmethod
    def build(cls, entries: Sequence[SectionEntry]) -> Projector:
        """Cut the sections' reference lines (``entries`` in database order) into segments and grid them."""
        seg_a, seg_u, seg_lo, seg_hi, seg_s, seg_sec, seg_len = [], [], [], [], [], [], []
        seg_range: dict[str, tuple[int, int]] = {}
        n_seg = 0
        for k, entry in enumerate(entries):
            line = entry.line
            pts = line.points
            m = len(pts) - 1
            d = np.diff(pts, axis=0)
            ln = np.hypot(d[:, 0], d[:, 1])
            lo = np.zeros(m)
            hi = ln.copy()
            lo[0], hi[-1] = -np.inf, np.inf
            seg_a.append(pts[:-1])
            seg_u.append(d / ln[:, None])
            seg_lo.append(lo)
            seg_hi.append(hi)
            seg_s.append(line.s_vertices_m[:-1])
            seg_sec.append(np.full(m, k))
            seg_len.append(ln)
            seg_range[entry.section.id] = (n_seg, n_seg + m)
            n_seg += m
        a = np.concatenate(seg_a)
        u = np.concatenate(seg_u)
        sec_of = np.concatenate(seg_sec)
        origin, grid, always = _build_grid(a, u, np.concatenate(seg_len), sec_of, entries)
        lo_all, hi_all, s_all = np.concatenate(seg_lo), np.concatenate(seg_hi), np.concatenate(seg_s)
        for arr in (a, u, sec_of, lo_all, hi_all, s_all):
            arr.setflags(write=False)
        return cls(
            entries=tuple(entries), seg_range=MappingProxyType(seg_range),
            seg_a=a, seg_u=u, seg_lo=lo_all, seg_hi=hi_all, seg_s=s_all, seg_sec=sec_of,
            grid_origin=origin, grid=MappingProxyType(grid), grid_always=always,
            sec_extent=np.array([e.extent_m for e in entries], dtype=np.float64),
        )

    def project(self, x_m: float, y_m: float, heading_rad: float | None, max_distance_m: float) -> Projection | None:
        """:meth:`road_db.index.RoadIndex.project` over every section: the point's grid cell, else all segments."""
        cell = (math.floor((x_m - self.grid_origin[0]) / _GRID_CELL_M),
                math.floor((y_m - self.grid_origin[1]) / _GRID_CELL_M))
        idx = self.grid.get(cell)
        if len(self.grid_always):
            idx = self.grid_always if idx is None else np.union1d(idx, self.grid_always)
        if idx is not None:
            found = self.best(x_m, y_m, heading_rad, idx)
            if found is not None and found[0] <= _GRID_NEAR_M:
                return self._finish(x_m, y_m, found, max_distance_m)
        return self._project_over(x_m, y_m, heading_rad, np.arange(len(self.seg_a)), max_distance_m)

    def project_on(self, x_m: float, y_m: float, heading_rad: float | None, section_ids: list[str],
                   max_distance_m: float) -> Projection | None:
        """:meth:`road_db.index.RoadIndex.project` among ``section_ids`` (known IDs, checked by the caller)."""
        parts = [np.arange(*self.seg_range[i]) for i in section_ids]
        idx = np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp)
        return self._project_over(x_m, y_m, heading_rad, idx, max_distance_m)

    def _project_over(self, x_m: float, y_m: float, heading_rad: float | None, idx: np.ndarray,
                      max_distance_m: float) -> Projection | None:
        found = self.best(x_m, y_m, heading_rad, idx)
        return None if found is None else self._finish(x_m, y_m, found, max_distance_m)

    def best(self, x_m: float, y_m: float, heading_rad: float | None, idx: np.ndarray) -> _Candidate | None:
        """Best candidate among segments ``idx`` (sorted by section): ``(cost, geometric cost, entry, s guess)``.

        Each section's candidate is its nearest segment; the first section (in ``idx`` order) of least cost wins.
        Sections are scored in the order of a lower bound of their cost, ``|offset| - extent_m`` (the point is at
        least that far from the lanes), and those whose bound exceeds the best cost found are skipped: the same
        winner as scoring them all (:meth:`best_exhaustive`), without scoring the far ones.
        """
        if len(idx) == 0:
            return None
        near = self._nearest(x_m, y_m, idx)
        u, rx, ry, d2 = near[1], near[2], near[3], near[5]
        sec: np.ndarray = near[6]  # section indices (integers)
        bounds = np.flatnonzero(np.diff(sec)) + 1
        starts = np.concatenate(([0], bounds))
        finite = math.isfinite(x_m) and math.isfinite(y_m) and (heading_rad is None or math.isfinite(heading_rad))
        if not finite or not np.all(np.isfinite(d2)):
            return self.best_exhaustive(x_m, y_m, heading_rad, idx)
        # each section's first nearest segment (np.argmin per group)
        mins = np.minimum.reduceat(d2, starts)
        hit = np.flatnonzero(d2 == np.repeat(mins, np.diff(np.append(starts, len(idx)))))
        first = hit[np.concatenate(([True], sec[hit[1:]] != sec[hit[:-1]]))]
        off = u[first, 0] * ry[first] - u[first, 1] * rx[first]
        lower = np.abs(off) - self.sec_extent[sec[first]]
        best_cost = math.inf
        scored: list[tuple[int, _Candidate]] = []
        for g in np.argsort(lower, kind="stable").tolist():
            if lower[g] > best_cost + _BOUND_SLACK_M:
                break
            cand = self._score(heading_rad, idx, near, int(first[g]))
            scored.append((g, cand))
            best_cost = min(best_cost, cand[0])
        return min((item for item in scored if item[1][0] == best_cost), key=lambda item: item[0])[1]

    def _nearest(self, x_m: float, y_m: float, idx: np.ndarray) -> tuple[FloatArray, ...]:
        """Per segment of ``idx``: ``(a, u, rx, ry, t, d2, section index)``, start point, direction, the point
        relative to the start, its clamped along-segment coordinate and squared distance to the segment."""
        a = self.seg_a[idx]
        u = self.seg_u[idx]
        rx = x_m - a[:, 0]
        ry = y_m - a[:, 1]
        t = np.clip(rx * u[:, 0] + ry * u[:, 1], self.seg_lo[idx], self.seg_hi[idx])
        dx = rx - t * u[:, 0]
        dy = ry - t * u[:, 1]
        return a, u, rx, ry, t, dx * dx + dy * dy, self.seg_sec[idx]

    def _score(self, heading_rad: float | None, idx: np.ndarray, near: tuple[FloatArray, ...], k: int) -> _Candidate:
        """``(cost, geometric cost, entry, s guess)`` of the candidate segment ``idx[k]`` (``near``: _nearest's)."""
        _, u, rx, ry, t, _, sec = near
        entry = self.entries[int(sec[k])]
        s_guess = float(self.seg_s[idx[k]] + t[k])
        offset = float(u[k, 0] * ry[k] - u[k, 1] * rx[k])
        geo = _lane_cost(entry, s_guess, offset)
        cost = geo
        if heading_rad is not None:
            road = entry.line.heading_at(min(max(s_guess, 0.0), entry.line.length_m))
            cost += HEADING_PENALTY_M * 0.5 * (1.0 - math.cos(heading_rad - road))
        return cost, geo, entry, s_guess

    def best_exhaustive(self, x_m: float, y_m: float, heading_rad: float | None,
                        idx: np.ndarray) -> _Candidate | None:
        """:meth:`best` scoring every section (the reference; used for non-finite input)."""
        if len(idx) == 0:
            return None
        near = self._nearest(x_m, y_m, idx)
        d2, sec = near[5], near[6]
        bounds = np.flatnonzero(np.diff(sec)) + 1
        starts = [0, *bounds.tolist()]
        ends = [*bounds.tolist(), len(idx)]
        best: _Candidate | None = None
        for g0, g1 in zip(starts, ends, strict=True):
            cand = self._score(heading_rad, idx, near, g0 + int(np.argmin(d2[g0:g1])))
            if best is None or cand[0] < best[0]:
                best = cand
        return best

    def _finish(self, x_m: float, y_m: float, found: _Candidate, max_distance_m: float) -> Projection | None:
        _, geo, entry, s_guess = found
        if geo > max_distance_m:
            return None
        s_m, offset_m = entry.line.refine(x_m, y_m, s_guess)
        px, py = entry.line.point_at(s_m)
        lane = lane_in(entry, s_m, offset_m)
        return Projection(entry.section.id, s_m, offset_m, None if lane is None else lane.id,
                          math.hypot(x_m - px, y_m - py))
