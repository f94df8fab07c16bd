"""The immutable, indexed road database and its queries (pure: no I/O, no clocks).

Frames and units: the database's local metric frame (x east, y north, metres; headings in radians counter-clockwise
from +x). Along a section, ``s_m`` is the arc length of its reference line from its first point and ``offset_m`` the
signed lateral distance from it, positive to the left. Positions follow the continuous polyline model of
:mod:`road_db.geometry` (continuous heading, exact pose/projection round trip).

Lane bands: lane ``l`` covers offsets ``[centre_offset_m - width_m/2, centre_offset_m + width_m/2]`` wherever
``start_s_m <= s <= end_s_m`` (``end_s_m`` None = the section's end; the merge taper is still part of the lane).

This module holds :class:`RoadIndex` with its look-ups, lane, geometry and connectivity queries (downstream loops);
the point projection behind :meth:`RoadIndex.project` is in :mod:`road_db.projection` and the per-section records in
:mod:`road_db.section_entry` (their public names are re-exported here).

Build with :meth:`RoadIndex.build`; a database with structural problems (duplicate or dangling IDs, degenerate
centrelines, see :data:`road_db.validate.STRUCTURAL_CODES`) is refused with a :class:`RoadDbError`; geometric quality
problems (narrow lanes, overlapping loops, ...) are left to :func:`road_db.validate.validate`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from road_db.errors import RoadDbError
from road_db.geometry import Polyline, local_to_geodetic
from road_db.models import Connection, Intersection, Lane, Loop, RoadDatabase, Rsu, Section, SignalPlan
from road_db.projection import HEADING_PENALTY_M, Projection, Projector
from road_db.section_entry import S_TOL_M, Band, SectionEntry, bands_at, lane_in

__all__ = [
    "DOWNSTREAM_MAX_DEPTH",
    "HEADING_PENALTY_M",
    "SAME_ROW_M",
    "S_TOL_M",
    "DownstreamLoop",
    "Pose",
    "Projection",
    "RoadIndex",
    "is_green",
]

#: A loop at most this far downstream of the source loop's entry edge is in the same row (not downstream), metres.
SAME_ROW_M = 0.01
#: Default search depth of :meth:`RoadIndex.downstream_loops`: sections entered through connections.
DOWNSTREAM_MAX_DEPTH = 4


@dataclass(frozen=True, slots=True)
class Pose:
    """A pose in the local metric frame: ``x_m`` east, ``y_m`` north, ``heading_rad`` CCW from +x."""

    x_m: float
    y_m: float
    heading_rad: float


@dataclass(frozen=True, slots=True)
class DownstreamLoop:
    """A calibration point downstream of another, ``distance_m`` along the road from the source loop's entry edge."""

    loop_id: str
    section_id: str
    lane_id: str
    distance_m: float


def is_green(plan: SignalPlan, group: str, t_s: float) -> bool:
    """Whether signal ``group`` is green at time ``t_s`` (seconds on the plan's clock).

    Green while ``(t_s - offset_s) mod cycle_s`` lies in ``[start, end)``; a window with ``start > end`` wraps
    around the cycle end. Unknown groups raise ``LookupError``.
    """
    try:
        start, end = plan.green_windows_s[group]
    except KeyError:
        raise LookupError(f"unknown signal group {group!r}") from None
    phase = (t_s - plan.offset_s) % plan.cycle_s
    return start <= phase < end if start <= end else (phase >= start or phase < end)


def _path_length_m(path: list[tuple[float, float]]) -> float:
    return sum(math.hypot(x1 - x0, y1 - y0) for (x0, y0), (x1, y1) in itertools.pairwise(path))


