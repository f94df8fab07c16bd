"""Whole-database consistency checks (pure): :func:`validate` lists every problem, it never stops at the first.

Single records are already checked by the pydantic models (:mod:`road_db.models`); this module checks what only the
whole database can tell. Each :class:`Problem` has a stable ``code`` (listed in :data:`CODES`), a ``where`` naming
the record by its position and ID (``sections[2].lanes[0] (e_link_0)``) and a human-readable ``message``.
Units are metres (``s_m`` along a section's reference line, offsets left +).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass

from protocol.ids import OFF_MAP_SECTION
from road_db.geometry import Polyline, polyline_length_m, segment_lengths_m, self_intersections
from road_db.models import Connection, Intersection, Lane, RoadDatabase, Section

#: Narrowest acceptable lane, metres.
MIN_LANE_WIDTH_M = 2.0
#: Segments shorter than this are reported as zero-length, metres.
MIN_SEGMENT_M = 1e-3
#: Slack for positions along a section and for lane-band overlaps, metres.
TOL_M = 0.01
#: How far a connection path's ends may be from the from-lane's end / the to-lane's start, metres.
CONNECTION_GAP_M = 2.0

CODES: dict[str, str] = {
    "duplicate-id": "two records of the same kind (or two lanes anywhere) share an ID",
    "reserved-id": f"a section named {OFF_MAP_SECTION!r}: the key chunk of positions on no section",
    "dangling-id": "a reference to a section, lane, loop or RSU that does not exist",
    "degenerate-centreline": "a centreline whose points all coincide",
    "zero-length-segment": "two consecutive centreline points coincide",
    "self-intersecting-centreline": "a centreline crosses or folds back onto itself",
    "lane-too-narrow": f"a lane narrower than {MIN_LANE_WIDTH_M} m",
    "lane-index-duplicate": "two lanes of a section share an index",
    "lane-index-order": "lane indices do not increase from right to left (index 0 must be rightmost)",
    "lane-range": "a lane's [start_s_m, end_s_m] is empty or outside its section, or its taper is longer than it",
    "lanes-overlap": "two lanes of a section overlap laterally where both exist",
    "stop-line-beyond-section": "a stop line beyond the section's end",
    "loop-lane-not-on-section": "a loop's lane belongs to another section",
    "loop-beyond-section": "a loop's detection zone extends beyond its section's end",
    "loop-outside-lane": "a loop's detection zone lies (partly) where its lane does not exist",
    "loops-overlap": "two loops on the same lane with overlapping detection zones",
    "rsu-loop-mismatch": "an RSU's loop list disagrees with the loops' rsu_id",
    "connection-lane-not-on-section": "a connection's from/to lane is not on its from/to section",
    "connection-lane-range": "a connection leaves a lane that ends early or enters a lane that starts late",
    "connection-geometry": f"a connection path that starts/ends more than {CONNECTION_GAP_M} m from its lanes",
    "duplicate-connection": "the same lane-to-lane connection listed twice",
    "signal-group-unknown": "a connection's signal group is not in its intersection's signal plan",
    "signal-window-invalid": "a green window outside [0, cycle] or of zero length",
}

#: Problems that make the database unusable for :class:`road_db.index.RoadIndex` (it refuses to build).
STRUCTURAL_CODES = frozenset({"duplicate-id", "reserved-id", "dangling-id", "degenerate-centreline",
                              "loop-lane-not-on-section", "connection-lane-not-on-section"})


@dataclass(frozen=True, slots=True)
class Problem:
    """One consistency problem: ``code`` (see :data:`CODES`), ``where`` (record path and ID), ``message``."""

    code: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.code} {self.where}: {self.message}"


@dataclass(frozen=True, slots=True)
class _LaneRef:
    lane: Lane
    section: Section
    where: str


def validate(db: RoadDatabase) -> list[Problem]:
    """Every consistency problem of a database, in file order (sections, loops, RSUs, intersections)."""
    out: list[Problem] = []
    lengths: dict[str, float] = {}
    lines: dict[str, Polyline] = {}
    for i, sec in enumerate(db.sections):
        lengths.setdefault(sec.id, polyline_length_m(sec.centreline))
        if sec.id not in lines and lengths[sec.id] > MIN_SEGMENT_M:
            lines[sec.id] = Polyline(sec.centreline)
        out.extend(_check_section(sec, f"sections[{i}]", sec.id))
    out.extend(_duplicates("section", [(f"sections[{i}]", s.id) for i, s in enumerate(db.sections)]))
    lane_refs: dict[str, _LaneRef] = {}
    lane_items = []
    for i, sec in enumerate(db.sections):
        for j, lane in enumerate(sec.lanes):
            where = f"sections[{i}].lanes[{j}]"
            lane_items.append((where, lane.id))
            lane_refs.setdefault(lane.id, _LaneRef(lane, sec, where))
    out.extend(_duplicates("lane", lane_items))
    sections = {s.id: s for s in db.sections}
    out.extend(_check_loops(db, sections, lengths, lane_refs))
    out.extend(_check_rsus(db))
    out.extend(_duplicates("intersection", [(f"intersections[{i}]", x.id) for i, x in enumerate(db.intersections)]))
    for i, inter in enumerate(db.intersections):
        out.extend(_check_intersection(inter, f"intersections[{i}]", sections, lines, lane_refs))
    return out


def _duplicates(kind: str, items: list[tuple[str, str]]) -> list[Problem]:
    counts = Counter(ident for _, ident in items)
    first: dict[str, str] = {}
    out = []
    for where, ident in items:
        if counts[ident] > 1:
            if ident in first:
                out.append(Problem("duplicate-id", f"{where} ({ident})", f"{kind} ID {ident!r} already used at "
                                   f"{first[ident]}"))
            else:
                first[ident] = where
    return out


def _lane_end_m(lane: Lane, length_m: float) -> float:
    return length_m if lane.end_s_m is None else lane.end_s_m


# -- sections ----------------------------------------------------------------------------------------------------
def _check_section(sec: Section, path: str, ident: str) -> list[Problem]:
    out: list[Problem] = []
    where = f"{path} ({ident})"
    if sec.id == OFF_MAP_SECTION:  # its vehicles' positions would read as off the map (protocol.keys)
        out.append(Problem("reserved-id", where, f"section ID {OFF_MAP_SECTION!r} is reserved for positions on no "
                           "section"))
    seg = segment_lengths_m(sec.centreline)
    length = float(seg.sum())
    if length <= MIN_SEGMENT_M:
        out.append(Problem("degenerate-centreline", where, f"centreline has length {length:.6g} m"))
        return out
    for k in [int(k) for k in (seg < MIN_SEGMENT_M).nonzero()[0]]:
        out.append(Problem("zero-length-segment", f"{where}.centreline[{k}]",
                           f"points {k} and {k + 1} coincide ({seg[k]:.3g} m apart)"))
    for i, j in self_intersections(sec.centreline):
        out.append(Problem("self-intersecting-centreline", f"{where}.centreline",
                           f"segment {i} ({i}->{i + 1}) intersects segment {j} ({j}->{j + 1})"))
    if sec.stop_line_s_m is not None and sec.stop_line_s_m > length + TOL_M:
        out.append(Problem("stop-line-beyond-section", where,
                           f"stop_line_s_m {sec.stop_line_s_m:.2f} m beyond the section's length {length:.2f} m"))
    out.extend(_check_lanes(sec, path, length))
    return out


def _check_lanes(sec: Section, path: str, length: float) -> list[Problem]:
    out: list[Problem] = []
    where = f"{path} ({sec.id})"
    lanes = list(enumerate(sec.lanes))
    for j, lane in lanes:
        lw = f"{path}.lanes[{j}] ({lane.id})"
        if lane.width_m < MIN_LANE_WIDTH_M:
            out.append(Problem("lane-too-narrow", lw, f"width {lane.width_m:.2f} m < {MIN_LANE_WIDTH_M} m"))
        end = _lane_end_m(lane, length)
        if lane.start_s_m >= end - TOL_M:
            out.append(Problem("lane-range", lw, f"empty range: start_s_m {lane.start_s_m:.2f} >= end {end:.2f} m"))
        if end > length + TOL_M:
            out.append(Problem("lane-range", lw, f"end_s_m {end:.2f} m beyond the section's length {length:.2f} m"))
        if lane.taper_m > max(end - lane.start_s_m, 0.0) + TOL_M:
            out.append(Problem("lane-range", lw, f"taper {lane.taper_m:.2f} m longer than the lane "
                                                 f"({max(end - lane.start_s_m, 0.0):.2f} m)"))
    by_index = Counter(lane.index for lane in sec.lanes)
    for idx, n in sorted(by_index.items()):
        if n > 1:
            ids = [lane.id for lane in sec.lanes if lane.index == idx]
            out.append(Problem("lane-index-duplicate", where, f"lanes {', '.join(ids)} share index {idx}"))
    ordered = sorted(sec.lanes, key=lambda la: la.index)
    for right, left in itertools.pairwise(ordered):
        if right.index != left.index and right.centre_offset_m >= left.centre_offset_m:
            out.append(Problem("lane-index-order", where,
                               f"lane {right.id} (index {right.index}, offset {right.centre_offset_m:+.2f} m) is not "
                               f"right of lane {left.id} (index {left.index}, offset {left.centre_offset_m:+.2f} m)"))
    for a_pos, (_, a) in enumerate(lanes):
        for _, b in lanes[a_pos + 1:]:
            s_overlap = min(_lane_end_m(a, length), _lane_end_m(b, length)) - max(a.start_s_m, b.start_s_m)
            lat = (min(a.centre_offset_m + a.width_m / 2, b.centre_offset_m + b.width_m / 2)
                   - max(a.centre_offset_m - a.width_m / 2, b.centre_offset_m - b.width_m / 2))
            if s_overlap > TOL_M and lat > TOL_M:
                out.append(Problem("lanes-overlap", where,
                                   f"lanes {a.id} and {b.id} overlap by {lat:.2f} m laterally over {s_overlap:.1f} m"))
    return out


# -- loops and RSUs ----------------------------------------------------------------------------------------------
def _check_loops(db: RoadDatabase, sections: dict[str, Section], lengths: dict[str, float],
                 lanes: dict[str, _LaneRef]) -> list[Problem]:
    out = _duplicates("loop", [(f"loops[{k}]", lp.id) for k, lp in enumerate(db.loops)])
    rsu_ids = {r.id for r in db.rsus}
    by_lane: dict[str, list[tuple[int, str]]] = {}
    for k, lp in enumerate(db.loops):
        where = f"loops[{k}] ({lp.id})"
        if lp.rsu_id not in rsu_ids:
            out.append(Problem("dangling-id", where, f"rsu_id {lp.rsu_id!r}: no such RSU"))
        if lp.section_id not in sections:
            out.append(Problem("dangling-id", where, f"section_id {lp.section_id!r}: no such section"))
        ref = lanes.get(lp.lane_id)
        if ref is None:
            out.append(Problem("dangling-id", where, f"lane_id {lp.lane_id!r}: no such lane"))
        elif lp.section_id in sections and ref.section.id != lp.section_id:
            out.append(Problem("loop-lane-not-on-section", where,
                               f"lane {lp.lane_id!r} is on section {ref.section.id!r}, not {lp.section_id!r}"))
        if lp.section_id not in sections:
            continue
        length = lengths[lp.section_id]
        zone_end = lp.s_m + lp.length_m
        if zone_end > length + TOL_M:
            out.append(Problem("loop-beyond-section", where, f"detection zone [{lp.s_m:.2f}, {zone_end:.2f}] m "
                                                             f"beyond the section's length {length:.2f} m"))
        if ref is not None and ref.section.id == lp.section_id:
            lane_end = _lane_end_m(ref.lane, length)
            if lp.s_m < ref.lane.start_s_m - TOL_M or zone_end > lane_end + TOL_M:
                out.append(Problem("loop-outside-lane", where,
                                   f"detection zone [{lp.s_m:.2f}, {zone_end:.2f}] m outside lane {lp.lane_id}'s "
                                   f"range [{ref.lane.start_s_m:.2f}, {lane_end:.2f}] m"))
            by_lane.setdefault(lp.lane_id, []).append((k, lp.id))
    loops = db.loops
    for lane_id, items in by_lane.items():
        ordered = sorted(items, key=lambda it: loops[it[0]].s_m)
        for (ka, ida), (kb, idb) in itertools.pairwise(ordered):
            a, b = loops[ka], loops[kb]
            if b.s_m < a.s_m + a.length_m - TOL_M:
                out.append(Problem("loops-overlap", f"loops[{kb}] ({idb})",
                                   f"detection zone [{b.s_m:.2f}, {b.s_m + b.length_m:.2f}] m overlaps loop {ida} "
                                   f"[{a.s_m:.2f}, {a.s_m + a.length_m:.2f}] m on lane {lane_id}"))
    return out


def _check_rsus(db: RoadDatabase) -> list[Problem]:
    out = _duplicates("RSU", [(f"rsus[{k}]", r.id) for k, r in enumerate(db.rsus)])
    loops = {lp.id: lp for lp in db.loops}
    listed_by: dict[str, set[str]] = {}
    for k, rsu in enumerate(db.rsus):
        where = f"rsus[{k}] ({rsu.id})"
        for loop_id, n in Counter(rsu.loop_ids).items():
            if n > 1:
                out.append(Problem("rsu-loop-mismatch", where, f"loop {loop_id!r} listed {n} times"))
        for loop_id in dict.fromkeys(rsu.loop_ids):
            lp = loops.get(loop_id)
            if lp is None:
                out.append(Problem("dangling-id", where, f"loop_ids: {loop_id!r}: no such loop"))
                continue
            listed_by.setdefault(loop_id, set()).add(rsu.id)
            if lp.rsu_id != rsu.id:
                out.append(Problem("rsu-loop-mismatch", where,
                                   f"lists loop {loop_id!r}, whose rsu_id is {lp.rsu_id!r}"))
    rsu_ids = {r.id for r in db.rsus}
    for k, lp in enumerate(db.loops):
        if lp.rsu_id in rsu_ids and lp.rsu_id not in listed_by.get(lp.id, set()):
            out.append(Problem("rsu-loop-mismatch", f"loops[{k}] ({lp.id})",
                               f"rsu_id is {lp.rsu_id!r}, but that RSU's loop_ids does not list it"))
    return out


# -- intersections -----------------------------------------------------------------------------------------------
def _check_intersection(inter: Intersection, path: str, sections: dict[str, Section], lines: dict[str, Polyline],
                        lanes: dict[str, _LaneRef]) -> list[Problem]:
    out: list[Problem] = []
    where = f"{path} ({inter.id})"
    plan = inter.signal_plan
    if plan is not None:
        for group, (start, end) in plan.green_windows_s.items():
            if not (0.0 <= start <= plan.cycle_s and 0.0 <= end <= plan.cycle_s) or start == end:
                out.append(Problem("signal-window-invalid", f"{where}.signal_plan",
                                   f"group {group!r}: window ({start}, {end}) s not a non-empty window in "
                                   f"[0, {plan.cycle_s}] s"))
    seen: dict[tuple[str, str], int] = {}
    for j, conn in enumerate(inter.connections):
        cw = f"{path}.connections[{j}] ({conn.from_lane}->{conn.to_lane})"
        key = (conn.from_lane, conn.to_lane)
        if key in seen:
            out.append(Problem("duplicate-connection", cw, f"same lanes as connections[{seen[key]}]"))
        seen.setdefault(key, j)
        out.extend(_check_connection(conn, cw, sections, lines, lanes))
        if conn.signal_group is not None and (plan is None or conn.signal_group not in plan.green_windows_s):
            have = "no signal plan" if plan is None else f"plan groups: {', '.join(sorted(plan.green_windows_s))}"
            out.append(Problem("signal-group-unknown", cw, f"signal_group {conn.signal_group!r} not in the "
                                                           f"intersection's plan ({have})"))
    return out


def _check_connection(conn: Connection, cw: str, sections: dict[str, Section], lines: dict[str, Polyline],
                      lanes: dict[str, _LaneRef]) -> list[Problem]:
    out: list[Problem] = []
    ok = True
    for role, sec_id, lane_id in (("from", conn.from_section, conn.from_lane), ("to", conn.to_section, conn.to_lane)):
        if sec_id not in sections:
            out.append(Problem("dangling-id", cw, f"{role}_section {sec_id!r}: no such section"))
            ok = False
        ref = lanes.get(lane_id)
        if ref is None:
            out.append(Problem("dangling-id", cw, f"{role}_lane {lane_id!r}: no such lane"))
            ok = False
        elif sec_id in sections and ref.section.id != sec_id:
            out.append(Problem("connection-lane-not-on-section", cw,
                               f"{role}_lane {lane_id!r} is on section {ref.section.id!r}, not {sec_id!r}"))
            ok = False
    if not ok:
        return out
    src, dst = lanes[conn.from_lane], lanes[conn.to_lane]
    src_line, dst_line = lines.get(conn.from_section), lines.get(conn.to_section)
    if src_line is None or dst_line is None:
        return out  # degenerate centreline, reported with its section
    src_len = src_line.length_m
    src_end = _lane_end_m(src.lane, src_len)
    if src_end < src_len - TOL_M:
        out.append(Problem("connection-lane-range", cw, f"from_lane {conn.from_lane} ends at {src_end:.2f} m, before "
                                                        f"its section's end ({src_len:.2f} m)"))
    if dst.lane.start_s_m > TOL_M:
        out.append(Problem("connection-lane-range", cw, f"to_lane {conn.to_lane} starts at {dst.lane.start_s_m:.2f} m, "
                                                        "not at its section's start"))
    if len(conn.path) >= 2:
        p0 = src_line.pose_at(src_end, src.lane.centre_offset_m)
        p1 = dst_line.pose_at(dst.lane.start_s_m, dst.lane.centre_offset_m)
        gap0 = math.hypot(conn.path[0][0] - p0[0], conn.path[0][1] - p0[1])
        gap1 = math.hypot(conn.path[-1][0] - p1[0], conn.path[-1][1] - p1[1])
        if gap0 > CONNECTION_GAP_M:
            out.append(Problem("connection-geometry", cw, f"path starts {gap0:.2f} m from the end of {conn.from_lane}"))
        if gap1 > CONNECTION_GAP_M:
            out.append(Problem("connection-geometry", cw, f"path ends {gap1:.2f} m from the start of {conn.to_lane}"))
    return out
