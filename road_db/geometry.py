"""Polyline geometry for reference lines and turn paths (pure, numpy).

Frame and units: points ``(x_m, y_m)`` in the database's local metric frame (x east, y north, metres); headings in
radians counter-clockwise from +x; curvature in 1/m, positive when the line turns left; lateral offsets in metres,
positive to the left of the direction of travel; ``s_m`` is the arc length from the first point.

The continuous model of a polyline used everywhere in the package
-----------------------------------------------------------------
* **Position** ``P(s)`` is piecewise linear: the polyline itself, extended along the first segment for ``s < 0`` and
  along the last segment for ``s > length``.
* **Heading** ``θ(s)`` is continuous: each segment's direction is attached to the segment's midpoint and ``θ`` is
  linearly interpolated between consecutive midpoints (constant before the first and after the last midpoint).
  A vehicle simulator therefore never sees a heading step at a vertex.
* **Curvature** ``κ(s) = dθ/ds`` is piecewise constant between segment midpoints (0 before the first and after the
  last). On a circle sampled with chord ``c`` it equals ``2 asin(c / 2R) / c``, i.e. ``1/R`` to ``c²/24R²``.
* **Offset poses** are ``P(s) + offset · n(θ(s))`` with the left normal ``n = (-sin θ, cos θ)``;
  :meth:`Polyline.project` inverts exactly this map (segment-wise nearest point, then Newton steps), so a pose and
  its projection round-trip to well under a millimetre.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from road_db.models import GeodeticOrigin

FloatArray = npt.NDArray[np.float64]

#: Consecutive points closer than this are treated as one (zero-length segments are dropped).
MIN_SEGMENT_M = 1e-9
_NEWTON_STEPS = 3
_CHUNK_ENTRIES = 2_000_000


def as_points(points: Sequence[tuple[float, float]] | FloatArray) -> FloatArray:
    """Points as an ``(N, 2)`` float array; raises ``ValueError`` for any other shape or non-finite values."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"expected an (N, 2) array of points, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points contain NaN or infinity")
    return arr


def segment_lengths_m(points: Sequence[tuple[float, float]] | FloatArray) -> FloatArray:
    """Length of each segment of a polyline, metres (``N - 1`` values)."""
    pts = as_points(points)
    return np.asarray(np.hypot(*np.diff(pts, axis=0).T), dtype=np.float64)


def polyline_length_m(points: Sequence[tuple[float, float]] | FloatArray) -> float:
    """Arc length of a polyline, metres (0 for fewer than two points)."""
    if len(points) < 2:
        return 0.0
    return float(segment_lengths_m(points).sum())