@dataclass(frozen=True, slots=True, eq=False, repr=False, weakref_slot=True)  # weakref: per-index caches elsewhere
class RoadIndex:
    """The road database, indexed for fast pure queries. Immutable; build with :meth:`RoadIndex.build`."""

    db: RoadDatabase
    _sections: Mapping[str, SectionEntry]
    _lanes: Mapping[str, tuple[Lane, str]]
    _loops: Mapping[str, Loop]
    _rsus: Mapping[str, Rsu]
    _intersections: Mapping[str, Intersection]
    _conn_from_lane: Mapping[str, tuple[Connection, ...]]
    _conn_intersection: Mapping[int, str]
    _section_order: tuple[str, ...]
    _projector: Projector  # the segments of every section and their grid, for project
    # interned results of lane_set_at: (section id, bit mask of its bands present) -> lanes (filled on demand)
    _lane_sets: dict[tuple[str, int], tuple[Lane, ...]] = field(default_factory=dict)

    # -- construction --------------------------------------------------------------------------------------------
    @classmethod
    def build(cls, db: RoadDatabase) -> RoadIndex:
        """Index a database. Raises :class:`RoadDbError` listing its structural problems, if any."""
        from road_db.validate import STRUCTURAL_CODES, validate

        fatal = [p for p in validate(db) if p.code in STRUCTURAL_CODES]
        if fatal:
            listing = "\n".join(f"  {p.code} {p.where}: {p.message}" for p in fatal[:20])
            raise RoadDbError(f"cannot index road database {db.name!r}: {len(fatal)} structural problem(s)\n{listing}")

        loops_by_section: dict[str, list[Loop]] = {s.id: [] for s in db.sections}
        for loop in db.loops:
            loops_by_section[loop.section_id].append(loop)
        succ: dict[str, list[Connection]] = {s.id: [] for s in db.sections}
        from_lane: dict[str, list[Connection]] = {}
        conn_inter: dict[int, str] = {}
        for inter in db.intersections:
            for conn in inter.connections:
                succ[conn.from_section].append(conn)
                from_lane.setdefault(conn.from_lane, []).append(conn)
                conn_inter[id(conn)] = inter.id

        entries: dict[str, SectionEntry] = {}
        lanes: dict[str, tuple[Lane, str]] = {}
        for sec in db.sections:
            line = Polyline(sec.centreline)
            bands = tuple(
                Band(lane, lane.centre_offset_m - lane.width_m / 2, lane.centre_offset_m + lane.width_m / 2,
                     lane.start_s_m, line.length_m if lane.end_s_m is None else lane.end_s_m)
                for lane in sorted(sec.lanes, key=lambda la: la.index)
            )
            for lane in sec.lanes:
                lanes[lane.id] = (lane, sec.id)
            entries[sec.id] = SectionEntry(
                section=sec, line=line, bands=bands,
                loops=tuple(sorted(loops_by_section[sec.id], key=lambda lp: (lp.s_m, lp.lane_id))),
                successors=tuple(succ[sec.id]),
                extent_m=max(max(abs(b.lo_m), abs(b.hi_m)) for b in bands),
            )
        order = tuple(s.id for s in db.sections)
        return cls(
            db=db,
            _sections=MappingProxyType(entries),
            _lanes=MappingProxyType(lanes),
            _loops=MappingProxyType({lp.id: lp for lp in db.loops}),
            _rsus=MappingProxyType({r.id: r for r in db.rsus}),
            _intersections=MappingProxyType({i.id: i for i in db.intersections}),
            _conn_from_lane=MappingProxyType({k: tuple(v) for k, v in from_lane.items()}),
            _conn_intersection=MappingProxyType(conn_inter),
            _section_order=order,
            _projector=Projector.build([entries[i] for i in order]),
        )

    def __repr__(self) -> str:
        return (f"RoadIndex({self.db.name!r}: {len(self._sections)} sections, {len(self._lanes)} lanes, "
                f"{len(self._loops)} loops)")

    # -- look-ups ------------------------------------------------------------------------------------------------
    def _entry(self, section_id: str) -> SectionEntry:
        try:
            return self._sections[section_id]
        except KeyError:
            raise LookupError(f"unknown section {section_id!r}") from None

    @property
    def section_ids(self) -> tuple[str, ...]:
        """Section IDs in database order."""
        return self._section_order

    def section(self, section_id: str) -> Section:
        """The section with this ID (``LookupError`` if unknown)."""
        return self._entry(section_id).section

    def lane(self, lane_id: str) -> Lane:
        """The lane with this ID (``LookupError`` if unknown)."""
        try:
            return self._lanes[lane_id][0]
        except KeyError:
            raise LookupError(f"unknown lane {lane_id!r}") from None

    def lane_section_id(self, lane_id: str) -> str:
        """ID of the section a lane belongs to."""
        try:
            return self._lanes[lane_id][1]
        except KeyError:
            raise LookupError(f"unknown lane {lane_id!r}") from None

    def loop(self, loop_id: str) -> Loop:
        """The loop with this ID (``LookupError`` if unknown)."""
        try:
            return self._loops[loop_id]
        except KeyError:
            raise LookupError(f"unknown loop {loop_id!r}") from None

    def rsu(self, rsu_id: str) -> Rsu:
        """The RSU with this ID (``LookupError`` if unknown)."""
        try:
            return self._rsus[rsu_id]
        except KeyError:
            raise LookupError(f"unknown RSU {rsu_id!r}") from None

    def intersection(self, intersection_id: str) -> Intersection:
        """The intersection with this ID (``LookupError`` if unknown)."""
        try:
            return self._intersections[intersection_id]
        except KeyError:
            raise LookupError(f"unknown intersection {intersection_id!r}") from None

    def intersection_of(self, conn: Connection) -> Intersection:
        """The intersection a connection (an object from this index's database) belongs to."""
        try:
            return self._intersections[self._conn_intersection[id(conn)]]
        except KeyError:
            raise LookupError(f"connection {conn.from_lane} -> {conn.to_lane} is not from this database") from None

    def polyline(self, section_id: str) -> Polyline:
        """The section's reference line as a :class:`~road_db.geometry.Polyline`."""
        return self._entry(section_id).line

    def section_length_m(self, section_id: str) -> float:
        """Arc length of the section's reference line, metres."""
        return self._entry(section_id).line.length_m

    def loops_on_section(self, section_id: str) -> list[Loop]:
        """Loops on a section, sorted by ``s_m`` (then lane ID)."""
        return list(self._entry(section_id).loops)

    # -- geometry ------------------------------------------------------------------------------------------------
    def pose_at(self, section_id: str, s_m: float, offset_m: float = 0.0) -> Pose:
        """Pose at arc length ``s_m`` and lateral offset ``offset_m`` (left +) of a section; heading = road direction.

        ``s_m`` outside ``[0, length]`` extrapolates along the end segments.
        """
        x, y, th = self._entry(section_id).line.pose_at(s_m, offset_m)
        return Pose(x, y, th)

    def curvature_at(self, section_id: str, s_m: float) -> float:
        """Curvature of the reference line at ``s_m``, 1/m, positive turning left."""
        return self._entry(section_id).line.curvature_at(s_m)

    def to_geodetic(self, x_m: float, y_m: float) -> tuple[float, float] | None:
        """WGS-84 ``(lat_deg, lon_deg)`` of a local point, None when the database has no geodetic origin."""
        origin = self.db.frame.geodetic_origin
        return None if origin is None else local_to_geodetic(x_m, y_m, origin)

    # -- lanes ---------------------------------------------------------------------------------------------------
    def lanes_at(self, section_id: str, s_m: float) -> list[Lane]:
        """Lanes that exist at ``s_m`` (``start_s_m <= s <= end``), in index order; empty outside the section."""
        return [b.lane for b in bands_at(self._entry(section_id), s_m)]

    def lane_set_at(self, section_id: str, s_m: float) -> tuple[Lane, ...]:
        """:meth:`lanes_at` as a tuple, the same object each time for the same lanes of a section (a caller can key
        what it derives from the lanes on it, holding on to the tuple)."""
        entry = self._entry(section_id)
        mask = 0
        if not (s_m < -S_TOL_M or s_m > entry.line.length_m + S_TOL_M):  # the tests of bands_at
            bit = 1
            for b in entry.bands:
                if b.start_s_m - S_TOL_M <= s_m <= b.end_s_m + S_TOL_M:
                    mask |= bit
                bit <<= 1
        key = (section_id, mask)
        found = self._lane_sets.get(key)
        if found is None:
            found = self._lane_sets.setdefault(key, tuple(b.lane for k, b in enumerate(entry.bands) if mask >> k & 1))
        return found

    def lane_at(self, section_id: str, s_m: float, offset_m: float) -> Lane | None:
        """The lane whose band contains ``offset_m`` at ``s_m`` (on a shared edge the lower index wins), or None."""
        return lane_in(self._entry(section_id), s_m, offset_m)

    def distance_to_stop_line_m(self, section_id: str, s_m: float) -> float | None:
        """``stop_line_s_m - s_m`` (negative once past it), or None when the section has no stop line."""
        stop = self._entry(section_id).section.stop_line_s_m
        return None if stop is None else stop - s_m

    # -- projection ----------------------------------------------------------------------------------------------
    def project_many(self, xy_m: np.ndarray, section_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Project ``(N, 2)`` points onto one section: ``(s_m, offset_m)`` arrays (vectorised, exact inverse of
        :meth:`pose_at`; ``s`` may fall outside ``[0, length]`` beyond the ends)."""
        return self._entry(section_id).line.project(np.asarray(xy_m, dtype=np.float64))

    def project(self, x_m: float, y_m: float, heading_rad: float | None = None,
                section_ids: Iterable[str] | None = None, *, max_distance_m: float = 30.0) -> Projection | None:
        """Project a point onto the best-matching section (optionally only among ``section_ids``).

        Each candidate section scores the point's distance to its drivable lanes (0 inside a lane band, counting the
        overshoot beyond its ends), plus, when ``heading_rad`` is given, ``HEADING_PENALTY_M * (1 - cos Δ) / 2`` for
        the difference to the road direction (so heading separates the two directions of a road that share a
        reference line). Returns None when no section's lanes are within ``max_distance_m``, and for a point that is
        not finite (a non-finite heading counts as no heading).
        """
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return None
        if heading_rad is not None and not math.isfinite(heading_rad):
            heading_rad = None
        if section_ids is not None:
            ids = list(section_ids)
            for sid in ids:
                self._entry(sid)
            return self._projector.project_on(x_m, y_m, heading_rad, ids, max_distance_m)
        return self._projector.project(x_m, y_m, heading_rad, max_distance_m)

    # -- connectivity --------------------------------------------------------------------------------------------
    def successors(self, section_id: str) -> list[Connection]:
        """Legal connections leaving a section (database order)."""
        return list(self._entry(section_id).successors)

    def connections_from_lane(self, lane_id: str) -> list[Connection]:
        """Legal connections leaving a lane (database order); empty for a lane without any (e.g. a dropped lane)."""
        self.lane(lane_id)
        return list(self._conn_from_lane.get(lane_id, ()))

    def connection_length_m(self, conn: Connection) -> float:
        """Length of a connection's path through the intersection, metres (0 for an empty path)."""
        return _path_length_m(conn.path)

    def connection_polyline(self, conn: Connection) -> Polyline | None:
        """A connection's path as a polyline (None when it has fewer than two distinct points)."""
        try:
            return Polyline(conn.path)
        except ValueError:
            return None

    def downstream_loops(self, loop_id: str, *, max_depth: int = DOWNSTREAM_MAX_DEPTH) -> list[DownstreamLoop]:
        """The next calibration points after a loop, with along-road distances from its entry edge.

        Rule: a vehicle that passed the loop's entry edge at ``s0`` on section S may change to any lane of S and
        leave S by any of its connections. Searching forward along every path:

        * on S itself, the loops whose entry edge lies more than ``SAME_ROW_M`` after ``s0`` (on any lane) are
          candidates; on a section entered through a connection, all its loops are;
        * on each section of the path, the "next row" is the first candidate loop of every lane; if there is one,
          the path stops there, otherwise it continues through all the section's connections (not re-entering a
          section already on the path) up to ``max_depth`` connections deep.

        The distance to a loop is the remaining length of S after ``s0``, plus, for each connection followed, its path
        length and the full length of intermediate sections, plus the loop's ``s_m`` on its section. A loop reached by
        several paths keeps its shortest distance. The result is sorted by distance, then loop ID.
        """
        src = self.loop(loop_id)
        found: dict[str, DownstreamLoop] = {}
        stack: list[tuple[str, float, float, int, frozenset[str]]] = [
            (src.section_id, src.s_m + SAME_ROW_M, 0.0 - src.s_m, 0, frozenset({src.section_id}))
        ]
        while stack:
            section_id, after_s, base_m, depth, visited = stack.pop()
            entry = self._sections[section_id]
            row: dict[str, Loop] = {}
            for lp in entry.loops:
                if lp.s_m > after_s and lp.id != loop_id and lp.lane_id not in row:
                    row[lp.lane_id] = lp
            if row:
                for lp in row.values():
                    dist = base_m + lp.s_m
                    old = found.get(lp.id)
                    if old is None or dist < old.distance_m:
                        found[lp.id] = DownstreamLoop(lp.id, lp.section_id, lp.lane_id, dist)
                continue
            if depth >= max_depth:
                continue
            end_m = base_m + entry.line.length_m
            for conn in entry.successors:
                if conn.to_section in visited:
                    continue
                stack.append((conn.to_section, -math.inf, end_m + _path_length_m(conn.path), depth + 1,
                              visited | {conn.to_section}))
        return sorted(found.values(), key=lambda d: (d.distance_m, d.loop_id))