def vertex_curvatures(points: Sequence[tuple[float, float]] | FloatArray) -> FloatArray:
    """Curvature (1/m, left +) at each interior vertex: the inverse radius of the circle through it and its neighbours.

    Returns ``N - 2`` values (the Menger curvature ``4·area / (|ab| |bc| |ca|)``, signed); 0 where points coincide.
    """
    pts = as_points(points)
    if len(pts) < 3:
        return np.zeros(0)
    a, b, c = pts[:-2], pts[1:-1], pts[2:]
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    denom = np.hypot(*ab.T) * np.hypot(*bc.T) * np.hypot(*ca.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(denom > 0.0, 2.0 * cross / np.where(denom > 0.0, denom, 1.0), 0.0)
    return np.asarray(k, dtype=np.float64)


def self_intersections(
    points: Sequence[tuple[float, float]] | FloatArray, tol_m: float = 1e-9
) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``, of segments of a polyline that intersect or overlap.

    Adjacent segments (which share a vertex) count only when the line folds back onto itself. Zero-length segments
    are ignored (report those separately).
    """
    pts = as_points(points)
    if len(pts) < 3:
        return []
    a, b = pts[:-1], pts[1:]
    keep = np.hypot(*(b - a).T) > MIN_SEGMENT_M
    idx = np.flatnonzero(keep)
    a, b = a[keep], b[keep]
    n = len(a)
    found: list[tuple[int, int]] = []
    d = b - a
    # Consecutive segments (after dropping zero-length ones) share a vertex: they count only when folding back.
    for k in range(n - 1):
        cross = d[k, 0] * d[k + 1, 1] - d[k, 1] * d[k + 1, 0]
        dot = d[k, 0] * d[k + 1, 0] + d[k, 1] * d[k + 1, 1]
        if dot < 0.0 and abs(cross) <= 1e-9 * abs(dot):
            found.append((int(idx[k]), int(idx[k + 1])))
    lo, hi = np.minimum(a, b), np.maximum(a, b)

    def orient(p: FloatArray, q: FloatArray, dq: FloatArray) -> FloatArray:
        rel = p - q
        return np.asarray(dq[..., 0] * rel[..., 1] - dq[..., 1] * rel[..., 0], dtype=np.float64)

    rows_per_chunk = max(1, _CHUNK_ENTRIES // max(n, 1))
    for r0 in range(0, n, rows_per_chunk):
        r1 = min(n, r0 + rows_per_chunk)
        ai, bi, di = a[r0:r1, None, :], b[r0:r1, None, :], d[r0:r1, None, :]
        aj, bj, dj = a[None, :, :], b[None, :, :], d[None, :, :]
        bbox = np.all((lo[r0:r1, None, :] <= hi[None, :, :] + tol_m) & (lo[None, :, :] <= hi[r0:r1, None, :] + tol_m),
                      axis=2)
        o1, o2 = orient(aj, ai, di), orient(bj, ai, di)
        o3, o4 = orient(ai, aj, dj), orient(bi, aj, dj)
        hit = bbox & (o1 * o2 <= tol_m) & (o3 * o4 <= tol_m)
        ii, jj = np.nonzero(hit)
        for i_local, j in zip(ii.tolist(), jj.tolist(), strict=True):
            i = r0 + i_local
            if j > i + 1:
                found.append((int(idx[i]), int(idx[j])))
    return sorted(set(found))


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class Polyline:
    """An immutable polyline with the continuous position/heading/curvature model described in the module doc.

    Consecutive duplicate points are dropped; at least two distinct points are required (``ValueError``).
    """

    __slots__ = ("_kappa", "_kappa_list", "_n_seg", "_s_list", "_s_mid", "_s_mid_list", "_seg_len", "_theta",
                 "_theta_list", "_u", "_u_list", "_xy", "_xy_list", "length_m")

    def __init__(self, points: Sequence[tuple[float, float]] | FloatArray) -> None:
        pts = as_points(points)
        if len(pts) < 2:
            raise ValueError(f"a polyline needs at least two points, got {len(pts)}")
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > MIN_SEGMENT_M
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a polyline needs at least two distinct points (all points coincide)")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        s = np.concatenate(([0.0], np.cumsum(seg_len)))
        theta = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        s_mid = s[:-1] + 0.5 * seg_len
        kappa = np.diff(theta) / np.diff(s_mid) if len(theta) > 1 else np.zeros(0)
        for arr in (pts, seg_len, s, theta, s_mid, kappa):
            arr.setflags(write=False)
        self._xy: FloatArray = pts
        self._seg_len: FloatArray = seg_len
        self._u: FloatArray = seg / seg_len[:, None]
        self._u.setflags(write=False)
        self._theta: FloatArray = theta
        self._s_mid: FloatArray = s_mid
        self._kappa: FloatArray = kappa
        self.length_m: float = float(s[-1])
        self._s_list: list[float] = s.tolist()
        self._s_mid_list: list[float] = s_mid.tolist()
        self._theta_list: list[float] = theta.tolist()
        self._xy_list: list[tuple[float, float]] = [(float(x), float(y)) for x, y in pts]
        # the scalar queries read plain floats (the same values as the arrays): numpy item access is slow
        self._u_list: list[tuple[float, float]] = [(float(ux), float(uy)) for ux, uy in self._u]
        self._kappa_list: list[float] = kappa.tolist()
        self._n_seg = len(seg_len)

    # -- read-only views ---------------------------------------------------------------------------------------
    @property
    def points(self) -> FloatArray:
        """The vertices, ``(N, 2)`` metres (read-only)."""
        return self._xy

    @property
    def s_vertices_m(self) -> FloatArray:
        """Arc length at each vertex, metres (read-only)."""
        return np.asarray(self._s_list)

    @property
    def segment_headings_rad(self) -> FloatArray:
        """Direction of each segment (unwrapped), radians."""
        return self._theta

    # -- scalar queries (pure python: fast for one value) ---------------------------------------------------------
    def _segment_of(self, s_m: float) -> int:
        return min(max(bisect_right(self._s_list, s_m) - 1, 0), self._n_seg - 1)

    def point_at(self, s_m: float) -> tuple[float, float]:
        """``P(s)``: the point at arc length ``s_m`` (extrapolated along the end segments outside ``[0, length]``)."""
        i = min(max(bisect_right(self._s_list, s_m) - 1, 0), self._n_seg - 1)
        x0, y0 = self._xy_list[i]
        ux, uy = self._u_list[i]
        ds = s_m - self._s_list[i]
        return x0 + ds * ux, y0 + ds * uy

    def heading_at(self, s_m: float) -> float:
        """``θ(s)``, radians in ``(-π, π]``: continuous, interpolated between segment midpoints."""
        return _wrap(self._heading_unwrapped(s_m))

    def _heading_unwrapped(self, s_m: float) -> float:
        mids = self._s_mid_list
        if s_m <= mids[0]:
            return self._theta_list[0]
        if s_m >= mids[-1]:
            return self._theta_list[-1]
        j = bisect_right(mids, s_m) - 1
        f = (s_m - mids[j]) / (mids[j + 1] - mids[j])
        return self._theta_list[j] + f * (self._theta_list[j + 1] - self._theta_list[j])

    def curvature_at(self, s_m: float) -> float:
        """``κ(s) = dθ/ds``, 1/m, left positive (0 before the first and after the last segment midpoint)."""
        mids = self._s_mid_list
        if s_m < mids[0] or s_m >= mids[-1]:
            return 0.0
        return self._kappa_list[bisect_right(mids, s_m) - 1]

    def pose_at(self, s_m: float, offset_m: float = 0.0) -> tuple[float, float, float]:
        """``(x_m, y_m, heading_rad)`` at arc length ``s_m`` and lateral offset ``offset_m`` (left +)."""
        x, y = self.point_at(s_m)
        th = self._heading_unwrapped(s_m)
        if offset_m:
            x -= offset_m * math.sin(th)
            y += offset_m * math.cos(th)
        return x, y, _wrap(th)

    def refine(self, x_m: float, y_m: float, s_m: float) -> tuple[float, float]:
        """Newton-refine a projection guess ``s_m`` of point ``(x_m, y_m)``; returns ``(s_m, offset_m)``."""
        s_m, off, _, _ = self.refine_full(x_m, y_m, s_m)
        return s_m, off

    def refine_full(self, x_m: float, y_m: float, s_m: float) -> tuple[float, float, float, float]:
        """:meth:`refine` with what a caller checks it by: ``(s_m, offset_m, along_m, heading_rad)``, the along-track
        residual ``(p - P(s)) · t(θ(s))`` and ``θ(s)`` (wrapped, as :meth:`heading_at`) at the refined ``s_m``.

        The loop is :meth:`point_at`, :meth:`_heading_unwrapped` and :meth:`curvature_at` written out (the same
        operations, sharing the searches), and so is the final evaluation (with :func:`_wrap`)."""
        s_list, xy, u, n_last = self._s_list, self._xy_list, self._u_list, self._n_seg - 1
        mids, thl, kap = self._s_mid_list, self._theta_list, self._kappa_list
        m0, m1 = mids[0], mids[-1]
        off = 0.0
        # min/max written as comparisons (the same values, NaN included: max(d, 0.1) keeps a NaN d)
        for _ in range(_NEWTON_STEPS):
            i = bisect_right(s_list, s_m) - 1
            if i < 0:
                i = 0
            elif i > n_last:
                i = n_last
            x0, y0 = xy[i]
            ux, uy = u[i]
            ds = s_m - s_list[i]
            px, py = x0 + ds * ux, y0 + ds * uy
            if m0 < s_m < m1:
                j = bisect_right(mids, s_m) - 1
                f = (s_m - mids[j]) / (mids[j + 1] - mids[j])
                th = thl[j] + f * (thl[j + 1] - thl[j])
                kappa = kap[j]
            elif s_m >= m1:  # (not NaN)
                th, kappa = thl[-1], 0.0
            else:
                th = self._heading_unwrapped(s_m)
                kappa = self.curvature_at(s_m)
            c, sn = math.cos(th), math.sin(th)
            rx, ry = x_m - px, y_m - py
            along = rx * c + ry * sn
            off = -rx * sn + ry * c
            denom = 1.0 - kappa * off
            if denom < 0.1:
                denom = 0.1
            s_m += along / denom
            if abs(along) < 1e-7:
                break
        i = bisect_right(s_list, s_m) - 1
        if i < 0:
            i = 0
        elif i > n_last:
            i = n_last
        x0, y0 = xy[i]
        ux, uy = u[i]
        ds = s_m - s_list[i]
        px, py = x0 + ds * ux, y0 + ds * uy
        # _heading_unwrapped and _wrap written out
        if s_m <= m0:
            th = thl[0]
        elif s_m >= m1:
            th = thl[-1]
        else:
            j = bisect_right(mids, s_m) - 1
            f = (s_m - mids[j]) / (mids[j + 1] - mids[j])
            th = thl[j] + f * (thl[j + 1] - thl[j])
        off = -(x_m - px) * math.sin(th) + (y_m - py) * math.cos(th)
        th_w = (th + math.pi) % (2.0 * math.pi) - math.pi
        along = (x_m - px) * math.cos(th_w) + (y_m - py) * math.sin(th_w)
        return s_m, off, along, th_w

    def project_point(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Project one point: ``(s_m, offset_m)`` (see :meth:`project`)."""
        s, off = self.project(np.array([[x_m, y_m]]))
        return float(s[0]), float(off[0])

    # -- vectorised queries -----------------------------------------------------------------------------------
    def points_at(self, s_m: FloatArray) -> FloatArray:
        """``P(s)`` for an array of arc lengths: ``(N, 2)``."""
        s = np.asarray(s_m, dtype=np.float64)
        s_v = np.asarray(self._s_list)
        i = np.clip(np.searchsorted(s_v, s, side="right") - 1, 0, len(self._seg_len) - 1)
        return np.asarray(self._xy[i] + (s - s_v[i])[:, None] * self._u[i], dtype=np.float64)

    def headings_at(self, s_m: FloatArray, *, wrap: bool = True) -> FloatArray:
        """``θ(s)`` for an array of arc lengths (wrapped to ``[-π, π)`` unless ``wrap=False``)."""
        th = np.interp(np.asarray(s_m, dtype=np.float64), self._s_mid, self._theta)
        return np.asarray((th + np.pi) % (2 * np.pi) - np.pi if wrap else th, dtype=np.float64)

    def curvatures_at(self, s_m: FloatArray) -> FloatArray:
        """``κ(s)`` for an array of arc lengths, 1/m."""
        s = np.asarray(s_m, dtype=np.float64)
        if len(self._kappa) == 0:
            return np.zeros_like(s)
        j = np.searchsorted(self._s_mid, s, side="right") - 1
        inside = (j >= 0) & (j < len(self._kappa))
        return np.where(inside, self._kappa[np.clip(j, 0, len(self._kappa) - 1)], 0.0)

    def poses_at(self, s_m: FloatArray, offset_m: FloatArray | float = 0.0) -> FloatArray:
        """``(N, 3)`` array of ``x_m, y_m, heading_rad`` at arc lengths ``s_m`` and offsets ``offset_m``."""
        s = np.asarray(s_m, dtype=np.float64)
        xy = self.points_at(s)
        th = self.headings_at(s, wrap=False)
        off = np.broadcast_to(np.asarray(offset_m, dtype=np.float64), s.shape)
        x = xy[:, 0] - off * np.sin(th)
        y = xy[:, 1] + off * np.cos(th)
        return np.column_stack((x, y, (th + np.pi) % (2 * np.pi) - np.pi))

    def nearest_segment(self, xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Segment-wise nearest point for ``(N, 2)`` points: ``(s_m, offset_m)`` before Newton refinement.

        Points beyond the ends project onto the extended end segments (``s`` below 0 or above the length).
        """
        pts = as_points(xy_m)
        n_seg = len(self._seg_len)
        lo = np.zeros(n_seg)
        hi = self._seg_len.copy()
        lo[0], hi[-1] = -np.inf, np.inf
        out_s = np.empty(len(pts))
        out_off = np.empty(len(pts))
        rows = max(1, _CHUNK_ENTRIES // n_seg)
        s_v = np.asarray(self._s_list[:-1])
        for r0 in range(0, len(pts), rows):
            p = pts[r0:r0 + rows]
            rel = p[:, None, :] - self._xy[None, :-1, :]
            t = rel[..., 0] * self._u[:, 0] + rel[..., 1] * self._u[:, 1]
            tc = np.clip(t, lo, hi)
            dx = rel[..., 0] - tc * self._u[:, 0]
            dy = rel[..., 1] - tc * self._u[:, 1]
            k = np.argmin(dx * dx + dy * dy, axis=1)
            rows_idx = np.arange(len(p))
            out_s[r0:r0 + rows] = s_v[k] + tc[rows_idx, k]
            cross = self._u[k, 0] * rel[rows_idx, k, 1] - self._u[k, 1] * rel[rows_idx, k, 0]
            out_off[r0:r0 + rows] = cross
        return out_s, out_off

    def project(self, xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Project ``(N, 2)`` points onto the line: ``(s_m, offset_m)`` arrays, inverse of :meth:`poses_at`.

        The segment-wise nearest point (extrapolated along the end segments, so ``s`` may be negative or exceed the
        length) seeds a few Newton steps on ``(p - P(s)) · t(θ(s)) = 0``.
        """
        pts = as_points(xy_m)
        s, _ = self.nearest_segment(pts)
        off = np.zeros_like(s)
        for _ in range(_NEWTON_STEPS):
            xy = self.points_at(s)
            th = self.headings_at(s, wrap=False)
            c, sn = np.cos(th), np.sin(th)
            rx, ry = pts[:, 0] - xy[:, 0], pts[:, 1] - xy[:, 1]
            along = rx * c + ry * sn
            off = -rx * sn + ry * c
            s = s + along / np.maximum(1.0 - self.curvatures_at(s) * off, 0.1)
        xy = self.points_at(s)
        th = self.headings_at(s, wrap=False)
        off = -(pts[:, 0] - xy[:, 0]) * np.sin(th) + (pts[:, 1] - xy[:, 1]) * np.cos(th)
        return s, off

    def offset_points(self, offset_m: float, s_from_m: float = 0.0, s_to_m: float | None = None,
                      max_step_m: float = 2.0) -> FloatArray:
        """Points of the line shifted by ``offset_m`` between two arc lengths (vertices kept), for drawing."""
        s_to = self.length_m if s_to_m is None else s_to_m
        if s_to <= s_from_m:
            return np.zeros((0, 2))
        s_v = np.asarray(self._s_list)
        inner = s_v[(s_v > s_from_m) & (s_v < s_to)]
        n = max(1, math.ceil((s_to - s_from_m) / max_step_m))
        s = np.unique(np.concatenate((np.linspace(s_from_m, s_to, n + 1), inner)))
        return self.poses_at(s, offset_m)[:, :2]


# -- WGS-84 local tangent plane ---------------------------------------------------------------------------------
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def _radii_m(lat_deg: float) -> tuple[float, float]:
    sl = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - _WGS84_E2 * sl * sl)
    meridian = _WGS84_A_M * (1.0 - _WGS84_E2) / (w * w * w)
    normal = _WGS84_A_M / w
    return meridian, normal


def local_to_geodetic(x_m: float, y_m: float, origin: GeodeticOrigin) -> tuple[float, float]:
    """Local east/north metres -> WGS-84 ``(lat_deg, lon_deg)`` on the tangent plane at ``origin``.

    First-order (equirectangular) map with the WGS-84 radii of curvature at the origin: error below 0.1 m within
    1 km of the origin, which is the scale of a road database.
    """
    meridian, normal = _radii_m(origin.lat_deg)
    lat = origin.lat_deg + math.degrees(y_m / meridian)
    lon = origin.lon_deg + math.degrees(x_m / (normal * math.cos(math.radians(origin.lat_deg))))
    return lat, lon


def geodetic_to_local(lat_deg: float, lon_deg: float, origin: GeodeticOrigin) -> tuple[float, float]:
    """Inverse of :func:`local_to_geodetic`: ``(x_m, y_m)`` east/north of ``origin``."""
    meridian, normal = _radii_m(origin.lat_deg)
    y = math.radians(lat_deg - origin.lat_deg) * meridian
    x = math.radians(lon_deg - origin.lon_deg) * normal * math.cos(math.radians(origin.lat_deg))
    return x, y
